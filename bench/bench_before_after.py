#!/usr/bin/env python
"""Lockstep ``sr-mav fly`` of an earlier commit against this tree, interleaved in one run: start-up and SR loop.

The earlier commit (``--before``, default the last commit of session 9) is checked out into a scratch git
worktree and run with this venv's interpreter and packages (``PYTHONPATH`` puts its ``sr_mav``, ``sim`` and
``companion`` first; both trees are byte-compiled, as ``make`` leaves a checkout, and warmed by one untimed
flight: numba's cache). Each repeat flies the 139-s baseline
mission (seed 0) with both trees, in turn, ``--log none`` and, with ``--logged``, with a flight log too. From
fly's ``timing``: spawn to the FC's first tick (the issue's start-up), spawn to the companion's SR loop, and
the SR loop's wall time and real-time factor; every flight's mission time, cycles and ``max_pnorm_mc`` must
equal this tree's ``sr-mav mission``.

Usage: ``python bench/bench_before_after.py [--before REV] [--repeats N] [--logged] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_sitl import code_state, machine_info, run_cli  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FLY = ("fly", "--clock", "lockstep", "--governor", "baseline", "--seed", "0", "--json")
KEYS = ("fc_first_tick_s", "startup_s", "flight_loop_s", "flight_loop_realtime_factor")


def run(tree: Path, *args: str) -> dict:
    """``sr-mav ARGS`` of ``tree``'s code, run outside both trees."""
    out, _ = run_cli(*args, timeout_s=600, env={"PYTHONPATH": str(tree)}, cwd=tempfile.gettempdir())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="3509654", help="the earlier commit (default: session 9's last)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--logged", action="store_true", help="also fly with a flight log")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    scratch = Path(tempfile.mkdtemp(prefix="sr-mav-before-"))
    worktree = scratch / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(worktree), a.before], check=True)
    try:
        trees = {"before": worktree, "after": ROOT}
        mission = run(ROOT, "mission", "--governor", "baseline", "--seed", "0", "--json")
        key = (mission["mission_time_s"], mission["cycles"], mission["max_pnorm_mc"])
        logs = ("no log", "log") if a.logged else ("no log",)
        for tree in trees.values():  # byte-compiled as `make` leaves a checkout, then a warm-up flight (numba cache)
            subprocess.run([sys.executable, "-m", "compileall", "-q", "sr_mav", "sim", "companion"], cwd=tree,
                           check=True, stdout=subprocess.DEVNULL)
            run(tree, *FLY, "--log", "none")
        rows: dict[str, list[dict]] = {f"{t} / {lg}": [] for lg in logs for t in trees}
        for i in range(a.repeats):
            for lg in logs:
                for name, tree in trees.items():
                    log = str(scratch / f"{name}-{i}.mcap") if lg == "log" else "none"  # a file of its own each
                    out = run(tree, *FLY, "--log", log)
                    row = {k: out["timing"][k] for k in KEYS}
                    row["parity"] = (out["mission_time_s"], out["cycles"], out["max_pnorm_mc"]) == key
                    rows[f"{name} / {lg}"].append(row)
                    print(f"{i + 1}/{a.repeats} {name:>6} / {lg}: first tick {row['fc_first_tick_s']:.2f} s, "
                          f"start-up {row['startup_s']:.2f} s, SR loop {row['flight_loop_s']:.3f} s "
                          f"({row['flight_loop_realtime_factor']:.1f}x), parity {row['parity']}",
                          file=sys.stderr, flush=True)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(worktree)], check=False)
        shutil.rmtree(scratch, ignore_errors=True)
    med = {name: {k: statistics.median(r[k] for r in rs) for k in KEYS} for name, rs in rows.items()}
    res = {"machine": machine_info(), "code": code_state(), "before": a.before, "mission": key, "runs": rows,
           "medians": med, "parity": all(r["parity"] for rs in rows.values() for r in rs)}
    if a.json:
        print(json.dumps(res))
        return 0
    print("| tree / log | FC first tick (s) | start-up (s) | SR loop (s) | x real time |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, d in med.items():
        print(f"| {name} | {d['fc_first_tick_s']:.2f} | {d['startup_s']:.2f} | {d['flight_loop_s']:.3f} | "
              f"{d['flight_loop_realtime_factor']:.1f} |")
    print(f"parity: {res['parity']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
