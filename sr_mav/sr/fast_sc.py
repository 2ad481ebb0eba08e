"""Secure-control ticks in one compiled call, for the in-process loop (mission, env, eval, training).

During SC nothing but the control loop runs: sensors, observer, LQR, rotors, plant, the safety
monitor's maxima. This kernel runs those ticks with the same compiled pieces the per-tick path uses
(``lqr_output``, ``observer_update``, ``saturate_wrench``, ``_rk4_inplace``) and the same noise rows, and
stops *before* any tick at which SC might end (T_est elapsed and the SC level within 1e-6 of rho_s on
the float32 estimate), or when its noise block runs out, the tick limit is reached, or the vehicle
crosses the termination level. The supervisor then decides that tick on the ordinary path, so the
kernel only skips ticks at which provably nothing but the control loop happens.
"""

from __future__ import annotations

import numpy as np

from sr_mav.control.flight_software import lqr_output, observer_update
from sr_mav.vehicle.dynamics import _rk4_inplace, njit
from sr_mav.vehicle.plant import saturate_wrench

#: Stop early when the SC level is within this factor of rho_s, so that rounding can never skip an exit.
HINT_MARGIN = 1.0 + 1e-6


@njit(cache=True)
def sc_ticks(truth, estimate, setpoint, last_input, k, ad, bd, l_gain, u_hover, c_idx, stds, noise, row,
             mixer, mixer_inv, f_max, params, dt_plant, n_steps, p, exit_hint, elapsed, n_est, max_ticks,
             rho_terminate, stats):
    """Run up to ``max_ticks`` SC ticks; returns (ticks run, next noise row, terminated).

    ``stats`` = [max_pnorm, max_pnorm_sc, cycle_max, last] is updated in place.
    """
    n = estimate.shape[0]
    u = np.empty(4)
    applied = np.empty(4)
    y = np.empty(c_idx.shape[0])
    scratch = np.empty(n)
    done = 0
    while done < max_ticks and row < noise.shape[0]:
        if elapsed + done >= n_est:
            v_est = 0.0
            for i in range(n):
                ei = np.float64(np.float32(estimate[i])) - setpoint[i]
                for j in range(n):
                    v_est += ei * p[i, j] * (np.float64(np.float32(estimate[j])) - setpoint[j])
            if v_est <= exit_hint:
                break
        for j in range(c_idx.shape[0]):
            y[j] = truth[c_idx[j]] + stds[j] * noise[row, j]
        row += 1
        lqr_output(estimate, setpoint, k, u_hover, u)
        observer_update(estimate, u, u_hover, y, c_idx, ad, bd, l_gain, scratch)
        for j in range(4):
            last_input[j] = u[j]
        saturate_wrench(u, mixer, mixer_inv, f_max, applied)
        _rk4_inplace(truth, applied, params, dt_plant, n_steps)
        v = 0.0
        finite = True
        for i in range(n):
            if not np.isfinite(truth[i]):
                finite = False
            ei = truth[i] - setpoint[i]
            for j in range(n):
                v += ei * p[i, j] * (truth[j] - setpoint[j])
        done += 1
        stats[0] = max(stats[0], v)
        stats[1] = max(stats[1], v)
        stats[2] = max(stats[2], v)
        stats[3] = v
        if v > rho_terminate or not finite:
            return done, row, True
    return done, row, False


class ControlTick:
    """One ordinary control tick (sensors, observer, LQR, rotors, plant) as one compiled call: :func:`sc_ticks`
    for a single tick that never stops early. The FC core takes it for every armed tick without a rollback or an
    attack's override; the per-tick path it replaces makes five compiled calls and the numpy around them, with
    the same pieces in the same order on the same noise row, so the state comes out bit for bit the same
    (tests/test_mission.py). The safety monitor still measures the tick on its own."""

    NEVER = 1 << 62
    """The T_est tick count given to the kernel: it never checks for an SC exit."""

    def __init__(self, plant, sensors, fsw, design):
        self.plant, self.sensors, self.fsw = plant, sensors, fsw
        self.kernel_args = (design.k, design.ad, design.bd, design.l, design.u_hover, sensors.c_idx, sensors.stds)
        """:func:`sc_ticks`'s arguments after the four state arrays (the in-process mission passes them too)."""
        self.plant_args = (plant._mixer, plant._mixer_inv, plant._f_max, plant.params, plant.dt_plant_s,
                           design.plant_steps_per_tick, design.p)
        """Its arguments after the noise block and row."""
        self._advance_s = design.plant_steps_per_tick * plant.dt_plant_s
        self._stats = np.zeros(4)
        self.usable = bool(np.array_equal(sensors.c_idx, fsw._c_idx))
        """The kernel takes one index list for what is measured and what the observer corrects: only when the
        sensors measure exactly the design's outputs (always, for a design built from the configuration)."""

    def __call__(self) -> np.ndarray:
        """Run the tick; returns the wrench the flight software sent (a copy)."""
        plant, sensors, fsw = self.plant, self.sensors, self.fsw
        sensors.rows_left()
        _, sensors.row, _ = sc_ticks(plant.state, fsw.estimate, fsw.setpoint, fsw.last_input, *self.kernel_args,
                                     sensors.block, sensors.row, *self.plant_args, -1.0, 0, self.NEVER, 1, np.inf,
                                     self._stats)
        plant.time_s += self._advance_s
        return fsw.last_input.copy()

