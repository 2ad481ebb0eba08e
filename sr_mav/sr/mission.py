"""The paper's mission flown in one process: the FC core and the supervisor wired without sockets.

Time is the control-tick counter. Values that cross the MAVLink wire in the two-process set-up (the
estimate, the setpoints) are rounded here exactly as the wire rounds them (float32), so a lockstep
flight over UDP reproduces this mission.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.errors import UsageError
from sr_mav.sr.attacks import make_attack
from sr_mav.sr.fast_sc import HINT_MARGIN, sc_ticks
from sr_mav.sr.fc_core import ACCEPTED, FlightControllerCore
from sr_mav.sr.governors import Governor, make_governor
from sr_mav.sr.state_machine import SRMode
from sr_mav.sr.summary import MissionSummary, summarize  # noqa: F401 (the mission's summary, here as well)
from sr_mav.sr.supervisor import Supervisor
from sr_mav.sr.wire import GUIDED, wire_round


def fc_summary(fc: FlightControllerCore) -> dict:
    """The FC's half of the mission summary."""
    return {
        **fc.monitor.summary(),
        "final_error_m": float(np.linalg.norm(fc.truth[:3] - fc.design.goal_ned)),
        "attack": fc.attack.name if fc.attack else "none",
        "protected_timer_rollbacks": sum(e.kind == "protected_timer" for e in fc.events),
        "noise_sigma": fc.design.config.noise.sigma,
    }


@dataclass
class MissionTrace:
    """Per-tick record of a mission, for tests and figures (NED; pnorm on ground truth)."""

    t_s: list[float] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    pnorm: list[float] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)
    estimate: list[np.ndarray] = field(default_factory=list)
    setpoint: list[np.ndarray] = field(default_factory=list)
    wrench: list[np.ndarray] = field(default_factory=list)
    events: list[tuple[int, str]] = field(default_factory=list)
    alphas: list[float] = field(default_factory=list)
    b_points: list[float] = field(default_factory=list)
    mc_max: list[float] = field(default_factory=list)
    fc_events: list = field(default_factory=list)


