"""The companion's message handlers and sends without a socket: real pymavlink messages in, datagrams in memory."""

from __future__ import annotations

import numpy as np
import pytest

from sr_mav.mavlink.autopilot_profiles import PROFILES
from sr_mav.mavlink.companion_handlers import (
    CONNECT_HANDLERS,
    FLIGHT_HANDLERS,
    MESSAGE_HANDLERS,
    awaiting_echoes,
    dispatch,
    on_attitude,
    on_autopilot_clock,
    on_autopilot_heartbeat,
    on_command_ack,
    on_heartbeat,
    on_local_position_ned,
    on_position,
    on_statustext,
    on_sys_status,
    on_timesync,
)
from sr_mav.mavlink.companion_link import CompanionError, CompanionLink
from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    CP_ALPHA_NAME,
    SR_PROTOCOL_TAG,
    SR_PROTOCOL_VERSION,
    mavlink,
)
from sr_mav.sr.governors import make_governor
from sr_mav.sr.state_machine import SRMode
from sr_mav.sr.supervisor import SRCommand, Supervisor

DT_MS = 10


class MemoryLink:
    """Stands in for :class:`~sr_mav.mavlink.link.MavLink`: every datagram that would have gone out, as the
    autopilot would decode its messages."""

    url = "memory"
    bad_frames = 0

    def __init__(self):
        self.datagrams: list[list] = []
        self._queued: list = []
        self._mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)

    def queue(self, msg) -> None:
        self._queued.append(mavlink.MAVLink(None).decode(bytearray(msg.pack(self._mav))))

    def flush(self) -> None:
        if self._queued:
            self.datagrams.append(self._queued)
            self._queued = []

    def send(self, msg) -> None:
        self.queue(msg)
        self.flush()

    def sent(self) -> list:
        return [msg for datagram in self.datagrams for msg in datagram]


class ListRecorder:
    """Stands in for the companion's flight log: the JSON records it was given."""

    def __init__(self):
        self.records: list[tuple[str, str, dict]] = []

    def json(self, topic: str, schema: str, data: dict) -> None:
        self.records.append((topic, schema, data))


def received(msg, system: int = 1, component: int = 1):
    """``msg`` as the companion's parser hands it over: packed by the sender's endpoint, decoded again."""
    sender = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(sender)))


def ack(command: int, result: int = mavlink.MAV_RESULT_ACCEPTED, last_checkpoint: int = 0, age: int = 0):
    """An autopilot's COMMAND_ACK; an SR one names the last checkpointed cycle in ``result_param2`` and the
    ticks from its decision to the FC taking it in ``progress``."""
    return received(mavlink.MAVLink_command_ack_message(command, result, age, last_checkpoint))


def local_position(t_ms: int, x: float = 1.0, y: float = 1.0, z: float = 1.0):
    return received(mavlink.MAVLink_local_position_ned_message(t_ms, x, y, z, 0.1, 0.2, 0.3))


def attitude(t_ms: int):
    return received(mavlink.MAVLink_attitude_message(t_ms, 0.01, 0.02, 0.03, 0.4, 0.5, 0.6))


@pytest.fixture
def lines() -> list[str]:
    """What the companion printed for the user."""
    return []


@pytest.fixture
def companion(design, lines) -> CompanionLink:
    supervisor = Supervisor(design, make_governor("baseline"))
    return CompanionLink(MemoryLink(), supervisor, DT_MS, max_ticks=100_000, log=lines.append)


# --- COMMAND_ACK ---------------------------------------------------------------------------------
def test_an_ack_for_a_pending_command_clears_it(companion, lines):
    companion.arm()
    (sent,) = companion.link.sent()
    assert sent.get_type() == "COMMAND_LONG" and sent.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert [sent.param1, sent.param7, sent.confirmation] == [1.0, 0.0, 0]
    assert set(companion.pending) == {mavlink.MAV_CMD_COMPONENT_ARM_DISARM}
    on_command_ack(companion, ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM))
    assert companion.pending == {} and companion.acks == 1 and companion.ack_failures == 0 and lines == []


