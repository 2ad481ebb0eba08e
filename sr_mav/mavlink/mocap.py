"""A motion-capture feed for PX4 SIH: its ground truth sent back as VISION_POSITION_ESTIMATE, noisy and late.

An indoor lab flies PX4 on a mocap system's pose: the companion computer forwards it to the autopilot as
an external-vision position, and EKF2 fuses it (:data:`EKF2_PARAMS`). In simulation the pose is SIH's own
state (HIL_STATE_QUATERNION, the simulated vehicle) with Gaussian noise of ``noise_m`` per axis, held back
``latency_ms`` of the autopilot's clock, in the lab's frame. An indoor lab has no GPS: :data:`EKF2_PARAMS`
turn its fusion off, so the EKF's local frame is the lab's. The lab frame here is north-east-down from the
EKF's origin (GPS_GLOBAL_ORIGIN, which PX4 SIH still sets at boot), so that the simulator's truth in a log
(``sr-mav report``) and the estimate are in one frame. ``sr-mav companion --mocap NOISE_M,LATENCY_MS``
sends it.

Pure: the companion's handlers feed :meth:`MocapFeed.truth` and send :meth:`MocapFeed.due`'s messages.
docs/autopilots.md, "PX4 with a motion-capture position".
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from sr_mav.mavlink import validate as v
from sr_mav.mavlink.protocol import mavlink, quaternion_to_euler
from sr_mav.vehicle.frames import flat_earth_ned


@dataclass(frozen=True)
class MocapConfig:
    """The simulated mocap system."""

    noise_m: float = 0.005
    """Standard deviation of the position noise, per axis (m): a lab system is good to a few mm."""
    latency_ms: int = 20
    """How late each pose reaches the autopilot, on its clock (ms)."""
    noise_rad: float = 0.005
    """Standard deviation of the attitude angles' noise (rad)."""
    seed: int = 0

    def __post_init__(self):
        if not (math.isfinite(self.noise_m) and 0 <= self.noise_m <= 1.0):
            raise ValueError(f"mocap noise must be in [0, 1] m, got {self.noise_m!r}")
        if not (isinstance(self.latency_ms, int) and 0 <= self.latency_ms <= 500):
            raise ValueError(f"mocap latency must be 0-500 ms, got {self.latency_ms!r}")


def ekf2_params(cfg: MocapConfig) -> dict[str, float]:
    """PX4 v1.14's EKF2 settings that fuse the feed as an indoor lab does: horizontal and vertical position
    from vision (``EKF2_EV_CTRL`` bits 0 and 1), height from vision (``EKF2_HGT_REF`` 3), no GPS (with GPS
    fused too, EKF2 estimates a bias between the two frames and the slow GPS wander stays in the estimate),
    the vision noise from the parameters, not the message, and the feed's latency."""
    return {"EKF2_EV_CTRL": 3, "EKF2_HGT_REF": 3, "EKF2_GPS_CTRL": 0, "EKF2_EV_NOISE_MD": 1,
            "EKF2_EVP_NOISE": max(cfg.noise_m, 0.01), "EKF2_EV_DELAY": float(cfg.latency_ms)}


EKF2_PARAMS = ekf2_params(MocapConfig())
"""The defaults' settings (docs/autopilots.md lists them)."""


class MocapFeed:
    """Truth in, VISION_POSITION_ESTIMATE out, ``latency_ms`` later on the autopilot's clock."""

    def __init__(self, cfg: MocapConfig):
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.origin: tuple[int, int, float] | None = None
        """The lab frame's origin: latitude, longitude (degE7), altitude (m AMSL); None: no pose is sent yet."""
        self.queue: deque[tuple[int, mavlink.MAVLink_message]] = deque()
        self.sent = 0

    def set_origin(self, lat_e7: int, lon_e7: int, alt_m: float) -> None:
        self.origin = (lat_e7, lon_e7, alt_m)

    def truth(self, t_ms: int, lat_e7: int, lon_e7: int, alt_m: float, rpy: tuple[float, float, float]) -> None:
        """One truth sample at ``t_ms`` (checked by the caller: whole degE7, finite altitude and angles)."""
        if self.origin is None:
            return
        ned = flat_earth_ned(lat_e7, lon_e7, alt_m, self.origin) + self.rng.normal(0.0, self.cfg.noise_m, 3)
        angles = np.asarray(rpy, dtype=float) + self.rng.normal(0.0, self.cfg.noise_rad, 3)
        angles[2] = (angles[2] + math.pi) % (2 * math.pi) - math.pi
        msg = mavlink.MAVLink_vision_position_estimate_message(
            t_ms * 1000, *(float(v) for v in ned), *(float(v) for v in angles), [math.nan] * 21, 0)
        self.queue.append((t_ms + self.cfg.latency_ms, msg))

    def due(self, now_ms: int) -> list:
        """The poses whose latency has passed by ``now_ms``."""
        out = []
        while self.queue and self.queue[0][0] <= now_ms:
            out.append(self.queue.popleft()[1])
        self.sent += len(out)
        return out


LAT_E7, LON_E7 = (-900_000_000, 900_000_000), (-1_800_000_000, 1_800_000_000)
ALT_MM = (-1_000_000, 100_000_000)
"""-1 km to 100 km AMSL."""


def checked_origin(msg) -> tuple[int, int, float]:
    """A GPS_GLOBAL_ORIGIN's latitude, longitude (degE7) and altitude (m), checked (else ``Refused``)."""
    return (v.integer(msg.latitude, "latitude", LAT_E7), v.integer(msg.longitude, "longitude", LON_E7),
            v.integer(msg.altitude, "altitude", ALT_MM) / 1000.0)


def checked_truth(msg) -> tuple[int, int, float, tuple[float, float, float]]:
    """A HIL_STATE_QUATERNION's position (degE7, degE7, m) and attitude (roll, pitch, yaw), checked."""
    lat, lon = v.integer(msg.lat, "lat", LAT_E7), v.integer(msg.lon, "lon", LON_E7)
    alt_m = v.integer(msg.alt, "alt", ALT_MM) / 1000.0
    q = msg.attitude_quaternion
    if not isinstance(q, (list, tuple)) or len(q) != 4:
        raise v.Refused(v.WRONG_TYPE, "attitude_quaternion", q)
    q = [v.finite(x, "attitude_quaternion", -1.5, 1.5) for x in q]
    if not 0.5 <= sum(x * x for x in q) <= 2.0:
        raise v.Refused(v.OUT_OF_RANGE, "attitude_quaternion", q)
    return lat, lon, alt_m, quaternion_to_euler(q)