def _seed_value(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UsageError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def apply_commands(fc: FlightControllerCore, supervisor: Supervisor, commands) -> None:
    """Hand the supervisor's commands and its setpoint stream to the FC as the wire would carry them."""
    for cmd in commands:
        if cmd.kind == "checkpoint":
            result = fc.sr_checkpoint(cmd.cycle, wire_round(cmd.setpoint), cmd.tick)
        else:
            result = fc.sr_rollback(cmd.cycle)
        if result != ACCEPTED:  # in one process the FC and the supervisor share the rule: it cannot happen
            raise RuntimeError(f"the FC refused the supervisor: {fc.events[-1].detail}")
    fc.position_target(wire_round(supervisor.setpoint))
    fc.heard_from_companion()


class _ExternalAlpha(Governor):
    """Hands the supervisor the alpha (and exit level) its owner decided (the mission's governor or the RL
    agent)."""

    name = "external"

    def __init__(self, times_exit: bool = False) -> None:
        self.value = 0.0
        self.level: float | None = None
        self.times_exit = times_exit

    def alpha(self, inp) -> float:
        return self.value

    def decide(self, inp) -> tuple[float, float | None]:
        return self.value, self.level


class MissionLoop:
    """The FC core and the supervisor wired in one process, advanced until the next decision.

    ``advance()`` runs control ticks until the supervisor is about to ask for a step (``"decision"``),
    the goal is reached (``"done"``), the vehicle became unstable (``"terminated"``) or the time limit
    passed (``"timeout"``); ``decide(alpha)`` supplies the step. The in-process mission and the gym env
    both drive this one loop.

    :param design: the configuration's matrices
    :param seed: seeds the sensor noise
    :param attack: an attack during MC windows, or None
    :param governor_name: reported in the summary
    :param times_exit: the governor also decides the SC exit level (``sc_exit = "governed"``)
    """

    def __init__(self, design, seed: int, attack=None, governor_name: str = "external", on_tick=None,
                 times_exit: bool = False):
        self.design = design
        self.seed = seed
        self.fc = FlightControllerCore(design, seed, attack)
        self.fc.set_mode(GUIDED)
        self.fc.arm(True)
        self._alpha = _ExternalAlpha(times_exit)
        self._alpha.name = governor_name
        self.sup = Supervisor(design, self._alpha)
        self.max_ticks = int(math.ceil(design.config.mission.max_time_s / design.ticks.dt_control_s))
        self.on_tick = on_tick
        self.pending: object | None = None
        self.cycle_max_pnorm = 0.0
        """Max of ``||x - x_sp||_P^2`` on ground truth since the last decision (the paper's r_mpn), the B point
        at the checkpoint included."""

    def advance(self) -> str:
        fc, sup = self.fc, self.sup
        while True:
            if fc.tick >= self.max_ticks:
                return "timeout"
            if self.on_tick is None and self._fast_forward():
                if fc.monitor.terminated:
                    return "terminated"
                continue
            estimate = wire_round(fc.estimate)
            if self.pending is None:
                self.pending = sup.decision_input(fc.tick, estimate)
                if self.pending is not None:
                    return "decision"
            commands = sup.update(fc.tick, estimate)
            self.pending = None
            if sup.done:
                return "done"
            apply_commands(fc, sup, commands)
            if any(cmd.kind == "checkpoint" for cmd in commands):  # the B point, sampled at the CP itself
                self.cycle_max_pnorm = max(self.cycle_max_pnorm, fc.monitor.last)
            fc.step()
            self.cycle_max_pnorm = max(self.cycle_max_pnorm, fc.monitor.last)
            if self.on_tick is not None:
                self.on_tick(self)
            if fc.monitor.terminated:
                return "terminated"

    def _fast_forward(self) -> bool:
        """Run the SC ticks at which only the control loop happens in one compiled call
        (:mod:`sr_mav.sr.fast_sc`); False when none could be skipped, so this tick takes the ordinary path."""
        fc, sup = self.fc, self.sup
        fsw = fc.fsw
        if (self.pending is not None or sup.start_tick is None or sup.mode is not SRMode.SC or fc.sr_mode != "SC"
                or fsw.in_rollback or fc.failsafe or not fc.armed
                or not np.array_equal(fsw.setpoint, fc.legit_setpoint)
                or not np.array_equal(fc.legit_setpoint, wire_round(sup.setpoint))):
            return False
        d, monitor, sensors, kernel = self.design, fc.monitor, fc.sensors, fc.control_tick
        sensors.rows_left()
        elapsed = fc.tick - sup.start_tick - sup.machine.mode_start_tick
        stats = np.array([monitor.max_pnorm, monitor.phase_max["SC"], self.cycle_max_pnorm, monitor.last])
        done, row, terminated = sc_ticks(
            fc.plant.state, fsw.estimate, fsw.setpoint, fsw.last_input, *kernel.kernel_args, sensors.block,
            sensors.row, *kernel.plant_args, sup.exit_hint() * HINT_MARGIN, elapsed, d.ticks.n_est,
            self.max_ticks - fc.tick, monitor.rho_terminate, stats)
        if done == 0:
            return False
        sensors.row = row
        fc.tick += done
        fc.last_companion_tick = sup.last_tick = fc.tick - 1
        fc.last_output = fsw.last_input.copy()
        monitor.max_pnorm, monitor.phase_max["SC"], self.cycle_max_pnorm, monitor.last = (float(v) for v in stats)
        monitor.terminated = monitor.terminated or terminated
        return True

    def decide(self, alpha: float, exit_level: float | None = None) -> None:
        """The step for the pending decision (and the next SC's exit level: ``times_exit`` governors); the CP
        happens on the next :meth:`advance`."""
        self._alpha.value = float(alpha)
        self._alpha.level = exit_level
        self.cycle_max_pnorm = 0.0

    def summary(self, wall_s: float) -> MissionSummary:
        return summarize(self.sup.summary(), fc_summary(self.fc), self.seed, wall_s)


class MissionRunner:
    """Flies (start -> goal) through the SR cycle; :meth:`run` returns the summary.

    :param config: the run's configuration (noise level, timing, airframe)
    :param governor: the setpoint governor deciding alpha at each CP
    :param seed: seeds the sensor noise; the same seed gives the same mission
    :param attack: name of an attack during MC windows (``none``, ``hijack``, ``freeze``, ``spoof``)
    :param record: keep a per-tick :class:`MissionTrace` in ``self.trace``
    """

    def __init__(self, config: SRMavConfig, governor: Governor, seed: int, attack: str | None = None,
                 record: bool = False):
        self.config = config
        self.design = build_design(config)
        self.governor = governor
        self.seed = _seed_value(seed)
        self.attack = make_attack(attack, self.design)
        self.trace = MissionTrace() if record else None

    def run(self) -> MissionSummary:
        wall0 = time.perf_counter()
        loop = MissionLoop(self.design, self.seed, self.attack, self.governor.name,
                           on_tick=self._record if self.trace is not None else None,
                           times_exit=self.governor.times_exit)
        while loop.advance() == "decision":
            loop.decide(*self.governor.decide(loop.pending))
        if self.trace is not None:
            trace, sup, fc = self.trace, loop.sup, loop.fc
            trace.events = [(tick, action.value) for tick, action in sup.machine.history]
            trace.alphas = list(sup.alphas)
            trace.b_points = list(fc.monitor.b_points)
            trace.mc_max = list(fc.monitor.mc_max)
            trace.fc_events = list(fc.events)
        summary = loop.summary(time.perf_counter() - wall0)
        shield = getattr(self.governor, "shield", None)
        if shield is not None:
            summary.shield_interventions = shield.interventions
        return summary

    def _record(self, loop: MissionLoop) -> None:
        trace, fc, sup = self.trace, loop.fc, loop.sup
        trace.t_s.append(fc.tick * self.design.ticks.dt_control_s)
        trace.mode.append(sup.mode.value)
        trace.pnorm.append(fc.monitor.last)
        trace.state.append(fc.truth.copy())
        trace.estimate.append(fc.estimate.copy())
        trace.setpoint.append(sup.setpoint.copy())
        trace.wrench.append(np.array(fc.last_output))


def run_mission(governor: str | Governor = "baseline", seed: int = 0, config: SRMavConfig | None = None,
                record: bool = False, attack: str | None = None) -> tuple[MissionSummary, MissionTrace | None]:
    """Fly one mission; returns the summary and, with ``record``, the per-tick trace."""
    gov = make_governor(governor) if isinstance(governor, str) else governor
    runner = MissionRunner(config or SRMavConfig(), gov, seed, attack, record)
    summary = runner.run()
    return summary, runner.trace
