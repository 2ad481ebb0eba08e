"""The paper's mission flown in one process: plant, sensors, flight software, SR supervisor, governor.

No sockets and no clocks: time is the control-tick counter. The same pieces run in the FC and companion
processes; this runner wires them together directly.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.design import Design, build_design
from sr_mav.errors import UsageError
from sr_mav.flight_software import FlightSoftware
from sr_mav.governors import Governor, governor_input, make_governor, next_setpoint
from sr_mav.plant import QuadrotorPlant
from sr_mav.sensors import Sensors
from sr_mav.sr import SRAction, SRMode, SRStateMachine


@dataclass
class MissionSummary:
    """The mission summary of DESIGN.md (pnorms are ``||x - x_sp||_P^2`` on ground truth)."""

    governor: str
    seed: int
    reached_goal: bool
    mission_time_s: float
    cycles: int
    max_pnorm_mc: float
    max_pnorm: float
    b_point_mean: float
    safety_violations: int
    left_safe_set: bool
    terminated: bool
    wall_s: float
    log: str | None = None
    noise_sigma: float = 0.0
    alpha_mean: float = 0.0
    b_point_max: float = 0.0
    final_error_m: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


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


def _seed_value(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UsageError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


class MissionRunner:
    """Flies (start -> goal) through the SR cycle; :meth:`run` returns the summary.

    :param config: the run's configuration (noise level, timing, airframe)
    :param governor: the setpoint governor deciding alpha at each CP
    :param seed: seeds the sensor noise; the same seed gives the same mission
    :param record: keep a per-tick :class:`MissionTrace` in ``self.trace``
    """

    def __init__(self, config: SRMavConfig, governor: Governor, seed: int, record: bool = False):
        self.config = config
        self.design: Design = build_design(config)
        self.governor = governor
        self.seed = _seed_value(seed)
        self.trace = MissionTrace() if record else None

    def run(self) -> MissionSummary:
        wall0 = time.perf_counter()
        d, cfg = self.design, self.config
        sr = cfg.sr
        p = d.p
        rng = np.random.default_rng(self.seed)
        plant = QuadrotorPlant(d.airframe, cfg.control.dt_plant_s, d.start_state)
        sensors = Sensors(cfg.noise, rng)
        fsw = FlightSoftware(d, d.start_state)
        machine = SRStateMachine(d.ticks)
        goal = d.goal_state
        setpoint = fsw.setpoint.copy()
        steps = d.plant_steps_per_tick
        max_ticks = int(math.ceil(cfg.mission.max_time_s / d.ticks.dt_control_s))
        trace = self.trace

        alphas: list[float] = []
        b_points: list[float] = []
        mc_max: list[float] = []
        max_pnorm = 0.0
        terminated = reached = False
        tick = 0
        for tick in range(max_ticks + 1):
            err = fsw.estimate - setpoint
            sc_ok = float(err @ p @ err) <= sr.rho_s
            at_goal = bool(np.array_equal(setpoint, goal))
            action = machine.update(tick, sc_ok, at_goal)
            if trace is not None and action is not None:
                trace.events.append((tick, action.value))
            if action is SRAction.FINISH:
                reached = True
                break
            if action is SRAction.CHECKPOINT:
                inp = governor_input(fsw.estimate, setpoint, goal, p, sr.rho_s, sr.rho_m)
                setpoint, alpha = next_setpoint(setpoint, goal, float(self.governor.alpha(inp)), p)
                fsw.set_setpoint(setpoint)
                fsw.checkpoint()
                alphas.append(alpha)
                e = plant.state - setpoint
                b_points.append(float(e @ p @ e))
                mc_max.append(b_points[-1])
                max_pnorm = max(max_pnorm, b_points[-1])
            elif action is SRAction.ROLLBACK:
                fsw.begin_rollback()
            if tick == max_ticks:
                break
            u = fsw.tick(sensors.measure(plant.state))
            plant.advance(u, steps)
            e = plant.state - setpoint
            v = float(e @ p @ e)
            if machine.mode is SRMode.MC:
                mc_max[-1] = max(mc_max[-1], v)
            if v > max_pnorm:
                max_pnorm = v
            if trace is not None:
                trace.t_s.append((tick + 1) * d.ticks.dt_control_s)
                trace.mode.append(machine.mode.value)
                trace.pnorm.append(v)
                trace.state.append(plant.state.copy())
                trace.estimate.append(fsw.estimate.copy())
                trace.setpoint.append(setpoint.copy())
                trace.wrench.append(np.array(u))
            if v > sr.rho_terminate or not np.all(np.isfinite(plant.state)):
                terminated = True
                break
        if trace is not None:
            trace.alphas, trace.b_points, trace.mc_max = alphas, b_points, mc_max
        return MissionSummary(
            governor=self.governor.name,
            seed=self.seed,
            reached_goal=reached,
            mission_time_s=round(tick * d.ticks.dt_control_s, 9),
            cycles=machine.cycle,
            max_pnorm_mc=max(mc_max, default=0.0),
            max_pnorm=max_pnorm,
            b_point_mean=float(np.mean(b_points)) if b_points else 0.0,
            safety_violations=int(sum(m > sr.rho_m for m in mc_max)),
            left_safe_set=max_pnorm > 1.0,
            terminated=terminated,
            wall_s=time.perf_counter() - wall0,
            noise_sigma=cfg.noise.sigma,
            alpha_mean=float(np.mean(alphas)) if alphas else 0.0,
            b_point_max=max(b_points, default=0.0),
            final_error_m=float(np.linalg.norm(plant.state[:3] - d.goal_ned)),
        )


def run_mission(governor: str | Governor = "baseline", seed: int = 0, config: SRMavConfig | None = None,
                record: bool = False) -> tuple[MissionSummary, MissionTrace | None]:
    """Fly one mission; returns the summary and, with ``record``, the per-tick trace."""
    gov = make_governor(governor) if isinstance(governor, str) else governor
    runner = MissionRunner(config or SRMavConfig(), gov, seed, record)
    summary = runner.run()
    return summary, runner.trace
