"""Ground-truth safety bookkeeping: ``||x - x_sp||_P^2`` per tick, per SR phase, per MC window."""

from __future__ import annotations

import numpy as np


class SafetyMonitor:
    """Measures what the summary reports, on ground truth against the legitimate setpoint.

    The B point of a cycle is the value right after CP (new setpoint, state not yet moved); an MC
    window runs from CP until the rollback starts; ``safety_violations`` counts MC windows above rho_m (the
    violations without an attack; under an attack they are its expected effect and leaving E(1),
    ``left_safe_set``, is the violation: ``docs/sr.md``, "Safety vocabulary").
    """

    def __init__(self, p: np.ndarray, rho_m: float, rho_terminate: float):
        self._p = p
        self.rho_m = rho_m
        self.rho_terminate = rho_terminate
        self.b_points: list[float] = []
        self.mc_max: list[float] = []
        self.phase_max = {"SC": 0.0, "MC": 0.0, "RB": 0.0}
        self.max_pnorm = 0.0
        self.terminated = False
        self.last = 0.0

    def pnorm2(self, state: np.ndarray, setpoint: np.ndarray) -> float:
        e = state - setpoint
        return float(e @ self._p @ e)

    def checkpoint(self, state: np.ndarray, setpoint: np.ndarray) -> float:
        v = self.pnorm2(state, setpoint)
        self.b_points.append(v)
        self.mc_max.append(v)
        self._record(v, "MC")
        return v

    def sample(self, state: np.ndarray, setpoint: np.ndarray, phase: str) -> float:
        v = self.pnorm2(state, setpoint)
        if phase == "MC" and self.mc_max:
            self.mc_max[-1] = max(self.mc_max[-1], v)
        self._record(v, phase)
        if v > self.rho_terminate or not np.isfinite(state).all():  # (the method: a third of np.all's cost)
            self.terminated = True
        return v

    def _record(self, v: float, phase: str) -> None:
        self.last = v
        if v > self.max_pnorm:
            self.max_pnorm = v
        if v > self.phase_max[phase]:
            self.phase_max[phase] = v

    def summary(self) -> dict:
        return {
            "max_pnorm_mc": max(self.mc_max, default=0.0),
            "max_pnorm": self.max_pnorm,
            "b_point_mean": float(np.mean(self.b_points)) if self.b_points else 0.0,
            "b_point_max": max(self.b_points, default=0.0),
            "safety_violations": int(sum(m > self.rho_m for m in self.mc_max)),
            "left_safe_set": self.max_pnorm > 1.0,
            "terminated": self.terminated,
            "max_pnorm_by_phase": dict(self.phase_max),
        }