def test_an_ack_for_nothing_pending_is_ignored(companion, lines):
    on_command_ack(companion, ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_DENIED))
    companion.arm()
    on_command_ack(companion, ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM))
    on_command_ack(companion, ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM))  # a duplicate
    assert companion.acks == 1 and companion.ack_failures == 0 and lines == []


def test_unsupported_sr_commands_leave_the_governor_flying_alone(companion, lines):
    companion.fc_tick, companion.last_t_ms = 12, 120  # the tick whose estimate decided them
    companion.send_sr(SRCommand("rollback", 3, 12))
    companion.send_sr(SRCommand("checkpoint", 4, 12, companion.supervisor.setpoint, 0.1))
    on_command_ack(companion, ack(CMD_SR_ROLLBACK, mavlink.MAV_RESULT_UNSUPPORTED))
    assert companion.supervisor.sr_commands is False
    on_command_ack(companion, ack(CMD_SR_CHECKPOINT, mavlink.MAV_RESULT_UNSUPPORTED))
    assert companion.acks == 2 and companion.ack_failures == 0 and companion.pending == {}
    assert len(lines) == 1 and "governor-only" in lines[0]  # said once


def test_a_refused_sr_command_is_a_failure_not_the_end(companion, lines):
    companion.send_sr(SRCommand("rollback", 3, 12))
    on_command_ack(companion, ack(CMD_SR_ROLLBACK, mavlink.MAV_RESULT_DENIED))
    assert companion.supervisor.sr_commands is True and companion.ack_failures == 1 and companion.acks == 1
    assert lines == ["rollback refused by the autopilot: MAV_RESULT_DENIED"]


@pytest.mark.parametrize("command, name", [(mavlink.MAV_CMD_DO_SET_MODE, "set mode"),
                                           (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, "arm")])
def test_a_refused_mode_or_arming_ends_the_companion(companion, lines, command, name):
    companion.command(command, [1])
    with pytest.raises(CompanionError, match=f"{name} refused by the autopilot \\(MAV_RESULT_FAILED\\)"):
        on_command_ack(companion, ack(command, mavlink.MAV_RESULT_FAILED))
    assert companion.ack_failures == 1 and lines == [f"{name} refused by the autopilot: MAV_RESULT_FAILED"]


# --- retries ---------------------------------------------------------------------------------------
def test_a_late_ack_gets_three_resends_then_a_failure(companion, lines):
    companion.request_stream(mavlink.MAVLINK_MSG_ID_ATTITUDE, 0)
    companion.check_timeouts()  # not due yet
    assert len(companion.link.sent()) == 1 and companion.ack_retries == 0
    for tries in (1, 2, 3):
        companion.fc_tick += 10  # ten autopilot ticks without an answer
        companion.check_timeouts()
        assert companion.link.sent()[-1].confirmation == tries and companion.ack_retries == tries
    companion.pending[mavlink.MAV_CMD_SET_MESSAGE_INTERVAL].sent_wall -= 0.5  # or half a second
    companion.check_timeouts()
    assert len(companion.link.sent()) == 4 and companion.pending == {} and companion.ack_failures == 1
    assert lines == ["no ACK for set message interval after 4 tries"]


def test_a_command_the_flight_needs_is_sent_until_acknowledged(companion, lines):
    """Giving up on an arm whose ACKs were lost would fly on as if armed (the take-off then DENIED)."""
    companion.arm()
    for tries in range(1, 9):
        companion.fc_tick += 10
        companion.check_timeouts()
        assert companion.link.sent()[-1].confirmation == tries
    assert set(companion.pending) == {mavlink.MAV_CMD_COMPONENT_ARM_DISARM} and companion.ack_failures == 0
    on_command_ack(companion, ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM))
    assert companion.pending == {} and lines == []


