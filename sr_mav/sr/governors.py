"""Setpoint governors: at each CP they choose alpha, the P-norm length of the next setpoint step.

``x_sp' = x_sp + alpha v`` (eq. ``update_NN``), v the P-unit direction from the setpoint to the goal;
the step is clamped at the goal. Every governor implements :class:`Governor` and is registered by name
(:mod:`sr_mav.sr.governor_registry`); the SAC policy's governor is ``sr_mav.rl.policy.RLGovernor``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from sr_mav.config import SRConfig
from sr_mav.control.sets import largest_step, min_governed_step_p, p_unit, pnorm
from sr_mav.errors import UsageError
from sr_mav.sr.governor_registry import (  # noqa: F401 (the registry, here as well)
    GovernorSpec,
    governor_names,
    governor_spec,
    make_governor,
    register_governor,
)


@dataclass(frozen=True)
class GovernorInput:
    """What a governor may look at when it decides (all on the estimate, never on ground truth)."""

    error: np.ndarray
    """``x_hat - x_sp`` at CP (12, NED)."""
    direction: np.ndarray
    """P-unit direction v from the setpoint toward the goal."""
    remaining_p: float
    """``||x_goal - x_sp||_P``: how much path is left."""
    p: np.ndarray
    rho_s: float
    rho_m: float
    margin: float
    """``[sr] step_margin``: the analytic step and the shield keep the estimate in E((1 - margin) rho_m)."""
    paper_margin: float
    """``[sr] paper_rule_margin``: baseline and conservative step to E((1 - paper_margin) rho_m) (0: the paper)."""
    min_step: float
    """``sc_exit = "governed"``: the shortest step the rule admits (0 under ``paper``)."""


class Governor(ABC):
    """Chooses ``alpha >= 0`` (P-norm units) from a :class:`GovernorInput`.

    Under ``[sr] sc_exit = "governed"`` a governor may also time the next SC exit (:meth:`decide`)."""

    name: ClassVar[str]
    times_exit: ClassVar[bool] = False
    """True if :meth:`decide` returns an SC exit level: such a governor needs ``sc_exit = "governed"``."""

    @abstractmethod
    def alpha(self, inp: GovernorInput) -> float:
        """The step length; the caller clamps it at the goal."""

    def decide(self, inp: GovernorInput) -> tuple[float, float | None]:
        """The step, and the level ``||x_hat - x_sp'||_P^2`` below which the next SC may end (None: the rule's
        default, rho_s). Only the ``governed`` rule reads the level; the rule's own checks still apply."""
        return self.alpha(inp), None


class ConservativeGovernor(Governor):
    """Eq. ``update_formula``: ``alpha = sqrt(rho_m) - sqrt(rho_s)``: from any estimate in E(rho_s) the step
    keeps it in E(rho_m) around the new setpoint (triangle inequality). With ``[sr] paper_rule_margin`` m,
    rho_m is ``(1 - m) rho_m`` (a validated design of a foreign autopilot; 0 by default)."""

    name = "conservative"

    def alpha(self, inp: GovernorInput) -> float:
        return max(math.sqrt((1.0 - inp.paper_margin) * inp.rho_m) - math.sqrt(inp.rho_s), 0.0)


class BaselineGovernor(Governor):
    """Eq. ``alpha_contr``: ``alpha = sqrt(rho_m) - ||x_hat - x_sp||_P``, the paper's baseline.

    By the triangle inequality it keeps ``||x_hat - x_sp'||_P <= sqrt(rho_m)`` whatever the direction of
    the error; since the SC condition bounds ``||x_hat - x_sp||_P`` by ``sqrt(rho_s)``, it is never below
    the conservative step.
    """

    name = "baseline"

    def alpha(self, inp: GovernorInput) -> float:
        return max(math.sqrt((1.0 - inp.paper_margin) * inp.rho_m) - pnorm(inp.error, inp.p), 0.0)


class AnalyticGovernor(Governor):
    """The largest alpha with ``||x_hat - x_sp'||_P^2 <= rho_m``, in closed form.

    With ``e = x_hat - x_sp`` the new error is ``e - alpha v`` and
    ``||e - alpha v||_P^2 = e'Pe - 2 alpha e'Pv + alpha^2``, so the largest admissible step is
    ``alpha = e'Pv + sqrt((e'Pv)^2 - e'Pe + rho_m)``. The baseline is its worst case (e against v), so it
    is never smaller than the baseline step when both see the same state.

    ``margin`` shrinks the target level to ``(1 - margin) rho_m``: the step is computed on the estimate,
    and the truth differs from it by the estimation error. Measured with ``sr-mav mission`` at the
    default noise on seeds 0-9: margin 0.02 -> 97 MC windows above rho_m, 0.05 -> 25, 0.10 -> 1,
    0.15 -> 0 (``[sr] step_margin``, the default: None reads it from the input).
    """

    name = "analytic"

    def __init__(self, margin: float | None = None):
        if margin is not None and not 0.0 <= margin < 1.0:
            raise UsageError(f"analytic governor margin must be in [0, 1), got {margin}")
        self.margin = margin

    def alpha(self, inp: GovernorInput) -> float:
        margin = inp.margin if self.margin is None else self.margin
        return largest_step(inp.error, inp.direction, inp.p, (1.0 - margin) * inp.rho_m) or 0.0  # None: no safe step


