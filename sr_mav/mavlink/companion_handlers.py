"""What the companion does with each message from the autopilot: tables of small functions, one per type.

Every handler takes the :class:`~sr_mav.mavlink.companion_link.CompanionLink` and one received pymavlink
message, and answers through the link's state and sends, so each works without a socket. The process
(``companion/process.py``) picks the table for its phase and calls :func:`dispatch` on every batch:

* :data:`MESSAGE_HANDLERS` on arrival, in every phase, and before anything else in the batch: an ACK in
  the same datagram as an estimate clears its command before that estimate can send the next of its kind;
* :data:`CONNECT_HANDLERS` while it waits for the autopilot;
* :data:`FLIGHT_HANDLERS` in the SR loop: the estimate, one supervisor update per autopilot tick.

What arrives is checked before use (:mod:`.validate`): ACKs and estimates count only from the autopilot
we fly with (its system and component), a non-finite or absurd estimate is refused instead of reaching the
supervisor, a TIMESYNC answer only if it echoes our own request. :func:`dispatch` counts each refusal by
reason class (:attr:`.CompanionLink.refusals`) and goes on with the next message.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from sr_mav.mavlink import validate as v
from sr_mav.mavlink.clock_guard import MAX_TIME_JUMP_MS
from sr_mav.mavlink.companion_link import (
    COMMAND_NAMES,
    REQUIRED_COMMANDS,
    CommandRefused,
    CompanionError,
    CompanionLink,
)
from sr_mav.mavlink.lockstep_grant import NEAR_MARGIN, level_message
from sr_mav.mavlink.mocap import checked_origin, checked_truth
from sr_mav.mavlink.protocol import (
    APPLET_VERSION_NAME,
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    estimate_from_messages,
    mavlink,
    paired,
    version_text,
)

Handler = Callable[[CompanionLink, object], None]



#: A command sent again may be acknowledged once per copy: the next one of its kind waits this long (s) for
#: those ACKs, so a late one cannot answer it (ODOMETRY's DENIED taken by LOCAL_POSITION_NED's late ACCEPTED)
ECHO_WINDOW_S = 0.5


def awaiting_echoes(c: CompanionLink) -> bool:
    """True while an ACK of a resent command's copy may still come (:data:`ECHO_WINDOW_S`)."""
    now = time.monotonic()
    c.echoes = {cmd: e for cmd, e in c.echoes.items() if e[1] > now}
    return bool(c.echoes)


#: An estimate component beyond this (m, m/s, rad, rad/s) is no estimate of a quadrotor: refused.
ESTIMATE_LIMIT = 1e6


def _from_autopilot(c: CompanionLink, msg) -> bool:
    """True for a message of the autopilot we fly with; another sender's is counted and ignored."""
    if (msg.get_srcSystem(), msg.get_srcComponent()) == c.target:
        return True
    c.foreign_source += 1
    return False


def on_command_ack(c: CompanionLink, msg) -> None:
    """The autopilot's answer to a pending command clears it; an ACK for nothing pending is ignored (not counted)."""
    if not _from_autopilot(c, msg):
        return
    command = v.integer(msg.command, "command", v.UINT16)
    result = v.integer(msg.result, "result", v.UINT8)
    pending = c.pending.pop(command, None)
    sr = command in (CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK)
    if sr and result != mavlink.MAV_RESULT_UNSUPPORTED and _sr_ack(c, pending, result, msg):
        return
    if pending is None:
        count, until = c.echoes.get(command, (0, 0.0))
        if count > 1:
            c.echoes[command] = (count - 1, until)
        else:
            c.echoes.pop(command, None)
        return
    if pending.confirmation > 0 and not sr:  # sent again: the copies' ACKs may still come (ECHO_WINDOW_S)
        c.echoes[command] = (pending.confirmation, time.monotonic() + ECHO_WINDOW_S)
    c.acks += 1
    if result == mavlink.MAV_RESULT_ACCEPTED:
        return
    if sr and result == mavlink.MAV_RESULT_UNSUPPORTED:
        _fly_governor_only(c)
        return
    c.ack_failures += 1
    name = COMMAND_NAMES.get(command, str(command))
    result_name = mavlink.enums["MAV_RESULT"][result].name if result in mavlink.enums["MAV_RESULT"] else result
    if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:  # one line for all of them (companion/process.py)
        msg_id = int(pending.params[0])
        stream = mavlink.mavlink_map[msg_id].msgname if msg_id in mavlink.mavlink_map else str(msg_id)
        c.refused_streams.append(f"{stream} {'off' if pending.params[1] < 0 else 'on'} ({result_name})")
        return
    if command in c.retry_refused:
        c.refused_commands[command] = result_name  # the process tries again (arming before the autopilot is ready)
        return
    said = f"; autopilot: {c.last_refusal_text!r}" if c.last_refusal_text else ""
    c.log(f"{name} refused by the autopilot: {result_name}{said}")
    if command in REQUIRED_COMMANDS:
        raise CommandRefused(name, result_name, said)