def test_the_late_acks_of_a_resent_command_are_awaited_before_the_next_of_its_kind(companion, lines):
    """Every copy of a SET_MESSAGE_INTERVAL may be acknowledged: a late ACCEPTED of one stream answering the
    next request hid ArduCopter's DENIED of ODOMETRY (a CI run at SPEEDUP 10, where 10 ticks are 10 ms)."""
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    companion.request_stream(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0)
    assert not awaiting_echoes(companion)
    companion.fc_tick += 10
    companion.check_timeouts()  # one copy
    on_command_ack(companion, ack(interval))
    assert companion.pending == {} and awaiting_echoes(companion)  # the copy's ACK may still come
    on_command_ack(companion, ack(interval))  # it came
    assert not awaiting_echoes(companion)
    companion.request_stream(mavlink.MAVLINK_MSG_ID_ODOMETRY, -1)
    on_command_ack(companion, ack(interval, mavlink.MAV_RESULT_DENIED))
    assert companion.refused_streams == ["ODOMETRY off (MAV_RESULT_DENIED)"] and lines == []


def test_a_lost_copy_ack_is_awaited_only_for_the_echo_window(companion, monkeypatch):
    import sr_mav.mavlink.companion_handlers as handlers

    companion.arm()
    companion.fc_tick += 10
    companion.check_timeouts()
    on_command_ack(companion, ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM))
    assert awaiting_echoes(companion)
    later = handlers.time.monotonic() + handlers.ECHO_WINDOW_S + 0.01
    monkeypatch.setattr(handlers.time, "monotonic", lambda: later)
    assert not awaiting_echoes(companion) and companion.echoes == {}


# --- the estimate ----------------------------------------------------------------------------------
@pytest.fixture
def updates(companion, monkeypatch) -> list[tuple[int, np.ndarray]]:
    """The supervisor's updates (tick, estimate), which answer no commands."""
    calls: list[tuple[int, np.ndarray]] = []
    monkeypatch.setattr(companion.supervisor, "update", lambda tick, estimate: calls.append((tick, estimate)) or [])
    return calls


def test_the_estimate_needs_position_and_attitude_of_one_tick(companion, updates):
    on_attitude(companion, attitude(120))  # no position yet
    on_local_position_ned(companion, local_position(110))
    on_attitude(companion, attitude(120))  # another tick's position
    assert updates == [] and companion.link.sent() == []
    dispatch(companion, [local_position(120, 2.0, 3.0, -4.0), attitude(120)], FLIGHT_HANDLERS)
    ((tick, estimate),) = updates
    lpos, att = local_position(120, 2.0, 3.0, -4.0), attitude(120)
    assert tick == 12 == companion.fc_tick and companion.last_t_ms == 120
    assert estimate.tolist() == [lpos.x, lpos.y, lpos.z, lpos.vx, lpos.vy, lpos.vz,
                                 att.roll, att.pitch, att.yaw, att.rollspeed, att.pitchspeed, att.yawspeed]
    (setpoint,) = companion.link.sent()
    assert setpoint.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and setpoint.time_boot_ms == 120
    assert len(companion.latency_ms) == 1


def test_a_repeated_tick_is_answered_again_and_a_stale_one_not_at_all(companion, updates):
    dispatch(companion, [local_position(120), attitude(120)], FLIGHT_HANDLERS)
    dispatch(companion, [local_position(120), attitude(120)], FLIGHT_HANDLERS)
    assert len(updates) == 1 and [m.time_boot_ms for m in companion.link.sent()] == [120, 120]
    dispatch(companion, [local_position(110), attitude(110)], FLIGHT_HANDLERS)
    assert len(updates) == 1 and len(companion.link.sent()) == 2


