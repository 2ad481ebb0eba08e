"""The run-time software image of the flight controller, and the protected store that keeps a clean copy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SoftwareImage:
    """Everything the flight software carries from one tick to the next.

    Restoring it is what makes SR costly: the estimate jumps back to its checkpointed value while the
    vehicle has moved on (paper, section "State Estimation").
    """

    estimate: np.ndarray
    """Observer state x_hat (12, NED)."""
    setpoint: np.ndarray
    """Setpoint x_sp (12, NED)."""
    last_input: np.ndarray
    """Controller memory: the last wrench sent to the mixer, held during rollback."""

    def copy(self) -> SoftwareImage:
        return SoftwareImage(self.estimate.copy(), self.setpoint.copy(), self.last_input.copy())


class ImageStore:
    """Protected memory: one clean image, written at CP, read back at RB."""

    def __init__(self) -> None:
        self._image: SoftwareImage | None = None

    @property
    def has_image(self) -> bool:
        return self._image is not None

    def save(self, image: SoftwareImage) -> None:
        self._image = image.copy()

    def load(self) -> SoftwareImage:
        if self._image is None:
            raise RuntimeError("rollback requested before any checkpoint")
        return self._image.copy()
