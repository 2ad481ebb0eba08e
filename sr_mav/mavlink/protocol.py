"""The MAVLink surface of sr-mav as pure data: ids, modes, masks, and the codecs of state vectors.

No sockets here. ``docs/protocol.md`` is the prose version of this file. Everything that crosses the
wire as float32 goes through :func:`sr_mav.sr.wire.wire_round`, which the in-process mission applies
too, so a lockstep flight over UDP and an in-process mission see bit-identical numbers.
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("MAVLINK20", "1")  # must precede the first pymavlink import
# mavutil loads this dialect when it is imported ("all", both wire versions, unless set): ours is common, which
# every link asks for anyway (sr_mav.mavlink.link), and which this module has loaded already
os.environ.setdefault("MAVLINK_DIALECT", "common")

import numpy as np
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

# --- identities -----------------------------------------------------------------------------------
FC_SYSTEM_ID = 1
FC_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
COMPANION_SYSTEM_ID = 1
COMPANION_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
from sr_mav.mavlink.endpoint import DEFAULT_COMPANION_URL, DEFAULT_GCS_URL  # noqa: E402, F401

# --- flight modes: ArduCopter's numbers are sr_mav.sr.wire.COPTER_MODES ---------------------------
PX4_OFFBOARD_CUSTOM_MODE = 6 << 16

# --- SR commands: COMMAND_LONG with MAV_CMD_USER_1/2 ----------------------------------------------
CMD_SR_CHECKPOINT = mavlink.MAV_CMD_USER_1  # 31010
"""param1 tag, param2 cycle id, param3 decision tick (the FC tick of the estimate the step was decided on),
param4 yaw (rad), param5-7 new setpoint x, y, z (NED m). Its ACK's ``result_param2``: the last checkpointed cycle."""
CMD_SR_ROLLBACK = mavlink.MAV_CMD_USER_2  # 31011
"""param1 tag, param2 cycle id, param3 protocol version. Its ACK's ``result_param2``: the last checkpointed cycle."""
SR_PROTOCOL_TAG = 21330.0  # 0x5352, "SR"
SR_PROTOCOL_VERSION = 2.0
"""2: the checkpoint's param3 is its decision tick (1: the version; a version-1 checkpoint is refused as late)."""

# --- SR mode on the wire: NAMED_VALUE_INT "SR_MODE" --------------------------------------------------
SR_MODE_NAME = b"SR_MODE"
SR_MODE_CODES = {"SC": 0, "MC": 2, "RB": 3}
SR_EVENT_NAME = b"SR_EVENT"
CP_ALPHA_NAME = b"CP_ALPHA"
"""NAMED_VALUE_FLOAT the companion sends with each checkpoint: that cycle's governor alpha."""
APPLET_VERSION_NAME = "SR_APPLET"
"""NAMED_VALUE_INT an autopilot running sr-mav's onboard SR applet sends once a second: its version as
``major * 10000 + minor * 100 + patch`` (ArduCopter's ``sr_fc.lua``, docs/autopilots.md)."""


def version_text(code: int) -> str:
    """``SR_APPLET``'s value as ``major.minor.patch``."""
    return f"{code // 10000}.{code // 100 % 100}.{code % 100}"


SR_EVENT_CODES = {"checkpoint": 1, "rollback": 2, "restored": 3, "protected_timer": 4, "failsafe": 5,
                  "attack_start": 6, "attack_end": 7}

# --- SET_POSITION_TARGET_LOCAL_NED -----------------------------------------------------------------
TYPE_MASK_POSITION_ONLY = 0x0DF8  # 3576: ignore velocity, acceleration, yaw, yaw rate
TYPE_MASK_POSITION_YAW = 0x09F8  # 2552: position and yaw
_POSITION_BITS = 0x0007
_VELOCITY_BITS = 0x0038
_ACCEL_BITS = 0x01C0
_FORCE_BIT = 0x0200
_YAW_BIT = 0x0400
SUPPORTED_FRAMES = {mavlink.MAV_FRAME_LOCAL_NED: "LOCAL_NED", mavlink.MAV_FRAME_LOCAL_OFFSET_NED: "LOCAL_OFFSET_NED",
                    mavlink.MAV_FRAME_BODY_NED: "BODY_NED", mavlink.MAV_FRAME_BODY_OFFSET_NED: "BODY_OFFSET_NED"}

