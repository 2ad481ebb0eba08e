"""When secure control may end, and which checkpoint steps may follow: the rules of ``[sr] sc_exit``.

Pure logic with one implementation for every path: the supervisor (in-process mission, gym env, companion)
asks it at each SC tick, the simulated FC asks it of each checkpoint it receives, and the log audit of each
recorded one. T_est is the timeline's (the state machine, the FC's SC clock); this module judges the state.
The safety argument is in docs/sr.md ("The SC exit rules").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sr_mav.config import SRConfig, SRMavConfig
from sr_mav.control.sets import largest_step, min_governed_step_p, pnorm, pnorm2
from sr_mav.errors import UsageError
from sr_mav.sr.governors import GovernorInput, governor_input, governor_names, governor_spec

PAPER = "paper"
GOVERNED = "governed"
SC_EXIT_RULES = (PAPER, GOVERNED)

#: Relative slack of the FC's and the audit's checks: the companion decides on the float32 estimate and
#: sends float32 setpoints rounded toward the old one (a step of 0.0327 loses up to ~1e-5 of itself), the FC
#: judges its float64 estimate. The supervisor aims that much inside (:meth:`SCExitRule.bound`).
CHECK_TOLERANCE = 1e-4


def check_governor_rule(governor, sr: SRConfig) -> None:
    """A governor that times the SC exit flies only under ``governed``: a one-line :class:`UsageError` if not."""
    if governor.times_exit and sr.sc_exit != GOVERNED:
        raise UsageError(f"governor {governor.name} times the SC exit: it needs [sr] sc_exit = \"governed\" "
                         "(--sc-exit governed)")


def check_entry_rule(governor, rule: str) -> None:
    """An entry ``NAME@RULE`` of ``sr-mav eval`` or a campaign: a governor that times the SC exit flies under
    ``governed`` only (a one-line :class:`UsageError`; :func:`check_governor_rule` says it for ``--sc-exit``)."""
    if governor.times_exit and rule != GOVERNED:
        raise UsageError(f"governor {governor.name} times the SC exit: it flies under governed only")


def parse_entry(text: str, config: SRMavConfig) -> tuple[str, str, str]:
    """``NAME`` or ``NAME@RULE`` -> (label, governor, sc_exit rule). Without a rule a governor that times the SC
    exit flies under ``governed`` and the others under the configuration's rule."""
    name, _, rule = text.partition("@")
    if rule and rule not in SC_EXIT_RULES:
        raise UsageError(f"--governors {text!r}: the rule after @ is paper or governed")
    if not rule:
        return name, name, GOVERNED if _times_exit(name) else config.sr.sc_exit
    return text, name, rule


def _times_exit(name: str) -> bool:
    return name in governor_names() and governor_spec(name).load().times_exit


def admitted_steps(inp: GovernorInput) -> tuple[float, float]:
    """``governed``: the steps the rule admits from this decision, [min step, largest step keeping the estimate
    in E((1 - margin) rho_m)] (the minimum aimed a little above, for the float32 wire); (0, 0) when none is
    (:meth:`SCExitRule.exit_ready` was not asked). The input carries the rule's levels."""
    largest = largest_step(inp.error, inp.direction, inp.p, (1.0 - inp.margin) * inp.rho_m)
    if largest is None:
        return 0.0, 0.0
    return min(min(inp.min_step, inp.remaining_p) * (1.0 + CHECK_TOLERANCE), largest), largest


