"""Identify our own simulated closed loop and compare with what we know it is (docs/identify.md figures).

For each seed: fly the default step plan on the in-process FC core (default noise, 60 % of the ticks
kept: irregular telemetry), fit, derive P and the levels, and compare the fitted poles with the sampled
LQR loop ``logm(Ad - Bd K) / dt`` and P with the reference design's box-only P. ``--missions`` also flies
the paper's mission with the reference P and with the identified P (loaded back from a design file).

    PYTHONPATH=. python bench/identify_own_sim.py --seeds 5 [--missions] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np
import scipy.linalg
from scipy.optimize import linear_sum_assignment

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.control.design_file import design_document, load_design, write_design
from sr_mav.control.identify import BLOCKS, IdentifyConfig, fit_closed_loop, identified_p, step_plan
from sr_mav.sr.governors import make_governor
from sr_mav.sr.identify_flight import fly_step_plan
from sr_mav.sr.mission import MissionLoop


def pole_error(fitted: np.ndarray, reference: np.ndarray) -> float:
    a, b = np.linalg.eigvals(fitted), np.linalg.eigvals(reference)
    cost = np.abs(a[:, None] - b[None, :]) / np.abs(b[None, :])
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].max())


def mission(design, governor: str) -> dict:
    gov, loop = make_governor(governor), MissionLoop(design, 0, None, governor)
    while (result := loop.advance()) == "decision":
        loop.decide(gov.alpha(loop.pending))
    s = loop.summary(0.0)
    return {"result": result, "mission_time_s": s.mission_time_s, "cycles": s.cycles,
            "safety_violations": s.safety_violations, "max_pnorm_mc": s.max_pnorm_mc}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--noise", type=float, default=0.005)
    ap.add_argument("--keep", type=float, default=0.6)
    ap.add_argument("--missions", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    config = SRMavConfig().replace(noise={"sigma": args.noise})
    design, ident = build_design(config), IdentifyConfig()
    sampled = np.real(scipy.linalg.logm(design.ad - design.bd @ design.k)) / design.ticks.dt_control_s
    diagonal = np.r_[np.ones(3) / math.sqrt(3), np.zeros(9)]
    rows = []
    for seed in range(args.seeds):
        fit = fit_closed_loop(fly_step_plan(design, step_plan(design.start_ned, 0.0, ident), seed, args.keep), ident)
        found = identified_p(fit, config, ident)
        row = {"seed": seed, "pole_error": pole_error(fit.a_c, sampled),
               "pole_error_by_block": {n: pole_error(fit.a_c[np.ix_(i, i)], sampled[np.ix_(i, i)])
                                       for n, i in BLOCKS.items()},
               "sim_fit_pct": fit.sim_fit_pct, "min_one_step_r2": min(fit.one_step_r2.values()),
               "p_rel_error": float(np.linalg.norm(found.p - design.p_box_only) / np.linalg.norm(design.p_box_only)),
               "diagonal_pnorm": float(math.sqrt(diagonal @ found.p @ diagonal)),
               "noise_floor": found.noise_floor, "levels": found.levels.__dict__,
               "poles": [[round(z.real, 3), round(z.imag, 3)] for z in np.linalg.eigvals(fit.a_c)]}
        if args.missions and seed == 0:
            path = Path(tempfile.mkdtemp()) / "design.json"
            write_design(path, design_document(fit, found, {"autopilot": "sr-mav sim"}, found.levels.overrides()))
            loaded = load_design(path, config)
            row["missions"] = {f"{name} {g}": mission(d, g) for name, d in (("reference", design),
                                                                          ("identified", loaded))
                               for g in ("baseline", "analytic")}
        rows.append(row)
    out = {"reference_diagonal_pnorm_box_only": float(math.sqrt(diagonal @ design.p_box_only @ diagonal)),
           "sampled_vs_continuous_pole_error": pole_error(sampled, design.a_cl), "seeds": rows}
    if args.json:
        print(json.dumps(out))
        return
    print(f"sampled LQR loop vs continuous A - BK: worst pole {out['sampled_vs_continuous_pole_error']:.3f}")
    for r in rows:
        blocks = " ".join(f"{n} {v:.3f}" for n, v in r["pole_error_by_block"].items())
        fits = " ".join(f"{n} {v:.1f}" for n, v in r["sim_fit_pct"].items())
        print(f"seed {r['seed']}: poles {r['pole_error']:.3f} ({blocks}) | fit % {fits} | min R2 "
              f"{r['min_one_step_r2']:.3f} | P {r['p_rel_error']:.3f} | ||d||_P {r['diagonal_pnorm']:.4f} | "
              f"q90 {r['noise_floor']['q90']:.2e} | T_est {r['levels']['t_est_s']:.2f} s")
        for name, m in r.get("missions", {}).items():
            print(f"  mission {name}: {m}")


if __name__ == "__main__":
    main()
