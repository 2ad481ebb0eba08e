"""The one place where the paper's frame meets MAVLink's.

The paper and the CLI speak x north, y east, altitude up (metres). The state vector, the plant and the
wire speak local NED (z down). Only the vertical axis flips, so the conversion is its own inverse.
"""

from __future__ import annotations

import numpy as np

_FLIP_Z = np.array([1.0, 1.0, -1.0])


def paper_to_ned(position_paper_m) -> np.ndarray:
    """(x, y, altitude) -> (north, east, down)."""
    return np.asarray(position_paper_m, dtype=float) * _FLIP_Z


def ned_to_paper(position_ned_m) -> np.ndarray:
    """(north, east, down) -> (x, y, altitude)."""
    return np.asarray(position_ned_m, dtype=float) * _FLIP_Z
