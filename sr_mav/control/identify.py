"""Closed-loop identification of a foreign autopilot from setpoint step responses (issue 12).

The SR conditions ``||x_hat - x_sp||_P^2 <= rho`` need a P that describes the closed loop actually
flown. On ArduCopter or PX4 that loop is the autopilot's own cascade, not our LQR, so we fly small
setpoint steps (:func:`step_plan`), fit the tracking-error dynamics ``e[k+1] = A_d e[k] (+ c)`` from
telemetry (:func:`fit_closed_loop`) and give P and SR levels that fit it (:func:`identified_p`).

Pure: no sockets, no clocks. ``docs/identify.md`` explains the model, the choices and the limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.sets import invariant_ellipsoid
from sr_mav.control.telemetry_grid import TelemetrySample, resample_segments, tracking_error
from sr_mav.errors import ConfigError
from sr_mav.vehicle.state import N_STATES, STATE_NAMES

BLOCKS: dict[str, tuple[int, ...]] = {
    "horizontal": (0, 1, 3, 4, 6, 7, 9, 10),  # x, y, vx, vy, roll, pitch, p, q
    "vertical": (2, 5),                        # z, vz
    "yaw": (8, 11),                            # yaw, r
}
"""The structured fit: at hover the linearized quadrotor splits into these blocks (tilt moves the
horizontal position, thrust the vertical, yaw torque the heading), so each is fitted on its own. North and
east stay in one block so the roll/pitch-to-north/east coupling may have any heading."""

LEAD = {"horizontal": (0, 1), "vertical": (2,), "yaw": (8,)}
"""The setpoint coordinates whose steps excite each block."""

AXES = {"north": 0, "east": 1, "down": 2, "yaw": 8}
"""The coordinates the multi-step simulation fit is reported on."""

__all__ = ["IdentifyConfig", "TelemetrySample", "ClosedLoopFit", "SRLevels", "IdentifiedDesign", "step_plan",
           "fit_closed_loop", "identified_p", "resample_segments", "tracking_error"]


@dataclass(frozen=True)
class IdentifyConfig:
    """The identification flight and the fit (defaults for ArduCopter/PX4-sized closed loops).

    The step must be large against the hover jitter (PX4 SIH position hold jitters 0.3-0.5 m) yet small
    enough that the autopilot stays linear (no speed or tilt limit). The defaults are checked on our own
    simulated loop only (docs/identify.md); ArduCopter and PX4 figures come with their flights.
    """

    step_m: float = 1.0
    """Amplitude of the north, east and down steps around the hover point (m)."""
    yaw_step_rad: float = math.radians(10.0)
    """Amplitude of the yaw steps; 0 leaves yaw unexcited and the fit refuses (see BLOCKS)."""
    hold_s: float = 10.0
    """How long each step's setpoint is held: long enough to settle and to see the hover noise."""
    hover_s: float = 10.0
    """The first hold, at the hover point: the noise floor before any step."""
    dt_s: float = 0.020
    """Uniform grid the irregular telemetry is resampled onto (linear interpolation) before the fit."""
    max_gap_s: float = 0.2
    """A telemetry gap longer than this splits a segment: nothing is interpolated across a dropout."""
    min_segment_s: float = 1.0
    """Segments shorter than this (after splitting) are left out of the fit."""
    bias: bool = True
    """Fit a constant term per block, ``e[k+1] = A_d e[k] + c``, for a steady tracking offset (an
    integrator still winding, wind) that A_d alone would have to explain. Our sim has none: with or
    without it the poles agree to 0.001 (seeds 0-2)."""
    iv_iterations: int = 3
    """Instrumental-variable refinements after the least-squares fit (0: plain least squares). Sensor
    noise enters the estimate through the observer, so the one-step residuals are coloured and plain
    least squares is biased (our sim, default noise, seeds 0-4: worst closed-loop pole 189-199 % off the
    reference with plain least squares, 3-17 % with IV; ``tests/test_identify.py``)."""
    settle_fraction: float = 0.1
    """A hold counts as settled once the fitted free response from its first error has
    ``||.||_P^2`` below this fraction of rho_s: what is left there is jitter, not the step's transient."""
    floor_quantile: float = 0.9
    """The hover quantile of ``||e||_P^2`` that the SC level rho_s must be above."""
    rho_margin: float = 1.2
    """Proposed rho_s = this times the hover quantile, when the configured rho_s is below it."""
    t_est_horizon_s: float = 60.0
    """How far the convergence time behind the proposed T_est is looked for."""


