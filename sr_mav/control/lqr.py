"""Textbook control operations, named as a control engineer would guess: LQR, c2d, observer gain.

The scipy solvers' results are memoized on disk with the SDPs' (:mod:`.solve_cache`): with a warm cache a
process builds its design without importing scipy.linalg (0.1-0.3 s of the companion's and the launcher's
start-up; the FC's numba imports it anyway, when its plant kernel loads).
"""

from __future__ import annotations

import numpy as np

from sr_mav.control.solve_cache import disk_memo
from sr_mav.errors import ConfigError


@disk_memo
def _care(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    import scipy.linalg

    return scipy.linalg.solve_continuous_are(a, b, q, r)


@disk_memo
def _dare(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    import scipy.linalg

    return scipy.linalg.solve_discrete_are(a, b, q, r)


@disk_memo
def _expm(m: np.ndarray) -> np.ndarray:
    import scipy.linalg

    return scipy.linalg.expm(m)


def lqr_gain(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Continuous-time LQR: ``K = R^-1 B' X`` with X the stabilizing solution of ``A'X + XA - XBR^-1B'X + Q = 0``."""
    try:
        x = _care(a, b, q, r)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(f"LQR design failed (is the model stabilizable and Q >= 0, R > 0?): {exc}") from None
    return np.linalg.solve(r, b.T @ x)


def discretize(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization ``(Ad, Bd)`` of ``x_dot = A x + B u`` at period ``dt_s``.

    ``expm(dt [[A, B], [0, 0]]) = [[Ad, Bd], [0, I]]``: the matrix exponential ``scipy.signal.cont2discrete``
    (method ``zoh``) takes, the same call on the same matrix, so the same bits (tests/test_design.py). Called
    directly because importing ``scipy.signal`` costs every FC and companion 0.6-0.9 s of start-up."""
    n, m = a.shape[0], b.shape[1]
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    ms = _expm(dt_s * block)
    return ms[:n, :n], ms[:n, n:]


def kalman_observer_gain(ad: np.ndarray, c: np.ndarray, process_cov: np.ndarray, meas_cov: np.ndarray) -> np.ndarray:
    """Steady-state Kalman gain L of the predictor observer ``x+ = Ad x + Bd u + L (y - C x)``.

    ``L = Ad S C' (C S C' + V)^-1`` with S from the discrete Riccati equation; ``Ad - L C`` is Schur stable.
    """
    try:
        s = _dare(ad.T, c.T, process_cov, meas_cov)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(f"observer design failed (is (A, C) detectable?): {exc}") from None
    return ad @ s @ c.T @ np.linalg.inv(c @ s @ c.T + meas_cov)