def _sr_ack(c: CompanionLink, pending, result: int, msg) -> bool:
    """What an SR ACK says about the cycle's checkpoint; True if nothing more is to be done with the ACK.

    ``result_param2`` is the autopilot's last checkpointed cycle: after a rollback sent while its checkpoint
    was unacknowledged it tells whether the checkpoint was taken (a refused rollback is then expected)."""
    last_cp = v.integer(getattr(msg, "result_param2", 0), "result_param2", v.INT32)
    age = v.integer(getattr(msg, "progress", 0), "progress", v.UINT8)
    if result == mavlink.MAV_RESULT_ACCEPTED or msg.command == CMD_SR_ROLLBACK:
        c.supervisor.align(last_cp, age)  # the MC window began ``age`` ticks after its decision
    if pending is None:  # a late ACK of a retry; an accepted checkpoint of the cycle in doubt settles it
        if msg.command == CMD_SR_CHECKPOINT and result == mavlink.MAV_RESULT_ACCEPTED and last_cp == c.in_doubt:
            c.checkpoint_outcome(last_cp, taken=True)
        return True
    cycle = int(pending.params[1])
    if msg.command == CMD_SR_CHECKPOINT:
        if result != mavlink.MAV_RESULT_ACCEPTED:
            c.refused_cycle = cycle
            c.checkpoint_outcome(cycle, taken=False)
        return False
    if cycle == c.in_doubt:
        c.acks += 1
        c.checkpoint_outcome(cycle, taken=last_cp >= cycle)
        return True
    return False


def _fly_governor_only(c: CompanionLink) -> None:
    """A stock autopilot: the governor still steps the setpoint, without checkpoints or rollbacks."""
    if c.supervisor.sr_commands:
        c.log("the autopilot does not support SR checkpoint/rollback (MAV_CMD_USER_1/2 answered "
              "UNSUPPORTED): running governor-only, no rejuvenation")
        c.supervisor.sr_commands = False


def on_timesync(c: CompanionLink, msg) -> None:
    """The autopilot's answer to our last TIMESYNC (``tc1`` set, our ``ts1`` echoed): one round trip. Only the
    first answer to a request counts (another sender could make up any round trip)."""
    tc1, ts1 = v.integer(msg.tc1, "tc1", v.INT64), v.integer(msg.ts1, "ts1", v.INT64)
    if tc1 != 0 and ts1 > 0 and ts1 == c.timesync_sent:
        c.timesync_sent = None
        c.rtt_ms.append((time.monotonic_ns() - ts1) / 1e6)


def on_statustext(c: CompanionLink, msg) -> None:
    """Printed with ``--verbose``; a warning or worse is kept as the reason a wait that times out names
    (ArduCopter's "PreArm: ..." lines, PX4's "Preflight Fail: ...")."""
    if not _from_autopilot(c, msg):
        return
    text = v.text(msg.text, "text", 50).strip()
    c.last_statustext = text
    if v.integer(msg.severity, "severity", v.UINT8) <= mavlink.MAV_SEVERITY_WARNING:
        c.last_refusal_text = text
    if c.verbose:
        c.log(f"autopilot: {text}")


