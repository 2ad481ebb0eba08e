#!/usr/bin/env python
"""Where a lockstep tick goes: the ping-pong of ``sr-mav fly --clock lockstep``, cut into its four legs.

Each endpoint stamps every datagram it sends and every batch it receives (``$SR_MAV_TIMELINE``, see
``sr_mav.mavlink.link.MavLink.timeline``; ``perf_counter`` is one clock for all processes of the machine). A tick
is then: FC tick (setpoint noticed -> estimate sent), FC -> companion (sent -> noticed), companion tick
(noticed -> setpoint sent), companion -> FC. A leg's "transit" includes the time the receiver takes to
notice the datagram, so work done between socket polls (the flight log) shows up there.

One run flies ``--log none`` and ``--log PATH`` interleaved, ``--repeats`` pairs (baseline governor, seed 0),
and prints the mean and tail of each leg, and the sum over the flight, for both.

Usage: ``python bench/bench_lockstep.py [--repeats N] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_sitl import code_state, machine_info, run_cli  # noqa: E402

FLY = ("fly", "--clock", "lockstep", "--governor", "baseline", "--seed", "0", "--json")
ESTIMATE, SETPOINT = "LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED"
LEGS = ("fc tick", "fc -> companion", "companion tick", "companion -> fc")


def _times(timeline: list, sent: int, kind: str) -> np.ndarray:
    return np.array([t for t, d, k in timeline if d == sent and k == kind])


def _gaps(start: np.ndarray, end: np.ndarray, limit_s: float = 0.005) -> np.ndarray:
    """For each ``start``, the time to the next ``end``; gaps over ``limit_s`` (start-up, a stall) are dropped."""
    idx = np.searchsorted(end, start)
    ok = idx < len(end)
    d = end[idx[ok]] - start[ok]
    return d[(d >= 0) & (d < limit_s)]


def legs(fc: list, companion: list) -> dict:
    """The four legs of the tick from the FC's and the companion's timelines."""
    fc_tx, fc_rx = _times(fc, 1, ESTIMATE), _times(fc, 0, SETPOINT)
    co_rx, co_tx = _times(companion, 0, ESTIMATE), _times(companion, 1, SETPOINT)
    out = {}
    for name, (a, b) in zip(LEGS, ((fc_rx, fc_tx), (fc_tx, co_rx), (co_rx, co_tx), (co_tx, fc_rx))):
        d = _gaps(a, b)
        out[name] = {"mean_us": float(d.mean() * 1e6), "p50_us": float(np.median(d) * 1e6),
                     "p99_us": float(np.percentile(d, 99) * 1e6), "sum_s": float(d.sum()), "n": int(len(d))}
    return out


def fly(log: str, workdir: Path) -> dict:
    tl = Path(tempfile.mkdtemp(dir=workdir))
    os.environ["SR_MAV_TIMELINE"] = str(tl)
    try:
        summary, _ = run_cli(*FLY, "--log", log)
    finally:
        del os.environ["SR_MAV_TIMELINE"]
    fc = json.loads(next(tl.glob("companion-*.json")).read_text())  # the FC's link to the companion
    companion = json.loads(next(tl.glob("fc-*.json")).read_text())
    return {"wall_s": summary["wall_s"], "legs": legs(fc, companion)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        run_cli(*FLY, "--log", "none")  # warm-up (numba cache)
        runs = {"none": [], "log": []}
        for i in range(args.repeats):
            runs["none"].append(fly("none", work))
            runs["log"].append(fly(str(work / f"flight-{i}.mcap"), work))
            print(f"[bench_lockstep] pair {i + 1}/{args.repeats}: wall_s {runs['none'][-1]['wall_s']:.2f} / "
                  f"{runs['log'][-1]['wall_s']:.2f} s", file=sys.stderr)
    med = {mode: {leg: {k: statistics.median(r["legs"][leg][k] for r in rs) for k in ("mean_us", "p50_us", "p99_us",
                                                                                       "sum_s")}
                  for leg in LEGS} for mode, rs in runs.items()}
    result = {"machine": machine_info(), "code": code_state(), "repeats": args.repeats, "median_legs": med,
              "wall_s": {m: statistics.median(r["wall_s"] for r in rs) for m, rs in runs.items()}}
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"| leg (median of {args.repeats}) | mean none | mean log | p99 none | p99 log | flight sum none | "
          "flight sum log |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for leg in LEGS:
        n, g = med["none"][leg], med["log"][leg]
        print(f"| {leg} | {n['mean_us']:.1f} us | {g['mean_us']:.1f} us | {n['p99_us']:.0f} us | {g['p99_us']:.0f} us "
              f"| {n['sum_s']:.3f} s | {g['sum_s']:.3f} s |")
    print(f"wall_s median: none {result['wall_s']['none']:.2f} s, log {result['wall_s']['log']:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
