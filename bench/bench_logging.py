#!/usr/bin/env python
"""The cost of the flight log: lockstep ``sr-mav fly`` with and without recording, and ``sr-mav report``.

One run measures, interleaved so both see the same machine state (baseline governor, seed 0):

* ``sr-mav fly --clock lockstep --log none --json`` (the baseline: nothing recorded) and
  ``sr-mav fly --clock lockstep --log PATH --json`` (the full MCAP log), ``--repeats`` pairs. Reported:
  the launcher's ``wall_s`` (spawn of both children until the merged summary, which with a log means
  until the file is complete) and the whole command's wall time, medians, and the ratios log / none.
  **Target: recording adds <= 10 %** to the lockstep wall time.
* ``sr-mav report LOG --json`` on one of those full-mission logs, ``--repeats`` times (whole command,
  interpreter start-up included), the same with ``--out DIR`` (the figures too), and, in this process,
  ``summary_from_log`` alone. **Target: <= 2 s.**
  Its summary must equal the live one (the keys of ``fly``, ``alpha_mean`` to 1e-6).

Each phase reports the CPU other processes used meanwhile (see ``bench_sitl.CpuWatch``): a busy
neighbour on 2 CPUs distorts the lockstep ping-pong; ``--wait-quiet S`` waits for a quiet machine.

Usage: ``python bench/bench_logging.py [--repeats N] [--wait-quiet S] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_sitl import CpuWatch, code_state, machine_info, run_cli, wait_quiet  # noqa: E402

TARGET_OVERHEAD = 0.10
TARGET_REPORT_S = 2.0
FLY = ("fly", "--clock", "lockstep", "--governor", "baseline", "--seed", "0", "--json")


def bench_recording(repeats: int, workdir: Path, log, quiet_s: float) -> dict:
    wait_quiet(quiet_s, log)
    log("warm-up: one untimed `sr-mav fly --log none` (numba cache)")
    run_cli(*FLY, "--log", "none")
    runs = []
    watch = CpuWatch()
    for i in range(repeats):
        pair = {}
        for mode in ("none", "log"):
            path = workdir / f"flight-{i}.mcap"
            run_watch = CpuWatch()
            out, cmd_s = run_cli(*FLY, "--log", "none" if mode == "none" else str(path))
            pair[mode] = {"wall_s": out["wall_s"], "cmd_wall_s": cmd_s,
                          "foreign_cpu_share": run_watch.result()["foreign_cpu_share"], "summary": out}
            if mode == "log":
                pair[mode]["log_bytes"] = path.stat().st_size
        runs.append(pair)
        log(f"pair {i + 1}/{repeats}: wall_s none {pair['none']['wall_s']:.2f} s, log {pair['log']['wall_s']:.2f} s "
            f"(+{(pair['log']['wall_s'] / pair['none']['wall_s'] - 1) * 100:.1f} %); commands "
            f"{pair['none']['cmd_wall_s']:.2f} / {pair['log']['cmd_wall_s']:.2f} s")

    def med(mode: str, key: str) -> float:
        return statistics.median(r[mode][key] for r in runs)

    res = {"repeats": repeats, "cpu": watch.result()}
    for key in ("wall_s", "cmd_wall_s"):
        res[key] = {"none": med("none", key), "log": med("log", key)}
        res[key]["overhead"] = res[key]["log"] / res[key]["none"] - 1
        res[key]["pair_overheads"] = [r["log"][key] / r["none"][key] - 1 for r in runs]
    res["log_bytes"] = runs[0]["log"]["log_bytes"]
    res["same_flight"] = all(r["log"]["summary"]["mission_time_s"] == r["none"]["summary"]["mission_time_s"]
                             and r["log"]["summary"]["cycles"] == r["none"]["summary"]["cycles"] for r in runs)
    res["met"] = res["wall_s"]["overhead"] <= TARGET_OVERHEAD
    res["_live"] = runs[0]["log"]["summary"]
    return res


def bench_report(repeats: int, path: Path, live: dict, log, quiet_s: float) -> dict:
    from sr_mav.logs.report import summary_from_log

    wait_quiet(quiet_s, log)
    cmd_walls, summary = [], None
    for _ in range(repeats):
        summary, wall = run_cli("report", str(path), "--json")
        cmd_walls.append(wall)
    out_walls = []
    for i in range(repeats):  # with the figures, audit.csv and summary.json
        _, wall = run_cli("report", str(path), "--out", str(path.parent / f"report-{i}"))
        out_walls.append(wall)
    t0 = time.perf_counter()
    summary_from_log(path)
    in_process = time.perf_counter() - t0
    keys = [k for k in live if k not in ("wall_s", "log", "alpha_mean") and k in summary]
    mismatched = [k for k in keys if summary[k] != live[k]]
    if abs(summary["alpha_mean"] - live["alpha_mean"]) > 1e-6:
        mismatched.append("alpha_mean")
    log(f"report: command median {statistics.median(cmd_walls):.2f} s, with --out "
        f"{statistics.median(out_walls):.2f} s, summary_from_log {in_process:.2f} s; "
        f"summary {'equals' if not mismatched else 'differs from'} the live one")
    return {"cmd_wall_s_median": statistics.median(cmd_walls), "cmd_wall_s": cmd_walls,
            "out_wall_s_median": statistics.median(out_walls), "out_wall_s": out_walls,
            "summary_from_log_s": in_process, "keys_compared": len(keys) + 1, "mismatched": mismatched,
            "met": max(statistics.median(cmd_walls), statistics.median(out_walls)) <= TARGET_REPORT_S}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="pairs of fly runs, and report runs (default 3)")
    ap.add_argument("--wait-quiet", type=float, default=0.0, metavar="S",
                    help="before each phase wait up to S s until other processes use < 15%% of one CPU")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")

    def log(text: str) -> None:
        print(f"[bench_logging] {text}", file=sys.stderr, flush=True)

    res = {"machine": machine_info(), "code": code_state()}
    with tempfile.TemporaryDirectory(prefix="sr-mav-bench-log-") as tmp:
        rec = bench_recording(args.repeats, Path(tmp), log, args.wait_quiet)
        live = rec.pop("_live")
        res["recording"] = rec
        res["report"] = bench_report(args.repeats, Path(tmp) / "flight-0.mcap", live, log, args.wait_quiet)
    if args.json:
        print(json.dumps(res))
        return 0
    r, p = res["recording"], res["report"]
    print(f"machine: {res['machine']}")
    print(f"code: {res['code']}")
    print("| measure | no log | with log | overhead | target |")
    print("|---|---:|---:|---:|---|")
    for key, name in (("wall_s", "fly wall_s (launcher)"), ("cmd_wall_s", "fly command")):
        print(f"| {name}, median of {r['repeats']} | {r[key]['none']:.2f} s | {r[key]['log']:.2f} s | "
              f"{r[key]['overhead'] * 100:+.1f} % | {'<= 10 %' if key == 'wall_s' else '-'} |")
    print(f"| pairs (wall_s) | | | {', '.join(f'{o * 100:+.1f} %' for o in r['wall_s']['pair_overheads'])} | |")
    print(f"log size {r['log_bytes'] / 1e6:.1f} MB; same flight with and without log: {r['same_flight']}; "
          f"other processes used {r['cpu']['foreign_cpu_share'] * 100:.0f} % of a CPU")
    print(f"report: command median {p['cmd_wall_s_median']:.2f} s, with --out (4 PNGs, audit.csv, summary.json) "
          f"{p['out_wall_s_median']:.2f} s (target <= {TARGET_REPORT_S:g} s), "
          f"summary_from_log in process {p['summary_from_log_s']:.2f} s; summary equals live: {not p['mismatched']}")
    return 0 if r["met"] and p["met"] and not p["mismatched"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
