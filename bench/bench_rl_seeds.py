#!/usr/bin/env python
"""Trained governors across training seeds and conditions, against the closed-form governors.

For each algorithm: ``sr-mav train --seeds`` (one run per seed) under the attack mix and a noise mix, then,
in each condition (nominal, each attack, noise x2), ``sr-mav eval --policies`` with every run's policy beside
baseline, analytic and early-exit on the same missions: the mean mission time over training seeds x missions
with its 95 % bootstrap interval, paired against baseline (docs/rl.md, "Results across training seeds").

    PYTHONPATH=. python bench/bench_rl_seeds.py [--algos sac,td3] [--seeds 0-4] [--decisions 20000]
        [--eval-seeds 0-19] [--sc-exit paper|governed] [--out runs/bench-rl-seeds]

``--sc-exit governed`` trains the policies of ``rl-early-exit`` (the agent also times the SC exit) and flies
them as that governor.

A run folder that holds a sweep.json is not trained again (a cut-off bench resumes where it was).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

SR_MAV = [sys.executable, "-m", "sr_mav.cli"]
CONDITIONS = {"nominal": [], "hijack": ["--attack", "hijack"], "freeze": ["--attack", "freeze"],
              "spoof": ["--attack", "spoof"], "noise x2": ["--noise", "0.01"]}
TRAINING = ["--attack", "none,hijack,freeze,spoof", "--noise-levels", "0.005,0.01"]


def policies(folder: Path) -> list[str]:
    """Each run's best policy (its best safe evaluation's), else its final one."""
    out = []
    for run in sorted(folder.glob("run-*")):
        best = run / "best_policy.npz"
        out.append(str(best if best.exists() else run / "policy.npz"))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algos", default="sac,td3")
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--decisions", type=int, default=20_000)
    ap.add_argument("--eval-seeds", default="0-19")
    ap.add_argument("--sc-exit", choices=("paper", "governed"), default="paper")
    ap.add_argument("--out", type=Path, default=Path("runs/bench-rl-seeds"))
    args = ap.parse_args()
    trained = "rl" if args.sc_exit == "paper" else "rl-early-exit"
    given = "--policies" if args.sc_exit == "paper" else "--early-exit-policies"
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict = {"training": {}, "conditions": {}}
    for algo in args.algos.split(","):
        folder = args.out / algo
        if not (folder / "sweep.json").exists():
            t0 = time.monotonic()
            subprocess.run([*SR_MAV, "train", "--algo", algo, "--seeds", args.seeds, "--decisions",
                            str(args.decisions), *TRAINING, "--sc-exit", args.sc_exit, "--out", str(folder),
                            "--json"], check=True,
                           stdout=subprocess.DEVNULL)
            results["training"][algo] = {"wall_s": round(time.monotonic() - t0, 1)}
            print(f"{algo}: trained {args.seeds} in {results['training'][algo]['wall_s']} s", file=sys.stderr)
        for name, extra in CONDITIONS.items():
            t0 = time.monotonic()
            out = subprocess.run([*SR_MAV, "eval", "--governors", f"baseline,analytic,early-exit,{trained}",
                                  "--seeds", args.eval_seeds, given, *policies(folder), "--json", *extra],
                                 check=True, capture_output=True, text=True)
            result = json.loads(out.stdout)
            result.pop("runs")
            results["conditions"].setdefault(name, {})[algo] = result
            print(f"{algo}, {name}: evaluated in {time.monotonic() - t0:.0f} s", file=sys.stderr)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print(table(results))
    return 0


def table(results: dict) -> str:
    """One row per condition, governor (and algorithm for rl): mean [CI], vs baseline [CI], safety."""
    lines = ["| condition | governor | mission time (s), mean [95 % CI] | vs baseline (s) [95 % CI] | reached | "
             "MC windows above rho_m | missions left E(1) |", "| --- | --- | --- | --- | ---: | ---: | ---: |"]
    for name, by_algo in results["conditions"].items():
        shown = set()
        for algo, result in by_algo.items():
            for governor, stats in result["over_training_seeds"].items():
                runs = len(result["policies"].get(governor, []))
                label = f"{governor} ({algo}, {runs} training seeds)" if runs else governor
                if label in shown:
                    continue
                shown.add(label)
                g = result["governors"][governor]
                if stats is None:
                    mean, vs = "-", "-"
                else:
                    mean = f"{stats['mean_s']:.2f} [{stats['low_s']:.2f}, {stats['high_s']:.2f}]"
                    vs = ("" if stats["vs_baseline_s"] is None else
                          f"{stats['vs_baseline_s']:+.2f} [{stats['vs_low_s']:+.2f}, {stats['vs_high_s']:+.2f}]")
                lines.append(f"| {name} | {label} | {mean} | {vs} | {g['reached']}/{g['missions']} | "
                             f"{g['safety_violations']} | {g['left_safe_set']} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
