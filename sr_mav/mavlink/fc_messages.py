"""The FC's answer to every message it receives: one function per type, found in :data:`MESSAGE_HANDLERS`.

:func:`handle` is the one place a received message is dispatched (a check in front of the table, such
as validation or signing, goes there; the signing gate does). Messages of other types are ignored.
Handlers addressed to a system get the target check (:func:`_for_us`) first: a message for another
system id is counted, not followed.

Every field a handler reads is checked by :mod:`.validate` before any ``int()``, index or state change;
a :class:`~.validate.Refused` raised there ends the handler and is counted and told (a capped ``refused:``
STATUSTEXT) by :func:`handle`. Commands are answered with their COMMAND_ACK by :mod:`.fc_commands`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from sr_mav.mavlink import link_policy as policy
from sr_mav.mavlink import lockstep_grant
from sr_mav.mavlink import validate as v
from sr_mav.mavlink.fc_commands import run_command
from sr_mav.mavlink.fc_endpoint import FlightControllerEndpoint
from sr_mav.mavlink.fc_params import param_value, write_param
from sr_mav.mavlink.link import MavLink
from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    FC_SYSTEM_ID,
    check_position_target,
    mavlink,
    setpoint_state,
    uses_yaw,
)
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
        ep.msg_signed = policy.signed(ep, msg)  # what an override needs (link_policy.OVERRIDES)
        try:
            handler(ep, link, msg)
        except v.Refused as refusal:
            ep.refuse(refusal, msg.get_type())


def _for_us(ep: FlightControllerEndpoint, msg, kind: str) -> bool:
    """True if ``msg`` is for our system id or for all (0); else counted, and logged now and then."""
    target = getattr(msg, "target_system", 0)
    if isinstance(target, bool) or target not in (0, FC_SYSTEM_ID):  # a bool is no system id (True == 1)
        ep.counters["foreign_target"] += 1
        if ep.counters["foreign_target"] in (1, 10, 100) or ep.counters["foreign_target"] % 1000 == 0:
            ep.log(f"ignored {kind} for system {target} (we are {FC_SYSTEM_ID}); "
                   f"{ep.counters['foreign_target']} so far")
        return False
    return True


def _ack(ep: FlightControllerEndpoint, link: MavLink, msg, result: int) -> None:
    """COMMAND_ACK to the sender. An SR command's carries the last checkpointed cycle id in ``result_param2``
    (-1: none) and how many ticks after its decision that checkpoint was taken in ``progress``: a companion
    whose ACKs were lost learns whether its checkpoint was taken, and any companion on which FC tick its MC
    window really began (docs/protocol.md)."""
    age, cycle = 0, 0
    if msg.command in (CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK):
        age, cycle = min(max(ep.core.cp_age, 0), 255), ep.core.last_checkpoint_id
    link.send(mavlink.MAVLink_command_ack_message(msg.command, result, age, cycle, msg.get_srcSystem(),
                                                  msg.get_srcComponent()))


def _on_command_long(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if not _for_us(ep, msg, "COMMAND_LONG"):
        return
    v.integer(msg.command, "command", v.UINT16)
    _ack(ep, link, msg, run_command(ep, link, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                                        msg.param5, msg.param6, msg.param7]))


def _on_command_int(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if not _for_us(ep, msg, "COMMAND_INT"):
        return
    v.integer(msg.command, "command", v.UINT16)
    _ack(ep, link, msg, run_command(ep, link, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                                        msg.x, msg.y, msg.z]))


def _on_set_mode(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if _for_us(ep, msg, "SET_MODE"):
        mode = v.integer(msg.custom_mode, "custom_mode", v.UINT32)
        if not policy.decide("mode", link.name, ep.core.sr_mission):  # no ACK, so never an override
            policy.refuse(ep, "SET_MODE", link.name)
            return
        ep.core.set_mode(mode)


def _on_set_position_target_local_ned(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """A position target in GUIDED (local, offset or body frame), checked first; refusals are counted and the
    first 20 told as STATUSTEXT. The companion's target stamped with the current tick's time acks the tick."""
    if not _for_us(ep, msg, "SET_POSITION_TARGET_LOCAL_NED"):
        return
    core = ep.core
    try:
        problem, setpoint = _checked_setpoint(core, msg)
    except v.Refused as refusal:
        ep.refusals[refusal.reason] = ep.refusals.get(refusal.reason, 0) + 1
        problem, setpoint = refusal.text, None
    if problem is None and not policy.decide("setpoint", link.name, core.sr_mission):
        ep.counters["policy_refused"] += 1
        problem = f"not from the {link.name} link in an SR mission"
    if problem is None:
        problem = core.setpoint_problem(setpoint)
    if problem is not None:
        ep.counters["refused_setpoints"] += 1
        if ep.counters["refused_setpoints"] <= 20 or ep.verbose:
            ep.statustext(f"setpoint refused: {problem}", mavlink.MAV_SEVERITY_WARNING)
    else:
        core.position_target(setpoint)
    if link is ep.companion:
        lockstep_grant.acknowledge(ep, msg)


def _checked_setpoint(core, msg) -> tuple[str | None, np.ndarray | None]:
    """(why a SET_POSITION_TARGET_LOCAL_NED cannot be followed, None) or (None, the 12-state setpoint);
    :class:`~.validate.Refused` for a field of the wrong type or out of its range."""
    frame = v.integer(msg.coordinate_frame, "coordinate_frame", v.UINT8)
    mask = v.integer(msg.type_mask, "type_mask", v.UINT16)
    x, y, z, yaw_in = (v.real(getattr(msg, f), f) for f in ("x", "y", "z", "yaw"))
    position = np.array([x, y, z], dtype=float)
    if frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
        position = position + core.estimate[:3]
    elif frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
        # as ArduCopter: an offset from the current position, x forward / y right rotated by yaw
        c, s_ = math.cos(core.estimate[8]), math.sin(core.estimate[8])
        position = core.estimate[:3] + np.array([c * x - s_ * y, s_ * x + c * y, z])
    problem = check_position_target(frame, mask, position, yaw_in)
    if problem is not None:
        return problem, None
    yaw = v.yaw(yaw_in) if uses_yaw(mask) else core.legit_setpoint[8]
    if core.mode != GUIDED:
        return f"position targets need GUIDED, mode is {core.mode_name}", None
    return None, setpoint_state(position, yaw)


def _on_param_request_list(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if _for_us(ep, msg, "PARAM_REQUEST_LIST") and ep.may_answer(link, len(ep.params)):
        for i, name in enumerate(ep.params):
            link.send(param_value(ep.params, name, i))


def _on_param_request_read(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """By name, or by index when param_index is not -1; an unknown one gets no answer."""
    if not _for_us(ep, msg, "PARAM_REQUEST_READ"):
        return
    names = list(ep.params)
    index = v.integer(msg.param_index, "param_index", v.INT16)
    name = v.text(msg.param_id, "param_id") if index < 0 else (names[index] if index < len(names) else "")
    if name in ep.params and ep.may_answer(link, 1):
        link.send(param_value(ep.params, name, names.index(name)))


def _on_param_set(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """Writable parameters take finite values within their bounds, and only while disarmed; a known
    parameter is echoed, changed or not."""
    if not _for_us(ep, msg, "PARAM_SET"):
        return
    name = v.text(msg.param_id, "param_id")
    if name not in ep.params:
        ep.statustext(f"unknown parameter {name}", mavlink.MAV_SEVERITY_WARNING, kind="param")
        return
    p = ep.params[name]
    value = v.real(msg.param_value, "param_value")
    if not p.writable:
        ep.statustext(f"{name} is read-only", mavlink.MAV_SEVERITY_WARNING, kind="param")
    elif ep.core.armed:
        ep.counters["policy_refused"] += 1
        ep.statustext(f"{name} is read-only while armed", mavlink.MAV_SEVERITY_WARNING, kind="param")
    else:
        try:
            write_param(ep.core, name, p, value)
        except v.Refused as refusal:
            ep.refusals[refusal.reason] = ep.refusals.get(refusal.reason, 0) + 1
            ep.statustext(f"{name}: bad value {value}", mavlink.MAV_SEVERITY_WARNING, kind="param")
    link.send(param_value(ep.params, name, list(ep.params).index(name)))


def _on_mission_request_list(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """No missions on board: a count of 0, so a ground station's mission download ends at once."""
    if _for_us(ep, msg, "MISSION_REQUEST_LIST"):
        mission_type = v.integer(msg.mission_type, "mission_type", v.UINT8)
        if not ep.may_answer(link, 1):
            return
        link.send(mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                        mission_type))


