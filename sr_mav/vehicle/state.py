"""The quadrotor's state and input layout, and the hover linearization: numpy only.

State (12, NED world frame, SI units), the order used everywhere in sr_mav::

    0-2   x, y, z        position, north-east-down (m)
    3-5   vx, vy, vz     velocity in the world frame (m/s)
    6-8   phi, theta, psi   ZYX Euler angles roll, pitch, yaw (rad)
    9-11  p, q, r        body rates, FRD body frame (rad/s)

Input ``u = [F, tau_phi, tau_theta, tau_psi]``: collective thrust (N, along -z_body) and body torques (N m).
The nonlinear equations themselves are in :mod:`sr_mav.vehicle.dynamics` (numba kernels): the design, the
companion and the logs need only this module, so they start without loading numba.
"""

from __future__ import annotations

import math

import numpy as np

STATE_NAMES = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")
INPUT_NAMES = ("F", "tau_phi", "tau_theta", "tau_psi")
N_STATES = 12
N_INPUTS = 4
POS = slice(0, 3)
VEL = slice(3, 6)
EUL = slice(6, 9)
RATES = slice(9, 12)


def hover_input(params: np.ndarray) -> np.ndarray:
    """The input that holds the vehicle still at level attitude: ``[m g, 0, 0, 0]``."""
    return np.array([params[0] * params[1], 0.0, 0.0, 0.0])


def linearize_hover(params: np.ndarray, yaw_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobians ``A = df/dx``, ``B = df/du`` at hover (level, at rest, F = m g, yaw ``yaw_rad``).

    At yaw 0 they are the authors' model: ``x_ddot = -g theta``, ``y_ddot = g phi``, ``z_ddot = -dF / m``,
    ``omega_dot = J^-1 tau``, plus the linear drag ``-(c_d / m) v`` when the airframe has one.
    """
    m, g, jx, jy, jz, drag = params
    a = np.zeros((N_STATES, N_STATES))
    b = np.zeros((N_STATES, N_INPUTS))
    a[POS, VEL] = np.eye(3)
    a[VEL, VEL] = -drag / m * np.eye(3)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    # d(-g R e3)/d(phi) and /d(theta) at level attitude
    a[3:6, 6] = -g * np.array([s, -c, 0.0])
    a[3:6, 7] = -g * np.array([c, s, 0.0])
    a[EUL, RATES] = np.eye(3)
    b[5, 0] = -1.0 / m
    b[9, 1] = 1.0 / jx
    b[10, 2] = 1.0 / jy
    b[11, 3] = 1.0 / jz
    return a, b
