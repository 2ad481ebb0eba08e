#!/usr/bin/env python
"""Lockstep ``sr-mav fly`` under each handshake, and ArduCopter SITL, in one run: real-time factor and start-up.

Each repeat flies the 139-s baseline mission (seed 0, ``--log none``) once per handshake, interleaved
(docs/protocol.md, Clocks): quiet level grants (the default), loud level grants
(``SR_MAV_LOCKSTEP_GRANTS=level``), plain grants that end only at their stamp (``=plain``) and the one-tick
handshake of a third-party companion (``SR_MAV_LOCKSTEP_GRANT_TICKS=0``, every tick one round trip), then,
with ``--arducopter``, the real ArduCopter SITL at ``SPEEDUP=1000`` (``arducopter_speed.py``: boot, EKF, take-off,
an 11-m move, landing). From fly's ``timing``: the SR loop's wall time and real-time factor (**target >= 100x:
the mission in under 1.39 s**), the start-up (spawn to the companion's SR loop) and spawn to the FC's first tick
(**target <= 1 s**), and the whole launcher's ``wall_s``. Every run's mission time, cycles and ``max_pnorm_mc``
must equal ``sr-mav mission``'s.

Usage: ``python bench/bench_lockstep_grants.py [--repeats N] [--arducopter] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_sitl import code_state, machine_info, run_cli  # noqa: E402

FLY = ("fly", "--clock", "lockstep", "--governor", "baseline", "--seed", "0", "--log", "none", "--json")
MODES = {"quiet grants": {}, "level grants": {"SR_MAV_LOCKSTEP_GRANTS": "level"},
         "plain grants": {"SR_MAV_LOCKSTEP_GRANTS": "plain"}, "one tick": {"SR_MAV_LOCKSTEP_GRANT_TICKS": "0"}}


def _arducopter():
    """``repeat -> row`` flying the real ArduCopter at SPEEDUP=1000 (``arducopter_speed.run_once``), or None."""
    import arducopter_speed
    from autopilots import find_ardupilot

    script = find_ardupilot()
    if script is None:
        print("no ArduCopter SITL (../shared/ardupilot/run-arducopter): --arducopter skipped", file=sys.stderr)
        return None
    params = arducopter_speed.stream_params(script)
    return lambda repeat: arducopter_speed.run_once(1000, repeat, 120.0, params)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--arducopter", action="store_true", help="also fly ArduCopter SITL once per repeat")
    parser.add_argument("--json", action="store_true")
    a = parser.parse_args(argv)
    copter = _arducopter() if a.arducopter else None
    mission, _ = run_cli("mission", "--governor", "baseline", "--seed", "0", "--json")
    key = (mission["mission_time_s"], mission["cycles"], mission["max_pnorm_mc"])
    runs: dict[str, list[dict]] = {m: [] for m in MODES}
    for i in range(a.repeats):
        for mode, env in MODES.items():
            out, command_s = run_cli(*FLY, timeout_s=600, env=env)
            t = out["timing"]
            runs[mode].append({"loop_s": t["flight_loop_s"], "factor": t["flight_loop_realtime_factor"],
                               "startup_s": t["startup_s"], "fc_first_tick_s": t["fc_first_tick_s"],
                               "wall_s": out["wall_s"], "command_s": command_s,
                               "resends": out["fc"]["counters"]["lockstep_resends"],
                               "repeats": out["companion"]["answer_repeats"],
                               "parity": (out["mission_time_s"], out["cycles"], out["max_pnorm_mc"]) == key})
            r = runs[mode][-1]
            print(f"{i + 1}/{a.repeats} {mode:>8}: loop {r['loop_s']:.3f} s ({r['factor']:.1f}x), start-up "
                  f"{r['startup_s']:.2f} s (FC first tick {r['fc_first_tick_s']:.2f} s), wall_s {r['wall_s']:.2f} s, "
                  f"resends {r['resends']}, parity {r['parity']}", file=sys.stderr, flush=True)
        if copter is not None:
            row = copter(i + 1)
            runs.setdefault("ArduCopter SITL", []).append(row)
            print(f"{i + 1}/{a.repeats} ArduCopter SPEEDUP=1000: {row.get('factor', 0):.1f}x "
                  f"({row.get('sim_s', 0):.1f} s in {row.get('wall_s', 0):.2f} s) {row.get('error', '')}",
                  file=sys.stderr, flush=True)
    med = {m: {k: statistics.median(r[k] for r in rs) for k in ("loop_s", "factor", "startup_s", "fc_first_tick_s",
                                                               "wall_s", "command_s")} for m, rs in runs.items()
           if m in MODES}
    if "ArduCopter SITL" in runs:
        good = [r for r in runs["ArduCopter SITL"] if "error" not in r]
        med["ArduCopter SITL"] = {k: statistics.median(r[k] for r in good) if good else None
                                  for k in ("factor", "sim_s", "wall_s")}
    res = {"machine": machine_info(), "code": code_state(), "mission": key, "runs": runs, "medians": med,
           "loop_ratio_one_tick_over_quiet": med["one tick"]["loop_s"] / med["quiet grants"]["loop_s"],
           "parity": all(r["parity"] for m, rs in runs.items() if m in MODES for r in rs)}
    if a.json:
        print(json.dumps(res))
    else:
        print("| handshake | SR loop (s) | x real time | start-up (s) | FC first tick (s) | fly wall_s (s) "
              "| command (s) |")
        for m, d in med.items():
            if m not in MODES:
                continue
            print(f"| {m} | {d['loop_s']:.3f} | {d['factor']:.1f} | {d['startup_s']:.2f} | "
                  f"{d['fc_first_tick_s']:.2f} | {d['wall_s']:.2f} | {d['command_s']:.2f} |")
        if "ArduCopter SITL" in med and med["ArduCopter SITL"]["factor"] is not None:
            d = med["ArduCopter SITL"]
            print(f"| ArduCopter SITL, SPEEDUP=1000 | {d['wall_s']:.3f} (its {d['sim_s']:.1f} s) | {d['factor']:.1f} "
                  "| | | | |")
        ratio = res["loop_ratio_one_tick_over_quiet"]
        print(f"one tick / quiet grants (SR loop): {ratio:.2f}; parity: {res['parity']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
