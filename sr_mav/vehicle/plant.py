"""The physical vehicle: nonlinear dynamics plus rotor saturation, advanced in plant steps."""

from __future__ import annotations

import numpy as np

from sr_mav.vehicle.airframe import Airframe
from sr_mav.vehicle.dynamics import _rk4_inplace, njit
from sr_mav.vehicle.state import N_STATES, hover_input


@njit(cache=True)
def saturate_wrench(u, mixer, mixer_inv, f_max, out):
    """``out = M clip(M^-1 u, 0, f_max)``: the wrench the rotors can really deliver."""
    f = np.empty(4)
    for i in range(4):
        acc = 0.0
        for j in range(4):
            acc += mixer_inv[i, j] * u[j]
        f[i] = min(max(acc, 0.0), f_max)
    for i in range(4):
        acc = 0.0
        for j in range(4):
            acc += mixer[i, j] * f[j]
        out[i] = acc


class QuadrotorPlant:
    """Ground truth of one quadrotor.

    The commanded wrench goes through the rotor mixer; each rotor's thrust is clipped to
    ``[0, rotor_max_thrust_n]`` and the wrench the rotors really produce drives the RK4 integration.
    Rotor spin-up lag (jMAVSim: 5 ms) is not modelled: it is a quarter of one control period.

    :param airframe: mass properties and rotor layout
    :param dt_plant_s: RK4 step
    :param state: initial 12-state (NED), hovering at the origin if omitted
    """

    def __init__(self, airframe: Airframe, dt_plant_s: float, state: np.ndarray | None = None):
        self.airframe = airframe
        self.dt_plant_s = float(dt_plant_s)
        self.params = airframe.params_vector()
        self._mixer = airframe.mixer()
        self._mixer_inv = np.linalg.inv(self._mixer)
        self._f_max = airframe.rotor_max_thrust_n
        self.state = np.zeros(N_STATES) if state is None else np.array(state, dtype=float)
        self.time_s = 0.0

    def warm_up(self) -> None:
        """Load (or compile) the numba kernel now, not on the first tick of a real-time loop."""
        _rk4_inplace(self.state.copy(), hover_input(self.params), self.params, self.dt_plant_s, 1)

    def rotor_thrusts(self, u: np.ndarray) -> np.ndarray:
        """Rotor thrusts the wrench ``u`` asks for, before saturation."""
        return self._mixer_inv @ u

    def saturate(self, u: np.ndarray) -> np.ndarray:
        """The wrench the rotors can really deliver for the command ``u``."""
        out = np.empty(4)
        saturate_wrench(np.asarray(u, dtype=float), self._mixer, self._mixer_inv, self._f_max, out)
        return out

    def advance(self, u_cmd: np.ndarray, n_steps: int) -> np.ndarray:
        """Hold ``u_cmd`` for ``n_steps`` plant steps; returns the wrench that was applied."""
        u = self.saturate(np.asarray(u_cmd, dtype=float))
        _rk4_inplace(self.state, u, self.params, self.dt_plant_s, int(n_steps))
        self.time_s += n_steps * self.dt_plant_s
        return u