def test_the_time_limit_counts_from_the_first_estimate(design, lines):
    companion = CompanionLink(MemoryLink(), Supervisor(design, make_governor("baseline")), DT_MS, max_ticks=3,
                              log=lines.append)
    for t_ms in (100, 110, 120):
        dispatch(companion, [local_position(t_ms), attitude(t_ms)], FLIGHT_HANDLERS)
    assert not companion.time_limit_reached and companion.supervisor.start_tick == 10
    dispatch(companion, [local_position(130), attitude(130)], FLIGHT_HANDLERS)
    assert companion.time_limit_reached and lines == ["mission time limit reached"]


# --- SR commands on the wire -----------------------------------------------------------------------
def test_a_checkpoint_and_its_alpha_go_ahead_of_the_setpoint_in_one_datagram(companion):
    companion.recorder = ListRecorder()
    companion.fc_tick, companion.last_t_ms = 12, 120
    setpoint = np.arange(12, dtype=float)
    companion.send_sr(SRCommand("checkpoint", 5, 12, setpoint, 0.25))
    assert companion.link.datagrams == []  # queued for the setpoint's datagram
    companion.send_setpoint(120)
    ((checkpoint, alpha, target),) = companion.link.datagrams
    assert checkpoint.command == CMD_SR_CHECKPOINT and checkpoint.confirmation == 0
    assert [checkpoint.param1, checkpoint.param2, checkpoint.param3, checkpoint.param4, checkpoint.param5,
            checkpoint.param6, checkpoint.param7] == [SR_PROTOCOL_TAG, 5, 12, 8.0, 0.0, 1.0, 2.0]  # p3: decided at 12
    assert (alpha.get_type(), alpha.name, alpha.value, alpha.time_boot_ms) == ("NAMED_VALUE_FLOAT",
                                                                              CP_ALPHA_NAME.decode(), 0.25, 120)
    assert target.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert companion.recorder.records == [("/companion/sr_commands", "sr_mav.SRCommand",
                                           {"fc_tick": 12, "kind": "checkpoint", "cycle": 5,
                                            "setpoint": [0.0, 1.0, 2.0], "alpha": 0.25})]
    assert set(companion.pending) == {CMD_SR_CHECKPOINT}


def test_a_rollback_carries_tag_cycle_and_version(companion):
    companion.send_sr(SRCommand("rollback", 7, 12))
    companion.link.flush()
    ((rollback,),) = companion.link.datagrams
    assert rollback.command == CMD_SR_ROLLBACK
    assert [rollback.param1, rollback.param2, rollback.param3, rollback.param4] == [SR_PROTOCOL_TAG, 7,
                                                                                    SR_PROTOCOL_VERSION, 0.0]


def test_a_lost_arming_ack_is_retried_on_the_autopilots_clock_before_the_mission(companion):
    companion.autopilot_found, companion.target = True, (1, 1)
    companion.arm()
    on_autopilot_clock(companion, attitude(90))
    companion.check_timeouts()
    assert companion.ack_retries == 0 and companion.fc_tick == 9
    on_autopilot_clock(companion, attitude(100))  # 10 ticks after the arm went out (wall time: none)
    companion.check_timeouts()
    assert companion.ack_retries == 1 and companion.link.sent()[-1].confirmation == 1
    on_autopilot_clock(companion, attitude(4_000_000_000))  # an implausible jump moves nothing
    assert companion.fc_tick == 10


# --- a checkpoint whose ACK was lost ------------------------------------------------------------------
def _checkpoint_unacked(companion, cycle: int = 5):
    """A realtime companion sent cycle's checkpoint (setpoint 0, 1, 2) and heard nothing back before its rollback."""
    companion.hold_unacked = True
    companion.fc_tick, companion.last_t_ms = 10, 100
    before = companion.supervisor.setpoint.copy()
    companion.send_setpoint(100)  # streamed, no checkpoint waiting: this is the setpoint the FC holds
    companion.supervisor.setpoint = new = np.arange(12, dtype=float)
    companion.send_sr(SRCommand("checkpoint", cycle, 10, new, 0.25))
    companion.send_setpoint(110)
    companion.fc_tick = 30
    companion.send_sr(SRCommand("rollback", cycle, 30))
    companion.link.flush()
    assert companion.in_doubt == cycle and set(companion.pending) == {CMD_SR_ROLLBACK}
    return before, new


