"""The controller design of one configuration: model, LQR, observer, safe set, SR timing and its bounds.

:func:`build_design` is the single place where a :class:`~sr_mav.config.SRMavConfig` becomes matrices;
the flight controller, the companion, the mission runner and the gym env all start from its result.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.lqr import discretize, kalman_observer_gain, lqr_gain
from sr_mav.control.sets import invariant_ellipsoid, max_step_p, pnorm
from sr_mav.control.solve_cache import disk_memo
from sr_mav.errors import ConfigError
from sr_mav.vehicle.airframe import Airframe, load_airframe
from sr_mav.vehicle.frames import paper_to_ned
from sr_mav.vehicle.sensors import output_matrix, output_stds
from sr_mav.vehicle.state import N_STATES, hover_input, linearize_hover


@dataclass(frozen=True)
class SRTicks:
    """SR timing in control ticks; every duration must be a whole number of ticks."""

    dt_control_s: float
    n_mc: int
    n_rb: int
    n_est: int
    n_cp_max_age: int = 50
    """A checkpoint decided more than this many ticks before the FC gets it is refused (``sr.cp_max_age_s``)."""

    @property
    def n_cycle_min(self) -> int:
        """Shortest SC -> CP -> MC -> RB cycle."""
        return self.n_est + self.n_mc + self.n_rb


@dataclass(frozen=True)
class Design:
    """Matrices and derived numbers of one configuration (state order of :mod:`sr_mav.vehicle.dynamics`)."""

    config: SRMavConfig
    airframe: Airframe
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    q: np.ndarray
    r: np.ndarray
    k: np.ndarray
    ad: np.ndarray
    bd: np.ndarray
    l: np.ndarray  # noqa: E741 - the observer gain L, named like the other matrices (a, b, c, k, p, q, r)
    p: np.ndarray
    p_box_only: np.ndarray
    u_hover: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    ticks: SRTicks
    plant_steps_per_tick: int
    start_ned: np.ndarray
    goal_ned: np.ndarray

    @property
    def start_state(self) -> np.ndarray:
        x = np.zeros(N_STATES)
        x[:3] = self.start_ned
        return x

    @property
    def goal_state(self) -> np.ndarray:
        x = np.zeros(N_STATES)
        x[:3] = self.goal_ned
        return x

    @property
    def a_cl(self) -> np.ndarray:
        return self.a - self.b @ self.k

    @property
    def mission_distance_p(self) -> float:
        """``||x_goal - x_start||_P``: the mission length in P-norm units."""
        return pnorm(self.goal_state - self.start_state, self.p)


def build_design(config: SRMavConfig | None = None) -> Design:
    """Compute (and memoize per configuration) the design; a bad configuration raises :class:`ConfigError`."""
    return _build_design_cached(config or SRMavConfig())


@functools.lru_cache(maxsize=16)
def _build_design_cached(config: SRMavConfig) -> Design:
    airframe = load_airframe(config.airframe)
    ctl, sr = config.control, config.sr
    _check_timing(config)
    # cheap checks first, so a bad config fails before the semidefinite programs run
    start = paper_to_ned(config.mission.start)
    goal = paper_to_ned(config.mission.goal)
    if np.allclose(start, goal):
        raise ConfigError("mission.start and mission.goal are the same point")
    ticks = SRTicks(
        dt_control_s=ctl.dt_control_s,
        n_mc=_ticks(sr.t_mc_s, ctl.dt_control_s, "sr.t_mc_s"),
        n_rb=_ticks(sr.t_rb_s, ctl.dt_control_s, "sr.t_rb_s"),
        n_est=_ticks(sr.t_est_s, ctl.dt_control_s, "sr.t_est_s"),
        n_cp_max_age=_ticks(sr.cp_max_age_s, ctl.dt_control_s, "sr.cp_max_age_s"),
    )
    plant_steps = _ticks(ctl.dt_control_s, ctl.dt_plant_s, "control.dt_control_s / dt_plant_s")
    params = airframe.params_vector()
    a, b = linearize_hover(params)
    c = output_matrix(config.noise)
    if ctl.q_weight <= 0 or ctl.r_weight <= 0:
        raise ConfigError("control.q_weight and control.r_weight must be > 0 (Q and R positive definite)")
    q = ctl.q_weight * np.eye(N_STATES)
    r = ctl.r_weight * np.eye(4)
    k = lqr_gain(a, b, q, r)
    a_cl = a - b @ k
    if np.max(np.linalg.eigvals(a_cl).real) >= 0:
        raise ConfigError("the LQR closed loop A - BK is not Hurwitz: the model is unstable under this design")
    ad, bd = discretize(a, b, ctl.dt_control_s)
    l_gain = kalman_observer_gain(ad, c, *observer_covariances(config))
    if np.max(np.abs(np.linalg.eigvals(ad - l_gain @ c))) >= 1:
        raise ConfigError("the observer error dynamics Ad - L C are not stable")

    box = np.array(ctl.box.half_widths())
    if np.any(box <= 0):
        raise ConfigError("every control.box half-width must be > 0")
    p_box = invariant_ellipsoid(a_cl, box)
    rotor_rows, rotor_headroom = rotor_constraint_rows(airframe, k, ctl.actuator_margin)
    if ctl.actuator_constraints:
        p = invariant_ellipsoid(a_cl, box, rotor_rows, rotor_headroom)
    else:
        p = p_box
    u_min, u_max = airframe.wrench_limits()
    return Design(
        config=config,
        airframe=airframe,
        a=a,
        b=b,
        c=c,
        q=q,
        r=r,
        k=k,
        ad=ad,
        bd=bd,
        l=l_gain,
        p=p,
        p_box_only=p_box,
        u_hover=hover_input(params),
        u_min=u_min,
        u_max=u_max,
        ticks=ticks,
        plant_steps_per_tick=plant_steps,
        start_ned=start,
        goal_ned=goal,
    )


def observer_covariances(config: SRMavConfig) -> tuple[np.ndarray, np.ndarray]:
    """Process and measurement covariances the Kalman gain L is designed for (see ObserverConfig)."""
    obs, dt = config.observer, config.control.dt_control_s
    values = [obs.design_sigma, obs.accel_sigma, obs.angular_accel_sigma, obs.drift_sigma]
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise ConfigError("observer.design_sigma, accel_sigma, angular_accel_sigma and drift_sigma must be > 0")
    drift, acc, ang = obs.drift_sigma**2, obs.accel_sigma**2 * dt, obs.angular_accel_sigma**2 * dt
    process = np.diag([drift] * 3 + [acc] * 3 + [drift] * 3 + [ang] * 3)
    meas = np.diag(output_stds(config.noise, obs.design_sigma) ** 2)
    return process, meas


def rotor_constraint_rows(airframe: Airframe, k: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``c_i = (M^-1 K)_i`` and bounds ``h_i``: rotor i's thrust deviation ``-c_i e`` must stay within ``h_i``.

    ``h_i`` is the smaller of the rotor's headroom up (``f_max - f_hover``) and down (``f_hover``), times
    ``margin``: on a symmetric ellipsoid this makes ``u = u_hover - K e`` feasible for every rotor.
    """
    if not 0 < margin <= 1:
        raise ConfigError("control.actuator_margin must be in (0, 1]")
    f_hover = airframe.hover_rotor_thrusts()
    headroom = np.minimum(f_hover, airframe.rotor_max_thrust_n - f_hover) * margin
    return np.linalg.solve(airframe.mixer(), k), headroom