@dataclass(frozen=True)
class ClosedLoopFit:
    """The fitted tracking-error model and how well it fits."""

    dt_s: float
    a_d: np.ndarray
    """``e[k+1] = A_d e[k] + c`` on the ``dt_s`` grid (block diagonal, see BLOCKS)."""
    a_c: np.ndarray
    """``Re(logm(A_d)) / dt_s``: the continuous closed loop, Hurwitz."""
    c: np.ndarray
    """The constant term (zeros when ``IdentifyConfig.bias`` is off)."""
    one_step_r2: dict[str, float]
    """Per state: 1 - SS_res / SS_tot of the one-step prediction."""
    sim_fit_pct: dict[str, float]
    """Per axis: NRMSE fit % of the model simulated from each segment's first error (MATLAB ``compare``)."""
    n_samples: int
    n_grid: int
    """Resampled points used (one-step pairs = n_grid - n_segments)."""
    n_segments: int
    segments: tuple[np.ndarray, ...]
    """The resampled errors of each segment, for the noise floor (not written to a design file)."""

    def report(self) -> dict:
        return {"dt_s": self.dt_s, "one_step_r2": self.one_step_r2, "sim_fit_pct": self.sim_fit_pct,
                "n_samples": self.n_samples, "n_grid": self.n_grid, "n_segments": self.n_segments,
                "poles_c": [[float(z.real), float(z.imag)] for z in sorted_poles(self.a_c)]}


@dataclass(frozen=True)
class SRLevels:
    """SR levels proposed for an identified loop; ``valid`` False says no choice fits (``reason`` why)."""

    rho_s: float
    rho_m: float
    t_est_s: float
    valid: bool
    reason: str

    def overrides(self, include_t_est: bool = False) -> dict[str, float]:
        """The ``[sr]`` values for a design file (empty when no valid choice exists).

        T_est is left out unless asked for: it is a worst-case settling time (see :func:`propose_levels`),
        far above the observer time the repo derives for its own loop (our sim, default noise, seeds 0-4:
        7.42-7.80 s identified against 0.63 s from ``required_t_est_s``).
        """
        if not self.valid:
            return {}
        out = {"rho_s": self.rho_s, "rho_m": self.rho_m}
        return {**out, "t_est_s": self.t_est_s} if include_t_est else out


@dataclass(frozen=True)
class IdentifiedDesign:
    """P of the identified loop, its hover noise floor and the SR levels that fit."""

    p: np.ndarray
    noise_floor: dict[str, float]
    """Quantiles of ``||e||_P^2`` over the settled part of the holds (``q50``, ``q90``, ``q99``, ``max``, ``n``)."""
    levels: SRLevels


def _setpoint(pos_ned: np.ndarray, yaw_rad: float) -> np.ndarray:
    x = np.zeros(N_STATES)
    x[:3] = pos_ned
    x[8] = (yaw_rad + math.pi) % (2 * math.pi) - math.pi  # MAVLink yaw in [-pi, pi)
    return x


def step_plan(hover_ned: Sequence[float], yaw_rad: float = 0.0,
              config: IdentifyConfig | None = None) -> list[tuple[float, np.ndarray]]:
    """The identification flight: ``(hold s, 12-state setpoint)`` pairs around a hover point.

    A hover hold, then for north, east, down and yaw in turn: +step, back, -step, back, each held
    ``hold_s``. Every step is both up and down so an asymmetric loop (thrust up vs. gravity down) shows.
    Positions are NED (down positive: the "+" down step descends).
    """
    cfg = config or IdentifyConfig()
    hover = np.asarray(hover_ned, dtype=float)
    if hover.shape != (3,) or not np.all(np.isfinite(hover)) or not math.isfinite(yaw_rad):
        raise ConfigError("the hover point must be 3 finite NED coordinates and the yaw finite")
    if not (cfg.step_m > 0 and cfg.hold_s > 0 and cfg.hover_s > 0 and cfg.yaw_step_rad >= 0):
        raise ConfigError("identify: step_m, hold_s and hover_s must be > 0, yaw_step_rad >= 0")
    plan = [(cfg.hover_s, _setpoint(hover, yaw_rad))]
    for axis in range(3):
        for sign in (1.0, 0.0, -1.0, 0.0):
            pos = hover.copy()
            pos[axis] += sign * cfg.step_m
            plan.append((cfg.hold_s, _setpoint(pos, yaw_rad)))
    if cfg.yaw_step_rad > 0:
        for sign in (1.0, 0.0, -1.0, 0.0):
            plan.append((cfg.hold_s, _setpoint(hover, yaw_rad + sign * cfg.yaw_step_rad)))
    return plan