def on_named_value_int(c: CompanionLink, msg) -> None:
    """``SR_APPLET`` from the autopilot: it runs sr-mav's onboard SR applet (ArduCopter's ``sr_fc.lua``), which
    takes the checkpoints and rollbacks and owns the MC window; the version is said once and summarised."""
    if not c.autopilot_found or (msg.get_srcSystem(), msg.get_srcComponent()) != c.target:
        return
    if v.text(msg.name, "name", 10) != APPLET_VERSION_NAME:
        return
    code = v.integer(msg.value, "value", (0, 999_999))
    version = version_text(code)
    if c.applet_version is None:
        c.log(f"the autopilot runs the sr_fc applet {version}: full SR, its checkpoints, rollbacks and MC windows "
              "onboard")
    c.applet_version = version


def on_autopilot_heartbeat(c: CompanionLink, msg) -> None:
    """Armed state and flight mode; once the mission flies, a disarm or a mode change ends the companion
    (the autopilot took the vehicle back: a failsafe, a pilot, a GCS), with the autopilot's last word."""
    if not c.autopilot_found or (msg.get_srcSystem(), msg.get_srcComponent()) != c.target:
        return  # before the target is known, or another sender's (counted by the flight handlers)
    armed = bool(v.integer(msg.base_mode, "base_mode", v.UINT8) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    custom_mode = v.integer(msg.custom_mode, "custom_mode", v.UINT32)
    c.armed, c.custom_mode = armed, custom_mode
    profile = c.flight_mode
    if profile is None:
        return
    said = f" (autopilot: {c.last_statustext!r})" if c.last_statustext else ""
    if not armed:
        raise CompanionError(f"the autopilot disarmed during the mission{said}")
    if profile.main_mode_of(custom_mode) != profile.main_mode:
        raise CompanionError(f"the autopilot left {profile.mode} during the mission (custom mode {custom_mode}){said}")


def on_sys_status(c: CompanionLink, msg) -> None:
    if c.autopilot_found and (msg.get_srcSystem(), msg.get_srcComponent()) == c.target:
        health = v.integer(msg.onboard_control_sensors_health, "onboard_control_sensors_health", v.UINT32)
        c.prearm_ok = bool(health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)


def on_position(c: CompanionLink, msg) -> None:
    """The latest position and velocity in every phase (the waits before the mission read them)."""
    if not c.autopilot_found or (msg.get_srcSystem(), msg.get_srcComponent()) != c.target:
        return
    values = [v.finite(getattr(msg, name), name, -ESTIMATE_LIMIT, ESTIMATE_LIMIT)
              for name in ("x", "y", "z", "vx", "vy", "vz")]
    c.position_ned, c.velocity_ned = np.array(values[:3]), np.array(values[3:])
    _advance_clock(c, v.integer(msg.time_boot_ms, "time_boot_ms", v.UINT32))


def _advance_clock(c: CompanionLink, t_ms: int) -> None:
    """The autopilot's clock moves forward only, and by at most :data:`MAX_TIME_JUMP_MS` at a time
    (:class:`~.clock_guard.ClockGuard`)."""
    if t_ms >= c.autopilot_ms and c.autopilot_clock.admits(c.autopilot_ms, t_ms):
        c.autopilot_ms = t_ms


def on_heartbeat(c: CompanionLink, msg) -> None:
    """The first heartbeat of an autopilot (not of a ground station or another companion) is our target."""
    if c.autopilot_found or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
        return
    c.target = (msg.get_srcSystem(), msg.get_srcComponent())
    c.autopilot_found = True
    address = getattr(msg, "source_address", None)
    if address is not None and hasattr(c.link, "bind_peer"):
        c.link.bind_peer(address)  # from now on the companion hears and answers this autopilot only
    where = f" at {address[0]}:{address[1]}" if address is not None else ""
    c.log(f"autopilot system {c.target[0]} component {c.target[1]} on {c.link.url}{where}")


def on_local_position_ned(c: CompanionLink, msg) -> None:
    if _from_autopilot(c, msg):
        c.lpos = msg


def on_attitude(c: CompanionLink, msg) -> None:
    """With the LOCAL_POSITION_NED of the same ``time_boot_ms``, the tick's estimate is complete."""
    if not _from_autopilot(c, msg):
        return
    t_ms = v.integer(msg.time_boot_ms, "time_boot_ms", v.UINT32)
    if c.lpos is not None and paired(c.lpos.time_boot_ms, t_ms, c.pair_tolerance_ms):
        on_estimate(c, c.lpos, msg)


def checked_estimate(lpos, att):
    """x_hat of the two messages, every component finite and within :data:`ESTIMATE_LIMIT` (else Refused)."""
    fields = ("x", "y", "z", "vx", "vy", "vz"), ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
    for msg, names in zip((lpos, att), fields):
        for name in names:
            v.finite(getattr(msg, name), name, -ESTIMATE_LIMIT, ESTIMATE_LIMIT)
    return estimate_from_messages(lpos, att)


def on_estimate(c: CompanionLink, lpos, att) -> None:
    """One supervisor update on the autopilot's tick: its SR commands, then the setpoint that answers the tick.
    An estimate that is not finite or out of range is refused before the supervisor sees it (the tick is
    not answered: the FC re-sends it, or the failsafe holds the last clean setpoint)."""
    t_ms = att.time_boot_ms
    if t_ms == c.last_t_ms:
        answer_again(c, t_ms)  # a repeat: our answer may have been lost, answer again
        return
    if t_ms < c.last_t_ms:
        return  # stale telemetry
    if not c.estimate_clock.admits(c.last_t_ms, t_ms):
        raise v.Refused(v.OUT_OF_RANGE, "time_boot_ms", t_ms)  # counted by dispatch, the tick not answered
    estimate = checked_estimate(lpos, att)
    estimate[:3] -= c.origin_ned  # mission coordinates (``--origin``)
    c.last_t_ms = t_ms
    c.fc_tick = t_ms // c.dt_ms
    sup = c.supervisor
    if c.grant_ticks:
        sup.skip_to(min(c.fc_tick - 1, c.granted_through))  # the ticks of our grants we did not see
    # past our grant, or near enough that the FC may have stopped (a quiet grant shows us only those ticks)
    fc_waits = c.fc_tick > c.granted_through or (
        c.answer_level is not None and sup.near_exit(estimate, c.answer_level * (1 + 2 * NEAR_MARGIN)))
    if c.in_doubt is None or sup.decision_input(c.fc_tick, estimate) is None:
        cycles = len(sup.alphas)
        for cmd in sup.update(c.fc_tick, estimate):  # (no step while the last checkpoint's fate is unknown)
            c.send_sr(cmd)
            fc_waits = True
        if not sup.sr_commands and len(sup.alphas) > cycles:
            c.record_step()  # governor-only: the step has no command, the log still gets it
    if not c.grant_ticks:
        c.send_setpoint(t_ms)
        c.latency_ms.append((time.monotonic() - c.received_at) * 1000)
    elif fc_waits:  # (else a tick of our last grant: the FC is not waiting for an answer)
        limit = max(0, min(c.grant_ticks, sup.start_tick + c.max_ticks - 1 - c.fc_tick))
        if c.in_doubt is not None:
            c.granted_through, c.answer_level = c.fc_tick, None
        elif c.grant_levels:
            c.granted_through, c.answer_level = sup.grant(c.fc_tick, limit)
        else:  # plain grants (docs/protocol.md, item 4)
            c.granted_through, c.answer_level = sup.quiet_through(c.fc_tick, limit), None
        c.answer_ms = c.granted_through * c.dt_ms
        _send_answer(c)
        c.latency_ms.append((time.monotonic() - c.received_at) * 1000)
    if sup.start_tick is not None and c.fc_tick - sup.start_tick >= c.max_ticks and not c.time_limit_reached:
        c.log("mission time limit reached")
        c.time_limit_reached = True


def _send_answer(c: CompanionLink, t_ms: int | None = None) -> None:
    """Our setpoint stamped with the last tick we grant; a grant that ends near the setpoint, or is quiet, has
    its level in front of it, in the same datagram (docs/protocol.md, item 5). ``t_ms``: a one-tick answer."""
    if t_ms is None and (c.answer_level is not None or c.quiet_grants):
        level = 0.0 if c.answer_level is None else c.answer_level * (1 + NEAR_MARGIN)
        c.link.queue(level_message(c.last_t_ms, level, c.supervisor.design.p, c.quiet_grants))
    c.send_setpoint(c.answer_ms if t_ms is None else t_ms)


def answer_again(c: CompanionLink, t_ms: int) -> None:
    """The autopilot re-sent the tick we answered: the SR commands of that tick still unacknowledged, then
    the answer, as the first time (the FC takes a command it has already carried out as a retry)."""
    c.answer_repeats += 1
    for p in c.pending.values():
        if p.command in (CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK) and p.sent_tick == c.fc_tick:
            c.link.queue(mavlink.MAVLink_command_long_message(*c.target, p.command, p.confirmation, *p.params))
            c.checkpoint_queued |= p.command == CMD_SR_CHECKPOINT
    _send_answer(c, None if c.grant_ticks and c.answer_ms >= t_ms else t_ms)


def on_autopilot_clock(c: CompanionLink, msg) -> None:
    """Before the mission loop's estimates, ATTITUDE's ``time_boot_ms`` still moves the FC tick that command
    retries count on: an ACK lost while arming is retried 10 autopilot ticks later, not after 0.5 s of wall
    time (150 ticks at speed-up 3: the FC's companion failsafe fires at 100)."""
    if not c.autopilot_found or (msg.get_srcSystem(), msg.get_srcComponent()) != c.target:
        return  # not our autopilot (counted by the flight handlers)
    t_ms = v.integer(msg.time_boot_ms, "time_boot_ms", v.UINT32)
    _advance_clock(c, t_ms)
    if c.last_t_ms >= 0:
        return  # the estimates own the FC tick now
    tick = t_ms // c.dt_ms
    if c.fc_tick == 0 or 0 <= tick - c.fc_tick <= MAX_TIME_JUMP_MS // c.dt_ms:
        c.fc_tick = max(c.fc_tick, tick)


def on_gps_global_origin(c: CompanionLink, msg) -> None:
    """The EKF's origin: the frame the mocap feed's poses are in (as LOCAL_POSITION_NED and the log's truth)."""
    if c.mocap is not None and _from_autopilot(c, msg) and c.mocap.origin is None:
        c.mocap.set_origin(*checked_origin(msg))


def on_hil_state_quaternion(c: CompanionLink, msg) -> None:
    """PX4 SIH's simulated vehicle: with ``--mocap``, the pose the mocap feed sends back, ``latency_ms`` later."""
    if c.mocap is not None and _from_autopilot(c, msg) and c.autopilot_ms >= 0:
        c.mocap.truth(c.autopilot_ms, *checked_truth(msg))


STATE_HANDLERS: dict[str, Handler] = {
    "HEARTBEAT": on_autopilot_heartbeat,
    "SYS_STATUS": on_sys_status,
    "LOCAL_POSITION_NED": on_position,
    "ATTITUDE": on_autopilot_clock,
}
"""What the autopilot says about itself; each keeps only the latest value, so the batch that carried the first
heartbeat can be handled again once the target is known (its estimate and health came before the heartbeat)."""
MESSAGE_HANDLERS: dict[str, Handler] = {
    "COMMAND_ACK": on_command_ack,
    "TIMESYNC": on_timesync,
    "STATUSTEXT": on_statustext,
    "NAMED_VALUE_INT": on_named_value_int,
    "GPS_GLOBAL_ORIGIN": on_gps_global_origin,
    "HIL_STATE_QUATERNION": on_hil_state_quaternion,
    **STATE_HANDLERS,
}
CONNECT_HANDLERS: dict[str, Handler] = {"HEARTBEAT": on_heartbeat}
FLIGHT_HANDLERS: dict[str, Handler] = {
    "LOCAL_POSITION_NED": on_local_position_ned,
    "ATTITUDE": on_attitude,
}


def dispatch(c: CompanionLink, msgs: list, handlers: dict[str, Handler]) -> None:
    """Each message, in arrival order, to its handler in ``handlers``; the types not in it are skipped."""
    for msg in msgs:
        handler = handlers.get(msg.get_type())
        if handler is not None:
            try:
                handler(c, msg)
            except v.Refused as refusal:
                c.refusals[refusal.reason] = n = c.refusals.get(refusal.reason, 0) + 1
                if n in (1, 10, 100) or n % 1000 == 0:
                    c.log(f"refused {msg.get_type()} {refusal.text} ({n} {refusal.reason} so far)")