def _ticks(duration_s: float, period_s: float, name: str) -> int:
    if not (math.isfinite(duration_s) and math.isfinite(period_s)) or duration_s <= 0 or period_s <= 0:
        raise ConfigError(f"{name} must be a positive duration")
    n = duration_s / period_s
    if abs(n - round(n)) > 1e-6 or round(n) < 1:
        raise ConfigError(f"{name} = {duration_s:g} s is not a whole number of {period_s:g} s periods")
    return int(round(n))


def _check_timing(config: SRMavConfig) -> None:
    sr = config.sr
    if not 0 < sr.rho_s < sr.rho_m < 1:
        raise ConfigError(f"need 0 < rho_s < rho_m < 1 (paper, section Safety), "
                          f"got rho_s={sr.rho_s:g}, rho_m={sr.rho_m:g}")
    if sr.sc_exit not in ("paper", "governed"):
        raise ConfigError(f"sr.sc_exit must be \"paper\" or \"governed\", got {sr.sc_exit!r}")
    if not 0 <= sr.step_margin < 1:
        raise ConfigError(f"sr.step_margin must be in [0, 1), got {sr.step_margin:g}")
    if not 0 < sr.min_step_fraction <= 1:
        raise ConfigError(f"sr.min_step_fraction must be in (0, 1], got {sr.min_step_fraction:g}")
    if sr.rho_terminate <= 1:
        raise ConfigError("sr.rho_terminate must be above 1 (outside the safe set E(1))")
    if config.noise.sigma < 0:
        raise ConfigError(f"noise.sigma must be >= 0, got {config.noise.sigma:g}")
    if config.mission.max_time_s <= 0:
        raise ConfigError("mission.max_time_s must be > 0")


# --------------------------------------------------------------------------------------------------
# Bounds that follow from the design (docs/sr.md explains each)


