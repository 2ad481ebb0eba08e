"""The governor-only SR audit and the mission summary of a companion log, from one
:class:`~sr_mav.logs.companion_report.CompanionPass`.

Per step (a ``checkpoint`` or ``step`` record, or a setpoint change on the wire in a log that predates
``step`` records): its SC duration since the previous cycle's end and whether T_est had passed, the SC test
``||x_hat - x_sp||_P^2 <= rho_s`` on the estimate of the step's tick (the one the supervisor decided on), the
B point against the new setpoint, the largest pnorm on the estimate in the T_MC window after it (ticks
``tick .. tick + T_MC``), the largest until the next step (``cycle_max``: governor-only, no rollback ends
the window at T_MC, so the state keeps converging on the new setpoint for the whole cycle), and the step
length. Everything is on the estimate: there is no ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sr_mav.vehicle.frames import paper_to_ned

AUDIT_COLUMNS = ("cycle", "kind", "tick", "t_s", "sc_start_tick", "sc_ticks", "sc_s", "t_est_ok", "sc_test_pnorm",
                 "sc_condition_ok", "b_point", "b_ok", "mc_max", "mc_samples", "mc_ok", "cycle_max", "complete",
                 "step_m", "alpha", "findings")
"""The columns of a companion log's ``audit.csv`` (one row per step)."""


def _window(state) -> tuple[int | None, int | None, str]:
    """The mission's first and last FC tick: the companion's SR_START/SR_END, else the steps and the log's end."""
    rep = state.report
    if "SR_START" in rep and "SR_END" in rep:
        return int(rep["SR_START"]), int(rep["SR_END"]), "companion report"
    ticks = state.ticks
    first = min((s["tick"] for s in state.steps + state.wire_steps), default=None)
    return first, (ticks[-1] if len(ticks) else None), "first step (no companion report)"


def _steps(state, start: int | None, end: int | None) -> list[dict]:
    """The recorded steps; in a log without ``step`` records (governor-only before they existed), with the
    setpoint changes on the wire that no record covers."""
    steps = list(state.steps)
    if not state.kinds.get("step") and not state.kinds.get("rollback"):
        recorded = {s["tick"] for s in steps}
        steps += [s for s in state.wire_steps if s["tick"] not in recorded]
        steps.sort(key=lambda s: s["tick"])
    if start is None:
        return steps
    return [s for s in steps if start < s["tick"] and (end is None or s["tick"] <= end)]


def build_audit(state, truncated: bool) -> dict:
    t = state.timing
    dt = t.dt_ms / 1000
    start, end, start_from = _window(state)
    rows = []
    sc_start = start if start_from == "companion report" else None
    last_tick = state.ticks[-1] if len(state.ticks) else -1
    for i, s in enumerate(_steps(state, start, end)):
        sc_ticks = None if sc_start is None else s["tick"] - sc_start
        findings = []
        row = {"cycle": s["cycle"] if s["cycle"] is not None else i + 1, "kind": s["kind"], "tick": s["tick"],
               "t_s": None if start is None else round((s["tick"] - start) * dt, 9), "sc_start_tick": sc_start,
               "sc_ticks": sc_ticks, "sc_s": None if sc_ticks is None else round(sc_ticks * dt, 9),
               "t_est_ok": None if sc_ticks is None else sc_ticks >= t.n_est,
               "sc_test_pnorm": s["sc_test_pnorm"],
               "sc_condition_ok": t.cp_condition_ok(s["sc_test_pnorm"], s["b_point"]),  # governed: the MC start
               "b_point": s["b_point"], "b_ok": None if s["b_point"] is None else s["b_point"] <= t.rho_m,
               "mc_max": s["mc_max"], "mc_samples": s["mc_samples"],
               "mc_ok": None if s["mc_max"] is None else s["mc_max"] <= t.rho_m,
               "complete": last_tick >= s["tick"] + t.n_mc, "step_m": s["step_m"], "alpha": s["alpha"]}
        for name, key in (("t_est", "t_est_ok"), ("sc_condition", "sc_condition_ok"), ("b_point", "b_ok"),
                          ("mc_max", "mc_ok")):
            if row[key] is False:
                findings.append(name)
        if s["sc_test_pnorm"] is None:
            findings.append("no_estimate")
        row["findings"] = findings
        rows.append(row)
        sc_start = s["resume_tick"]
    ticks = np.frombuffer(state.ticks, dtype=np.int64)
    pn = np.frombuffer(state.pnorms, dtype=np.float64)
    inside = np.ones(len(ticks), dtype=bool) if start is None else (ticks >= start) & (ticks <= (end or ticks[-1]))
    pn_in = pn[inside]
    _cycle_maxima(rows, ticks[inside], pn_in, t.rho_m)
    outside_ticks = int(np.sum(pn_in > 1.0))
    return {
        "ground_truth": False,
        "source": "estimate",
        "sr_commands": bool(state.kinds.get("rollback")) and not state.kinds.get("step"),
        "timing": {"dt_control_s": dt, "n_est": t.n_est, "n_mc": t.n_mc, "n_rb": t.n_rb, "rho_s": t.rho_s,
                   "rho_m": t.rho_m, "sc_exit": t.sc_exit},
        "mission_start_tick": start, "mission_end_tick": end, "mission_start_from": start_from,
        "cycles": len(rows),
        "steps_from_wire": sum(r["kind"] == "setpoint" for r in rows),
        "sc_test_failed": sum(r["t_est_ok"] is False or r["sc_condition_ok"] is False for r in rows),
        "t_est_failed": sum(r["t_est_ok"] is False for r in rows),
        "sc_condition_failed": sum(r["sc_condition_ok"] is False for r in rows),
        "no_estimate": sum(r["sc_test_pnorm"] is None for r in rows),
        "b_above_rho_m": sum(r["b_ok"] is False for r in rows),
        "mc_above_rho_m": sum(r["mc_ok"] is False for r in rows),
        "cycles_above_rho_m": sum("cycle_max" in r["findings"] for r in rows),
        "estimates": int(len(pn_in)),
        "max_pnorm": float(pn_in.max()) if len(pn_in) else 0.0,
        "outside_e1_ticks": outside_ticks,
        "outside_e1_s": round(outside_ticks * dt, 9),
        "final_position_ned": _last_position(state, inside),
        "truncated": truncated,
        "rows": rows,
    }


