"""Nonlinear 6-DOF quadrotor: equations of motion and their RK4 integration (numba kernels).

State ``x`` (12) and input ``u = [F, tau_phi, tau_theta, tau_psi]`` as laid out in :mod:`sr_mav.vehicle.state`
(which also holds the hover linearization):

    p_dot     = v
    v_dot     = g e3 - (F / m) R(phi, theta, psi) e3 - (c_d / m) v
    eul_dot   = W(phi, theta) omega
    omega_dot = J^-1 (tau - omega x J omega)

The kernels are compiled with numba when it is installed (the only speed-critical code in the project);
without numba the same functions run as plain Python.
"""

from __future__ import annotations

import math

import numpy as np

from sr_mav.vehicle.state import N_STATES

try:
    from numba import njit
except ModuleNotFoundError:  # pragma: no cover - numba is a declared dependency

    def njit(*args, **kwargs):
        if args and callable(args[0]):
            return args[0]
        return lambda fn: fn


@njit(cache=True, fastmath=False)
def _derivatives(x, u, prm, out):
    m, g, jx, jy, jz, drag = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    phi, theta, psi = x[6], x[7], x[8]
    p, q, r = x[9], x[10], x[11]
    cphi, sphi = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    f_m = u[0] / m
    out[0] = x[3]
    out[1] = x[4]
    out[2] = x[5]
    out[3] = -f_m * (cphi * sth * cpsi + sphi * spsi) - drag / m * x[3]
    out[4] = -f_m * (cphi * sth * spsi - sphi * cpsi) - drag / m * x[4]
    out[5] = g - f_m * (cphi * cth) - drag / m * x[5]
    out[6] = p + (q * sphi + r * cphi) * sth / cth
    out[7] = q * cphi - r * sphi
    out[8] = (q * sphi + r * cphi) / cth
    out[9] = (u[1] + (jy - jz) * q * r) / jx
    out[10] = (u[2] + (jz - jx) * p * r) / jy
    out[11] = (u[3] + (jx - jy) * p * q) / jz


@njit(cache=True, fastmath=False)
def _rk4_inplace(x, u, prm, dt, n_steps):
    n = x.shape[0]
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    tmp = np.empty(n)
    for _ in range(n_steps):
        _derivatives(x, u, prm, k1)
        for i in range(n):
            tmp[i] = x[i] + 0.5 * dt * k1[i]
        _derivatives(tmp, u, prm, k2)
        for i in range(n):
            tmp[i] = x[i] + 0.5 * dt * k2[i]
        _derivatives(tmp, u, prm, k3)
        for i in range(n):
            tmp[i] = x[i] + dt * k3[i]
        _derivatives(tmp, u, prm, k4)
        for i in range(n):
            x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


def derivatives(x: np.ndarray, u: np.ndarray, params: np.ndarray) -> np.ndarray:
    """``x_dot = f(x, u)`` of the nonlinear plant (params from :meth:`Airframe.params_vector`)."""
    out = np.empty(N_STATES)
    _derivatives(np.asarray(x, dtype=float), np.asarray(u, dtype=float), params, out)
    return out


def rk4_integrate(x: np.ndarray, u: np.ndarray, params: np.ndarray, dt_s: float, n_steps: int) -> np.ndarray:
    """Integrate ``n_steps`` classical RK4 steps of ``dt_s`` with ``u`` held constant; returns a new state."""
    x = np.array(x, dtype=float)
    _rk4_inplace(x, np.ascontiguousarray(u, dtype=float), params, float(dt_s), int(n_steps))
    return x
