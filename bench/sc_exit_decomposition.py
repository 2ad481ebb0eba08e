"""Where the paper-rule cycle spends its time, and what the governed SC exit rule buys (issue 13; docs/sr.md).

    PYTHONPATH=. python bench/sc_exit_decomposition.py [--seeds 0-4] [--json]

Printed, each measured here:

1. The closed loop's slow modes: the poles of A - BK, and how long the linear loop takes to bring an error
   from the analytic step's E(0.85 rho_m) to E(rho_s) along one axis at a time (x, y, z, yaw).
2. The SC wait beyond T_est at the analytic step (paper rule): its mean, with the default noise and without
   noise (the part the noise jitter at the E(rho_s) boundary adds), and with the restored estimate replaced
   by the truth at each rollback (the part the 0.21-s-old image adds).
3. A constant step through the shield, margin 0.15 against 0.05: the level-off at ~136 s is the shield's
   margin (with a smaller one the time keeps falling and the truth leaves E(rho_m)).
4. The governed rule: the early-exit heuristic over its level factor c, the exit at T_est (c = 8), and the
   paper-rule baseline and analytic governors on the same seeds.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import scipy.linalg

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.control.flight_software import FlightSoftware
from sr_mav.sr.governors import AnalyticGovernor, EarlyExitGovernor, Governor, Shield, governor_input, make_governor
from sr_mav.sr.mission import run_mission
from sr_mav.sr.state_machine import SRAction


def settle_times(design) -> dict:
    """Seconds for the linear closed loop to bring a one-axis error from E(0.85 rho_m) into E(rho_s)."""
    sr, dt = design.config.sr, 0.01
    step = scipy.linalg.expm(design.a_cl * dt)
    out = {}
    for name, i in (("x", 0), ("y", 1), ("z", 2), ("yaw", 8)):
        e = np.zeros(12)
        e[i] = 1.0
        e *= math.sqrt(0.85 * sr.rho_m / (e @ design.p @ e))
        t = 0.0
        while e @ design.p @ e > sr.rho_s and t < 60:
            e, t = step @ e, t + dt
        out[name] = round(t, 2)
    return out


def sc_wait_beyond_t_est(config: SRMavConfig, seeds, truth_restore: bool = False) -> float:
    """Mean SC seconds after T_est over the SCs between a resume and the next checkpoint, analytic step.

    ``truth_restore``: the rollback restores the true state as the estimate (at the RB tick's start), so the
    observer has no 0.21-s-old estimate to unlearn: the difference is the old estimate's share of the wait."""
    from sr_mav.sr import fc_core

    original_restore, original_step = FlightSoftware.restore, fc_core.FlightControllerCore.step
    truth = [None]

    def restore(self) -> None:
        original_restore(self)
        self.estimate[:] = truth[0]

    def step(self) -> None:
        truth[0] = self.plant.state.copy()
        original_step(self)

    if truth_restore:
        FlightSoftware.restore, fc_core.FlightControllerCore.step = restore, step
    waits = []
    try:
        design = build_design(config)
        for seed in seeds:
            _, trace = run_mission("analytic", seed, config, record=True)
            for (t0, a0), (t1, a1) in zip(trace.events, trace.events[1:]):
                if a0 == SRAction.RESUME.value and a1 == SRAction.CHECKPOINT.value:
                    waits.append((t1 - t0 - design.ticks.n_est) * design.ticks.dt_control_s)
    finally:
        FlightSoftware.restore, fc_core.FlightControllerCore.step = original_restore, original_step
    return float(np.mean(waits))


class ConstantShielded(Governor):
    name = "constant"

    def __init__(self, alpha: float, margin: float):
        self.value, self.shield = alpha, Shield(margin)

    def alpha(self, inp) -> float:
        return self.shield(self.value, inp)


def missions(governor_factory, seeds, config=None) -> dict:
    runs = [run_mission(governor_factory(), s, config)[0] for s in seeds]
    t = np.array([r.mission_time_s for r in runs])
    return {"time_mean_s": round(float(t.mean()), 2), "time_std_s": round(float(t.std()), 2),
            "cycles": float(np.mean([r.cycles for r in runs])),
            "violations": int(sum(r.safety_violations for r in runs)),
            "max_pnorm_mc": round(float(max(r.max_pnorm_mc for r in runs)), 5),
            "reached": int(sum(r.reached_goal for r in runs))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    a, b = (int(v) for v in args.seeds.split("-"))
    seeds = list(range(a, b + 1))
    base = SRMavConfig()
    design = build_design(base)
    poles = sorted(np.linalg.eigvals(design.a_cl), key=lambda z: -z.real)
    out = {"slowest_poles": [f"{z.real:.3f}{z.imag:+.3f}j" for z in poles[:4]], "settle_s": settle_times(design)}
    noisy = sc_wait_beyond_t_est(base, seeds)
    quiet = sc_wait_beyond_t_est(base.replace(noise={"sigma": 0.0}), seeds)
    restored = sc_wait_beyond_t_est(base, seeds, truth_restore=True)
    out["sc_beyond_t_est_s"] = {"default_noise": round(noisy, 3), "no_noise": round(quiet, 3),
                                "truth_restored": round(restored, 3),
                                "noise_part": round(noisy - quiet, 3), "old_estimate_part": round(noisy - restored, 3)}
    out["constant_step"] = {f"alpha {al} margin {m}": missions(lambda al=al, m=m: ConstantShielded(al, m), seeds[:3])
                            for m in (0.15, 0.05) for al in (0.07, 0.08, 0.10)}
    governed = base.replace(sr={"sc_exit": "governed"})
    out["paper_rule"] = {name: missions(lambda name=name: make_governor(name), seeds)
                         for name in ("baseline", "analytic")}
    out["governed_early_exit"] = {f"c {c:g}": missions(lambda c=c: EarlyExitGovernor(c), seeds, governed)
                                  for c in (1, 1.5, 2, 2.5, 3, 8)}
    inp = governor_input(design.start_state, design.start_state, design.goal_state, design.p, base.sr)
    out["analytic_first_step"] = round(AnalyticGovernor().alpha(inp), 5)
    if args.json:
        print(json.dumps(out))
        return
    for key, value in out.items():
        if isinstance(value, dict):
            print(key)
            for k, v in value.items():
                print(f"  {k}: {v}")
        else:
            print(f"{key}: {value}")


if __name__ == "__main__":
    main()