def _on_file_transfer_protocol(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    if not _for_us(ep, msg, "FILE_TRANSFER_PROTOCOL"):
        return
    req = v.byte_array(msg.payload, "payload", 4)
    if not ep.may_answer(link, 1):
        return
    # NAK (opcode 129) of the request's opcode with error FileNotFound (10): no MAVFTP here;
    # a reply carries the request's sequence number + 1
    seq = (int.from_bytes(req[0:2], "little") + 1) % 65536
    reply = seq.to_bytes(2, "little") + bytes([req[2], 129, 1, req[3], 0, 0]) + b"\x00" * 4 + bytes([10])
    link.send(mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                             list(reply.ljust(251, b"\x00"))))


def _on_named_value_float(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """The companion's lockstep level (:func:`.lockstep_grant.on_level`); any other named value is the log's."""
    if link is ep.companion:
        lockstep_grant.on_level(ep, msg)


def _on_timesync(ep: FlightControllerEndpoint, link: MavLink, msg) -> None:
    """A request (tc1 0) is answered with our clock; answers to requests are not ours to take."""
    if v.integer(msg.tc1, "tc1", v.INT64) == 0 and ep.may_answer(link, 1):
        now_ns = int((time.monotonic() - ep.boot_wall) * 1e9)
        link.send(mavlink.MAVLink_timesync_message(now_ns, v.integer(msg.ts1, "ts1", v.INT64)))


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
    "NAMED_VALUE_FLOAT": _on_named_value_float,
}
"""Handler by message type (``msg.get_type()``)."""