@pytest.mark.parametrize("taken", [True, False])
def test_the_rollback_ack_settles_a_checkpoint_whose_ack_was_lost(companion, lines, taken):
    before, new = _checkpoint_unacked(companion)
    sent = len(companion.link.datagrams)
    companion.send_setpoint(120)  # in doubt: neither the old setpoint nor the new one goes out
    assert len(companion.link.datagrams) == sent
    result = mavlink.MAV_RESULT_ACCEPTED if taken else mavlink.MAV_RESULT_DENIED  # DENIED: no such checkpoint
    on_command_ack(companion, ack(CMD_SR_ROLLBACK, result, last_checkpoint=5 if taken else 4))
    assert companion.in_doubt is None and companion.pending == {} and lines == []  # no failure: expected
    assert (companion.checkpoint_acks_lost, companion.lost_cycles) == ((1, 0) if taken else (0, 1))
    assert np.array_equal(companion.supervisor.setpoint, new if taken else before)
    companion.send_setpoint(130)
    assert companion.link.datagrams[-1][-1].x == (0.0 if taken else before[0])


@pytest.mark.parametrize("when", ["in MC", "after the rollback"])
def test_a_checkpoint_taken_late_moves_the_timeline_with_the_fc(companion, when):
    """The FC took the checkpoint 3 ticks after its decision: the rollback and T_est follow its clock."""
    sup, n = companion.supervisor, companion.supervisor.design.ticks
    sup.machine.cycle, sup.start_tick = 4, 0
    sup.machine._enter(SRMode.MC, 100)
    if when == "after the rollback":
        sup.machine._enter(SRMode.SC, 100 + n.n_mc + n.n_rb)
    on_command_ack(companion, ack(CMD_SR_ROLLBACK if when != "in MC" else CMD_SR_CHECKPOINT,
                                  last_checkpoint=4, age=3))
    on_command_ack(companion, ack(CMD_SR_CHECKPOINT, last_checkpoint=4, age=3))  # a second ACK: once per cycle
    start = 100 + 3 + (0 if when == "in MC" else n.n_mc + n.n_rb)
    assert sup.machine.mode_start_tick == start
    on_command_ack(companion, ack(CMD_SR_CHECKPOINT, last_checkpoint=3, age=5))  # an older cycle's: ignored
    assert sup.machine.mode_start_tick == start


def test_a_late_checkpoint_ack_settles_it_too(companion):
    _, new = _checkpoint_unacked(companion)
    on_command_ack(companion, ack(CMD_SR_CHECKPOINT, mavlink.MAV_RESULT_ACCEPTED, last_checkpoint=5))
    assert companion.in_doubt is None and companion.checkpoint_acks_lost == 1
    assert np.array_equal(companion.supervisor.setpoint, new)


def test_a_refused_checkpoint_steps_back_and_sends_no_rollback(companion, lines):
    companion.hold_unacked = True
    companion.fc_tick, companion.last_t_ms = 10, 100
    before = companion.supervisor.setpoint.copy()
    companion.send_setpoint(100)
    companion.supervisor.setpoint = np.arange(12, dtype=float)
    companion.send_sr(SRCommand("checkpoint", 5, 10, companion.supervisor.setpoint, 0.25))
    companion.send_setpoint(110)
    on_command_ack(companion, ack(CMD_SR_CHECKPOINT, mavlink.MAV_RESULT_DENIED, last_checkpoint=4))  # too late
    assert companion.lost_cycles == 1 and np.array_equal(companion.supervisor.setpoint, before)
    assert lines == ["checkpoint refused by the autopilot: MAV_RESULT_DENIED"]
    companion.send_sr(SRCommand("rollback", 5, 30))
    assert companion.pending == {}  # nothing to roll back


