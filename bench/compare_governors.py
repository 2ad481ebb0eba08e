#!/usr/bin/env python
"""Mission time, cycles and B points of each governor over many seeds, next to the paper's figures.

Not a speed benchmark: the figure table of ``bench/README.md`` ("Governors on the reference
configuration"). Usage: ``python bench/compare_governors.py [--seeds 20] [--noise SIGMA] [--json]``
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design, min_mission_time_s
from sr_mav.sr.mission import run_mission

GOVERNORS = ("conservative", "baseline", "analytic")
PAPER = {"baseline": {"mission_time_s": 116.0, "b_point_mean": 0.0075},
         "rl": {"mission_time_s": 106.0, "b_point_mean": 0.009}}


def compare(seeds: int, noise: float | None) -> dict:
    config = SRMavConfig() if noise is None else SRMavConfig().replace(noise={"sigma": noise})
    rows = {}
    for name in GOVERNORS:
        runs = [run_mission(name, seed, config)[0] for seed in range(seeds)]
        times = np.array([r.mission_time_s for r in runs])
        rows[name] = {
            "missions": seeds,
            "reached": sum(r.reached_goal for r in runs),
            "mission_time_mean_s": float(times.mean()),
            "mission_time_std_s": float(times.std()),
            "cycles_mean": float(np.mean([r.cycles for r in runs])),
            "b_point_mean": float(np.mean([r.b_point_mean for r in runs])),
            "max_pnorm_mc": float(max(r.max_pnorm_mc for r in runs)),
            "safety_violations": int(sum(r.safety_violations for r in runs)),
            "left_safe_set": int(sum(r.left_safe_set for r in runs)),
        }
    return {"noise_sigma": config.noise.sigma, "min_mission_time_s": min_mission_time_s(build_design(config)),
            "governors": rows, "paper": PAPER}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1 per governor (default 20)")
    parser.add_argument("--noise", type=float, default=None, help="position noise std in m (default: config)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    result = compare(args.seeds, args.noise)
    if args.json:
        print(json.dumps(result))
        return
    print(f"noise sigma {result['noise_sigma']:g} m, seeds 0-{args.seeds - 1}; "
          f"bound for any safe governor: {result['min_mission_time_s']:.2f} s")
    print(f"{'governor':<13} {'reached':>7} {'time mean (s)':>13} {'std':>5} {'cycles':>6} {'B mean':>7} "
          f"{'max MC':>7} {'viol.':>5}")
    for name, r in result["governors"].items():
        print(f"{name:<13} {r['reached']:>4}/{r['missions']:<2} {r['mission_time_mean_s']:>13.2f} "
              f"{r['mission_time_std_s']:>5.2f} {r['cycles_mean']:>6.1f} {r['b_point_mean']:>7.5f} "
              f"{r['max_pnorm_mc']:>7.5f} {r['safety_violations']:>5}")
    print("paper: baseline 116 s, B ~ 0.0075; RL 106 s, B ~ 0.009")


if __name__ == "__main__":
    main()
