"""The flight controller's software: observer, LQR and the software image, one control tick at a time.

Pure logic: measurements in, wrench out. The FC process wraps it with MAVLink; the in-process mission
and the gym env call it directly.
"""

from __future__ import annotations

import numpy as np

from sr_mav.control.design import Design
from sr_mav.control.image import ImageStore, SoftwareImage
from sr_mav.vehicle.dynamics import njit


@njit(cache=True)
def lqr_output(estimate, setpoint, k, u_hover, out):
    """Eq. ``control_est`` around hover: ``out = u_hover - K (x_hat - x_sp)``."""
    for i in range(out.shape[0]):
        acc = u_hover[i]
        for j in range(estimate.shape[0]):
            acc -= k[i, j] * (estimate[j] - setpoint[j])
        out[i] = acc


@njit(cache=True)
def observer_update(estimate, u, u_hover, measurement, c_idx, ad, bd, l_gain, scratch):
    """The predictor observer, in place: ``x_hat <- Ad x_hat + Bd (u - u_hover) + L (y - C x_hat)``."""
    n = estimate.shape[0]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += ad[i, j] * estimate[j]
        for j in range(u.shape[0]):
            acc += bd[i, j] * (u[j] - u_hover[j])
        for j in range(c_idx.shape[0]):
            acc += l_gain[i, j] * (measurement[j] - estimate[c_idx[j]])
        scratch[i] = acc
    for i in range(n):
        estimate[i] = scratch[i]


class FlightSoftware:
    """Discrete observer (eq. ``observer``) and state feedback (eq. ``control_est``) with SR support.

    Each tick: ``u = u_hover - K (x_hat - x_sp)``, then the predictor observer
    ``x_hat+ = Ad x_hat + Bd (u - u_hover) + L (y - C x_hat)``. During a rollback the software is not
    running: ``u`` stays at its last value and the estimate is frozen; when T_RB has elapsed the clean
    image is restored.

    :param design: the configuration's matrices
    :param initial_estimate: x_hat at power-up (12, NED)
    """

    def __init__(self, design: Design, initial_estimate: np.ndarray):
        self.design = design
        self._k = design.k
        self._ad = design.ad
        self._bd = design.bd
        self._l = design.l
        self._c_idx = np.ascontiguousarray(np.nonzero(design.c)[1])
        self._u_hover = design.u_hover
        self._scratch = np.empty(12)
        # the three arrays are updated in place, never rebound: a batch of vehicles may own them
        self.estimate = np.array(initial_estimate, dtype=float)
        self.setpoint = self.estimate.copy()
        self.setpoint[3:] = 0.0
        self.last_input = self._u_hover.copy()
        self.store = ImageStore()
        self.rollback_ticks_left = 0
        self.checkpoints = 0
        self.rollbacks = 0

    @property
    def in_rollback(self) -> bool:
        return self.rollback_ticks_left > 0

    def image(self) -> SoftwareImage:
        return SoftwareImage(self.estimate, self.setpoint, self.last_input)

    def set_setpoint(self, setpoint: np.ndarray) -> None:
        self.setpoint[:] = setpoint

    def checkpoint(self) -> None:
        """CP: save the clean image (estimate, setpoint, controller memory) to protected memory."""
        self.store.save(self.image())
        self.checkpoints += 1

    def begin_rollback(self) -> None:
        """RB: stop the software for T_RB; the input is held at its last value meanwhile."""
        self.rollback_ticks_left = self.design.ticks.n_rb
        self.rollbacks += 1

    def restore(self) -> None:
        image = self.store.load()
        self.estimate[:] = image.estimate
        self.setpoint[:] = image.setpoint
        self.last_input[:] = image.last_input

    def rollback_tick(self) -> np.ndarray:
        """One tick of rollback: the held input; the image is restored when T_RB has elapsed."""
        self.rollback_ticks_left -= 1
        u = self.last_input.copy()
        if self.rollback_ticks_left == 0:
            self.restore()
        return u

    def control(self) -> np.ndarray:
        """The wrench for the coming tick from the current estimate."""
        u = np.empty(4)
        lqr_output(self.estimate, self.setpoint, self._k, self._u_hover, u)
        return u

    def observe(self, u: np.ndarray, measurement: np.ndarray) -> None:
        """Propagate the estimate with the wrench sent and correct it with the measurement."""
        observer_update(self.estimate, u, self._u_hover, measurement, self._c_idx, self._ad, self._bd, self._l,
                        self._scratch)
        self.last_input[:] = u

    def tick(self, measurement: np.ndarray, override=None) -> np.ndarray:
        """One control period: returns the wrench to apply until the next tick.

        ``override(u)`` models compromised software: it replaces the computed output, and the replaced
        value is what the mixer gets, what the observer propagates and what a rollback holds.
        """
        if self.rollback_ticks_left > 0:
            return self.rollback_tick()
        u = self.control()
        if override is not None:
            u = np.asarray(override(u), dtype=float)
        self.observe(u, np.asarray(measurement, dtype=float))
        return u