def _cycle_maxima(rows: list[dict], ticks: np.ndarray, pn: np.ndarray, rho_m: float) -> None:
    """Each row's ``cycle_max``: the largest pnorm from its step to the next step (or the mission's end);
    a finding ``cycle_max`` (a notice: the paper's safety level covers the T_MC window only) above rho_m."""
    for i, r in enumerate(rows):
        lo = np.searchsorted(ticks, r["tick"])
        hi = np.searchsorted(ticks, rows[i + 1]["tick"]) if i + 1 < len(rows) else len(ticks)
        seg = pn[lo + 1:hi]
        r["cycle_max"] = max([float(seg.max()) if len(seg) else 0.0, *([r["b_point"]] if r["b_point"] else [])])
        if r["cycle_max"] > rho_m:
            r["findings"].append("cycle_max")


def _last_position(state, inside: np.ndarray) -> list[float] | None:
    """The last estimated position in the mission window (mission coordinates, NED), or None."""
    idx = np.flatnonzero(inside)
    if not len(idx):
        return None
    i = int(idx[-1])
    return [float(v) for v in state.xyz[3 * i:3 * i + 3]]


def build_summary(state, audit: dict, path: Path, truncated: bool) -> dict:
    rep, t, rows = state.report, state.timing, audit["rows"]
    b_points = [r["b_point"] for r in rows if r["b_point"] is not None]
    windows = [r["mc_max"] for r in rows if r["mc_max"] is not None]
    max_pnorm = max([audit["max_pnorm"], *windows])
    has_report = {"SR_START", "SR_END", "SR_DONE"} <= set(rep)
    alphas = [r["alpha"] for r in rows if r["alpha"] is not None]
    goal = paper_to_ned(state.config["mission"]["goal"]) if "mission" in state.config else None
    final = audit["final_position_ned"]
    rho_terminate = state.config.get("sr", {}).get("rho_terminate", 10.0)
    return {
        "governor": rep.get("governor", state.run.get("governor")),
        "source": "companion",
        "ground_truth": False,
        "sr_commands": audit["sr_commands"],
        "reached_goal": bool(rep.get("SR_DONE", 0)),
        "mission_time_s": round((rep["SR_END"] - rep["SR_START"]) * t.dt_ms / 1000, 9) if has_report else None,
        "cycles": int(rep["SR_CYCLES"]) if "SR_CYCLES" in rep else len(rows),
        "max_pnorm_mc": max(windows, default=0.0),
        "max_pnorm": max_pnorm,
        "b_point_mean": float(np.mean(b_points)) if b_points else 0.0,
        "b_point_max": max(b_points, default=0.0),
        "safety_violations": audit["mc_above_rho_m"],
        "left_safe_set": max_pnorm > 1.0,
        "terminated": max_pnorm > rho_terminate,
        "alpha_mean": rep["SR_ALPHA"] if "SR_ALPHA" in rep else (float(np.mean(alphas)) if alphas else None),
        "shield_interventions": rep.get("SR_SHIELD"),
        "final_error_m": (float(np.linalg.norm(np.array(final) - goal))
                          if final is not None and goal is not None else None),
        "profile": state.run.get("profile"),
        "autopilot_url": state.run.get("autopilot_url"),
        "log": str(path),
        "truncated": truncated,
        "companion_report": has_report,
    }
