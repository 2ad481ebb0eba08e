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
import os
import sys
import time

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.sr.governors import make_governor, step_from_action
from sr_mav.sr.mission import MissionLoop
from sr_mav.sr.sc_exit import admitted_steps

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from alpha_search_bound import _seeds, admissible, fly, governor_choice, print_table, table  # noqa: E402

FRACTIONS = (0.8, 0.9, 0.95, 1.0)
"""Of the admitted range's top: ``lo + f (hi - lo)``."""
LEVELS = (1.25, 1.5, 2.0, 2.5, 3.0, 8.0)
"""The next SC's exit level, in rho_s."""


def candidates(loop: MissionLoop, fractions, levels, rho_s: float, rho_m: float):
    """Each (alpha, exit level) of the grid, flown on a copy of the loop to its next decision: ``(alpha, level,
    copy, result)`` for the admissible ones (:func:`alpha_search_bound.admissible`)."""
    lo, hi = admitted_steps(loop.pending)
    for f in fractions:
        alpha = lo + f * (hi - lo)
        for c in levels:
            trial = copy.deepcopy(loop)
            trial.decide(alpha, c * rho_s)
            result = trial.advance()
            if admissible(trial, result, rho_m):
                yield alpha, c * rho_s, trial, result


def searcher(rho_s: float, rho_m: float):
    def choose(loop: MissionLoop) -> tuple[float, float]:
        start = loop.fc.tick
        best, best_score = (admitted_steps(loop.pending)[1], 2.0 * rho_s), -math.inf
        for alpha, level, trial, result in candidates(loop, FRACTIONS, LEVELS, rho_s, rho_m):
            ticks = max(trial.fc.tick - start, 1)
            score = 1e9 - ticks if result == "done" else alpha / ticks
            if score > best_score:
                best, best_score = (alpha, level), score
        return best

    return choose


def rollout_searcher(rho_s: float, rho_m: float, fractions=(0.9, 1.0), levels=(1.5, 2.0, 3.0, 8.0)):
    """One step of policy improvement on the early-exit heuristic: each candidate is followed by the heuristic
    (c = 2) to the end of the mission on the copy, and the candidate that finishes first wins (its own cycle
    admissible on ground truth). Better than the heuristic by construction, and optimistic (it sees the noise)."""
    base = make_governor("early-exit")

    def choose(loop: MissionLoop) -> tuple[float, float]:
        best, best_end = base.decide(loop.pending), math.inf
        for alpha, level, trial, result in candidates(loop, fractions, levels, rho_s, rho_m):
            while result == "decision":
                trial.decide(*base.decide(trial.pending))
                result = trial.advance()
            end = trial.fc.tick if result == "done" else math.inf
            if end < best_end:
                best, best_end = (alpha, level), end
        return best

    return choose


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
    out = table(rows, "baseline (paper rule)")
    if args.json:
        print(json.dumps({"seeds": args.seeds, "search_wall_s": search_wall, "rows": out}))
        return
    print(f"seeds {args.seeds}, default noise; {len(FRACTIONS) * len(LEVELS)} candidates per decision "
          f"({search_wall:.0f} s of search)")
    print_table(out)


if __name__ == "__main__":
    main()
