"""What the SR core must know of the MAVLink wire, as plain numbers: float32 rounding and Copter modes.

Everything that crosses the wire as float32 (setpoints, the estimate) goes through :func:`wire_round`,
and the in-process mission applies the same rounding, so a lockstep flight over UDP and an in-process
mission see bit-identical numbers. No pymavlink here: ``sr_mav.mavlink.protocol`` builds the message
surface on top of these.
"""

from __future__ import annotations

import numpy as np

# --- ArduCopter flight modes (custom_mode numbers) -----------------------------------------------
COPTER_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "GUIDED": 4, "LOITER": 5, "BRAKE": 17}
"""Modes the simulated FC accepts. All but GUIDED hold the current setpoint; only GUIDED takes position targets."""
GUIDED = COPTER_MODES["GUIDED"]
MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}


def wire_round(values: np.ndarray) -> np.ndarray:
    """What a float64 vector becomes after a float32 MAVLink field and back."""
    return np.asarray(values, dtype=np.float32).astype(np.float64)


def wire_round_toward(values: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Round to float32 like :func:`wire_round`, but never past ``values`` as seen from ``toward``.

    A setpoint step rounded this way is never longer on the wire than the governor chose it, so the
    rounding cannot push the estimate outside the level set the governor guaranteed.
    """
    values = np.asarray(values, dtype=np.float64)
    toward = np.asarray(toward, dtype=np.float64)
    rounded = np.asarray(values, dtype=np.float32)
    overshoot = np.abs(rounded.astype(np.float64) - toward) > np.abs(values - toward)
    rounded = np.where(overshoot, np.nextafter(rounded, toward.astype(np.float32)), rounded)
    return rounded.astype(np.float64)