@dataclass(frozen=True)
class SCExitRule:
    """The configured rule, with its levels.

    :param sr: the ``[sr]`` section (rho_s, rho_m, step_margin, sc_exit, min_step_fraction)
    :param n_est: T_est in control ticks
    """

    sr: SRConfig
    n_est: int

    @classmethod
    def from_design(cls, design) -> SCExitRule:
        return cls(design.config.sr, design.ticks.n_est)

    @property
    def governed(self) -> bool:
        return self.sr.sc_exit == GOVERNED

    @property
    def step_level(self) -> float:
        """``(1 - step_margin) rho_m``: under ``governed`` MC starts with the estimate inside E(step_level)."""
        return (1.0 - self.sr.step_margin) * self.sr.rho_m

    @property
    def min_step(self) -> float:
        """The shortest step (P-norm) a governed checkpoint may take, unless it reaches the goal."""
        return min_governed_step_p(self.sr.rho_s, self.sr.rho_m, self.sr.min_step_fraction)

    def _floor(self, inp: GovernorInput) -> float:
        return min(self.min_step, inp.remaining_p)

    def exit_ready(self, inp: GovernorInput, level: float | None = None) -> bool:
        """May SC end at this tick with a checkpoint (T_est elapsed is the caller's to check)?

        ``paper``: ``||x_hat - x_sp||_P^2 <= rho_s``. ``governed``: ``||x_hat - x_sp||_P^2 <= level`` (the
        governor's, default rho_s) and a step of at least :attr:`min_step` (or to the goal) keeps the estimate
        in E(:attr:`step_level`) around the new setpoint."""
        e_pe = pnorm2(inp.error, inp.p)
        if not self.governed:
            return e_pe <= self.sr.rho_s
        if e_pe > (self.sr.rho_s if level is None else level):
            return False
        bound = largest_step(inp.error, inp.direction, inp.p, self.step_level)
        return bound is not None and bound >= self._floor(inp)

    def ready(self, estimate: np.ndarray, setpoint: np.ndarray, goal: np.ndarray, p: np.ndarray,
              level: float | None = None) -> bool:
        """The state half of an SC exit at this tick. At the goal the mission ends under both rules as in the
        paper, and ``paper`` exits the same way: ``||x_hat - x_sp||_P^2 <= rho_s``, one quadratic form on the
        per-tick path; ``governed`` away from the goal: :meth:`exit_ready` on the governor's input."""
        if not self.governed or np.array_equal(setpoint, goal):
            return pnorm2(estimate - setpoint, p) <= self.sr.rho_s
        return self.exit_ready(governor_input(estimate, setpoint, goal, p, self.sr), level)

    def hint(self, level: float | None, at_goal: bool) -> float:
        """The largest ``||x_hat - x_sp||_P^2`` at which SC could end now: below it the compiled SC ticks stop."""
        if at_goal or not self.governed or level is None:
            return self.sr.rho_s
        return level

    def bound(self, alpha: float, inp: GovernorInput) -> float:
        """``governed``: the governor's step clipped to :func:`admitted_steps`; ``paper``: unchanged (the paper's
        governors bound themselves)."""
        if not self.governed:
            return alpha
        lo, hi = admitted_steps(inp)
        return min(max(alpha, lo), hi)

    def checkpoint_problem(self, sc_ticks: int, estimate: np.ndarray, setpoint: np.ndarray,
                           new_setpoint: np.ndarray, goal: np.ndarray, p: np.ndarray) -> str | None:
        """Why a checkpoint breaks the ``governed`` rule (None: it keeps it; ``paper``: always None).

        The check of the one who starts MC (the FC, on its own estimate; the audit, on the logged one): at least
        T_est of SC (``sc_ticks`` on the decision's estimate), the estimate inside E(rho_m) around the new
        setpoint (the T_MC certification's start; the companion aimed at E(step_level), the rest is slack for
        the ticks between its decision and the FC), and a step of at least :attr:`min_step` unless to the goal."""
        if not self.governed:
            return None
        if sc_ticks < self.n_est:
            return f"after {sc_ticks} ticks of SC (T_est {self.n_est})"
        start = pnorm2(estimate - new_setpoint, p)
        if not start <= self.sr.rho_m * (1.0 + CHECK_TOLERANCE):
            return f"MC would start at ||x_hat - x_sp'||_P^2 = {start:.6g} > rho_m {self.sr.rho_m:g}"
        step = pnorm(new_setpoint - setpoint, p)
        if not np.array_equal(new_setpoint, goal) and step < self.min_step * (1.0 - CHECK_TOLERANCE):
            return f"a step of {step:.6g} (P-norm) < the governed minimum {self.min_step:.6g}"
        return None
