"""What the FC sends unasked: heartbeat, telemetry streams on the simulation clock, SR events.

One builder per telemetry message (:data:`TELEMETRY`), the per-tick schedule (:func:`publish`: the
estimate first, in a datagram of its own, then the rest) and the core's events as STATUSTEXT and
NAMED_VALUE_INT (:func:`publish_events`). All take the :class:`.fc_endpoint.FlightControllerEndpoint`.
Integer fields are converted with :func:`.saturate.sat_int` (clamped to the field's C type, NaN to 0 or the
field's "unknown"): no estimate or truth the plant can reach makes a builder raise.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from sr_mav import __version__
from sr_mav.mavlink.fc_endpoint import DEFAULT_PERIODS, MESSAGE_NAMES, FlightControllerEndpoint
from sr_mav.mavlink.lockstep_grant import ends_here
from sr_mav.mavlink.protocol import (
    SR_EVENT_CODES,
    SR_EVENT_NAME,
    SR_MODE_CODES,
    SR_MODE_NAME,
    TYPE_MASK_POSITION_ONLY,
    euler_to_quaternion,
    mavlink,
)
from sr_mav.mavlink.saturate import sat_int
from sr_mav.mavlink.validate import INT16, INT32, UINT16
from sr_mav.sr.wire import COPTER_MODES

#: Home of the local NED frame (Carnegie Mellon University, the authors' lab), ground level.
HOME_LAT_DEG = 40.4433
HOME_LON_DEG = -79.9436
HOME_ALT_M = 300.0
_EARTH_RADIUS_M = 6378137.0

#: Events a ground station should see as STATUSTEXT; the others only in the log (and stderr with --verbose).
_LOUD_EVENTS = ("protected_timer", "failsafe", "failsafe_cleared", "refused", "armed", "disarmed", "mode")
_WARNING_EVENTS = ("protected_timer", "failsafe", "refused")


def to_global(ned: np.ndarray) -> tuple[float, float, float]:
    """Latitude, longitude (deg) and altitude (m) of a local NED position, flat earth around home."""
    lat = HOME_LAT_DEG + math.degrees(ned[0] / _EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(ned[1] / (_EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return lat, lon, HOME_ALT_M - ned[2]


_POSITION_MODES = {COPTER_MODES[name] for name in ("GUIDED", "LOITER", "BRAKE")}


def heartbeat(ep: FlightControllerEndpoint):
    core = ep.core
    # as ArduCopter's base_mode(): STABILIZE and MANUAL_INPUT always, GUIDED while its horizontal position
    # controller runs (in GUIDED, LOITER or BRAKE, armed or not), ARMED (docs/protocol.md)
    base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
    if core.mode in _POSITION_MODES:
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if core.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    state = mavlink.MAV_STATE_ACTIVE if core.armed else mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             base, core.mode, state, 3)


# Python floats, not numpy scalars, in the per-tick messages: packed (and logged) every tick, they are
# several times cheaper.
def _attitude(ep: FlightControllerEndpoint):
    return mavlink.MAVLink_attitude_message(ep.core.time_boot_ms, *ep.core.estimate[6:12].tolist())


def _local_position_ned(ep: FlightControllerEndpoint):
    return mavlink.MAVLink_local_position_ned_message(ep.core.time_boot_ms, *ep.core.estimate[0:6].tolist())


def _odometry(ep: FlightControllerEndpoint):
    core = ep.core
    est = core.estimate
    nan_cov = [float("nan")] + [0.0] * 20
    return mavlink.MAVLink_odometry_message(
        core.time_boot_ms * 1000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, *est[0:3],
        euler_to_quaternion(*est[6:9]), *est[3:6], *est[9:12], nan_cov, nan_cov, core.fsw.rollbacks % 256,
        mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def _global_position_int(ep: FlightControllerEndpoint):
    est = ep.core.estimate
    lat, lon, alt = to_global(est[:3])
    hdg = sat_int(math.degrees(est[8]) % 360 * 100, 0, 35999, nan=UINT16[1])  # UINT16_MAX: unknown
    return mavlink.MAVLink_global_position_int_message(
        ep.core.time_boot_ms, _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), _i32(-est[2] * 1000),
        _i16(est[3] * 100), _i16(est[4] * 100), _i16(est[5] * 100), hdg)


def _i32(value: float) -> int:
    return sat_int(value, *INT32)


def _i16(value: float) -> int:
    return sat_int(value, *INT16)


def _sim_state(ep: FlightControllerEndpoint):
    truth = ep.core.truth
    lat, lon, alt = to_global(truth[:3])
    q = euler_to_quaternion(*truth[6:9])
    return mavlink.MAVLink_sim_state_message(
        *q, *truth[6:9], 0.0, 0.0, -ep.design.airframe.gravity_m_s2, *truth[9:12], lat, lon, alt,
        0.0, 0.0, *truth[3:6], _i32(lat * 1e7), _i32(lon * 1e7))


def _hil_state_quaternion(ep: FlightControllerEndpoint):
    truth = ep.core.truth
    lat, lon, alt = to_global(truth[:3])
    return mavlink.MAVLink_hil_state_quaternion_message(
        ep.core.time_boot_ms * 1000, euler_to_quaternion(*truth[6:9]), *truth[9:12], _i32(lat * 1e7),
        _i32(lon * 1e7), _i32(alt * 1000), *(_i16(v * 100) for v in truth[3:6]), 0, 0, 0, 0, 0)


def _sys_status(ep: FlightControllerEndpoint):
    sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_GPS
               | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
    errors = sum(link.bad_frames for link in ep.links)
    return mavlink.MAVLink_sys_status_message(sensors, sensors, sensors, 0, 16800, -1, -1, 0,
                                              min(errors, 65535), 0, 0, 0, 0)


def _system_time(ep: FlightControllerEndpoint):
    return mavlink.MAVLink_system_time_message(int(time.time() * 1e6), ep.core.time_boot_ms)


def _home_position(ep: FlightControllerEndpoint):
    return mavlink.MAVLink_home_position_message(int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7),
                                                 int(HOME_ALT_M * 1000), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)


def _position_target_local_ned(ep: FlightControllerEndpoint):
    """The setpoint the vehicle holds, with the type_mask ArduCopter echoes for a GUIDED position target (3576)."""
    sp = ep.core.legit_setpoint
    return mavlink.MAVLink_position_target_local_ned_message(
        ep.core.time_boot_ms, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_ONLY, *sp[0:3].tolist(),
        0, 0, 0, 0, 0, 0, float(sp[8]), 0)


def _named_value_int(ep: FlightControllerEndpoint):
    return mavlink.MAVLink_named_value_int_message(ep.core.time_boot_ms, SR_MODE_NAME, SR_MODE_CODES[ep.core.sr_mode])


def _named_value_float(ep: FlightControllerEndpoint):
    return mavlink.MAVLink_named_value_float_message(ep.core.time_boot_ms, b"SIM_PNORM", ep.core.monitor.last)


TELEMETRY: dict[str, Callable[[FlightControllerEndpoint], object]] = {
    "HEARTBEAT": heartbeat, "ATTITUDE": _attitude, "LOCAL_POSITION_NED": _local_position_ned, "ODOMETRY": _odometry,
    "GLOBAL_POSITION_INT": _global_position_int, "SIM_STATE": _sim_state,
    "HIL_STATE_QUATERNION": _hil_state_quaternion, "SYS_STATUS": _sys_status, "SYSTEM_TIME": _system_time,
    "HOME_POSITION": _home_position, "POSITION_TARGET_LOCAL_NED": _position_target_local_ned,
    "NAMED_VALUE_INT": _named_value_int, "NAMED_VALUE_FLOAT": _named_value_float,
}
"""The builder of every stream in :data:`.fc_endpoint.DEFAULT_PERIODS`, by message name."""


def telemetry(ep: FlightControllerEndpoint, name: str):
    """The stream message ``name`` as of the current tick (KeyError for a name that is not a stream)."""
    return TELEMETRY[name](ep)


def autopilot_version():
    caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
    major, minor, patch = (int(v) for v in __version__.split("."))
    version = (major << 24) | (minor << 16) | (patch << 8) | 255
    return mavlink.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)


def requested_message(ep: FlightControllerEndpoint, msg_id: int):
    """The answer to a request for message ``msg_id`` (AUTOPILOT_VERSION or a stream), or None if we have none."""
    if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        return autopilot_version()
    if msg_id in MESSAGE_NAMES:
        return telemetry(ep, MESSAGE_NAMES[msg_id])
    return None


def publish(ep: FlightControllerEndpoint, log_tick: bool = True, quiet: bool = False) -> None:
    """Telemetry due at the current tick: the estimate first, in a datagram of its own so the companion
    can start on it at once, then (``log_tick``, with a flight log) the tick's log rows, off the lockstep
    critical path, then everything else (heartbeat, streams, events). ``quiet``: a tick of a quiet lockstep
    grant, whose estimate the companion does not get (docs/protocol.md, Clocks, item 5)."""
    tick = ep.core.tick
    links, periods = ep.links, ep.periods
    built: dict[str, object] = {}
    for name in ("LOCAL_POSITION_NED", "ATTITUDE"):
        for link in links:
            if quiet and link is ep.companion:
                continue
            period = periods[link.name][name]
            if period > 0 and tick % period == 0:
                if name not in built:
                    built[name] = TELEMETRY[name](ep)
                link.queue(built[name])
    ep.flush()
    if log_tick and ep.flight_log is not None:
        ep.flight_log.record_tick()
    wall = time.monotonic()
    if tick - ep.last_heartbeat_tick >= DEFAULT_PERIODS["HEARTBEAT"] or wall - ep.last_heartbeat_wall >= 1.0:
        ep.broadcast(heartbeat(ep))
        ep.last_heartbeat_tick, ep.last_heartbeat_wall = tick, wall
    for link in links:
        for name, period in periods[link.name].items():
            if name in ("LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT") or period <= 0 or tick % period:
                continue
            if name not in built:
                built[name] = TELEMETRY[name](ep)
            link.queue(built[name])
    publish_events(ep)
    ep.flush()


def publish_heartbeat(ep: FlightControllerEndpoint) -> None:
    """A heartbeat now, on the wall clock (while lockstep waits and the simulation clock stands still)."""
    ep.broadcast(heartbeat(ep))
    ep.flush()
    ep.last_heartbeat_wall = time.monotonic()


def publish_events(ep: FlightControllerEndpoint) -> None:
    """The core's new events, to the flight log, as SR_EVENT codes and (the loud ones) as STATUSTEXT;
    and the SR mode whenever it has changed."""
    core = ep.core
    events = core.events
    while ep.events_seen < len(events):
        ev = events[ep.events_seen]
        ep.events_seen += 1
        if ep.flight_log is not None:
            ep.flight_log.event(ev)
        if ev.kind in SR_EVENT_CODES:
            ep.broadcast(mavlink.MAVLink_named_value_int_message(core.time_boot_ms, SR_EVENT_NAME,
                                                                 SR_EVENT_CODES[ev.kind]))
        if ev.kind in _LOUD_EVENTS:
            severity = mavlink.MAV_SEVERITY_WARNING if ev.kind in _WARNING_EVENTS else mavlink.MAV_SEVERITY_INFO
            ep.statustext(f"{ev.kind.replace('_', ' ')}: {ev.detail}".strip(": "), severity)
        elif ep.verbose:
            ep.log(f"{ev.kind} {ev.detail}")
    if core.sr_mode != ep.last_sr_mode:
        ep.last_sr_mode = core.sr_mode
        ep.broadcast(mavlink.MAVLink_named_value_int_message(core.time_boot_ms, SR_MODE_NAME,
                                                             SR_MODE_CODES[core.sr_mode]))


def publish_tick(ep, lockstep: bool) -> None:
    """The telemetry of the tick the FC just stepped to: in lockstep, a grant with a level first ends here if
    the estimate is near (:func:`~sr_mav.mavlink.lockstep_grant.ends_here`), and a tick inside a quiet grant
    sends the companion no estimate."""
    if lockstep and ep.grant_level is not None:
        ends_here(ep)
    publish(ep, quiet=lockstep and ep.quiet_grant and ep.ack_tick >= ep.core.tick)