# --- the other messages ----------------------------------------------------------------------------
def test_only_an_answered_timesync_is_a_round_trip(companion):
    on_timesync(companion, received(mavlink.MAVLink_timesync_message(0, 12345)))  # the autopilot asks
    assert companion.rtt_ms == []
    companion.keepalive()
    ours = companion.link.sent()[0]
    on_timesync(companion, received(mavlink.MAVLink_timesync_message(987, ours.ts1)))
    assert len(companion.rtt_ms) == 1 and companion.rtt_ms[0] >= 0


def test_statustext_is_shown_only_when_verbose(companion, lines):
    text = received(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, b"EKF ok"))
    on_statustext(companion, text)
    companion.verbose = True
    on_statustext(companion, text)
    assert lines == ["autopilot: EKF ok"]


def test_the_first_autopilot_heartbeat_picks_the_target(companion, lines):
    def heartbeat(autopilot: int, system: int, component: int):
        return received(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, autopilot, 0, 0,
                                                          mavlink.MAV_STATE_ACTIVE, 3), system, component)

    dispatch(companion, [heartbeat(mavlink.MAV_AUTOPILOT_INVALID, 255, 190)], CONNECT_HANDLERS)  # a GCS
    assert not companion.autopilot_found
    on_heartbeat(companion, heartbeat(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 7, 1))
    on_heartbeat(companion, heartbeat(mavlink.MAV_AUTOPILOT_PX4, 8, 1))
    assert companion.autopilot_found and companion.target == (7, 1)
    assert lines == ["autopilot system 7 component 1 on memory"]


def test_the_autopilots_sr_applet_is_heard_once_and_only_from_it(companion, lines):
    """SR_APPLET names the onboard applet's version (docs/autopilots.md): from our autopilot only, said once,
    in the summary; another name, another sender or a value out of range changes nothing."""
    companion.autopilot_found, companion.target = True, (1, 1)

    def named(name: bytes, value, source=(1, 1)):
        msg = mavlink.MAVLink_named_value_int_message(10, name, 0)
        msg.value = value
        msg._header = mavlink.MAVLink_header(msg.get_msgId(), srcSystem=source[0], srcComponent=source[1])
        return msg

    dispatch(companion, [named(b"SR_APPLET", 10203, (1, 191)), named(b"SR_EVENT", 1), named(b"SR_APPLET", -1),
                         named(b"SR_APPLET", float("nan")), named(b"SR_APPLET", 10**7)], MESSAGE_HANDLERS)
    assert companion.applet_version is None and companion.summary()["sr_applet"] is None
    assert sum(companion.refusals.values()) == 3
    dispatch(companion, [named(b"SR_APPLET", 10203)] * 3, MESSAGE_HANDLERS)
    assert companion.summary()["sr_applet"] == "1.2.3"
    assert [line for line in lines if "sr_fc applet" in line] == [
        "the autopilot runs the sr_fc applet 1.2.3: full SR, its checkpoints, rollbacks and MC windows onboard"]


def test_each_phase_handles_its_own_messages():
    # ATTITUDE: the clock; HEARTBEAT, SYS_STATUS, LOCAL_POSITION_NED: the autopilot's state before the mission;
    # GPS_GLOBAL_ORIGIN, HIL_STATE_QUATERNION: the mocap feed's frame and truth (--mocap)
    assert set(MESSAGE_HANDLERS) == {"COMMAND_ACK", "TIMESYNC", "STATUSTEXT", "ATTITUDE", "HEARTBEAT", "SYS_STATUS",
                                     "LOCAL_POSITION_NED", "NAMED_VALUE_INT", "GPS_GLOBAL_ORIGIN",
                                     "HIL_STATE_QUATERNION"}
    assert set(CONNECT_HANDLERS) == {"HEARTBEAT"}
    assert set(FLIGHT_HANDLERS) == {"LOCAL_POSITION_NED", "ATTITUDE"}


