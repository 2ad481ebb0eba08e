"""The companion's brain: the SR supervisor and the setpoint governor, fed with estimates on FC ticks.

Pure logic. The companion process feeds it telemetry decoded from MAVLink; the in-process mission feeds
it the FC core's estimate rounded as the wire would round it. It answers with the commands to send.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sr_mav.control.design import Design
from sr_mav.control.sets import pnorm2
from sr_mav.sr.governors import Governor, GovernorInput, governor_input, next_setpoint
from sr_mav.sr.sc_exit import SCExitRule, check_governor_rule
from sr_mav.sr.state_machine import SRAction, SRMode, SRStateMachine
from sr_mav.sr.wire import wire_round, wire_round_toward


@dataclass(frozen=True)
class SRCommand:
    """A command for the FC: ``checkpoint`` (with the cycle's new setpoint) or ``rollback``."""

    kind: str
    cycle: int
    tick: int
    """The FC tick of the estimate the command was decided on (the FC refuses a checkpoint too old)."""
    setpoint: np.ndarray | None = None
    alpha: float | None = None
    """Checkpoint: the governor's alpha for this cycle (the companion reports it as ``CP_ALPHA``)."""


def governed_step(governor: Governor, estimate: np.ndarray, setpoint: np.ndarray, goal: np.ndarray,
                  p: np.ndarray, rule: SCExitRule) -> tuple[np.ndarray, float, float | None]:
    """One CP decision: the governor's alpha on the estimate, bounded by the SC exit rule, the step clamped
    at the goal and rounded for the wire; returns the new setpoint, the alpha applied and the governor's
    exit level for the next SC (None: the rule's default).

    The supervisor and ``sr-mav replay --governor`` (the what-if on a log) both decide through this one
    function, so a what-if with the flight's own governor reproduces the recorded setpoints bit for bit.
    """
    goal = wire_round(goal)  # the goal as a setpoint can reach it (see Supervisor.goal)
    inp = governor_input(estimate, setpoint, goal, p, rule.sr)
    alpha, level = governor.decide(inp)
    new, alpha = next_setpoint(setpoint, goal, rule.bound(float(alpha), inp), p)
    return wire_round_toward(new, setpoint), alpha, level  # what the FC will receive, bit for bit


class Supervisor:
    """SR timeline plus governor.

    :param design: the configuration
    :param governor: decides alpha at each CP
    :param sr_commands: send checkpoint/rollback; False for governor-only operation against an
        autopilot without SR support (the timeline and the SC condition still gate every step)
    """

    def __init__(self, design: Design, governor: Governor, sr_commands: bool = True):
        self.design = design
        self.governor = governor
        self.sr_commands = sr_commands
        self.rule = SCExitRule.from_design(design)
        check_governor_rule(governor, self.rule.sr)
        self.exit_level: float | None = None
        """The governor's level for this SC's exit (``governed`` only; None: rho_s)."""
        self.machine = SRStateMachine(design.ticks)
        self.setpoint = design.start_state
        self.goal = wire_round(design.goal_state)
        """The goal as the wire carries it (its nearest float32). Setpoints go out as float32 rounded never
        past the governor's step, so a goal float32 cannot hold (1.4 m, say) would stay one float32 step
        away for ever and the mission would never finish; the difference is below 1e-7 m."""
        self.start_tick: int | None = None
        self.finish_tick: int | None = None
        self.last_tick: int | None = None
        self.alphas: list[float] = []
        self._p = design.p
        self._aligned_cycle = -1
        """The cycle whose timeline :meth:`align` last moved (only the current cycle can be moved)."""

    @property
    def done(self) -> bool:
        return self.finish_tick is not None

    @property
    def mode(self) -> SRMode:
        return self.machine.mode

    @property
    def at_goal(self) -> bool:
        return bool(np.array_equal(self.setpoint, self.goal))

    def _sc_condition(self, estimate: np.ndarray) -> bool:
        """The state half of the SC exit: the rule's (:meth:`SCExitRule.ready`)."""
        return self.rule.ready(estimate, self.setpoint, self.goal, self._p, self.exit_level)

    def exit_hint(self) -> float:
        """Below this ``||x_hat - x_sp||_P^2`` SC may end now (the compiled SC ticks stop there)."""
        return self.rule.hint(self.exit_level, self.at_goal)

    def decision_input(self, tick: int, estimate: np.ndarray) -> GovernorInput | None:
        """If :meth:`update` at ``tick`` would ask the governor for a step, what the governor will see."""
        rel = tick - (tick if self.start_tick is None else self.start_tick)
        if self.at_goal or not self.machine.sc_exit_due(rel, True) or not self._sc_condition(estimate):
            return None  # (the state test only where the timeline allows an exit)
        return governor_input(estimate, self.setpoint, self.goal, self._p, self.rule.sr)

    def update(self, tick: int, estimate: np.ndarray) -> list[SRCommand]:
        """Called once per FC tick with the estimate of that tick; returns the commands to send now."""
        if self.start_tick is None:
            self.start_tick = tick
        self.last_tick = tick
        rel = tick - self.start_tick
        due = self.machine.sc_exit_due(rel, True)  # (the state test only where the timeline allows an exit)
        action = self.machine.update(rel, due and self._sc_condition(estimate), self.at_goal)
        if action is SRAction.FINISH:
            self.finish_tick = tick
        elif action is SRAction.CHECKPOINT:
            self.setpoint, alpha, self.exit_level = governed_step(self.governor, estimate, self.setpoint,
                                                                  self.goal, self._p, self.rule)
            self.alphas.append(alpha)
            if self.sr_commands:
                return [SRCommand("checkpoint", self.machine.cycle, tick, self.setpoint, float(alpha))]
        elif action is SRAction.ROLLBACK and self.sr_commands:
            return [SRCommand("rollback", self.machine.cycle, tick)]
        return []

    def quiet_through(self, tick: int, limit: int) -> int:
        """After :meth:`update` at ``tick``: the last tick, at most ``tick + limit``, up to which every update is
        a function of the tick alone (no command, no new setpoint, the estimate unread). ``tick`` itself when
        the next tick may already decide."""
        if self.start_tick is None:
            return tick
        decision = self.machine.next_decision_tick()  # in the machine's ticks, relative to start_tick
        if decision is None:
            return tick
        return max(tick, min(tick + limit, self.start_tick + decision - 1))

    def grant(self, tick: int, limit: int) -> tuple[int, float | None]:
        """After :meth:`update` at ``tick``: the last tick to grant, and the ``||x_hat - x_sp||_P^2`` at or below
        which the grant must end early (None: it runs to its end). SC after T_est reads the SC condition on
        every tick, but cannot end while the estimate stays above :meth:`exit_hint`: its ticks are granted
        up to ``limit`` ahead with that level (docs/protocol.md, Clocks, item 5)."""
        through = self.quiet_through(tick, limit)
        if through > tick or limit <= 0 or self.start_tick is None or self.mode is not SRMode.SC:
            return through, None
        return tick + limit, self.exit_hint()

    def skip_to(self, tick: int) -> None:
        """The FC ran every tick after our last update up to ``tick`` under our grants without our seeing them
        (a quiet grant, or lost telemetry). Each was quiet (:meth:`quiet_through`) or, in SC after T_est, had
        its estimate farther than the grant's level, which :meth:`exit_hint` bounds: no update would have
        acted on any of them, so the timeline just moves on."""
        if self.last_tick is not None and tick > self.last_tick:
            self.last_tick = tick

    def near_exit(self, estimate: np.ndarray, level: float) -> bool:
        """In SC: is the estimate within ``level`` of the setpoint (where a grant with that level ends)?"""
        return self.mode is SRMode.SC and pnorm2(estimate - self.setpoint, self._p) <= level

    def align(self, cycle: int, age: int) -> None:
        """The FC took ``cycle``'s checkpoint ``age`` ticks after it was decided (a late arrival over a lossy
        link): its MC window, rollback and T_est all run that much later, so the timeline moves with it
        (once per cycle; ``age`` is at most the FC's bound, so a later cycle is never touched)."""
        machine = self.machine
        if cycle != machine.cycle or cycle == self._aligned_cycle or age <= 0:
            return
        self._aligned_cycle = cycle
        if machine.mode in (SRMode.MC, SRMode.RB, SRMode.SC):
            machine.mode_start_tick += age

    def summary(self) -> dict:
        """The supervisor's half of the mission summary (ground-truth figures come from the FC)."""
        dt = self.design.ticks.dt_control_s
        end = self.finish_tick if self.finish_tick is not None else self.last_tick
        elapsed = 0 if end is None or self.start_tick is None else end - self.start_tick
        return {
            "governor": self.governor.name,
            "reached_goal": self.done,
            "mission_time_s": round(elapsed * dt, 9),
            "cycles": self.machine.cycle,
            "alpha_mean": float(np.mean(self.alphas)) if self.alphas else 0.0,
            "sr_commands": self.sr_commands,
            "shield_interventions": getattr(getattr(self.governor, "shield", None), "interventions", 0),
        }
