"""The SR mode timeline SC -> CP -> MC -> RB -> SC as a pure state machine on the control-tick clock.

No sockets, no clocks: the caller passes the tick number and whether the SC condition holds; the
machine answers with the transitions to carry out. The in-process mission, the companion process and
the gym env all drive this one class.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from sr_mav.control.design import SRTicks


class SRMode(str, Enum):
    SC = "SC"
    """Secure control: isolated; waits at least T_est and until ``||x_hat - x_sp||_P^2 <= rho_s``."""
    CP = "CP"
    """Checkpoint: zero-duration; the governor moves the setpoint and the clean image is saved."""
    MC = "MC"
    """Mission control: connected and vulnerable for T_MC."""
    RB = "RB"
    """Rollback: for T_RB the input is held and the clean image is loaded."""
    DONE = "DONE"
    """The setpoint is the goal and the SC condition holds there."""


class SRAction(str, Enum):
    """What the caller must do when the machine changes mode."""

    CHECKPOINT = "checkpoint"
    """Run the governor, send the new setpoint, save the image (SC -> CP -> MC)."""
    ROLLBACK = "rollback"
    """Start the rollback: hold the input, load the clean image (MC -> RB)."""
    RESUME = "resume"
    """The restored software runs in secure control again (RB -> SC)."""
    FINISH = "finish"
    """Mission complete (SC -> DONE)."""


@dataclass
class SRStateMachine:
    """SR supervisor timeline. ``update`` is called once at the start of every control tick.

    :param ticks: T_MC, T_RB, T_est in control ticks
    """

    ticks: SRTicks
    mode: SRMode = SRMode.SC
    mode_start_tick: int = 0
    cycle: int = 0
    history: list[tuple[int, SRAction]] = field(default_factory=list)

    def ticks_in_mode(self, tick: int) -> int:
        return tick - self.mode_start_tick

    def sc_exit_due(self, tick: int, sc_condition: bool) -> bool:
        """Would SC end at ``tick`` (with a CP, or the finish at the goal)? A query, no state change."""
        return self.mode is SRMode.SC and tick - self.mode_start_tick >= self.ticks.n_est and sc_condition

    def next_decision_tick(self) -> int | None:
        """The first tick at which :meth:`update` may act or read the SC condition; every tick before it is
        a function of the tick alone (None: every tick may, or the mission is done)."""
        if self.mode is SRMode.SC:
            return self.mode_start_tick + self.ticks.n_est
        if self.mode is SRMode.MC:
            return self.mode_start_tick + self.ticks.n_mc
        if self.mode is SRMode.RB:
            return self.mode_start_tick + self.ticks.n_rb
        return None

    def update(self, tick: int, sc_condition: bool, setpoint_at_goal: bool) -> SRAction | None:
        """Advance to ``tick``; return the action to carry out at its start, if any."""
        elapsed = tick - self.mode_start_tick
        action: SRAction | None = None
        if self.mode is SRMode.SC:
            if self.sc_exit_due(tick, sc_condition):
                action = SRAction.FINISH if setpoint_at_goal else SRAction.CHECKPOINT
                self._enter(SRMode.DONE if setpoint_at_goal else SRMode.MC, tick)
                if action is SRAction.CHECKPOINT:
                    self.cycle += 1
        elif self.mode is SRMode.MC:
            if elapsed >= self.ticks.n_mc:
                action = SRAction.ROLLBACK
                self._enter(SRMode.RB, tick)
        elif self.mode is SRMode.RB:
            if elapsed >= self.ticks.n_rb:
                action = SRAction.RESUME
                self._enter(SRMode.SC, tick)
        if action is not None:
            self.history.append((tick, action))
        return action

    def _enter(self, mode: SRMode, tick: int) -> None:
        self.mode = mode
        self.mode_start_tick = tick
