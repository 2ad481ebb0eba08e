"""PX4 SIH's truth: the mocap feed that sends it back (sr_mav/mavlink/mocap.py) and its reading from a log
(HIL_STATE_QUATERNION in sr_mav/logs/companion_report.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sr_mav.logs.companion_report import SimStateTruth
from sr_mav.mavlink.mocap import MocapConfig, MocapFeed, ekf2_params
from sr_mav.mavlink.protocol import euler_to_quaternion
from sr_mav.vehicle.frames import LOCATION_SCALING_FACTOR_M

ORIGIN = (454671136, -737578368, 32.799)  # PX4 SIH's EKF origin (GPS_GLOBAL_ORIGIN)


def test_a_pose_is_sent_latency_ms_later_on_the_autopilots_clock_in_the_origins_frame():
    feed = MocapFeed(MocapConfig(noise_m=0.0, noise_rad=0.0, latency_ms=20))
    feed.truth(1000, ORIGIN[0] + 100, ORIGIN[1], ORIGIN[2] - 2.0, (0.0, 0.0, 0.5))
    assert feed.queue == type(feed.queue)()  # no frame yet: nothing is sent
    feed.set_origin(*ORIGIN)
    feed.truth(1000, ORIGIN[0] + 100, ORIGIN[1] - 50, ORIGIN[2] - 2.0, (0.1, -0.2, 0.5))
    assert feed.due(1019) == []
    (pose,) = feed.due(1020)
    assert pose.usec == 1_000_000 and feed.sent == 1
    east_scale = math.cos(math.radians((2 * ORIGIN[0] + 100) / 2 * 1e-7))
    assert pose.x == pytest.approx(100 * LOCATION_SCALING_FACTOR_M, abs=1e-6)  # 1.11 m north
    assert pose.y == pytest.approx(-50 * LOCATION_SCALING_FACTOR_M * east_scale, abs=1e-6)
    assert pose.z == pytest.approx(2.0) and (pose.roll, pose.pitch, pose.yaw) == pytest.approx((0.1, -0.2, 0.5))


def test_the_noise_has_the_configured_spread_and_is_seeded():
    def poses(seed):
        feed = MocapFeed(MocapConfig(noise_m=0.01, latency_ms=0, seed=seed))
        feed.set_origin(*ORIGIN)
        for t in range(2000):
            feed.truth(t, *ORIGIN, (0.0, 0.0, 0.0))
        return np.array([[p.x, p.y, p.z] for p in feed.due(10**6)])

    a = poses(3)
    assert np.allclose(a.std(axis=0), 0.01, rtol=0.1) and np.allclose(a.mean(axis=0), 0.0, atol=0.002)
    assert np.array_equal(a, poses(3)) and not np.array_equal(a, poses(4))


@pytest.mark.parametrize("noise, latency", [(-0.1, 20), (float("nan"), 20), (2.0, 20), (0.01, -1), (0.01, 501),
                                            (0.01, 2.5)])
def test_a_mocap_config_out_of_range_is_refused(noise, latency):
    with pytest.raises(ValueError):
        MocapConfig(noise_m=noise, latency_ms=latency)


def test_the_ekf2_parameters_fuse_vision_position_and_height_without_gps():
    params = ekf2_params(MocapConfig(noise_m=0.002, latency_ms=35))
    assert params["EKF2_EV_CTRL"] == 3 and params["EKF2_HGT_REF"] == 3 and params["EKF2_GPS_CTRL"] == 0
    assert params["EKF2_EVP_NOISE"] == 0.01 and params["EKF2_EV_DELAY"] == 35.0  # (a floor of 1 cm)


def _hil(lat=ORIGIN[0] + 200, lon=ORIGIN[1], alt=31799, q=None, **rest):
    rec = {"lat": lat, "lon": lon, "alt": alt, "vx": 120, "vy": -40, "vz": 10, "rollspeed": 0.01,
           "pitchspeed": 0.02, "yawspeed": -0.03, "attitude_quaternion": q or euler_to_quaternion(0.05, -0.1, 1.2)}
    rec.update(rest)
    return rec


def test_a_logs_hil_state_quaternion_is_the_12_state_truth_in_mission_coordinates():
    truth = SimStateTruth(np.zeros(3))
    truth.reference("/mavlink/decoded/GPS_GLOBAL_ORIGIN", {"latitude": ORIGIN[0], "longitude": ORIGIN[1],
                                                           "altitude": 32799})
    x = truth.state(_hil(), None, "HIL_STATE_QUATERNION")
    assert x[:3] == pytest.approx([200 * LOCATION_SCALING_FACTOR_M, 0.0, 1.0], abs=1e-6)  # 1 m below the origin
    assert x[3:6] == pytest.approx([1.2, -0.4, 0.1]) and x[6:9] == pytest.approx([0.05, -0.1, 1.2])
    assert x[9:] == pytest.approx([0.01, 0.02, -0.03]) and truth.message == "HIL_STATE_QUATERNION"
    assert truth.state({"lat_int": ORIGIN[0], "lon_int": ORIGIN[1], "alt": 32.0}, None) is None  # one kind a log


@pytest.mark.parametrize("change", [{"q": [0.0, 0.0, 0.0, 0.0]}, {"q": [float("nan"), 0, 0, 1]},
                                    {"attitude_quaternion": 1.0}, {"attitude_quaternion": [1, 0, 0]},
                                    {"vx": None}, {"alt": float("inf")}, {"lat": 1.5}, {"lat": 10**12}])
def test_a_crafted_hil_state_quaternion_is_no_truth(change):
    truth = SimStateTruth(np.zeros(3))
    truth.reference("/mavlink/decoded/GPS_GLOBAL_ORIGIN", {"latitude": ORIGIN[0], "longitude": ORIGIN[1],
                                                           "altitude": 32799})
    rec = _hil(q=change.pop("q", None))
    rec.update(change)
    assert truth.state(rec, None, "HIL_STATE_QUATERNION") is None and truth.refused == 1
