"""The one place where the paper's frame meets MAVLink's.

The paper and the CLI speak x north, y east, altitude up (metres). The state vector, the plant and the
wire speak local NED (z down). Only the vertical axis flips, so the conversion is its own inverse.
"""

from __future__ import annotations

import math

import numpy as np

_FLIP_Z = np.array([1.0, 1.0, -1.0])


def paper_to_ned(position_paper_m) -> np.ndarray:
    """(x, y, altitude) -> (north, east, down)."""
    return np.asarray(position_paper_m, dtype=float) * _FLIP_Z


def ned_to_paper(position_ned_m) -> np.ndarray:
    """(north, east, down) -> (x, y, altitude)."""
    return np.asarray(position_ned_m, dtype=float) * _FLIP_Z


LOCATION_SCALING_FACTOR_M = 0.011131884502145034
"""Metres per 1e-7 degree of latitude: ArduPilot's ``LOCATION_SCALING_FACTOR`` (``AP_Common/Location.h``), with
which it turns degE7 differences into metres (``Location::get_distance_NE``)."""


def flat_earth_ned(lat_e7: int, lon_e7: int, alt_m: float, origin: tuple[int, int, float]) -> np.ndarray:
    """(north, east, down) of a global position from ``origin`` (lat, lon degE7, alt m): the autopilots' flat
    earth, east scaled by the cosine of the mean latitude."""
    lat0, lon0, alt0 = origin
    scale = math.cos(math.radians((lat_e7 + lat0) / 2 * 1e-7))
    return np.array([(lat_e7 - lat0) * LOCATION_SCALING_FACTOR_M,
                     (lon_e7 - lon0) * LOCATION_SCALING_FACTOR_M * scale, alt0 - alt_m])
