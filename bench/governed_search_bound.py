"""How fast could any governor fly under the governed SC exit rule? A one-step lookahead search (issue 13).

At every checkpoint of the in-process mission under ``sc_exit = "governed"``, each candidate (a step, as a
fraction of the range the rule admits, and the exit level of the SC that follows) is flown on a deep copy
of the whole loop (the FC core with its noise generator, the supervisor) to the next decision and judged on
ground truth: admissible if ``||x - x_sp||_P^2`` stayed within rho_m over the cycle (B point included). The
search keeps the admissible candidate with the most path per tick, or the one that finishes first. Every copy
sees the very noise the flight will see, so no governor that decides on the estimate can do better at a
single decision; being greedy, the search is a reference, not a proof.

    PYTHONPATH=. python bench/governed_search_bound.py [--seeds 0-4] [--rollout] [--json]

``--rollout`` adds the stronger reference: at each decision, each of 8 candidates is followed by the early-exit
heuristic to the goal on the copy, and the one that finishes first is taken (one step of policy improvement:
never worse than the heuristic, and it sees the noise).

In the same run: the paper-rule baseline and analytic governors, the early-exit heuristic and the shipped
rl-early-exit policy on the same seeds, for the ratios.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.sr.governors import make_governor, step_from_action
from sr_mav.sr.mission import MissionLoop
from sr_mav.sr.sc_exit import admitted_steps

FRACTIONS = (0.8, 0.9, 0.95, 1.0)
"""Of the admitted range's top: ``lo + f (hi - lo)``."""
LEVELS = (1.25, 1.5, 2.0, 2.5, 3.0, 8.0)
"""The next SC's exit level, in rho_s."""


def fly(design, seed: int, choose, times_exit: bool) -> dict:
    """One mission where ``choose(loop)`` gives each decision's (alpha, exit level)."""
    loop = MissionLoop(design, seed, None, "search", times_exit=times_exit)
    t0 = time.perf_counter()
    while (result := loop.advance()) == "decision":
        loop.decide(*choose(loop))
    s = loop.summary(time.perf_counter() - t0)
    return {"seed": seed, "result": result, "mission_time_s": s.mission_time_s, "cycles": s.cycles,
            "safety_violations": s.safety_violations, "max_pnorm_mc": s.max_pnorm_mc}


def searcher(rho_s: float, rho_m: float):
    def choose(loop: MissionLoop) -> tuple[float, float]:
        lo, hi = admitted_steps(loop.pending)
        start = loop.fc.tick
        best, best_score = (hi, 2.0 * rho_s), -math.inf
        for f in FRACTIONS:
            alpha = lo + f * (hi - lo)
            for c in LEVELS:
                trial = copy.deepcopy(loop)
                trial.decide(alpha, c * rho_s)
                result = trial.advance()
                mc = trial.fc.monitor.mc_max
                if result == "terminated" or (mc and mc[-1] > rho_m) or trial.cycle_max_pnorm > rho_m:
                    continue
                ticks = max(trial.fc.tick - start, 1)
                score = 1e9 - ticks if result == "done" else alpha / ticks
                if score > best_score:
                    best, best_score = (alpha, c * rho_s), score
        return best

    return choose


def rollout_searcher(rho_s: float, rho_m: float, fractions=(0.9, 1.0), levels=(1.5, 2.0, 3.0, 8.0)):
    """One step of policy improvement on the early-exit heuristic: each candidate is followed by the heuristic
    (c = 2) to the end of the mission on the copy, and the candidate that finishes first wins (its own cycle
    admissible on ground truth). Better than the heuristic by construction, and optimistic (it sees the noise)."""
    base = make_governor("early-exit")

    def choose(loop: MissionLoop) -> tuple[float, float]:
        lo, hi = admitted_steps(loop.pending)
        best, best_end = base.decide(loop.pending), math.inf
        for f in fractions:
            alpha = lo + f * (hi - lo)
            for c in levels:
                trial = copy.deepcopy(loop)
                trial.decide(alpha, c * rho_s)
                result = trial.advance()
                mc = trial.fc.monitor.mc_max
                if result == "terminated" or (mc and mc[-1] > rho_m) or trial.cycle_max_pnorm > rho_m:
                    continue
                while result == "decision":
                    trial.decide(*base.decide(trial.pending))
                    result = trial.advance()
                end = trial.fc.tick if result == "done" else math.inf
                if end < best_end:
                    best, best_end = (alpha, c * rho_s), end
        return best

    return choose


def governor_choice(name: str):
    gov = make_governor(name)
    return lambda loop: gov.decide(loop.pending)


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--rollout", action="store_true",
                    help="also the rollout search (every candidate followed by the heuristic to the goal; minutes)")
    args = ap.parse_args()
    paper = build_design(SRMavConfig())
    governed = build_design(SRMavConfig().replace(sr={"sc_exit": "governed"}))
    sr = governed.config.sr
    seeds = _seeds(args.seeds)
    rows = {}
    for name in ("baseline", "analytic"):
        rows[f"{name} (paper rule)"] = [fly(paper, s, governor_choice(name), False) for s in seeds]
    for name in ("early-exit", "rl-early-exit"):
        rows[f"{name} (governed)"] = [fly(governed, s, governor_choice(name), True) for s in seeds]
    rows["largest step, exit at T_est (governed)"] = [
        fly(governed, s, lambda loop: (step_from_action(1.0, *admitted_steps(loop.pending)), 8 * sr.rho_s), True)
        for s in seeds]
    t0 = time.perf_counter()
    rows["search (governed)"] = [fly(governed, s, searcher(sr.rho_s, sr.rho_m), True) for s in seeds]
    search_wall = time.perf_counter() - t0
    if args.rollout:
        rows["rollout on early-exit (governed)"] = [fly(governed, s, rollout_searcher(sr.rho_s, sr.rho_m), True)
                                                    for s in seeds]
    base = np.mean([r["mission_time_s"] for r in rows["baseline (paper rule)"]])
    out = {}
    for name, rs in rows.items():
        t = np.array([r["mission_time_s"] for r in rs])
        out[name] = {"mission_time_s": float(t.mean()), "std": float(t.std()),
                     "vs_baseline_pct": float(100 * (t.mean() / base - 1)),
                     "cycles": float(np.mean([r["cycles"] for r in rs])),
                     "reached": sum(r["result"] == "done" for r in rs), "n": len(rs),
                     "mc_windows_above_rho_m": int(sum(r["safety_violations"] for r in rs))}
    if args.json:
        print(json.dumps({"seeds": args.seeds, "search_wall_s": search_wall, "rows": out}))
        return
    print(f"seeds {args.seeds}, default noise; {len(FRACTIONS) * len(LEVELS)} candidates per decision "
          f"({search_wall:.0f} s of search)")
    print("| governor | mission time (s) | vs baseline | cycles | reached | MC windows > rho_m |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, r in out.items():
        print(f"| {name} | {r['mission_time_s']:.2f} ± {r['std']:.2f} | {r['vs_baseline_pct']:+.1f} % | "
              f"{r['cycles']:.1f} | {r['reached']}/{r['n']} | {r['mc_windows_above_rho_m']} |")


if __name__ == "__main__":
    main()
