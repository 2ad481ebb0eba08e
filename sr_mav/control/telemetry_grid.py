"""Irregular telemetry onto a uniform grid, one segment per constant setpoint (for :mod:`.identify`).

Real telemetry comes at uneven times (ArduCopter SITL: ATTITUDE 100 Hz, LOCAL_POSITION_NED ~50 Hz; PX4
~100 Hz with jitter); a discrete-time fit needs equal steps and must not straddle a setpoint change.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from sr_mav.errors import ConfigError
from sr_mav.vehicle.state import N_STATES


@dataclass(frozen=True)
class TelemetrySample:
    """One estimate as the companion builds it (``estimate_from_messages``) and the setpoint then in force."""

    t_s: float
    """Autopilot time (s), e.g. ``time_boot_ms / 1000``."""
    x_hat: np.ndarray
    """12-state estimate, NED, state order of :mod:`sr_mav.vehicle.dynamics`."""
    x_sp: np.ndarray
    """12-state setpoint: position and yaw, the rest zero."""


def tracking_error(x_hat: np.ndarray, x_sp: np.ndarray) -> np.ndarray:
    """``x_hat - x_sp`` with the yaw difference wrapped to [-pi, pi)."""
    e = np.asarray(x_hat, dtype=float) - np.asarray(x_sp, dtype=float)
    e[..., 8] = (e[..., 8] + math.pi) % (2 * math.pi) - math.pi
    return e


def resample_segments(samples: Iterable[TelemetrySample], dt_s: float = 0.020, max_gap_s: float = 0.2,
                      min_segment_s: float = 1.0) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """Tracking errors on a uniform ``dt_s`` grid, one array per constant-setpoint stretch of telemetry.

    A segment ends where the setpoint changes or telemetry pauses longer than ``max_gap_s``; within it
    each state is linearly interpolated (yaw unwrapped first) at ``t0 + k dt_s``. Segments shorter than
    ``min_segment_s`` are dropped. Returns the segments, their setpoints and the sample count.
    """
    rows = sorted(samples, key=lambda s: float(s.t_s))
    if not rows:
        raise ConfigError("identify: no telemetry samples")
    t = np.array([float(s.t_s) for s in rows])
    x_hat = np.array([np.asarray(s.x_hat, dtype=float) for s in rows])
    x_sp = np.array([np.asarray(s.x_sp, dtype=float) for s in rows])
    if x_hat.shape != (len(rows), N_STATES) or x_sp.shape != x_hat.shape:
        raise ConfigError(f"identify: every x_hat and x_sp must have {N_STATES} states")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x_hat)) and np.all(np.isfinite(x_sp))):
        raise ConfigError("identify: a telemetry sample holds a non-finite number")
    change = np.any(x_sp[1:] != x_sp[:-1], axis=1) | (np.diff(t) > max_gap_s)
    bounds = np.concatenate([[0], np.nonzero(change)[0] + 1, [len(t)]])
    segments, setpoints = [], []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        ts, keep = np.unique(t[lo:hi], return_index=True)  # duplicate stamps: the first one counts
        if ts.size < 2 or ts[-1] - ts[0] < min_segment_s:
            continue
        e = tracking_error(x_hat[lo:hi][keep], x_sp[lo:hi][keep])
        e[:, 8] = np.unwrap(e[:, 8])
        grid = ts[0] + dt_s * np.arange(int(math.floor((ts[-1] - ts[0]) / dt_s + 1e-9)) + 1)
        segments.append(np.column_stack([np.interp(grid, ts, e[:, i]) for i in range(N_STATES)]))
        setpoints.append(x_sp[lo])
    if not segments:
        raise ConfigError(f"identify: no constant-setpoint stretch of at least {min_segment_s:g} s "
                          f"without a gap over {max_gap_s:g} s")
    return segments, setpoints, len(rows)