def segment_owners(setpoints: Sequence[np.ndarray]) -> list[set[str]]:
    """The blocks whose own setpoint step each segment follows (the first segment: every block).

    A block is fitted only on its own segments: during another block's step its states move by the
    nonlinear coupling (tilt costs vertical thrust), which a linear block model would fold into its
    own dynamics (our sim, noise-free: the vertical poles 0.94 % off without this, 0.00 % with it; with
    default noise the difference is within the noise, see docs/identify.md).
    """
    owners: list[set[str]] = []
    for i, sp in enumerate(setpoints):
        if i == 0:
            owners.append(set(BLOCKS))
            continue
        moved = {j for j in range(N_STATES) if sp[j] != setpoints[i - 1][j]}
        mine = {name for name, lead in LEAD.items() if moved & set(lead)}
        owners.append(mine if moved else owners[-1])  # a gap split keeps its segment's owners
    return owners


def _block_data(segments: Sequence[np.ndarray], idx: tuple[int, ...], bias: bool):
    now = np.concatenate([s[:-1, idx] for s in segments])
    if bias:
        now = np.column_stack([now, np.ones(len(now))])
    return now, np.concatenate([s[1:, idx] for s in segments])


def _fit_block(segments: Sequence[np.ndarray], idx: tuple[int, ...], cfg: IdentifyConfig) -> np.ndarray:
    """``theta`` (regressors x states) of one block: least squares, then ``iv_iterations`` of
    instrumental variables with the fitted model's noise-free simulation as instruments."""
    regressors, targets = _block_data(segments, idx, cfg.bias)
    theta, *_ = np.linalg.lstsq(regressors, targets, rcond=None)
    n = len(idx)
    for _ in range(cfg.iv_iterations):
        a, c = theta[:n].T, (theta[n] if cfg.bias else np.zeros(n))
        sims = [simulate(a, c, s[0, idx], len(s)) for s in segments]
        instruments = np.concatenate([s[:-1] for s in sims])
        if cfg.bias:
            instruments = np.column_stack([instruments, np.ones(len(instruments))])
        theta, *_ = np.linalg.lstsq(instruments.T @ regressors, instruments.T @ targets, rcond=None)
    return theta


def fit_closed_loop(samples: Sequence[TelemetrySample], config: IdentifyConfig | None = None) -> ClosedLoopFit:
    """Fit of the tracking-error dynamics ``e[k+1] = A_d e[k] + c`` from telemetry.

    Each block of :data:`BLOCKS` is fitted on its own segments (:func:`segment_owners`) by
    ``numpy.linalg.lstsq`` over their one-step pairs (no pair spans a setpoint change or a gap), refined
    by instrumental variables. A_d is block diagonal; ``A_c = Re(logm(A_d)) / dt`` must be Hurwitz,
    else a :class:`ConfigError` says why.
    """
    cfg = config or IdentifyConfig()
    if not (cfg.dt_s > 0 and cfg.max_gap_s > 0 and cfg.min_segment_s > 0):
        raise ConfigError("identify: dt_s, max_gap_s and min_segment_s must be > 0")
    segments, setpoints, n_samples = resample_segments(samples, cfg.dt_s, cfg.max_gap_s, cfg.min_segment_s)
    owners = segment_owners(setpoints)
    a_d = np.zeros((N_STATES, N_STATES))
    c = np.zeros(N_STATES)
    for name, idx in BLOCKS.items():
        own = [s for s, o in zip(segments, owners) if name in o]
        if sum(name in o for o in owners[1:]) == 0:
            lead = ", ".join(STATE_NAMES[i] for i in LEAD[name])
            raise ConfigError(f"identify: the {name} block is not excited: no setpoint step on {lead} "
                              "(fly the full step_plan)")
        theta = _fit_block(own, idx, cfg)
        a_d[np.ix_(idx, idx)] = theta[: len(idx)].T
        if cfg.bias:
            c[list(idx)] = theta[-1]
    a_c = continuous_model(a_d, cfg.dt_s)
    now = np.concatenate([s[:-1] for s in segments])
    nxt = np.concatenate([s[1:] for s in segments])
    residual = ((nxt - (now @ a_d.T + c)) ** 2).sum(axis=0)
    spread = ((nxt - nxt.mean(axis=0)) ** 2).sum(axis=0)
    r2 = {STATE_NAMES[i]: float(1 - residual[i] / spread[i]) if spread[i] > 0 else float("nan")
          for i in range(N_STATES)}
    return ClosedLoopFit(dt_s=cfg.dt_s, a_d=a_d, a_c=a_c, c=c, one_step_r2=r2,
                         sim_fit_pct=simulation_fit(a_d, c, segments), n_samples=n_samples,
                         n_grid=int(sum(len(s) for s in segments)), n_segments=len(segments),
                         segments=tuple(segments))