# --- set-up commands -------------------------------------------------------------------------------
def test_streams_mode_and_arming(companion):
    companion.request_stream(mavlink.MAVLINK_MSG_ID_ATTITUDE, 0)
    companion.request_stream(mavlink.MAVLINK_MSG_ID_ODOMETRY, -1)
    companion.set_mode(PROFILES["ardupilot"])
    companion.set_mode(PROFILES["px4"])
    streams = companion.link.sent()[:2]
    assert [(m.param1, m.param2) for m in streams] == [(mavlink.MAVLINK_MSG_ID_ATTITUDE, DT_MS * 1000),
                                                       (mavlink.MAVLINK_MSG_ID_ODOMETRY, -1)]
    guided, offboard = companion.link.sent()[2:]
    assert [guided.param1, guided.param2, guided.param3] == [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 0]
    assert [offboard.param1, offboard.param2, offboard.param3] == [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0]
    assert PROFILES["px4"].setpoints_before_mode_s > 1.0 and PROFILES["ardupilot"].setpoints_before_mode_s == 0


def test_the_mission_report_is_one_datagram_after_the_flight(companion):
    companion.report_mission()  # never started: nothing to report
    assert companion.link.datagrams == []
    dispatch(companion, [local_position(100), attitude(100)], FLIGHT_HANDLERS)
    companion.report_mission()
    report = companion.link.datagrams[-1]
    assert [m.get_type() for m in report] == ["STATUSTEXT"] + ["NAMED_VALUE_INT"] * 5 + ["NAMED_VALUE_FLOAT"]
    assert report[0].text == "governor: baseline"
    assert {m.name: m.value for m in report[1:6]} == {"SR_START": 10, "SR_END": 10, "SR_DONE": 0, "SR_CYCLES": 0,
                                                      "SR_SHIELD": 0}


# --- a real autopilot's state: readiness, mode, arming (docs/autopilots.md) ------------------------------
def autopilot_heartbeat(armed: bool, custom_mode: int, autopilot: int = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return received(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, autopilot, base, custom_mode,
                                                      mavlink.MAV_STATE_ACTIVE, 3))


def test_before_the_mission_a_heartbeat_is_state_in_flight_a_disarm_ends_the_companion(companion):
    on_autopilot_heartbeat(companion, autopilot_heartbeat(False, 0))
    assert companion.armed is None  # no target yet
    companion.autopilot_found = True
    on_autopilot_heartbeat(companion, autopilot_heartbeat(False, 0))
    assert companion.armed is False and companion.custom_mode == 0
    companion.flight_mode = PROFILES["ardupilot"]
    on_autopilot_heartbeat(companion, autopilot_heartbeat(True, 4))  # armed in GUIDED: all well
    disarming = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, b"Disarming motors")
    on_statustext(companion, received(disarming))
    with pytest.raises(CompanionError, match="disarmed during the mission .autopilot: 'Disarming motors'"):
        on_autopilot_heartbeat(companion, autopilot_heartbeat(False, 4))
    with pytest.raises(CompanionError, match="left GUIDED during the mission .custom mode 9"):
        on_autopilot_heartbeat(companion, autopilot_heartbeat(True, 9))  # LAND: a failsafe took over


def test_px4_modes_are_read_from_the_main_mode_bits(companion):
    companion.autopilot_found, companion.flight_mode = True, PROFILES["px4"]
    on_autopilot_heartbeat(companion, autopilot_heartbeat(True, 6 << 16, mavlink.MAV_AUTOPILOT_PX4))  # OFFBOARD
    with pytest.raises(CompanionError, match="left OFFBOARD"):
        on_autopilot_heartbeat(companion, autopilot_heartbeat(True, (4 << 16) | (3 << 24), mavlink.MAV_AUTOPILOT_PX4))