def max_safe_step_p(design: Design) -> float:
    """Largest P-norm setpoint step any governor can take while respecting the SR conditions.

    At CP the SC condition gives ``||x_hat - x_sp|| <= sqrt(rho_s)``; the safety condition asks
    ``||x_hat - x_sp'|| <= sqrt(rho_m)``. By the triangle inequality ``alpha <= sqrt(rho_s) + sqrt(rho_m)``.
    """
    return max_step_p(design.config.sr.rho_s, design.config.sr.rho_m)


def min_mission_cycles(design: Design) -> int:
    return math.ceil(design.mission_distance_p / max_safe_step_p(design) - 1e-12)


def min_mission_time_s(design: Design) -> float:
    """Lower bound on the mission time for any SR-respecting governor.

    The first CP comes after at least T_est of SC; each of the N >= ceil(D_P / alpha_max) cycles then
    lasts at least T_MC + T_RB + T_est before the next CP (or, after the last one, before the SC condition
    may be declared at the goal). Mission time >= T_est + N (T_MC + T_RB + T_est), on the tick grid.
    """
    t = design.ticks
    return (t.n_est + min_mission_cycles(design) * t.n_cycle_min) * t.dt_control_s


def attack_input_vertices(design: Design, authority: float | None = None) -> np.ndarray:
    """Vertices of the attacker's input deviations ``w = u - u_hover`` (16 rows of 4).

    ``authority=None``: anything the rotors can make, f in [0, f_max]^4. A number a in (0, 1]: each rotor
    within ``a`` times its headroom of hover (the attacker model T_MC is certified against).
    """
    af = design.airframe
    if authority is None:
        lo, hi = np.zeros(4), np.full(4, af.rotor_max_thrust_n)
    else:
        if not 0 < authority <= 1:
            raise ConfigError(f"attack authority must be in (0, 1], got {authority}")
        f_hover = af.hover_rotor_thrusts()
        h = np.minimum(f_hover, af.rotor_max_thrust_n - f_hover) * authority
        lo, hi = f_hover - h, f_hover + h
    corners = np.array(np.meshgrid(*[[lo[i], hi[i]] for i in range(4)], indexing="ij")).reshape(4, -1).T
    return corners @ af.mixer().T - design.u_hover