class EarlyExitGovernor(AnalyticGovernor):
    """The analytic step, and SC ends (``sc_exit = "governed"``) once ``||x_hat - x_sp||_P^2 <= c rho_s``
    instead of rho_s: a heuristic for the governed rule (c measured in docs/sr.md)."""

    name = "early-exit"
    times_exit = True
    LEVEL_FACTOR = 2.0
    """c: exit at 2 rho_s (docs/sr.md: the sweep over c)."""

    def __init__(self, level_factor: float | None = None):
        super().__init__()
        self.level_factor = self.LEVEL_FACTOR if level_factor is None else float(level_factor)
        if not self.level_factor > 0:
            raise UsageError(f"early-exit level factor must be > 0, got {level_factor}")

    def decide(self, inp: GovernorInput) -> tuple[float, float | None]:
        return self.alpha(inp), self.level_factor * inp.rho_s


class Shield:
    """Clips a requested alpha to the largest step that keeps the estimate in E((1 - margin) rho_m).

    The rule is the analytic governor's bound, so a shielded policy can never step farther than the
    SR safety condition allows on the estimate; ``interventions`` counts the clipped requests.
    """

    def __init__(self, margin: float | None = None, widen_to_design: bool = False):
        self._bound = AnalyticGovernor(margin)
        self._design_bound = AnalyticGovernor() if widen_to_design and margin is not None else None
        self.margin = margin
        """None: ``[sr] step_margin`` (from the input)."""
        self.widen_to_design = widen_to_design
        """A trained policy's shield: the input's ``[sr] step_margin`` where it is wider than ``margin`` (a design
        validated on a foreign autopilot, ``sr-mav identify``), so the policy never steps past what it allows."""
        self.interventions = 0
        self.decisions = 0

    def __call__(self, alpha: float, inp: GovernorInput) -> float:
        self.decisions += 1
        limit = self._bound.alpha(inp)
        if self._design_bound is not None and inp.margin > self.margin:
            limit = min(limit, self._design_bound.alpha(inp))
        if alpha > limit:
            self.interventions += 1
            return limit
        return max(alpha, 0.0)


def alpha_from_action(action: float, alpha_max: float) -> float:
    """The RL action in [-1, 1] mapped linearly onto [0, alpha_max]."""
    return (min(max(float(action), -1.0), 1.0) + 1.0) * 0.5 * alpha_max


#: ``governed``: the top of the RL step action's range is a plateau at the largest admitted step. SAC's tanh-
#: squashed actions approach +1 only asymptotically, and the largest step is often the best one (0.95 of it
#: costs 3 %: 125.85 against 122.13 s, bench/sc_exit_decomposition.py).
STEP_ACTION_PLATEAU = 0.2


def step_from_action(action: float, lo: float, hi: float) -> float:
    """The RL step action in [-1, 1] mapped linearly onto the admitted steps [lo, hi] (``governed``), the top
    :data:`STEP_ACTION_PLATEAU` of the action range all at ``hi``."""
    u = (min(max(float(action), -1.0), 1.0) + 1.0) * 0.5 / (1.0 - STEP_ACTION_PLATEAU)
    return lo + min(u, 1.0) * max(hi - lo, 0.0)


#: The RL exit action maps onto SC exit levels ``c rho_s`` with c from 0.5 to 8 on a log scale (8 rho_s is
#: above (1 - margin) rho_m: the level no longer binds and SC ends once T_est and the rule allow).
EXIT_LEVEL_FACTORS = (0.5, 8.0)


def exit_level_from_action(action: float, rho_s: float) -> float:
    """The RL exit action in [-1, 1] mapped log-linearly onto ``[0.5, 8] rho_s``."""
    lo, hi = (math.log(c) for c in EXIT_LEVEL_FACTORS)
    u = (min(max(float(action), -1.0), 1.0) + 1.0) * 0.5
    return math.exp(lo + u * (hi - lo)) * rho_s


def governor_input(estimate: np.ndarray, setpoint: np.ndarray, goal: np.ndarray, p: np.ndarray,
                   sr: SRConfig) -> GovernorInput:
    to_goal = goal - setpoint
    min_step = min_governed_step_p(sr.rho_s, sr.rho_m, sr.min_step_fraction) if sr.sc_exit == "governed" else 0.0
    return GovernorInput(estimate - setpoint, p_unit(to_goal, p), pnorm(to_goal, p), p, sr.rho_s, sr.rho_m,
                         sr.step_margin, sr.paper_rule_margin, min_step)


def next_setpoint(setpoint: np.ndarray, goal: np.ndarray, alpha: float, p: np.ndarray) -> tuple[np.ndarray, float]:
    """``x_sp + alpha v`` clamped at the goal; returns the new setpoint and the alpha actually applied."""
    if not math.isfinite(alpha) or alpha < 0:
        raise ValueError(f"governor returned an invalid alpha {alpha!r}")
    to_goal = goal - setpoint
    remaining = pnorm(to_goal, p)
    if alpha >= remaining:
        return goal.copy(), remaining
    return setpoint + alpha * p_unit(to_goal, p), alpha
