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
