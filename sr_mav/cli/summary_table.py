"""The mission summary of ``sr-mav mission`` and ``sr-mav fly`` as the two-column table a person reads, and the
lines that end a flight's text: where its log is and what to run next."""

from __future__ import annotations

import os
import shlex
import shutil
import sys
from pathlib import Path

#: The governors ``docs/examples/fly_ardupilot.sh`` flies as they are (the others need ``--sc-exit governed``).
PAPER_RULE_GOVERNORS = ("conservative", "baseline", "analytic", "rl")
ARDUPILOT_SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "examples" / "fly_ardupilot.sh"
"""The ArduPilot flight of a source checkout (absent from an installed wheel: then not suggested)."""


def fly_start_line(governor: str, seed: int, clock: str, speedup: float, mission) -> str:
    """What ``sr-mav fly`` is about to do, before the seconds of silence a flight takes."""
    start, goal = (",".join(f"{v:g}" for v in p) for p in (mission.start, mission.goal))
    clock = "lockstep" if clock == "lockstep" else f"real time x{speedup:g}"
    return (f"flying ({start}) -> ({goal}) m: {governor} governor, seed {seed}, {clock}; flight controller and "
            "companion are two processes on MAVLink/UDP...")


def format_summary(s: dict) -> str:
    """The mission summary as a two-column table."""
    rows = [
        ("governor", s["governor"]),
        ("seed", s["seed"]),
        ("noise sigma", f"{s['noise_sigma']:g} m"),
        ("attack", s.get("attack", "none")),
        ("reached goal", "yes" if s["reached_goal"] else "NO"),
        ("mission time", f"{s['mission_time_s']:.2f} s"),
        ("lower bound, any SR governor", f"{s['min_mission_time_s']:.2f} s" if "min_mission_time_s" in s else "-"),
        ("SR cycles", s["cycles"]),
        ("mean alpha (step fraction)", f"{s['alpha_mean']:.4f}"),
        ("B points mean / max", f"{s['b_point_mean']:.5f} / {s['b_point_max']:.5f}"),
        ("max ||x-x_sp||_P^2 in MC", f"{s['max_pnorm_mc']:.5f}"),
        ("max ||x-x_sp||_P^2", f"{s['max_pnorm']:.5f}"),
        ("MC windows above rho_m", s["safety_violations"]),
        ("left E(1)", "YES" if s["left_safe_set"] else "no"),
        ("terminated as unstable", "YES" if s["terminated"] else "no"),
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
    if "log" in s and "clock" in s:  # a flight's log (`sr-mav mission` writes none)
        rows.append(("log", shown_path(s["log"]) if s["log"] else "none (--log none)"))
    return table(rows)


def table(rows: list[tuple[str, object]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def shown_path(path: str | os.PathLike) -> str:
    """``path`` as a command line takes it: relative to the working folder when inside it, quoted if needed."""
    absolute = Path(path).resolve()
    try:
        text = str(absolute.relative_to(Path.cwd().resolve()))
    except ValueError:
        text = str(absolute)
    return shlex.quote(text)


def sr_mav_command() -> str:
    """How to type ``sr-mav`` here: the command name if it is the one on PATH, else the path this run was
    started by (``make run``: ``.venv/bin/sr-mav``)."""
    argv0 = sys.argv[0] if sys.argv and sys.argv[0] else ""
    on_path = shutil.which("sr-mav")
    if Path(argv0).name != "sr-mav" or (on_path and Path(on_path).resolve() == Path(argv0).resolve()):
        return "sr-mav"
    return shlex.quote(argv0) if "/" in argv0 else "sr-mav"


def next_steps(commands: list[tuple[str, str]]) -> str:
    """``what next:`` and one command a line, each after what it does as a shell comment (the block pastes
    into a shell as it is)."""
    return "\n".join(["what next:", *(line for c, what in commands for line in (f"  # {what}", f"  {c}"))])


def fly_next_steps(s: dict) -> str:
    """The end of ``sr-mav fly``'s text: the report of this flight's log, the comparison of the governors, the
    same SR on ArduPilot's own SITL."""
    sr_mav = sr_mav_command()
    commands = []
    if s.get("log"):
        log = Path(s["log"])
        commands.append((f"{sr_mav} report {shown_path(log)} --out {shown_path(log.with_suffix(''))}",
                         "this flight's figures and its per-cycle SR audit"))
    commands.append((f"{sr_mav} eval --seeds 0-19", "compare the governors on 20 missions"))
    if ARDUPILOT_SCRIPT.exists():
        governor = s["governor"] if s["governor"] in PAPER_RULE_GOVERNORS else ""
        commands.append((f"{shown_path(ARDUPILOT_SCRIPT)} {governor}".rstrip(),
                         "the same SR on ArduPilot's ArduCopter SITL (needs ../shared/ardupilot)"))
    return next_steps(commands)


def format_companion_summary(s: dict, log: str | None) -> str:
    """The end of ``sr-mav companion``'s text: the mission on the autopilot's clock, which SR flew, its log."""
    mode = "governor-only: the autopilot does not take SR commands" if not s.get("sr_commands") else (
        f"full SR, onboard by the sr_fc applet {s['sr_applet']}" if s.get("sr_applet") else "full SR")
    rows = [("governor", s["governor"]),
            ("reached goal", "yes" if s["reached_goal"] else "NO"),
            ("mission time", f"{s['mission_time_s']:.2f} s (the autopilot's clock)"),
            ("SR cycles", f"{s['cycles']} ({mode})"),
            ("mean alpha (step fraction)", f"{s['alpha_mean']:.4f}"),
            ("log", shown_path(log) if log else "none (--log PATH records one)")]
    return table(rows)