def continuous_model(a_d: np.ndarray, dt_s: float) -> np.ndarray:
    """``A_c = logm(A_d) / dt``, refused when A_d has no real logarithm or the loop is not stable."""
    radius = float(np.max(np.abs(np.linalg.eigvals(a_d))))
    if radius >= 1:
        raise ConfigError(f"identify: the fitted loop is not stable (spectral radius {radius:.4f} >= 1): "
                          "too little excitation, an autopilot that did not follow the steps, or holds too short")
    import scipy.linalg  # here, not at the top: a companion reading a design file starts without scipy

    log = scipy.linalg.logm(a_d)
    if np.max(np.abs(np.imag(log))) > 1e-6 * max(np.max(np.abs(log)), 1.0):
        raise ConfigError("identify: the fitted A_d has an eigenvalue on the negative real axis, so no real "
                          "continuous model exists at this grid step (a loop faster than the grid: lower dt_s)")
    a_c = np.real(log) / dt_s
    worst = float(np.max(np.linalg.eigvals(a_c).real))
    if worst >= 0:
        raise ConfigError(f"identify: the continuous model is not Hurwitz (max Re = {worst:.3g})")
    return a_c


def simulate(a_d: np.ndarray, c: np.ndarray, e0: np.ndarray, n: int) -> np.ndarray:
    """``n`` points of the fitted model's free response from ``e0`` (``e0`` first)."""
    out = np.empty((n, len(e0)))
    out[0] = e0
    for k in range(1, n):
        out[k] = a_d @ out[k - 1] + c
    return out


def simulation_fit(a_d: np.ndarray, c: np.ndarray, segments: Sequence[np.ndarray]) -> dict[str, float]:
    """NRMSE fit % per axis, ``100 (1 - ||y - y_sim|| / ||y - mean y||)``, over all segments' simulations."""
    measured = np.concatenate(segments)
    simulated = np.concatenate([simulate(a_d, c, s[0], len(s)) for s in segments])
    out = {}
    for name, i in AXES.items():
        spread = np.linalg.norm(measured[:, i] - measured[:, i].mean())
        out[name] = float(100 * (1 - np.linalg.norm(measured[:, i] - simulated[:, i]) / spread)) \
            if spread > 0 else float("nan")
    return out


def sorted_poles(a: np.ndarray) -> np.ndarray:
    """Eigenvalues, slowest first (by real part, then imaginary)."""
    poles = np.linalg.eigvals(a)
    return poles[np.lexsort((poles.imag, -poles.real))]


def convergence_time_s(a_c: np.ndarray, p: np.ndarray, ratio: float, horizon_s: float,
                       dt_s: float = 0.01) -> float:
    """First time after which ``||exp(A_c t)||_P <= ratio`` for good (up to ``horizon_s``; inf if never)."""
    import scipy.linalg

    root = np.real(scipy.linalg.sqrtm(p))
    step = root @ scipy.linalg.expm(a_c * dt_s) @ np.linalg.inv(root)
    n = int(round(horizon_s / dt_s))
    norms = np.empty(n + 1)
    m = np.eye(len(a_c))
    for k in range(n + 1):
        norms[k] = np.linalg.norm(m, 2)
        m = step @ m
    above = np.nonzero(norms > ratio)[0]
    if not above.size:
        return 0.0
    if above[-1] == n:
        return math.inf
    return float((above[-1] + 1) * dt_s)


