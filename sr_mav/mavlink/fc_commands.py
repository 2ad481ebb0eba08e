"""The FC's COMMAND_LONG / COMMAND_INT commands: one function each, found in :data:`COMMAND_HANDLERS`.

A handler gets the endpoint, the link the command came on, the command number and its seven
parameters (COMMAND_INT's x, y, z as params 5-7; numbers, possibly NaN or infinite) and returns the
MAV_RESULT for the COMMAND_ACK, which :mod:`.fc_messages` sends. A command not in the table is
UNSUPPORTED, and counted. Every param a handler reads goes through :mod:`.validate` first; a
:class:`~.validate.Refused` raised there is answered by :func:`run_command` (DENIED, counted, a capped
``refused:`` STATUSTEXT) before anything changed.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from sr_mav.mavlink import link_policy as policy
from sr_mav.mavlink import validate as v
from sr_mav.mavlink.fc_endpoint import DEFAULT_PERIODS, MESSAGE_NAMES, FlightControllerEndpoint
from sr_mav.mavlink.fc_telemetry import requested_message
from sr_mav.mavlink.link import MavLink
from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    SR_PROTOCOL_TAG,
    TYPE_MASK_POSITION_ONLY,
    check_position_target,
    mavlink,
    setpoint_state,
)
from sr_mav.sr.fc_core import ACCEPTED, DENIED
from sr_mav.sr.wire import GUIDED

CommandHandler = Callable[[FlightControllerEndpoint, MavLink, int, list], int]

#: param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in flight (ArduPilot's magic number).
_FORCE_DISARM = 21196.0


def _arm_disarm(ep: FlightControllerEndpoint, link: MavLink, command: int, p: list) -> int:
    """param1 1 arms, 0 disarms (> 0.5 arms; outside [0, 1], NaN included, refused rather than read as a
    disarm); param2 21196 forces (NaN: no)."""
    arm = v.finite(p[0], "param1", 0.0, 1.0) > 0.5
    force = abs(p[1] - _FORCE_DISARM) < 0.5
    kind = "arm" if arm else "disarm"
    if not policy.decide(kind, link.name, ep.core.sr_mission, override=force and ep.msg_signed):
        policy.refuse(ep, kind, link.name)
        return DENIED
    return ep.core.arm(arm, force=force)


def _set_mode(ep: FlightControllerEndpoint, link: MavLink, command: int, p: list) -> int:
    mode = v.integer(p[1], "param2", v.UINT32)
    if not policy.decide("mode", link.name, ep.core.sr_mission, override=mode != GUIDED and ep.msg_signed):
        policy.refuse(ep, "mode", link.name)
        return DENIED
    return ep.core.set_mode(mode)


def _takeoff(ep: FlightControllerEndpoint, link: MavLink, command: int, p: list) -> int:
    """Climb to param7 metres above where the vehicle is told to be; armed in GUIDED only."""
    core = ep.core
    if not math.isfinite(p[6]):
        raise v.Refused(v.NON_FINITE, "param7", p[6])
    if not policy.decide("takeoff", link.name, core.sr_mission):
        policy.refuse(ep, "takeoff", link.name)
        return DENIED
    if not core.armed or core.mode != GUIDED or not 0 < p[6] <= 100:
        return DENIED
    core.position_target(setpoint_state([core.legit_setpoint[0], core.legit_setpoint[1], -p[6]],
                                        core.legit_setpoint[8]))
    return ACCEPTED


def _not_ours(ep: FlightControllerEndpoint, p: list) -> bool:
    """An SR command number without the SR tag (some other protocol on MAV_CMD_USER_n; a NaN tag is no tag),
    or SR commands off: counted as unsupported."""
    if not abs(p[0] - SR_PROTOCOL_TAG) <= 0.5 or not ep.sr_commands:
        ep.counters["unsupported_commands"] += 1
        return True
    return False


def _sr_refused(ep: FlightControllerEndpoint, link: MavLink) -> bool:
    """SR commands come only from the companion link while an SR mission runs (:mod:`.link_policy`)."""
    if policy.decide("sr", link.name, ep.core.sr_mission):
        return False
    policy.refuse(ep, "SR command", link.name)
    return True


def _counting_stale(ep: FlightControllerEndpoint, result: int, before: tuple[int, int]) -> int:
    ep.counters["stale_cycle_ids"] += ep.core.stale_cycle_ids - before[0]
    ep.counters["late_checkpoints"] += ep.core.late_checkpoints - before[1]
    return result


def _sr_checkpoint(ep: FlightControllerEndpoint, link: MavLink, command: int, p: list) -> int:
    """CP of cycle param2, decided on the estimate of tick param3, with the cycle's setpoint (param5-7, yaw
    param4); the setpoint is checked first."""
    if _not_ours(ep, p):
        return mavlink.MAV_RESULT_UNSUPPORTED
    cycle = v.integer(p[1], "cycle id", v.SR_CYCLE_ID)
    decided_tick = v.integer(p[2], "decision tick", v.SR_TICK)
    if _sr_refused(ep, link):
        return DENIED
    position = np.array(p[4:7], dtype=float)
    yaw = v.yaw(p[3], "param4") if math.isfinite(p[3]) else 0.0
    problem = check_position_target(mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_ONLY, position, 0.0)
    if problem:
        ep.counters["refused_setpoints"] += 1
        ep.statustext(f"checkpoint refused: {problem}", mavlink.MAV_SEVERITY_WARNING)
        return DENIED
    before = ep.core.stale_cycle_ids, ep.core.late_checkpoints
    return _counting_stale(ep, ep.core.sr_checkpoint(cycle, setpoint_state(position, yaw), decided_tick), before)


def _sr_rollback(ep: FlightControllerEndpoint, link: MavLink, command: int, p: list) -> int:
    """RB of cycle param2."""
    if _not_ours(ep, p):
        return mavlink.MAV_RESULT_UNSUPPORTED
    cycle = v.integer(p[1], "cycle id", v.SR_CYCLE_ID)
    if _sr_refused(ep, link):
        return DENIED
    before = ep.core.stale_cycle_ids, ep.core.late_checkpoints
    return _counting_stale(ep, ep.core.sr_rollback(cycle), before)


def _request_message(ep: FlightControllerEndpoint, link: MavLink, command: int, p: list) -> int:
    """REQUEST_MESSAGE (id in param1) and the two older commands that ask for one message: the answer goes
    to the requesting link only."""
    msg_id = {mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
              mavlink.MAV_CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION}.get(command)
    if msg_id is None:  # the two older commands take no param; REQUEST_MESSAGE names the id in param1
        msg_id = v.integer(p[0], "param1", v.MSG_ID)
    reply = requested_message(ep, msg_id)
    if reply is None:
        return DENIED
    link.send(reply)
    return ACCEPTED


def _set_message_interval(ep: FlightControllerEndpoint, link: MavLink, command: int, p: list) -> int:
    """Stream param1 every param2 microseconds on the requesting link (-1 off, 0 default), in whole ticks.

    param2 is an int32 in ArduPilot: finite, at most INT32_MAX us, and (as ArduCopter) DENIED at -2 or below;
    a value in (-2, 0) is -1 (off)."""
    name = MESSAGE_NAMES.get(v.integer(p[0], "param1", v.MSG_ID))
    if name is None:
        return DENIED
    interval_us, periods = v.finite(p[1], "param2", -2.0, v.INT32[1]), ep.periods[link.name]
    if interval_us <= -2.0:
        raise v.Refused(v.OUT_OF_RANGE, "param2", interval_us)
    if interval_us < 0:
        periods[name] = 0
    elif interval_us == 0:
        periods[name] = DEFAULT_PERIODS[name]
    else:
        periods[name] = max(1, int(round(interval_us / 1e6 / ep.design.ticks.dt_control_s)))
    return ACCEPTED


COMMAND_HANDLERS: dict[int, CommandHandler] = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _arm_disarm,
    mavlink.MAV_CMD_DO_SET_MODE: _set_mode,
    mavlink.MAV_CMD_NAV_TAKEOFF: _takeoff,
    CMD_SR_CHECKPOINT: _sr_checkpoint,
    CMD_SR_ROLLBACK: _sr_rollback,
    mavlink.MAV_CMD_REQUEST_MESSAGE: _request_message,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _request_message,
    mavlink.MAV_CMD_GET_HOME_POSITION: _request_message,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _set_message_interval,
}


def run_command(ep: FlightControllerEndpoint, link: MavLink, command: int, p: list) -> int:
    """Carry out one COMMAND_LONG/COMMAND_INT; the MAV_RESULT goes into its COMMAND_ACK."""
    handler = COMMAND_HANDLERS.get(command)
    if handler is not None:
        try:
            return handler(ep, link, command, v.command_params(p))
        except v.Refused as refusal:
            ep.refuse(refusal, f"cmd {command}")
            return refusal.result
    ep.counters["unsupported_commands"] += 1
    if ep.counters["unsupported_commands"] <= 10 or ep.verbose:
        ep.log(f"command {command} unsupported")
    return mavlink.MAV_RESULT_UNSUPPORTED
