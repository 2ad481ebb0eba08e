"""How fast could any step-length-only governor fly? A one-step lookahead search over alpha (issue 13, point 3).

At every checkpoint of the in-process mission, each candidate alpha is tried on a copy of the whole loop (the
FC core with its noise generator, the supervisor): the copy flies to its next decision, and the candidate is
judged on ground truth. A candidate is admissible if ``||x - x_sp||_P^2`` stayed within rho_m over that
cycle, its MC window (B point included) and the SC wait after it. The search keeps the admissible
candidate with the most path per second (P-norm step over the cycle's duration), or the one that finishes
first. Since every copy sees the very noise the flight
will see, the bound is optimistic: no governor that decides on the estimate alone can beat it. It is the
reference the paper-faithful RL policy is reported against.

    PYTHONPATH=. python bench/alpha_search_bound.py [--seeds 0-4] [--grid 12] [--json]

The candidates are ``f * a0`` for ``f`` in ``linspace(0.3, 1.2, grid)``, where ``a0`` is the analytic
governor's step without its margin (the largest step that keeps the estimate in E(rho_m)), clamped at the
goal by the supervisor. In the same run the shipped governors fly the same seeds, for the ratios.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time

import numpy as np

from sr_mav.control.design import build_design
from sr_mav.sr.governors import AnalyticGovernor, make_governor
from sr_mav.sr.mission import MissionLoop


def fly(design, seed: int, choose, times_exit: bool = False) -> dict:
    """One mission where ``choose(loop)`` gives each decision's ``(alpha, exit level)`` (a level only with
    ``times_exit``, the governed rule: bench/governed_search_bound.py)."""
    loop = MissionLoop(design, seed, None, "search", times_exit=times_exit)
    t0 = time.perf_counter()
    while (result := loop.advance()) == "decision":
        loop.decide(*choose(loop))
    s = loop.summary(time.perf_counter() - t0)
    return {"seed": seed, "result": result, "mission_time_s": s.mission_time_s, "cycles": s.cycles,
            "safety_violations": s.safety_violations, "max_pnorm_mc": s.max_pnorm_mc, "wall_s": s.wall_s}


def searcher(grid: int, rho_m: float):
    factors = np.linspace(0.3, 1.2, grid)
    a0_governor = AnalyticGovernor(margin=0.0)

    def choose(loop: MissionLoop) -> float:
        a0 = a0_governor.alpha(loop.pending)
        start = loop.fc.tick
        best, best_score = None, -math.inf
        for f in factors:
            trial = copy.deepcopy(loop)
            trial.decide(f * a0)
            result = trial.advance()
            if not admissible(trial, result, rho_m):
                continue
            ticks = max(trial.fc.tick - start, 1)
            # finishing is the best outcome (sooner is better); otherwise the most path per tick
            score = 1e9 - ticks if result == "done" else f * a0 / ticks
            if score > best_score:
                best, best_score = f * a0, score
        return (best if best is not None else 0.3 * a0), None  # none admissible: the smallest step tried

    return choose


def admissible(trial: MissionLoop, result: str, rho_m: float) -> bool:
    """A candidate flown to its next decision kept ground truth in E(rho_m): over its MC window (B point
    included) and over the whole cycle (which holds the window too)."""
    mc = trial.fc.monitor.mc_max
    return not (result == "terminated" or (mc and mc[-1] > rho_m) or trial.cycle_max_pnorm > rho_m)


def governor_choice(name: str):
    gov = make_governor(name)
    return lambda loop: gov.decide(loop.pending)


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def table(rows: dict[str, list[dict]], base: str) -> dict[str, dict]:
    """Per row of missions: mean and std of the time, the ratio against row ``base``, cycles, reach, windows."""
    base_s = np.mean([r["mission_time_s"] for r in rows[base]])
    out = {}
    for name, rs in rows.items():
        t = np.array([r["mission_time_s"] for r in rs])
        out[name] = {"mission_time_s": float(t.mean()), "std": float(t.std()),
                     "vs_baseline_pct": float(100 * (t.mean() / base_s - 1)),
                     "cycles": float(np.mean([r["cycles"] for r in rs])),
                     "reached": sum(r["result"] == "done" for r in rs), "n": len(rs),
                     "mc_windows_above_rho_m": int(sum(r["safety_violations"] for r in rs))}
    return out


def print_table(out: dict[str, dict]) -> None:
    print("| governor | mission time (s) | vs baseline | cycles | reached | MC windows > rho_m |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, r in out.items():
        print(f"| {name} | {r['mission_time_s']:.2f} ± {r['std']:.2f} | {r['vs_baseline_pct']:+.1f} % | "
              f"{r['cycles']:.1f} | {r['reached']}/{r['n']} | {r['mc_windows_above_rho_m']} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--grid", type=int, default=12)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    design = build_design()
    rho_m = design.config.sr.rho_m
    rows = {}
    for name in ("baseline", "analytic", "rl"):
        rows[name] = [fly(design, seed, governor_choice(name)) for seed in _seeds(args.seeds)]
    t0 = time.perf_counter()
    rows["search bound"] = [fly(design, seed, searcher(args.grid, rho_m)) for seed in _seeds(args.seeds)]
    search_wall = time.perf_counter() - t0
    out = table(rows, "baseline")
    if args.json:
        print(json.dumps({"seeds": args.seeds, "grid": args.grid, "search_wall_s": search_wall, "rows": out}))
        return
    print(f"seeds {args.seeds}, default noise; search grid {args.grid} candidates per decision "
          f"({search_wall:.0f} s of wall time)")
    print_table(out)


if __name__ == "__main__":
    main()