def noise_floor(fit: ClosedLoopFit, p: np.ndarray, level: float) -> np.ndarray:
    """``||e||_P^2`` on the settled part of every segment: from the point where the fitted free response
    from the segment's first error stays below ``level`` (in ``||.||_P^2``)."""
    values = []
    for seg in fit.segments:
        free = simulate(fit.a_d, np.zeros(N_STATES), seg[0], len(seg))
        unsettled = np.nonzero(np.einsum("ki,ij,kj->k", free, p, free) > level)[0]
        start = unsettled[-1] + 1 if unsettled.size else 0
        values.append(np.einsum("ki,ij,kj->k", seg[start:], p, seg[start:]))
    return np.concatenate(values)


def propose_levels(floor: np.ndarray, a_c: np.ndarray, p: np.ndarray, config: SRMavConfig,
                   ident: IdentifyConfig | None = None) -> SRLevels:
    """rho_s above the hover quantile (paper's rho_m / rho_s ratio kept, rho_m < 1), and T_est.

    T_est here is not the repo's observer time (the autopilot's estimator is not identified): it is the
    time the fitted loop needs to bring the worst point of E(rho_m) into E(rho_s) for good, on the
    control tick grid.
    """
    cfg = ident or IdentifyConfig()
    sr = config.sr
    quantile = float(np.quantile(floor, cfg.floor_quantile))
    rho_s, rho_m = sr.rho_s, sr.rho_m
    reason = f"the configured rho_s = {rho_s:g} is above the hover q{100 * cfg.floor_quantile:g} = {quantile:.4g}"
    if quantile > rho_s:
        rho_s = cfg.rho_margin * quantile
        rho_m = rho_s * sr.rho_m / sr.rho_s
        reason = (f"hover q{100 * cfg.floor_quantile:g} of ||e||_P^2 = {quantile:.4g} is above rho_s = {sr.rho_s:g}: "
                  f"rho_s = {cfg.rho_margin:g} x that, rho_m at the paper's ratio {sr.rho_m / sr.rho_s:.4g}")
    tick = config.control.dt_control_s
    t_conv = convergence_time_s(a_c, p, math.sqrt(rho_s / rho_m), cfg.t_est_horizon_s, tick)
    t_est = max(math.ceil(t_conv / tick - 1e-9), 1) * tick if math.isfinite(t_conv) else math.inf
    if rho_m >= 1:
        return SRLevels(rho_s, rho_m, t_est, False, f"no valid SR levels: {reason} gives rho_m = {rho_m:.4g} >= 1 "
                        "(the safe set is E(1)); the hover jitter is too large for this safe box")
    if not math.isfinite(t_est):
        return SRLevels(rho_s, rho_m, t_est, False, f"no valid T_est: the fitted loop does not bring E(rho_m) "
                        f"into E(rho_s) within {cfg.t_est_horizon_s:g} s")
    return SRLevels(rho_s, rho_m, round(t_est, 9), True, reason)


def identified_p(fit: ClosedLoopFit, config: SRMavConfig | None = None,
                 ident: IdentifyConfig | None = None) -> IdentifiedDesign:
    """P of the largest invariant ellipsoid of the fitted ``A_c`` in the config's safety box, the hover
    noise floor in that P-norm, and the SR levels that fit it.

    Only the box constrains E(1): the autopilot's gains and rotor limits are not known, so the actuator
    rows of the reference design (``control.actuator_constraints``) cannot be added.
    """
    config = config or SRMavConfig()
    box = np.array(config.control.box.half_widths())
    p = invariant_ellipsoid(fit.a_c, box)
    p = 0.5 * (p + p.T)
    ident = ident or IdentifyConfig()
    floor = noise_floor(fit, p, ident.settle_fraction * config.sr.rho_s)
    if floor.size == 0:
        raise ConfigError("identify: no settled hover in the holds (hold_s too short for this loop)")
    q = np.quantile(floor, [0.5, 0.9, 0.99])
    stats = {"q50": float(q[0]), "q90": float(q[1]), "q99": float(q[2]), "max": float(floor.max()),
             "n": int(floor.size)}
    return IdentifiedDesign(p=p, noise_floor=stats, levels=propose_levels(floor, fit.a_c, p, config, ident))
