"""The FC's answer to every message it receives: one function per type, found in :data:`MESSAGE_HANDLERS`.

:func:`handle` is the one place a received message is dispatched (a check in front of the table, such
as validation or signing, goes there; the signing gate does). Messages of other types are ignored.
Handlers addressed to a system get the target check (:func:`_for_us`) first: a message for another
system id is counted, not followed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from sr_mav.mavlink.fc_commands import run_command
from sr_mav.mavlink.fc_endpoint import FlightControllerEndpoint
from sr_mav.mavlink.fc_params import param_value, write_param
from sr_mav.mavlink.link import MavLink
from sr_mav.mavlink.protocol import FC_SYSTEM_ID, check_position_target, mavlink, setpoint_state, uses_yaw
from sr_mav.sr.wire import GUIDED

MessageHandler = Callable[[FlightControllerEndpoint, MavLink, object], None]


def handle(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """Dispatch one received message; any message on the companion link is its sign of life.

    With signing, only a signed message is the companion's sign of life (a forged heartbeat must not hold
    off the failsafe), and the gate (:class:`sr_mav.mavlink.signing.SigningGate`) comes before any handler:
    an unsigned state-changing message is counted and dropped unanswered.
    """
    if link is ep.companion and (ep.signing is None or msg.get_signed()):
        ep.core.heard_from_companion()
    handler = MESSAGE_HANDLERS.get(msg.get_type())
    if handler is not None and (ep.signing is None or ep.signing.admit(msg)):
        handler(ep, link, msg)


def _for_us(ep: FlightControllerEndpoint, msg, kind: str) -> bool:
    """True if ``msg`` is for our system id or for all (0); else counted, and logged now and then."""
    target = getattr(msg, "target_system", 0)
    if target not in (0, FC_SYSTEM_ID):
        ep.counters["foreign_target"] += 1
        if ep.counters["foreign_target"] in (1, 10, 100) or ep.counters["foreign_target"] % 1000 == 0:
            ep.log(f"ignored {kind} for system {target} (we are {FC_SYSTEM_ID}); "
                   f"{ep.counters['foreign_target']} so far")
        return False
    return True


def _ack(link: MavLink, msg, result: int) -> None:
    link.send(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                  msg.get_srcComponent()))


def _on_command_long(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if not _for_us(ep, msg, "COMMAND_LONG"):
        return
    _ack(link, msg, run_command(ep, link, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                                        msg.param5, msg.param6, msg.param7]))


def _on_command_int(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if not _for_us(ep, msg, "COMMAND_INT"):
        return
    _ack(link, msg, run_command(ep, link, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                                        msg.x, msg.y, msg.z]))


def _on_set_mode(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if _for_us(ep, msg, "SET_MODE"):
        ep.core.set_mode(int(msg.custom_mode))


def _on_set_position_target_local_ned(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """A position target in GUIDED (local, offset or body frame), checked first; refusals are counted and the
    first 20 told as STATUSTEXT. The companion's target stamped with the current tick's time acks the tick."""
    if not _for_us(ep, msg, "SET_POSITION_TARGET_LOCAL_NED"):
        return
    core = ep.core
    position = np.array([msg.x, msg.y, msg.z], dtype=float)
    if msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
        position = position + core.estimate[:3]
    elif msg.coordinate_frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
        # as ArduCopter: an offset from the current position, x forward / y right rotated by yaw
        c, s_ = math.cos(core.estimate[8]), math.sin(core.estimate[8])
        position = core.estimate[:3] + np.array([c * msg.x - s_ * msg.y, s_ * msg.x + c * msg.y, msg.z])
    problem = check_position_target(msg.coordinate_frame, msg.type_mask, position, msg.yaw)
    if problem is None and core.mode != GUIDED:
        problem = f"position targets need GUIDED, mode is {core.mode_name}"
    if problem is not None:
        ep.counters["refused_setpoints"] += 1
        if ep.counters["refused_setpoints"] <= 20 or ep.verbose:
            ep.statustext(f"setpoint refused: {problem}", mavlink.MAV_SEVERITY_WARNING)
    else:
        yaw = float(msg.yaw) if uses_yaw(msg.type_mask) else core.legit_setpoint[8]
        core.position_target(setpoint_state(position, yaw))
    if link is ep.companion and msg.time_boot_ms == core.time_boot_ms:
        ep.ack_tick = core.tick


def _on_param_request_list(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if _for_us(ep, msg, "PARAM_REQUEST_LIST"):
        for i, name in enumerate(ep.params):
            link.send(param_value(ep.params, name, i))


def _on_param_request_read(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """By name, or by index when param_index is not -1; an unknown one gets no answer."""
    if not _for_us(ep, msg, "PARAM_REQUEST_READ"):
        return
    names = list(ep.params)
    name = msg.param_id if msg.param_index < 0 else (names[msg.param_index] if msg.param_index < len(names) else "")
    if name in ep.params:
        link.send(param_value(ep.params, name, names.index(name)))


def _on_param_set(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """Writable parameters take finite values >= 0; a known parameter is echoed, changed or not."""
    if not _for_us(ep, msg, "PARAM_SET"):
        return
    name = msg.param_id
    if name not in ep.params:
        ep.statustext(f"unknown parameter {name}", mavlink.MAV_SEVERITY_WARNING)
        return
    p = ep.params[name]
    if not p.writable:
        ep.statustext(f"{name} is read-only", mavlink.MAV_SEVERITY_WARNING)
    elif not math.isfinite(msg.param_value) or msg.param_value < 0:
        ep.statustext(f"{name}: bad value {msg.param_value}", mavlink.MAV_SEVERITY_WARNING)
    else:
        write_param(ep.core, name, p, msg.param_value)
    link.send(param_value(ep.params, name, list(ep.params).index(name)))


def _on_mission_request_list(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """No missions on board: a count of 0, so a ground station's mission download ends at once."""
    if _for_us(ep, msg, "MISSION_REQUEST_LIST"):
        link.send(mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                        msg.mission_type))


def _on_file_transfer_protocol(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if not _for_us(ep, msg, "FILE_TRANSFER_PROTOCOL"):
        return
    req = bytes(msg.payload)
    # NAK (opcode 129) of the request's opcode with error FileNotFound (10): no MAVFTP here;
    # a reply carries the request's sequence number + 1
    seq = (int.from_bytes(req[0:2], "little") + 1) % 65536
    reply = seq.to_bytes(2, "little") + bytes([req[2], 129, 1, req[3], 0, 0]) + b"\x00" * 4 + bytes([10])
    link.send(mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                             list(reply.ljust(251, b"\x00"))))


def _on_timesync(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """A request (tc1 0) is answered with our clock; answers to requests are not ours to take."""
    if msg.tc1 == 0:
        now_ns = int((time.monotonic() - ep.boot_wall) * 1e9)
        link.send(mavlink.MAVLink_timesync_message(now_ns, msg.ts1))


MESSAGE_HANDLERS: dict[str, MessageHandler] = {
    "COMMAND_LONG": _on_command_long,
    "COMMAND_INT": _on_command_int,
    "SET_MODE": _on_set_mode,
    "SET_POSITION_TARGET_LOCAL_NED": _on_set_position_target_local_ned,
    "PARAM_REQUEST_LIST": _on_param_request_list,
    "PARAM_REQUEST_READ": _on_param_request_read,
    "PARAM_SET": _on_param_set,
    "MISSION_REQUEST_LIST": _on_mission_request_list,
    "FILE_TRANSFER_PROTOCOL": _on_file_transfer_protocol,
    "TIMESYNC": _on_timesync,
}
"""Handler by message type (``msg.get_type()``)."""
