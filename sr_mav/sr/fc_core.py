"""The simulated flight controller without its radio: vehicle, sensors, flight software, SR image,
protected timer, failsafe and attacks, advanced one control tick at a time.

``sim/`` wraps it in MAVLink over UDP; the in-process mission calls it directly. Every command returns
a MAV_RESULT so the MAVLink shell only has to put it in a COMMAND_ACK.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sr_mav.config import DEFAULT_PROTECTED_MARGIN_TICKS
from sr_mav.control.design import Design
from sr_mav.control.flight_software import FlightSoftware
from sr_mav.sr.attacks import Attack
from sr_mav.sr.fast_sc import ControlTick
from sr_mav.sr.monitor import SafetyMonitor
from sr_mav.sr.sc_exit import SCExitRule
from sr_mav.sr.wire import GUIDED, MODE_NAMES, wire_round
from sr_mav.vehicle.plant import QuadrotorPlant
from sr_mav.vehicle.sensors import Sensors

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
FAILED = mavlink.MAV_RESULT_FAILED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED



@dataclass(frozen=True)
class FCEvent:
    tick: int
    kind: str
    detail: str = ""
    value: float | None = None
    """checkpoint: the B point; rollback / protected_timer: the largest ||x - x_sp||_P^2 of the MC window."""
    decided_tick: int | None = None
    """checkpoint: the tick of the estimate the companion decided it on (None: not known)."""


class FlightControllerCore:
    """One simulated autopilot.

    :param design: the configuration's matrices
    :param seed: seeds the sensor noise
    :param attack: active during every MC window, or None
    :param protected_margin_ticks: the protected timer rolls back on its own if no rollback command has
        come ``T_MC`` plus this many ticks after a checkpoint (default 2 ticks = 20 ms)
    :param companion_timeout_ticks: after this long without a word from the companion the FC holds the
        last checkpointed (clean) setpoint (default 100 ticks = 1 s; None: no companion, no failsafe)
    """

    def __init__(self, design: Design, seed: int, attack: Attack | None = None,
                 protected_margin_ticks: int = DEFAULT_PROTECTED_MARGIN_TICKS,
                 companion_timeout_ticks: int | None = 100):
        self.design = design
        cfg = design.config
        self.plant = QuadrotorPlant(design.airframe, cfg.control.dt_plant_s, design.start_state)
        self.sensors = Sensors(cfg.noise, np.random.default_rng(seed))
        self.fsw = FlightSoftware(design, design.start_state)
        self.monitor = SafetyMonitor(design.p, cfg.sr.rho_m, cfg.sr.rho_terminate)
        self.control_tick = ControlTick(self.plant, self.sensors, self.fsw, design)
        """An ordinary armed tick in one compiled call (the in-process mission's SC kernel takes its arguments)."""
        self.attack = attack
        self.protected_margin_ticks = protected_margin_ticks
        self.companion_timeout_ticks = companion_timeout_ticks
        self.dt_ms = int(round(design.ticks.dt_control_s * 1000))
        self.tick = 0
        self.armed = False
        self.mode = 0  # STABILIZE, as ArduCopter boots
        self.legit_setpoint = self.fsw.setpoint.copy()
        self.sr_mode = "SC"
        self.sc_start_tick = 0
        """The first tick of the current SC (0: since boot; a resume: the tick after the rollback's)."""
        self.sc_rule = SCExitRule.from_design(design)
        self._goal = wire_round(design.goal_state)
        self.cp_tick = -1
        self.last_checkpoint_id = -1
        self.last_rollback_id = -1
        self.stale_cycle_ids = 0
        """Checkpoints and rollbacks refused for a replayed, stale or unknown cycle id."""
        self.late_checkpoints = 0
        """Checkpoints refused because they were decided too long ago (see :meth:`sr_checkpoint`)."""
        self.cp_age = 0
        """Ticks from the last checkpoint's decision to the FC taking it (its SR ACKs tell the companion)."""
        self.retired_cycle = -1
        """A cycle rolled back before its checkpoint came (lost on the way): a late copy of it is refused."""
        self.rollback_due: int | None = None
        """The cycle of a rollback command that came before T_MC was up: it is carried out at exactly T_MC."""
        self.sr_mission = False
        """An SR mission runs: from the first accepted checkpoint until disarmed (:mod:`sr_mav.mavlink.link_policy`)."""
        self.last_companion_tick = 0
        self.failsafe = False
        self.events: list[FCEvent] = []
        self.last_output = design.u_hover.copy()

    # --- state --------------------------------------------------------------------------------
    @property
    def time_boot_ms(self) -> int:
        return self.tick * self.dt_ms

    @property
    def truth(self) -> np.ndarray:
        return self.plant.state

    @property
    def estimate(self) -> np.ndarray:
        return self.fsw.estimate

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.mode, str(self.mode))

    def _event(self, kind: str, detail: str = "", value: float | None = None,
               decided_tick: int | None = None) -> FCEvent:
        event = FCEvent(self.tick, kind, detail, value, decided_tick)
        self.events.append(event)
        return event

    # --- commands -----------------------------------------------------------------------------
    def arm(self, arm: bool, force: bool = False) -> int:
        if arm == self.armed:
            return ACCEPTED  # idempotent
        if not arm and not force and self.truth[2] < -0.05:
            self._event("refused", "disarm refused: vehicle is flying (use force)")
            return DENIED
        self.armed = arm
        if not arm:
            self.sr_mission = False
        self._event("armed" if arm else "disarmed")
        return ACCEPTED

    def set_mode(self, custom_mode: int) -> int:
        if custom_mode not in MODE_NAMES:
            self._event("refused", f"mode {custom_mode} unsupported")
            return FAILED  # as ArduCopter for a mode it does not have ("No such mode N")
        if custom_mode != self.mode:
            self.mode = custom_mode
            if custom_mode != GUIDED:  # every other mode holds where the vehicle is told to be now
                self.position_target(self.legit_setpoint)
            self._event("mode", self.mode_name)
        return ACCEPTED

    def position_target(self, setpoint: np.ndarray) -> None:
        """A new legitimate setpoint (already checked by the caller)."""
        self.legit_setpoint = np.array(setpoint, dtype=float)
        if not self.fsw.in_rollback:
            self.fsw.set_setpoint(self.legit_setpoint)

    def setpoint_problem(self, setpoint: np.ndarray) -> str | None:
        """During an SR mission the setpoint moves only through a checkpoint: a position target that differs
        from the checkpointed setpoint is refused (why, or None)."""
        if self.sr_mission and self.fsw.store.has_image and not np.array_equal(
                np.asarray(setpoint, dtype=float), self.fsw.store.load().setpoint):
            return "differs from the checkpointed setpoint"
        return None

    def _stale(self, what: str, cycle_id: int) -> int:
        self.stale_cycle_ids += 1
        self._event("refused", f"{what} {cycle_id} refused: stale cycle id (last {self.last_checkpoint_id})")
        return DENIED

    def heard_from_companion(self) -> None:
        self.last_companion_tick = self.tick
        if self.failsafe:
            self.failsafe = False
            self._event("failsafe_cleared", "companion back")

    def sr_checkpoint(self, cycle_id: int, setpoint: np.ndarray, decided_tick: int | None = None) -> int:
        """CP: take the cycle's setpoint and save the clean image; the MC window (and any attack) begins.

        ``decided_tick``: the tick of the estimate the companion decided the step on. A checkpoint older than
        ``n_cp_max_age`` ticks (a late retry over a slow, lossy link), or from a tick not reached yet, is refused:
        the step was computed for a state the vehicle is no longer in. None: not known (the check is off)."""
        if cycle_id == self.last_checkpoint_id:
            return ACCEPTED  # a retry of a command already carried out
        if cycle_id < self.last_checkpoint_id or cycle_id <= self.retired_cycle:
            return self._stale("checkpoint", cycle_id)  # a replay (cycle ids strictly increase), or rolled back
        if decided_tick is not None:
            age = self.tick - decided_tick
            if not 0 <= age <= self.design.ticks.n_cp_max_age:
                self.late_checkpoints += 1
                self._event("refused", f"checkpoint {cycle_id} refused: decided at tick {decided_tick}, "
                            f"{age} ticks ago (at most {self.design.ticks.n_cp_max_age})")
                return DENIED
        if not self.armed or self.mode != GUIDED:
            self._event("refused", "checkpoint refused: not armed in GUIDED")
            return DENIED
        if self.sr_mode != "SC":
            self._event("refused", f"checkpoint refused during {self.sr_mode}")
            return TEMPORARILY_REJECTED
        decided = self.tick if decided_tick is None else decided_tick
        problem = self.sc_rule.checkpoint_problem(decided - self.sc_start_tick, self.fsw.estimate,
                                                  self.legit_setpoint, np.asarray(setpoint, dtype=float),
                                                  self._goal, self.design.p)
        if problem is not None:  # sc_exit = "governed": the rule every path shares (sr_mav/sr/sc_exit.py)
            self._event("refused", f"checkpoint {cycle_id} refused: {problem}")
            return DENIED
        self.position_target(setpoint)
        self.fsw.checkpoint()
        self.last_checkpoint_id = cycle_id
        self.cp_age = 0 if decided_tick is None else self.tick - decided_tick
        self.sr_mission = True
        self.sr_mode = "MC"
        self.cp_tick = self.tick
        b = self.monitor.checkpoint(self.truth, self.legit_setpoint)
        self._event("checkpoint", f"cycle {cycle_id}, B {b:.5f}", b, decided_tick)
        if self.attack is not None:
            self.attack.begin(self.fsw.last_input)
            self._event("attack_start", self.attack.name)
        return ACCEPTED

    def sr_rollback(self, cycle_id: int) -> int:
        """RB: hold the output for T_RB and restore the clean image."""
        if cycle_id < 0 or self.last_checkpoint_id < 0 or cycle_id < self.last_checkpoint_id:
            return self._stale("rollback", cycle_id)  # no such checkpoint (yet), or a replay
        if (cycle_id in (self.last_rollback_id, self.rollback_due)
                or (cycle_id == self.last_checkpoint_id and self.sr_mode != "MC")):
            return ACCEPTED  # retried, or the protected timer already did it
        if cycle_id != self.last_checkpoint_id or self.sr_mode != "MC":
            if cycle_id == self.last_checkpoint_id + 1:  # the next cycle's checkpoint never came: that cycle is
                self.retired_cycle = cycle_id           # over, its checkpoint is refused if it comes after all
            self._event("refused", f"rollback {cycle_id} refused: no such checkpoint")
            return DENIED
        if self.tick - self.cp_tick < self.design.ticks.n_mc:
            self.rollback_due = cycle_id  # early (its checkpoint came late): the FC owns the window, T_MC it is
            return ACCEPTED
        self._begin_rollback(cycle_id, "rollback")
        return ACCEPTED

    def _begin_rollback(self, cycle_id: int, kind: str) -> None:
        if self.attack is not None:
            self._event("attack_end", self.attack.name)
        self.fsw.begin_rollback()
        self.last_rollback_id = cycle_id
        self.sr_mode = "RB"
        self._event(kind, f"cycle {cycle_id}", self.monitor.mc_max[-1] if self.monitor.mc_max else None)

    # --- time ---------------------------------------------------------------------------------
    def step(self) -> None:
        """Advance one control tick: timers, flight software (maybe attacked), vehicle, monitor."""
        if self.sr_mode == "MC" and self.tick - self.cp_tick >= self.design.ticks.n_mc:
            if self.rollback_due == self.last_checkpoint_id:
                self._begin_rollback(self.last_checkpoint_id, "rollback")
            elif self.tick - self.cp_tick >= self.design.ticks.n_mc + self.protected_margin_ticks:
                self._begin_rollback(self.last_checkpoint_id, "protected_timer")
        if (self.armed and not self.failsafe and self.companion_timeout_ticks is not None
                and self.tick - self.last_companion_tick > self.companion_timeout_ticks):
            self.failsafe = True
            safe = self.fsw.store.load().setpoint if self.fsw.store.has_image else self.legit_setpoint
            self.position_target(safe)
            self._event("failsafe", "companion silent: holding the last checkpointed setpoint")
        if self.armed:
            override = None
            if self.sr_mode == "MC" and self.attack is not None:
                self.fsw.set_setpoint(self.attack.setpoint(self.legit_setpoint))
                attack, fsw = self.attack, self.fsw
                override = lambda u: attack.output(u, fsw.estimate, fsw.setpoint)  # noqa: E731
            phase = self.sr_mode
            if override is None and not self.fsw.in_rollback and self.control_tick.usable:
                self.last_output = self.control_tick()
            else:
                self.last_output = self.fsw.tick(self.sensors.measure(self.plant.state), override)
                self.plant.advance(self.last_output, self.design.plant_steps_per_tick)
            if self.sr_mode == "RB" and not self.fsw.in_rollback:
                self.sr_mode = "SC"
                self.sc_start_tick = self.tick + 1
                self._event("restored")
            self.monitor.sample(self.plant.state, self.legit_setpoint, phase)
        self.tick += 1
