"""What the flight software measures: ``y = C x + n`` for a named sensor suite."""

from __future__ import annotations

import numpy as np

from sr_mav.config import NoiseConfig
from sr_mav.errors import ConfigError
from sr_mav.vehicle.state import N_STATES

#: Measured state indices of each sensor suite (state order of :mod:`sr_mav.vehicle.dynamics`).
SENSOR_SUITES: dict[str, tuple[int, ...]] = {
    "pose_rates": (0, 1, 2, 6, 7, 8, 9, 10, 11),
    "position_yaw": (0, 1, 2, 8),
}


def measured_states(noise: NoiseConfig) -> tuple[int, ...]:
    try:
        return SENSOR_SUITES[noise.sensors]
    except KeyError:
        raise ConfigError(f"unknown sensor suite {noise.sensors!r} (known: {', '.join(SENSOR_SUITES)})") from None


def output_matrix(noise: NoiseConfig) -> np.ndarray:
    idx = measured_states(noise)
    c = np.zeros((len(idx), N_STATES))
    c[np.arange(len(idx)), idx] = 1.0
    return c


def output_stds(noise: NoiseConfig, sigma: float) -> np.ndarray:
    """Std of each measured output when the position std is ``sigma`` metres."""
    per_state = np.empty(N_STATES)
    per_state[0:3] = 1.0
    per_state[3:6] = np.nan  # velocities are never measured
    per_state[6:9] = noise.attitude_per_position
    per_state[9:12] = noise.rate_per_position
    return sigma * per_state[list(measured_states(noise))]


class Sensors:
    """Noisy measurements from ground truth, reproducible from a numpy ``Generator``.

    Normals are drawn in blocks of ``BLOCK`` ticks and handed out row by row, so a compiled loop can
    consume the same rows as :meth:`measure` would: the noise sequence does not depend on the path.
    """

    BLOCK = 256

    def __init__(self, noise: NoiseConfig, rng: np.random.Generator):
        self.c_idx = np.ascontiguousarray(measured_states(noise), dtype=np.int64)
        self.stds = np.ascontiguousarray(output_stds(noise, noise.sigma))
        self.rng = rng
        self.block = np.empty((0, self.stds.shape[0]))
        self.row = 0

    def rows_left(self) -> int:
        """Rows of noise still in the current block (refilled on demand)."""
        if self.row >= self.block.shape[0]:
            self.block = self.rng.standard_normal((self.BLOCK, self.stds.shape[0]))
            self.row = 0
        return self.block.shape[0] - self.row

    def measure(self, state: np.ndarray) -> np.ndarray:
        self.rows_left()
        n = self.block[self.row]
        self.row += 1
        return state[self.c_idx] + self.stds * n
