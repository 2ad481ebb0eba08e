#!/usr/bin/env python
"""Campaigns and sweeps on the two backends: the same results, the wall time, what Ray adds, a kill and resume.

One run measures, on this machine (all figures of one run, ratios against the local pool of the same run):

* **Per-job overhead.** ``--jobs`` trivial jobs (they return at once) on the process pool and on Ray, two
  workers each, start-up apart: what each engine costs per job. Ray's start and stop of a local instance,
  timed alone.
* **A campaign of ``--missions`` missions** (baseline and analytic x none and hijack x T_MC 0.2 and 0.3 x
  seeds), ``sr-mav campaign --json`` as a user runs it: the pool and Ray, 2 and 1 workers, interleaved
  (pool 2, Ray 2, pool 1, Ray 1). Every results file must equal the first (``wall_s`` aside). The cost
  model ``start-up + sum(mission wall_s) / workers`` is set against the measured wall time.
* **Kill and resume.** The pool campaign with 2 workers, its process group killed (SIGKILL) once
  ``--kill-at`` of the missions are in results.jsonl, then ``--resume``: no id twice, every mission once,
  results equal to the uninterrupted run's.
* **A 4-run training sweep on Ray** (2 seeds x 2 learning rates, ``--decisions`` each) and its report.

Usage: ``python bench/bench_campaign.py [--missions N] [--jobs N] [--decisions N] [--skip-sweep] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_sitl import code_state, machine_info, run_cli  # noqa: E402

CELLS = 8  # 2 governors x 2 attacks x 2 T_MC


def spec_text(missions: int) -> str:
    seeds = max(1, missions // CELLS)
    return (f'[campaign]\ngovernors = ["baseline", "analytic"]\nattacks = ["none", "hijack"]\n'
            f'seeds = "0-{seeds - 1}"\n[grid.sr]\nt_mc_s = [0.2, 0.3]\n')


def nothing(shared, item):
    """A job that costs nothing: what is left is the engine's own cost."""
    return item


def bench_overhead(jobs: int, log) -> dict:
    import ray.cloudpickle

    from sr_mav.backends import Backend

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    out = {}
    t0 = time.perf_counter()
    with Backend("ray", workers=2).open():
        pass
    out["ray_start_stop_s"] = time.perf_counter() - t0
    for name in ("local", "ray"):
        with Backend(name, workers=2).open() as runner:
            list(runner.run(nothing, None, list(range(20))))  # workers up and warm
            t0 = time.perf_counter()
            got = sorted(r for _, r in runner.run(nothing, None, list(range(jobs))))
            out[f"{name}_per_job_ms"] = (time.perf_counter() - t0) / jobs * 1e3
        assert got == list(range(jobs))
        log(f"{jobs} empty jobs on {name}, 2 workers: {out[f'{name}_per_job_ms']:.3f} ms per job")
    log(f"Ray local instance start + stop: {out['ray_start_stop_s']:.2f} s")
    return out


def results_of(folder: Path) -> dict:
    lines = [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()]
    return {r["id"]: {k: v for k, v in r.items() if k != "wall_s"} for r in lines}


def bench_campaigns(missions: int, work: Path, log) -> dict:
    spec = work / "campaign.toml"
    spec.write_text(spec_text(missions))
    runs, reference = {}, None
    for backend, workers in (("local", 2), ("ray", 2), ("local", 1), ("ray", 1)):
        name = f"{backend}-{workers}"
        out = work / name
        report, wall = run_cli("campaign", str(spec), "--out", str(out), "--backend", backend,
                               "--workers", str(workers), "--json", timeout_s=3600)
        got = results_of(out)
        reference = reference or got
        walls = [json.loads(line)["wall_s"] for line in (out / "results.jsonl").read_text().splitlines()]
        runs[name] = {"wall_s": wall, "missions": report["missions"], "identical": got == reference,
                      "mission_cpu_s": sum(walls), "mission_wall_median_s": sorted(walls)[len(walls) // 2],
                      "model_s": sum(walls) / workers}
        log(f"{name}: {wall:.1f} s for {report['missions']} missions; sum of missions {sum(walls):.1f} s; "
            f"identical to local-2: {got == reference}")
    base = runs["local-2"]["wall_s"]
    for r in runs.values():
        r["vs_local_2"] = r["wall_s"] / base
    return runs


def bench_resume(missions: int, work: Path, kill_at: float, log) -> dict:
    spec = work / "campaign.toml"
    out = work / "killed"
    cmd = [sys.executable, "-m", "sr_mav.cli", "campaign", str(spec), "--out", str(out), "--workers", "2", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    path, target = out / "results.jsonl", int(kill_at * missions)
    while proc.poll() is None:
        if path.exists() and path.read_bytes().count(b"\n") >= target:
            os.killpg(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.05)
    proc.wait()
    data = path.read_bytes()
    before = data.count(b"\n")
    cut = len(data) - (data.rfind(b"\n") + 1)
    report, wall = run_cli("campaign", str(spec), "--out", str(out), "--resume", "--json", timeout_s=3600)
    lines = path.read_text().splitlines()
    ids = [json.loads(line)["id"] for line in lines]
    same = results_of(out) == results_of(work / "local-2")
    log(f"killed with {before} whole lines (+{cut} bytes cut), resumed in {wall:.1f} s flying {len(lines) - before}; "
        f"{len(lines)} lines, {len(set(ids))} ids; identical to the uninterrupted run: {same}")
    return {"lines_at_kill": before, "cut_bytes": cut, "resumed_flew": len(lines) - before, "lines": len(lines),
            "unique_ids": len(set(ids)), "identical": same, "resume_wall_s": wall, "missions": report["missions"]}


def bench_sweep(decisions: int, work: Path, log) -> dict:
    spec = work / "sweep.toml"
    spec.write_text(f'[sweep]\nseeds = [0, 1]\nselect_seeds = "100-109"\n[grid]\nlearning_rate = [3e-4, 1e-3]\n'
                    f"[options]\ndecisions = {decisions}\nlearning_starts = 200\neval_every = {decisions // 2}\n")
    report, wall = run_cli("train", "--sweep", str(spec), "--out", str(work / "sweep"), "--backend", "ray", "--json",
                           timeout_s=3600)
    from sr_mav.rl.sweep import format_sweep

    log(format_sweep(report))
    log(f"4-run sweep on Ray: {wall:.1f} s")
    return {"wall_s": wall, "report": {k: v for k, v in report.items() if k != "options"}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--missions", type=int, default=1000)
    parser.add_argument("--jobs", type=int, default=2000)
    parser.add_argument("--kill-at", type=float, default=0.4)
    parser.add_argument("--decisions", type=int, default=1000)
    parser.add_argument("--skip-sweep", action="store_true")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    def log(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    res = {"machine": machine_info(), "code": code_state(), "missions": args.missions}
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        work = Path(tmp)
        res["overhead"] = bench_overhead(args.jobs, log)
        res["campaigns"] = bench_campaigns(args.missions, work, log)
        res["resume"] = bench_resume(args.missions, work, args.kill_at, log)
        if not args.skip_sweep:
            res["sweep"] = bench_sweep(args.decisions, work, log)
    if args.json:
        print(json.dumps(res))
    else:
        print("| run | wall (s) | vs local-2 | sum of missions (s) | model (s) | identical |")
        for name, r in res["campaigns"].items():
            print(f"| {name} | {r['wall_s']:.1f} | {r['vs_local_2']:.3f} | {r['mission_cpu_s']:.1f} | "
                  f"{r['model_s']:.1f} | {r['identical']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
