#!/usr/bin/env python
"""Lockstep ``sr-mav fly`` with grants against the one-tick handshake, in one run: real-time factor and start-up.

Each repeat flies the 139-s baseline mission (seed 0, ``--log none``) twice, interleaved: with the companion's
grants (the default, docs/protocol.md) and with ``SR_MAV_LOCKSTEP_GRANT_TICKS=0`` (every tick answered, the
handshake before grants and of any third-party companion). From fly's ``timing``: the SR loop's wall time and
real-time factor (**target >= 100x: the mission in under 1.39 s**), the start-up (spawn to the companion's SR
loop) and spawn to the FC's first tick (**target <= 1 s**), and the whole launcher's ``wall_s``. Every run's
mission time, cycles and ``max_pnorm_mc`` must equal ``sr-mav mission``'s.

Usage: ``python bench/bench_lockstep_grants.py [--repeats N] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_sitl import code_state, machine_info  # noqa: E402

FLY = ("fly", "--clock", "lockstep", "--governor", "baseline", "--seed", "0", "--log", "none", "--json")
MODES = {"grants": {}, "one tick": {"SR_MAV_LOCKSTEP_GRANT_TICKS": "0"}}


def run(args: tuple[str, ...], env: dict) -> dict:
    done = subprocess.run([sys.executable, "-m", "sr_mav.cli", *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, **env})
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {done.stderr.strip().splitlines()[-1:]}")
    return json.loads(done.stdout)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    a = parser.parse_args(argv)
    mission = run(("mission", "--governor", "baseline", "--seed", "0", "--json"), {})
    key = (mission["mission_time_s"], mission["cycles"], mission["max_pnorm_mc"])
    runs: dict[str, list[dict]] = {m: [] for m in MODES}
    for i in range(a.repeats):
        for mode, env in MODES.items():
            t0 = time.perf_counter()
            out = run(FLY, env)
            t = out["timing"]
            runs[mode].append({"loop_s": t["flight_loop_s"], "factor": t["flight_loop_realtime_factor"],
                               "startup_s": t["startup_s"], "fc_first_tick_s": t["fc_first_tick_s"],
                               "wall_s": out["wall_s"], "command_s": time.perf_counter() - t0,
                               "resends": out["fc"]["counters"]["lockstep_resends"],
                               "repeats": out["companion"]["answer_repeats"],
                               "parity": (out["mission_time_s"], out["cycles"], out["max_pnorm_mc"]) == key})
            r = runs[mode][-1]
            print(f"{i + 1}/{a.repeats} {mode:>8}: loop {r['loop_s']:.3f} s ({r['factor']:.1f}x), start-up "
                  f"{r['startup_s']:.2f} s (FC first tick {r['fc_first_tick_s']:.2f} s), wall_s {r['wall_s']:.2f} s, "
                  f"resends {r['resends']}, parity {r['parity']}", file=sys.stderr, flush=True)
    med = {m: {k: statistics.median(r[k] for r in rs) for k in ("loop_s", "factor", "startup_s", "fc_first_tick_s",
                                                               "wall_s", "command_s")} for m, rs in runs.items()}
    res = {"machine": machine_info(), "code": code_state(), "mission": key, "runs": runs, "medians": med,
           "loop_ratio_one_tick_over_grants": med["one tick"]["loop_s"] / med["grants"]["loop_s"],
           "parity": all(r["parity"] for rs in runs.values() for r in rs)}
    if a.json:
        print(json.dumps(res))
    else:
        print("| handshake | SR loop (s) | x real time | start-up (s) | FC first tick (s) | fly wall_s (s) "
              "| command (s) |")
        for m, d in med.items():
            print(f"| {m} | {d['loop_s']:.3f} | {d['factor']:.1f} | {d['startup_s']:.2f} | "
                  f"{d['fc_first_tick_s']:.2f} | {d['wall_s']:.2f} | {d['command_s']:.2f} |")
        print(f"one tick / grants (SR loop): {res['loop_ratio_one_tick_over_grants']:.2f}; parity: {res['parity']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
