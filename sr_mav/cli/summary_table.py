"""The mission summary of ``sr-mav mission`` and ``sr-mav fly`` as the two-column table a person reads."""

from __future__ import annotations


def format_summary(s: dict) -> str:
    """The mission summary as a two-column table."""
    rows = [
        ("governor", s["governor"]),
        ("seed", s["seed"]),
        ("noise sigma", f"{s['noise_sigma']:g} m"),
        ("attack", s.get("attack", "none")),
        ("reached goal", "yes" if s["reached_goal"] else "NO"),
        ("mission time", f"{s['mission_time_s']:.2f} s"),
        ("bound (any safe governor)", f"{s['min_mission_time_s']:.2f} s" if "min_mission_time_s" in s else "-"),
        ("SR cycles", s["cycles"]),
        ("mean alpha", f"{s['alpha_mean']:.4f}"),
        ("B points mean / max", f"{s['b_point_mean']:.5f} / {s['b_point_max']:.5f}"),
        ("max ||x-x_sp||_P^2 in MC", f"{s['max_pnorm_mc']:.5f}"),
        ("max ||x-x_sp||_P^2", f"{s['max_pnorm']:.5f}"),
        ("MC windows above rho_m", s["safety_violations"]),
        ("left E(1)", "YES" if s["left_safe_set"] else "no"),
        ("terminated", "YES" if s["terminated"] else "no"),
        ("final position error", f"{s['final_error_m']:.4f} m"),
        ("wall time", f"{s['wall_s']:.2f} s"),
    ]
    if s.get("protected_timer_rollbacks"):
        rows.insert(-1, ("protected-timer rollbacks", s["protected_timer_rollbacks"]))
    if s.get("max_pnorm_by_phase"):
        rows.insert(-3, ("max ||x-x_sp||_P^2 SC/MC/RB", " / ".join(f"{s['max_pnorm_by_phase'][k]:.4f}"
                                                                    for k in ("SC", "MC", "RB"))))
    if "clock" in s:
        rows.append(("clock", s["clock"]))
        timing = s.get("timing") or {}
        if timing.get("flight_loop_s"):
            rows.append(("start-up / SR loop", f"{timing['startup_s']:.2f} s / {timing['flight_loop_s']:.2f} s "
                                               f"({timing['flight_loop_realtime_factor']:.1f}x real time)"))
        lat = s["companion"]["reaction_latency_ms"]
        rows.append(("companion reaction p50/p99", f"{lat['p50']:.3f} / {lat['p99']:.3f} ms"))
        if s["clock"] == "realtime":
            late = s["fc"]["tick_lateness_ms"]
            rows.append(("FC tick lateness p50/p99", f"{late['p50']:.3f} / {late['p99']:.3f} ms"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