#: Setpoints farther than this from home (m) are refused as out of range.
MAX_SETPOINT_RANGE_M = 1000.0
LOCKSTEP_GRANT_MAX_TICKS = 50
"""Lockstep: the companion's setpoint stamped up to this many ticks past the current one acknowledges every
tick through it (a grant; docs/protocol.md). Half the FC's 1-s companion failsafe, so a grant never trips it."""
LOCKSTEP_SPIN_S = 0.02
"""Lockstep: how long a waiting FC or companion polls its socket before it sleeps in ``select``. A wake-up
from ``select`` costs milliseconds on small virtual machines; a quiet grant of 50 ticks lasts 20 ms at
25 x real time."""


def check_position_target(coordinate_frame: int, type_mask: int, position: np.ndarray, yaw: float) -> str | None:
    """Why a SET_POSITION_TARGET_LOCAL_NED cannot be followed, or None if it can."""
    if coordinate_frame not in SUPPORTED_FRAMES:
        return (f"frame {coordinate_frame} unsupported "
                "(use LOCAL_NED=1, LOCAL_OFFSET_NED=7, BODY_NED=8, BODY_OFFSET_NED=9)")
    # As ArduCopter (GCS_MAVLINK_Copter::handle_message_set_position_target_local_ned): a vector is ignored
    # when any of its bits is set, and the force bit only matters when accelerations are used.
    if type_mask & _POSITION_BITS:
        return f"type_mask {type_mask:#06x} ignores position; only position targets are supported"
    if not type_mask & _VELOCITY_BITS or not type_mask & _ACCEL_BITS:
        what = ("velocity" if not type_mask & _VELOCITY_BITS
                else "force" if type_mask & _FORCE_BIT else "acceleration")
        return f"type_mask {type_mask:#06x} asks for {what} control; only position is supported"
    if not np.all(np.isfinite(position)) or (not type_mask & _YAW_BIT and not np.isfinite(yaw)):
        return "setpoint has NaN or infinite values"
    if np.max(np.abs(position)) > MAX_SETPOINT_RANGE_M or np.linalg.norm(position) > MAX_SETPOINT_RANGE_M:
        return f"setpoint {np.round(position, 1).tolist()} m is beyond {MAX_SETPOINT_RANGE_M:g} m from home"
    return None


def uses_yaw(type_mask: int) -> bool:
    return not type_mask & _YAW_BIT


def setpoint_state(position_ned: np.ndarray, yaw_rad: float = 0.0) -> np.ndarray:
    """The 12-state setpoint of a position target: at rest, level, at ``yaw_rad``."""
    x = np.zeros(12)
    x[:3] = position_ned
    x[8] = yaw_rad
    return x


#: A real autopilot stamps ATTITUDE and LOCAL_POSITION_NED apart (ArduCopter SITL 10 ms, PX4 SITL up to 12 ms):
#: outside lockstep an ATTITUDE completes the estimate with a position at most this much older (ms).
PAIR_TOLERANCE_MS = 25

def paired(position_ms: int, attitude_ms: int, tolerance_ms: int) -> bool:
    """Do a LOCAL_POSITION_NED and an ATTITUDE make one estimate? The position at most ``tolerance_ms`` older
    (0: the same ``time_boot_ms``, lockstep's one tick). The companion, identify and the log's report agree."""
    return 0 <= attitude_ms - position_ms <= tolerance_ms


def estimate_from_messages(lpos, att) -> np.ndarray:
    """x_hat from a LOCAL_POSITION_NED and an ATTITUDE of the same ``time_boot_ms``."""
    return np.array([lpos.x, lpos.y, lpos.z, lpos.vx, lpos.vy, lpos.vz,
                     att.roll, att.pitch, att.yaw, att.rollspeed, att.pitchspeed, att.yawspeed], dtype=np.float64)


def quaternion_to_euler(q) -> tuple[float, float, float]:
    """A MAVLink quaternion [w, x, y, z] (normalized here) to ZYX Euler angles (roll, pitch, yaw)."""
    norm = math.sqrt(sum(float(v) * float(v) for v in q))
    w, x, y, z = (float(v) / norm for v in q)
    return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """ZYX Euler angles to the MAVLink quaternion order [w, x, y, z]."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return [float(cr * cp * cy + sr * sp * sy), float(sr * cp * cy - cr * sp * sy),
            float(cr * sp * cy + sr * cp * sy), float(cr * cp * sy - sr * sp * cy)]
