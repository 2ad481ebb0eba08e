#!/usr/bin/env python
"""The main job as a user times it: ``sr-mav fly --governor baseline --seed 0``, shell to summary, of an earlier
commit against this tree, interleaved in one run.

The earlier commit (``--before``) is checked out into a scratch git worktree and run with this venv's
interpreter and packages (``PYTHONPATH`` puts its ``sr_mav``, ``sim`` and ``companion`` first); both trees are
byte-compiled, as ``make`` leaves a checkout, and warmed by one untimed flight each (numba's and the design's
disk caches). Each repeat runs, for both trees in turn (the order alternates), the whole command
``python -m sr_mav.cli fly --governor baseline --seed 0 --json`` with its default log and with ``--log none``,
and times it from spawn to exit. From fly's ``timing``: start-up (spawn of the launcher's FC child to its first
tick) and the SR loop. Every flight's mission time, cycles and ``max_pnorm_mc`` must equal this tree's
``sr-mav mission``; each repeat's two logs must hold the same flight (``bench/log_content.py``: every state,
view and event record, in order, and the metadata) and give the same ``sr-mav report --json`` (the summary and
the audit, recomputed from each log by its own tree), which ``sr-mav report LOG --out DIR`` times.

Usage: ``python bench/bench_fly_command.py [--before REV] [--repeats N] [--json]``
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
from log_content import differences  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FLY = ("fly", "--governor", "baseline", "--seed", "0", "--json")
KEYS = ("whole_s", "fc_first_tick_s", "flight_loop_s")
PATHS = ("log", "files")
"""Keys of ``sr-mav report --json`` that name files (the log's, the ones --out wrote), not the flight."""


def run(tree: Path, *args: str) -> tuple[dict, float]:
    """``sr-mav ARGS`` of ``tree``'s code, run outside both trees: (its JSON, the whole command's seconds)."""
    return run_cli(*args, timeout_s=600, env={"PYTHONPATH": str(tree)}, cwd=tempfile.gettempdir())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="c9b538f", help="the earlier commit (default: session 16's last)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    scratch = Path(tempfile.mkdtemp(prefix="sr-mav-fly-command-"))
    worktree = scratch / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(worktree), a.before], check=True)
    trees = {"before": worktree, "after": ROOT}
    runs: dict[str, list[dict]] = {f"{t} / {lg}": [] for t in trees for lg in ("log", "no log")}
    report_s: dict[str, list[float]] = {t: [] for t in trees}
    same_log: list[list[str]] = []
    try:
        mission, _ = run(ROOT, "mission", "--governor", "baseline", "--seed", "0", "--json")
        key = (mission["mission_time_s"], mission["cycles"], mission["max_pnorm_mc"])
        for tree in trees.values():
            subprocess.run([sys.executable, "-m", "compileall", "-q", "sr_mav", "sim", "companion"], cwd=tree,
                           check=True, stdout=subprocess.DEVNULL)
            run(tree, *FLY, "--log", "none")
        for i in range(a.repeats):
            names = list(trees) if i % 2 == 0 else list(reversed(trees))
            logs = {}
            for lg in ("log", "no log"):
                for name in names:
                    log = scratch / f"{name}-{i}.mcap"
                    out, whole = run(trees[name], *FLY, "--log", str(log) if lg == "log" else "none")
                    row = {"whole_s": whole, **{k: out["timing"][k] for k in KEYS[1:]},
                           "parity": (out["mission_time_s"], out["cycles"], out["max_pnorm_mc"]) == key}
                    runs[f"{name} / {lg}"].append(row)
                    if lg == "log":
                        logs[name] = log
                    print(f"{i + 1}/{a.repeats} {name:>6} / {lg:<6}: whole {whole:.2f} s "
                          f"({key[0] / whole:.1f}x), first tick {row['fc_first_tick_s']:.2f} s, "
                          f"SR loop {row['flight_loop_s']:.3f} s, parity {row['parity']}", file=sys.stderr, flush=True)
            found = differences(str(logs["before"]), str(logs["after"]))
            reports = {}
            for name in names:
                out_dir = scratch / f"report-{name}-{i}"
                reports[name], seconds = run(trees[name], "report", str(logs[name]), "--out", str(out_dir), "--json")
                report_s[name].append(seconds)
                shutil.rmtree(out_dir, ignore_errors=True)
            if {k: v for k, v in reports["before"].items() if k not in PATHS} != \
                    {k: v for k, v in reports["after"].items() if k not in PATHS}:
                found.append("sr-mav report --json differs")
            same_log.append(found)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(worktree)], check=False)
        shutil.rmtree(scratch, ignore_errors=True)
    med = {name: {k: statistics.median(r[k] for r in rows) for k in KEYS} for name, rows in runs.items()}
    log_cost = {t: statistics.median(lg["whole_s"] / no["whole_s"] - 1 for lg, no in
                                     zip(runs[f"{t} / log"], runs[f"{t} / no log"])) for t in trees}
    res = {"machine": machine_info(), "code": code_state(), "before": a.before, "mission": key, "runs": runs,
           "medians": med, "log_cost": log_cost, "report_out_s": {t: statistics.median(v) for t, v in report_s.items()},
           "parity": all(r["parity"] for rows in runs.values() for r in rows),
           "same_log": all(not d for d in same_log), "log_differences": same_log}
    if a.json:
        print(json.dumps(res))
        return 0
    print("| tree / log | whole command (s) | x real time | start-up: FC first tick (s) | SR loop (s) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, d in med.items():
        print(f"| {name} | {d['whole_s']:.2f} | {key[0] / d['whole_s']:.1f} | {d['fc_first_tick_s']:.2f} | "
              f"{d['flight_loop_s']:.3f} |")
    print("\n" + ", ".join(f"{t}: the log costs {100 * c:+.1f} % of the whole command, report --out "
                          f"{res['report_out_s'][t]:.2f} s" for t, c in log_cost.items()))
    print(f"parity: {res['parity']}; the same flight in both trees' logs: {res['same_log']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
