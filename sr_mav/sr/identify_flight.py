"""The identification flight on our own simulated autopilot, in process (no sockets, no SR cycle).

What ``sr-mav identify`` flies over MAVLink on a foreign autopilot, flown here on the FC core, so the
fit of :mod:`sr_mav.control.identify` can be checked against a loop whose truth we know (the sampled
LQR loop ``Ad - Bd K``). Each tick runs the compiled control loop of the mission's fast path
(:func:`~sr_mav.sr.fast_sc.sc_ticks`, one tick per call), which ``FlightControllerCore.step`` matches.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sr_mav.control.design import Design
from sr_mav.control.identify import TelemetrySample
from sr_mav.sr.fast_sc import sc_ticks
from sr_mav.sr.fc_core import FlightControllerCore
from sr_mav.sr.wire import GUIDED


def armed_core(design: Design, seed: int) -> FlightControllerCore:
    """An FC core armed in GUIDED at the mission start, with no companion failsafe (no companion)."""
    fc = FlightControllerCore(design, seed, companion_timeout_ticks=None)
    fc.set_mode(GUIDED)
    fc.arm(True)
    return fc


def fast_tick(fc: FlightControllerCore) -> None:
    """One control tick through the compiled kernel: sensors, observer, LQR, rotors, plant."""
    d, fsw, sensors, plant = fc.design, fc.fsw, fc.sensors, fc.plant
    sensors.rows_left()
    _, sensors.row, _ = sc_ticks(
        plant.state, fsw.estimate, fsw.setpoint, fsw.last_input, d.k, d.ad, d.bd, d.l, d.u_hover, sensors.c_idx,
        sensors.stds, sensors.block, sensors.row, plant._mixer, plant._mixer_inv, plant._f_max, plant.params,
        plant.dt_plant_s, d.plant_steps_per_tick, d.p, 0.0, 0, 10**9, 1, 1e9, np.zeros(4))
    fc.tick += 1


def fly_step_plan(design: Design, plan: Sequence[tuple[float, np.ndarray]], seed: int,
                  keep: float = 1.0) -> list[TelemetrySample]:
    """Fly ``plan`` (from :func:`~sr_mav.control.identify.step_plan`) and return its telemetry.

    :param design: the configuration's matrices (its noise level is the sensors')
    :param plan: ``(hold s, 12-state setpoint)`` pairs
    :param seed: seeds the sensor noise and the telemetry thinning
    :param keep: each tick's estimate is kept with this probability: below 1 the telemetry is irregular,
        as over a real link (ArduCopter SITL sends LOCAL_POSITION_NED at about half the ATTITUDE rate)
    """
    fc = armed_core(design, seed)
    rng = np.random.default_rng(1000 + seed)
    dt = design.ticks.dt_control_s
    out = []
    for hold_s, setpoint in plan:
        setpoint = np.asarray(setpoint, dtype=float)
        fc.position_target(setpoint)
        for _ in range(int(round(hold_s / dt))):
            if rng.random() < keep:
                out.append(TelemetrySample(fc.tick * dt, fc.estimate.copy(), setpoint))
            fast_tick(fc)
    return out