def _reach_components(design: Design, horizon_s: float,
                      vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, ``||Phi(t)||_P`` and ``int_0^t max_w ||Phi(s) B w||_P ds`` on the ``dt_plant`` grid."""
    dt = design.config.control.dt_plant_s
    n = int(round(horizon_s / dt))
    free, forced = _reach_table(design.p, design.a, design.b @ vertices.T, np.array([dt, n]))
    return np.arange(n + 1) * dt, free, forced


@disk_memo
def _reach_table(p: np.ndarray, a: np.ndarray, bw: np.ndarray, dt_n: np.ndarray) -> np.ndarray:
    """``[||Phi(t)||_P, int max_w ||Phi B w||_P]`` at ``t = 0, dt, ..., n dt`` (``dt_n = [dt, n]``), memoized on
    disk: a few thousand matrix norms, which every flight log's design report needs at the FC's start."""
    import scipy.linalg  # (not on the FC's and companion's start-up path)

    dt, n = float(dt_n[0]), int(dt_n[1])
    root = np.real(scipy.linalg.sqrtm(p))
    root_inv = np.linalg.inv(root)
    step = scipy.linalg.expm(a * dt)
    phi = np.eye(N_STATES)
    free = np.empty(n + 1)
    forced_rate = np.empty(n + 1)
    for i in range(n + 1):
        free[i] = np.linalg.norm(root @ phi @ root_inv, 2)
        forced_rate[i] = np.max(np.linalg.norm(root @ phi @ bw, axis=0))
        phi = step @ phi
    forced = np.concatenate([[0.0], np.cumsum(0.5 * (forced_rate[1:] + forced_rate[:-1]) * dt)])
    return np.stack([free, forced])


def reach_bound_curve(design: Design, horizon_s: float = 1.0, rho0: float | None = None,
                      authority: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Upper bound on ``||e(t)||_P`` from ``E(rho0)`` under the worst admissible input (linear model).

    With the software compromised the input is anything the attacker can make: ``e(t) = Phi(t) e0 +
    int_0^t Phi(s) B w(t - s) ds``, ``Phi = exp(A t)`` open loop. Hence ``||e(t)||_P <= sqrt(rho0)
    ||Phi(t)||_P + int_0^t max_w ||Phi(s) B w||_P ds``, the max over the 16 vertices of the input set
    (a convex function of w peaks at a vertex). Returns times and the bound on the ``dt_plant`` grid.
    """
    rho0 = design.config.sr.rho_m if rho0 is None else rho0
    t, free, forced = _reach_components(design, horizon_s, attack_input_vertices(design, authority))
    return t, math.sqrt(rho0) * free + forced


def longest_safe_t_mc_s(design: Design, authority: float | None = None) -> float:
    """Longest T_MC for which the reach bound from E(rho_m) stays inside E(1) through T_MC + T_RB."""
    t, bound = reach_bound_curve(design, authority=authority)
    outside = np.nonzero(bound > 1.0)[0]
    t_uc = t[outside[0] - 1] if outside.size else t[-1]
    return max(float(t_uc) - design.config.sr.t_rb_s, 0.0)


def certified_attack_authority(design: Design) -> float:
    """Largest attacker authority (fraction of rotor headroom) for which the configured T_MC is safe.

    The forced part of the reach bound is linear in the authority a, so the bound at T_UC = T_MC + T_RB
    is ``sqrt(rho_m) free + a forced_1``; it equals 1 at ``a = (1 - sqrt(rho_m) free) / forced_1``.
    """
    sr = design.config.sr
    t_uc = sr.t_mc_s + sr.t_rb_s
    t, free, forced = _reach_components(design, t_uc, attack_input_vertices(design, 1.0))
    slack = 1.0 - math.sqrt(sr.rho_m) * free[-1]
    if slack <= 0:
        return 0.0
    return float(min(slack / forced[-1], 1.0))


def observer_error_norms(design: Design, horizon_s: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """``||(Ad - L C)^k||_P`` on the control tick grid: how the observer shrinks an error, in P-norm."""
    dt = design.config.control.dt_control_s
    n = int(round(horizon_s / dt))
    return np.arange(n + 1) * dt, _power_norms(design.p, design.ad - design.l @ design.c, np.array([n]))


@disk_memo
def _power_norms(p: np.ndarray, m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``||m^k||_P`` for ``k = 0 ... n``, memoized on disk (as :func:`_reach_table`)."""
    import scipy.linalg  # (not on the FC's and companion's start-up path)

    root = np.real(scipy.linalg.sqrtm(p))
    step = root @ m @ np.linalg.inv(root)
    power = np.eye(N_STATES)
    out = np.empty(int(n[0]) + 1)
    for i in range(len(out)):
        out[i] = np.linalg.norm(power, 2)
        power = step @ power
    return out


def required_t_est_s(design: Design) -> float:
    """Observer time T_est: after a rollback the estimate error can be as large as ``1 + sqrt(rho_m)`` in
    P-norm (the state anywhere in E(1), the restored estimate in E(rho_m)). T_est is the first time after
    which the observer has shrunk that error below ``sqrt(rho_s)`` for good, so the SC test on x_hat is
    then within the SC ball's own size of the truth."""
    sr = design.config.sr
    t, norms = observer_error_norms(design)
    ratio = math.sqrt(sr.rho_s) / (1.0 + math.sqrt(sr.rho_m))
    above = np.nonzero(norms > ratio)[0]
    if not above.size:
        return 0.0
    if above[-1] == len(t) - 1:
        return math.inf
    return float(t[above[-1] + 1])


@disk_memo
def _step_output(a: np.ndarray, b: np.ndarray, c: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``scipy.signal.step`` of ``(A, B, C, 0)`` on the grid ``t``, memoized on disk: scipy.signal costs 0.9-1.3 s
    to import, and every flight log's design report has this figure."""
    import scipy.signal

    _, y = scipy.signal.step(scipy.signal.StateSpace(a, b, c, np.zeros((1, 1))), T=t)
    return np.asarray(y).ravel()


def step_response(design: Design, axis: int = 0, step_m: float = 1.0, horizon_s: float = 30.0) -> dict:
    """Linear closed-loop response of position ``axis`` to a setpoint step: rise, settling, overshoot."""
    b_ref = design.b @ design.k[:, [axis]] * step_m
    t = np.linspace(0.0, horizon_s, 3001)
    y = _step_output(design.a_cl, b_ref, np.eye(N_STATES)[[axis]], t) / step_m
    rise = float(t[np.argmax(y >= 0.9)] - t[np.argmax(y >= 0.1)])
    outside = np.nonzero(np.abs(y - 1.0) > 0.02)[0]
    settle = float(t[outside[-1] + 1]) if outside.size and outside[-1] + 1 < len(t) else float("nan")
    return {"axis": ["x", "y", "z"][axis], "step_m": step_m, "rise_time_10_90_s": rise,
            "settling_time_2pct_s": settle, "overshoot_pct": float(max(y.max() - 1.0, 0.0) * 100)}
