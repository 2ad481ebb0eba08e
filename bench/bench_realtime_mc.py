"""Realtime flights at several speed-ups: does every MC window last exactly T_MC on the FC clock? (issue 11)

    PYTHONPATH=$PWD .venv/bin/python bench/bench_realtime_mc.py [--speedups 1,5,20] [--seed 0] [--json]

Each row: `sr-mav fly --clock realtime --speedup S` (signed, baseline), then `sr-mav report` on its log:
finished, cycles, the set of MC window lengths (ticks), MC windows longer than T_MC (20 ticks), who ended
the windows (rollback command / protected timer), the audit's violations, FC tick lateness p99 and the
achieved real-time factor (mission seconds per flight-loop wall second).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile

from bench_lossy_links import sr_mav


def row(speedup: float, seed: int, log: str) -> dict:
    s, err = sr_mav("fly", "--seed", str(seed), "--clock", "realtime", "--speedup", repr(speedup), "--log", log)
    if s is None:
        return {"speedup": speedup, "error": err}
    report, err = sr_mav("report", log)
    if report is None:
        return {"speedup": speedup, "error": err}
    audit = report["audit"]
    mc = [r["mc_ticks"] for r in audit["rows"] if r["mc_ticks"] is not None]
    by = [r["rollback_by"] for r in audit["rows"] if r["rollback_by"]]
    return {"speedup": speedup, "finished": s["reached_goal"], "cycles": s["cycles"],
            "mission_time_s": s["mission_time_s"], "mc_ticks": sorted(set(mc)),
            "mc_over_t_mc": sum(1 for t in mc if t > 20), "by_command": by.count("command"),
            "fc_checkpoints": len(mc), "late_checkpoints": s["fc"]["counters"].get("late_checkpoints"),
            "lost_cycles": s["companion"]["lost_cycles"],
            "by_timer": by.count("protected_timer"), "violations": audit["violations"],
            "lateness_p99_ms": s["fc"]["tick_lateness_ms"].get("p99"), "rtf": s["mission_time_s"] / s["wall_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speedups", default="1,5,20")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, speedup in enumerate(float(v) for v in a.speedups.split(",")):
            rows.append(row(speedup, a.seed, f"{tmp}/rt-{i}.mcap"))
            print(rows[-1], file=sys.stderr, flush=True)
    if a.json:
        print(json.dumps(rows))
        return
    print("| speed-up | finished | cycles (companion / FC) | late CPs refused | mission s | MC ticks | MC > T_MC | "
          "ended by command / timer | audit violations | tick lateness p99 ms | real-time factor |")
    print("| ---: | --- | --- | ---: | ---: | --- | ---: | --- | --- | ---: | ---: |")
    for r in rows:
        if "error" in r:
            print(f"| {r['speedup']:g} | no ({r['error']}) |" + " |" * 9)
            continue
        print(f"| {r['speedup']:g} | {'yes' if r['finished'] else 'no'} | {r['cycles']} / {r['fc_checkpoints']} | "
              f"{r['late_checkpoints']} | {r['mission_time_s']:.2f} | "
              f"{r['mc_ticks']} | {r['mc_over_t_mc']} | {r['by_command']} / {r['by_timer']} | "
              f"{r['violations'] or 'none'} | {r['lateness_p99_ms']:.2f} | {r['rtf']:.1f} |")


if __name__ == "__main__":
    main()