def test_readiness_comes_from_sys_status_and_the_position(companion):
    companion.autopilot_found = True
    status = mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 0, -1, -1, 0, 0, 0, 0, 0, 0)
    on_sys_status(companion, received(status))
    assert companion.prearm_ok is False
    status.onboard_control_sensors_health = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    on_sys_status(companion, received(status))
    on_position(companion, local_position(2000, 1.0, 2.0, -3.0))
    assert companion.prearm_ok is True and companion.position_ned.tolist() == [1.0, 2.0, -3.0]
    assert companion.autopilot_ms == 2000
    on_sys_status(companion, received(status, system=9))  # another system's health says nothing
    on_position(companion, local_position(9_000_000, 5.0, 5.0, 5.0))  # an implausible clock jump
    assert companion.autopilot_ms == 2000


def test_a_warning_is_kept_as_the_reason_an_info_is_not(companion):
    for severity, text in ((mavlink.MAV_SEVERITY_CRITICAL, b"PreArm: Need Alt Estimate"),
                           (mavlink.MAV_SEVERITY_INFO, b"EKF3 IMU0 initialised")):
        on_statustext(companion, received(mavlink.MAVLink_statustext_message(severity, text)))
    assert companion.last_refusal_text == "PreArm: Need Alt Estimate"
    assert companion.last_statustext == "EKF3 IMU0 initialised"


def test_refused_streams_are_collected_and_arming_can_be_retried(companion, lines):
    companion.request_stream(mavlink.MAVLINK_MSG_ID_ODOMETRY, -1)
    on_command_ack(companion, ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_DENIED))
    assert companion.refused_streams == ["ODOMETRY off (MAV_RESULT_DENIED)"] and lines == []
    companion.retry_refused.add(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    companion.arm()
    on_command_ack(companion, ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_FAILED))  # no raise
    assert companion.refused_commands == {mavlink.MAV_CMD_COMPONENT_ARM_DISARM: "MAV_RESULT_FAILED"}


def test_outside_lockstep_an_attitude_pairs_with_a_slightly_older_position(companion, updates):
    companion.pair_tolerance_ms = 25
    on_local_position_ned(companion, local_position(100))
    on_attitude(companion, attitude(110))  # ArduCopter SITL: the position 10 ms older
    on_attitude(companion, attitude(140))  # 40 ms: too old
    on_local_position_ned(companion, local_position(150))
    on_attitude(companion, attitude(145))  # the position is newer than the attitude: wait for the next
    assert [tick for tick, _ in updates] == [11]


def test_the_origin_shifts_the_estimate_in_and_the_setpoint_out(companion, updates):
    companion.origin_ned = np.array([10.0, -20.0, -30.0])
    dispatch(companion, [local_position(120, 11.0, -19.0, -31.0), attitude(120)], FLIGHT_HANDLERS)
    ((_, estimate),) = updates
    assert estimate[:3].tolist() == [1.0, 1.0, -1.0]  # mission coordinates
    (setpoint,) = companion.link.sent()
    sp = companion.supervisor.setpoint
    assert [setpoint.x, setpoint.y, setpoint.z] == pytest.approx([sp[0] + 10, sp[1] - 20, sp[2] - 30])


def test_a_timeout_after_px4s_accelerometer_bias_complaint_names_the_quirk():
    """PX4 SIH boots about 1 in 25 with an accelerometer bias that never settles: the wait's one line says so."""
    from types import SimpleNamespace

    from companion.phases import AutopilotPhases

    phases = AutopilotPhases()
    phases.autopilot = SimpleNamespace(last_refusal_text="Preflight Fail: High Accelerometer Bias")
    line = phases._reasons(lambda: "1.52 m away")
    assert line.startswith(" (1.52 m away; autopilot: 'Preflight Fail: High Accelerometer Bias'; ")
    assert "restart PX4" in line and "\n" not in line
    phases.autopilot.last_refusal_text = "PreArm: Need Position Estimate"
    assert "restart PX4" not in phases._reasons(None)
