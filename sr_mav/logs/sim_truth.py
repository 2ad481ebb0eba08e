"""A simulator's ground truth in a companion log (ArduCopter SITL's SIM_STATE, PX4 SIH's HIL_STATE_QUATERNION)
as the 12-state x in mission coordinates, for :mod:`sr_mav.logs.companion_report`'s audit on truth.
"""

from __future__ import annotations

import math

import numpy as np

from sr_mav.logs.companion_audit import PLAUSIBLE, degrees_e7, finite_fields
from sr_mav.mavlink.protocol import quaternion_to_euler
from sr_mav.vehicle.frames import flat_earth_ned

_ORIGIN_RANK = {"GPS_GLOBAL_ORIGIN": 3, "HOME_POSITION": 2, "first SIM_STATE vs LOCAL_POSITION_NED": 1}
_TRUTH_FIELDS = ("vn", "ve", "vd", "roll", "pitch", "yaw", "xgyro", "ygyro", "zgyro")
_HIL_FIELDS = ("vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed")
TRUTH_MESSAGES = ("SIM_STATE", "HIL_STATE_QUATERNION")
"""The simulators' ground truth a companion log may hold: ArduCopter SITL's, PX4 SIH's."""


class SimStateTruth:
    """SIM_STATE (108, common dialect), a simulator's ground truth, as the 12-state x of ``docs/model.md`` in
    mission coordinates, so that ``||x - x_sp||_P^2`` compares with the estimate's.

    Used: attitude, body rates (``xgyro``..), NED velocity (``vn ve vd``), ``lat_int``/``lon_int`` (degE7, 1.1
    cm; the float ``lat``/``lon`` are float32) and ``alt`` (m AMSL). No time field: a sample is stamped with the
    ``time_boot_ms`` of the last rx ATTITUDE or LOCAL_POSITION_NED before it (ArduCopter sends it in the same
    stream pass, the sim in the same tick). Position: ArduPilot's flat earth (``LOCATION_SCALING_FACTOR_M``,
    east times the cosine of the mean latitude, as ``Location::get_distance_NE``) from the origin of the local
    frame: GPS_GLOBAL_ORIGIN (the EKF origin, which LOCAL_POSITION_NED is relative to: exact, and ArduCopter
    sends it unasked), else HOME_POSITION with its own local ``x y z`` (``sr-mav sim``'s home is its origin),
    else the first SIM_STATE against the LOCAL_POSITION_NED before it (approximate: that estimate's error
    shifts every position); a better one replaces a worse from then on. ``origin_ned`` is taken off, as from
    the estimate. (SIMSTATE, 164, ardupilotmega only, is not decoded here and has no altitude or velocity.)

    HIL_STATE_QUATERNION (115), PX4 SIH's truth, the same way: ``lat``/``lon`` (degE7), ``alt`` (mm), ``vx vy
    vz`` (cm/s, NED), the attitude quaternion as roll, pitch, yaw (ZYX), the body rates. Its ``time_usec`` is
    0 on PX4 SIH: it is stamped like SIM_STATE.
    """

    def __init__(self, mission_origin_ned: np.ndarray):
        self.mission_origin = mission_origin_ned
        self.source: str | None = None  # where the origin came from (a key of _ORIGIN_RANK)
        self._ref: tuple[int, int, float, np.ndarray] | None = None  # lat, lon (degE7), alt (m), local NED there
        self.refused = 0
        self.message: str | None = None  # the first truth message taken (a name of TRUTH_MESSAGES)

    def reference(self, topic: str, rec: dict) -> None:
        """A GPS_GLOBAL_ORIGIN or HOME_POSITION (``latitude``/``longitude`` degE7, ``altitude`` mm)."""
        name = topic.rsplit("/", 1)[-1]
        geo = degrees_e7(rec, "latitude", "longitude")
        alt = finite_fields(rec, ("altitude",), 1e3 * PLAUSIBLE)  # mm
        local = [0.0, 0.0, 0.0] if name == "GPS_GLOBAL_ORIGIN" else finite_fields(rec, ("x", "y", "z"))
        if geo is None or alt is None or local is None:
            return
        self._offer(name, geo, alt[0] / 1000.0, np.array(local))

    def _offer(self, source: str, geo: tuple[int, int], alt_m: float, local: np.ndarray) -> None:
        if self.source is None or _ORIGIN_RANK[source] > _ORIGIN_RANK[self.source]:
            self.source, self._ref = source, (geo[0], geo[1], alt_m, local)

    def state(self, rec: dict, lpos: dict | None, message: str = "SIM_STATE") -> np.ndarray | None:
        """x (12, mission coordinates) of one SIM_STATE or HIL_STATE_QUATERNION; None for a malformed one or
        before any origin. A log's first truth message is its truth: a second kind is not mixed in."""
        if self.message is not None and message != self.message:
            return None
        geo, alt, rest = (_sim_state if message == "SIM_STATE" else _hil_state)(rec)
        if geo is None or alt is None or rest is None:
            self.refused += 1
            return None
        self.message = message
        local = None if self.source is not None or lpos is None else finite_fields(lpos, ("x", "y", "z"))
        if local is not None:
            self._offer("first SIM_STATE vs LOCAL_POSITION_NED", geo, alt[0], np.array(local))
        if self._ref is None:
            return None
        lat0, lon0, alt0, local0 = self._ref
        ned = flat_earth_ned(geo[0], geo[1], alt[0], (lat0, lon0, alt0)) + local0 - self.mission_origin
        return np.array([*ned, *rest])


def _sim_state(rec: dict) -> tuple:
    """SIM_STATE's (lat, lon) degE7, [alt m] and the 9 other truth fields (None where malformed)."""
    return degrees_e7(rec, "lat_int", "lon_int"), finite_fields(rec, ("alt",)), finite_fields(rec, _TRUTH_FIELDS)


def _hil_state(rec: dict) -> tuple:
    """HIL_STATE_QUATERNION's, in SIM_STATE's units and order (m, m/s, rad, rad/s)."""
    geo, alt_mm = degrees_e7(rec, "lat", "lon"), finite_fields(rec, ("alt",), 1e3 * PLAUSIBLE)
    rest = finite_fields(rec, _HIL_FIELDS)
    q = rec.get("attitude_quaternion")
    if not isinstance(q, list) or len(q) != 4 or rest is None:
        return geo, None, None
    q = finite_fields(dict(zip("wxyz", q)), tuple("wxyz"), 2.0)
    if q is None or not 0.5 <= math.fsum(v * v for v in q) <= 2.0:
        return geo, None, None
    roll, pitch, yaw = quaternion_to_euler(q)
    vx, vy, vz, p, q_rate, r = rest
    return (geo, None if alt_mm is None else [alt_mm[0] / 1000.0],
            [vx / 100, vy / 100, vz / 100, roll, pitch, yaw, p, q_rate, r])
