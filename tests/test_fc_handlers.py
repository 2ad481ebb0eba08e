"""The FC's message and command handlers, called without a socket.

Each test builds a :class:`FlightControllerEndpoint` around a real core with two in-memory links, feeds
it real pymavlink messages (packed and decoded, so they carry a sender as on the wire) through
:func:`sr_mav.mavlink.fc_messages.handle`, and looks at what was sent and what changed.
"""

from __future__ import annotations

import math

import pytest

from sr_mav.mavlink.fc_commands import COMMAND_HANDLERS
from sr_mav.mavlink.fc_endpoint import DEFAULT_PERIODS, FlightControllerEndpoint
from sr_mav.mavlink.fc_messages import MESSAGE_HANDLERS, handle
from sr_mav.mavlink.fc_params import make_params
from sr_mav.mavlink.fc_telemetry import TELEMETRY, heartbeat, publish_events
from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    FC_SYSTEM_ID,
    SR_PROTOCOL_TAG,
    TYPE_MASK_POSITION_ONLY,
    mavlink,
)
from sr_mav.sr.fc_core import FlightControllerCore
from sr_mav.sr.wire import COPTER_MODES, GUIDED

GCS_SYSTEM, GCS_COMPONENT = 255, 190
_SENDER = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM, srcComponent=GCS_COMPONENT)


class MemoryLink:
    """Stands in for :class:`sr_mav.mavlink.link.MavLink`: keeps what is sent, in order."""

    def __init__(self, name: str):
        self.name = name
        self.sent: list = []
        self.bad_frames = 0
        self.bad_reasons: dict[str, int] = {}
        self.recorder = None

    def send(self, msg) -> None:
        self.sent.append(msg)

    def queue(self, msg) -> None:
        self.sent.append(msg)

    def flush(self) -> None:
        pass

    def types(self) -> list[str]:
        return [m.get_type() for m in self.sent]

    def only(self, kind: str) -> list:
        return [m for m in self.sent if m.get_type() == kind]


def received(msg):
    """``msg`` as the FC's link would hand it over: packed by a ground station, then decoded."""
    return _SENDER.decode(bytearray(msg.pack(_SENDER)))


@pytest.fixture
def ep(design) -> FlightControllerEndpoint:
    core = FlightControllerCore(design, 0)
    return FlightControllerEndpoint(core, design, make_params(design.config, core, 0, None, 1.0),
                                    MemoryLink("gcs"), MemoryLink("companion"))


def command(ep, cmd: int, *params: float, link=None, target: int = FC_SYSTEM_ID):
    """Send COMMAND_LONG ``cmd`` on ``link`` (the GCS link by default, the companion link for an SR command:
    the only one that may send them during an SR mission); the link's COMMAND_ACK result."""
    link = link or (ep.companion if cmd in (CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK) else ep.gcs)
    p = list(params) + [0.0] * (7 - len(params))
    handle(ep, link, received(mavlink.MAVLink_command_long_message(target, 1, cmd, 0, *p)))
    acks = link.only("COMMAND_ACK")
    return acks[-1].result if acks else None


def arm_in_guided(ep) -> None:
    assert command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert command(ep, mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED) == mavlink.MAV_RESULT_ACCEPTED


def checkpoint(ep, cycle: int, x: float = 1.0, y: float = 1.0, z: float = -1.0, tag: float = SR_PROTOCOL_TAG):
    return command(ep, CMD_SR_CHECKPOINT, tag, cycle, ep.core.tick, 0.0, x, y, z)  # decided now


def through_mc(ep) -> None:
    """Fly the MC window to its last tick: a rollback now is on time (one before is carried out at T_MC)."""
    for _ in range(ep.core.cp_tick + ep.core.design.ticks.n_mc - ep.core.tick):
        ep.core.step()


def test_the_tables_cover_what_the_fc_answers():
    assert set(MESSAGE_HANDLERS) == {"COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED",
                                     "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "MISSION_REQUEST_LIST",
                                     "FILE_TRANSFER_PROTOCOL", "TIMESYNC", "NAMED_VALUE_FLOAT"}
    assert {CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE,
            mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink.MAV_CMD_GET_HOME_POSITION} == set(COMMAND_HANDLERS)


def test_odometry_reset_counter_wraps_as_its_uint8_field_after_255_rollbacks(ep):
    """A long flight rolls back hundreds of times (about 55 per mission): the counter wraps instead of raising."""
    ep.core.fsw.rollbacks = 300
    frame = received(TELEMETRY["ODOMETRY"](ep))
    assert frame.get_type() == "ODOMETRY" and frame.reset_counter == 300 % 256


def test_arm_is_acked_to_the_sender_and_a_disarm_in_flight_needs_force(ep):
    assert command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    ack = ep.gcs.only("COMMAND_ACK")[0]
    assert (ack.command, ack.target_system, ack.target_component) == (mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                                      GCS_SYSTEM, GCS_COMPONENT)
    assert ep.core.armed and ep.companion.sent == []  # the ack goes to the requesting link only
    assert command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED  # idempotent
    assert command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_DENIED  # 1 m up
    assert ep.core.armed and ep.core.events[-1].kind == "refused"
    assert command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == mavlink.MAV_RESULT_ACCEPTED
    assert not ep.core.armed


def test_an_unknown_mode_fails_as_in_arducopter_and_set_mode_gets_no_ack(ep):
    assert command(ep, mavlink.MAV_CMD_DO_SET_MODE, 1, 99) == mavlink.MAV_RESULT_FAILED
    assert ep.core.mode == COPTER_MODES["STABILIZE"]
    handle(ep, ep.gcs, received(mavlink.MAVLink_set_mode_message(FC_SYSTEM_ID, 1, GUIDED)))
    assert ep.core.mode == GUIDED and ep.gcs.only("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_FAILED
    assert len(ep.gcs.only("COMMAND_ACK")) == 1


def test_takeoff_needs_armed_guided_and_a_height_up_to_100_m(ep):
    assert command(ep, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == mavlink.MAV_RESULT_DENIED
    arm_in_guided(ep)
    assert command(ep, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 101) == mavlink.MAV_RESULT_DENIED
    assert command(ep, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, math.nan) == mavlink.MAV_RESULT_DENIED
    assert command(ep, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.core.legit_setpoint[:3].tolist() == [1.0, 1.0, -5.0]


def test_checkpoint_is_refused_when_not_guided(ep):
    assert command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert checkpoint(ep, 1) == mavlink.MAV_RESULT_DENIED
    assert ep.core.sr_mode == "SC" and ep.core.events[-1].detail == "checkpoint refused: not armed in GUIDED"
    assert ep.counters["refused_setpoints"] == 0


def test_checkpoint_and_rollback_of_a_cycle(ep):
    arm_in_guided(ep)
    assert checkpoint(ep, 7, 2.0, 1.0, -1.5) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.core.sr_mode == "MC" and ep.core.legit_setpoint[:3].tolist() == [2.0, 1.0, -1.5]
    assert checkpoint(ep, 7) == mavlink.MAV_RESULT_ACCEPTED  # a retry
    assert command(ep, CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, 6) == mavlink.MAV_RESULT_DENIED
    assert command(ep, CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, 7) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.core.sr_mode == "MC" and ep.core.rollback_due == 7  # early: the FC owns the window
    assert command(ep, CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, 7) == mavlink.MAV_RESULT_ACCEPTED  # a retry of it
    for _ in range(ep.core.design.ticks.n_mc + 1):
        assert ep.core.sr_mode == "MC"
        ep.core.step()
    rollback = [e for e in ep.core.events if e.kind in ("rollback", "protected_timer")]
    assert [(e.kind, e.tick - ep.core.cp_tick) for e in rollback] == [("rollback", ep.core.design.ticks.n_mc)]


def test_a_rollback_for_a_checkpoint_that_never_came_retires_its_cycle(ep):
    arm_in_guided(ep)
    assert command(ep, CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, 0) == mavlink.MAV_RESULT_DENIED  # before any: stale
    assert checkpoint(ep, 1) == mavlink.MAV_RESULT_ACCEPTED
    through_mc(ep)
    assert command(ep, CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, 1) == mavlink.MAV_RESULT_ACCEPTED
    for _ in range(3):
        ep.core.step()
    assert command(ep, CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, 2) == mavlink.MAV_RESULT_DENIED  # cycle 2's CP was lost
    assert checkpoint(ep, 2) == mavlink.MAV_RESULT_DENIED and ep.core.sr_mode == "SC"  # its late copy
    assert checkpoint(ep, 3) == mavlink.MAV_RESULT_ACCEPTED  # the next cycle goes on


def test_a_rollback_on_time_is_carried_out_at_once(ep):
    arm_in_guided(ep)
    assert checkpoint(ep, 7) == mavlink.MAV_RESULT_ACCEPTED
    through_mc(ep)
    assert command(ep, CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, 7) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.core.sr_mode == "RB" and ep.core.events[-1].tick - ep.core.cp_tick == ep.core.design.ticks.n_mc


def test_a_checkpoint_decided_too_long_ago_or_in_the_future_is_denied_and_counted(ep):
    arm_in_guided(ep)
    for _ in range(ep.core.design.ticks.n_cp_max_age + 10):
        ep.core.step()
    age = ep.core.design.ticks.n_cp_max_age
    for decided in (ep.core.tick - age - 1, ep.core.tick + 1):
        assert command(ep, CMD_SR_CHECKPOINT, SR_PROTOCOL_TAG, 1, decided, 0.0, 1, 1, -1) == mavlink.MAV_RESULT_DENIED
        assert ep.core.sr_mode == "SC" and "refused: decided at tick" in ep.core.events[-1].detail
    assert ep.counters["late_checkpoints"] == 2 and ep.core.last_checkpoint_id == -1
    assert command(ep, CMD_SR_CHECKPOINT, SR_PROTOCOL_TAG, 1, ep.core.tick - age, 0.0, 1, 1, -1) == 0  # the bound
    assert ep.core.sr_mode == "MC" and ep.core.events[-1].decided_tick == ep.core.tick - age
    ack = ep.companion.only("COMMAND_ACK")[-1]
    assert ack.result_param2 == 1  # an SR ACK names the last checkpointed cycle


def test_checkpoint_with_a_bad_setpoint_is_denied_counted_and_told(ep):
    arm_in_guided(ep)
    assert checkpoint(ep, 1, x=math.nan) == mavlink.MAV_RESULT_DENIED
    assert ep.counters["refused_setpoints"] == 1 and ep.core.sr_mode == "SC"
    for link in ep.links:
        assert link.only("STATUSTEXT")[-1].text == "checkpoint refused: setpoint has NaN or infinite values"[:50]


def test_sr_commands_without_the_tag_or_switched_off_are_unsupported(ep):
    arm_in_guided(ep)
    assert checkpoint(ep, 1, tag=0.0) == mavlink.MAV_RESULT_UNSUPPORTED
    assert command(ep, CMD_SR_ROLLBACK, 0.0, 1) == mavlink.MAV_RESULT_UNSUPPORTED
    assert ep.counters["unsupported_commands"] == 2
    ep.sr_commands = False
    assert checkpoint(ep, 1) == mavlink.MAV_RESULT_UNSUPPORTED
    assert ep.counters["unsupported_commands"] == 3 and ep.core.sr_mode == "SC"


def test_an_unknown_command_is_unsupported_and_counted(ep):
    assert command(ep, mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500) == mavlink.MAV_RESULT_UNSUPPORTED
    assert ep.counters["unsupported_commands"] == 1


def test_command_int_takes_params_5_to_7_from_x_y_z(ep):
    arm_in_guided(ep)
    msg = mavlink.MAVLink_command_int_message(FC_SYSTEM_ID, 1, mavlink.MAV_FRAME_LOCAL_NED, CMD_SR_CHECKPOINT, 0, 0,
                                              SR_PROTOCOL_TAG, 3, ep.core.tick, 0.0, 2, 1, -1.0)
    handle(ep, ep.gcs, received(msg))
    assert ep.gcs.only("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_ACCEPTED
    assert ep.core.legit_setpoint[:3].tolist() == [2.0, 1.0, -1.0]


def test_a_message_for_another_system_is_counted_not_followed(ep):
    assert command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=42) is None
    assert not ep.core.armed and ep.counters["foreign_target"] == 1
    assert command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=0) == mavlink.MAV_RESULT_ACCEPTED


def test_set_message_interval_changes_only_the_requesting_links_period(ep):
    odometry = mavlink.MAVLINK_MSG_ID_ODOMETRY
    assert command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, odometry, 100_000) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.periods["gcs"]["ODOMETRY"] == 10 and ep.periods["companion"]["ODOMETRY"] == 1
    assert command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, odometry, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.periods["gcs"]["ODOMETRY"] == 1  # never faster than a tick
    assert command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, odometry, -1) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.periods["gcs"]["ODOMETRY"] == 0
    assert command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, odometry, 0) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.periods["gcs"]["ODOMETRY"] == DEFAULT_PERIODS["ODOMETRY"]
    assert command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_VFR_HUD,
                   100_000) == mavlink.MAV_RESULT_DENIED
    assert ep.periods["companion"] == DEFAULT_PERIODS


def test_requested_messages_go_to_the_requesting_link_before_the_ack(ep):
    assert command(ep, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.gcs.types() == ["AUTOPILOT_VERSION", "COMMAND_ACK"]
    assert command(ep, mavlink.MAV_CMD_GET_HOME_POSITION) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.gcs.types()[-2] == "HOME_POSITION"
    sys_status = mavlink.MAVLINK_MSG_ID_SYS_STATUS
    assert command(ep, mavlink.MAV_CMD_REQUEST_MESSAGE, sys_status) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.gcs.types()[-2] == "SYS_STATUS"
    assert command(ep, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_VFR_HUD) == mavlink.MAV_RESULT_DENIED
    assert ep.companion.sent == []


def test_position_targets_need_guided_and_the_companions_stamped_target_acks_the_tick(ep):
    def target(link, x, time_boot_ms=0, frame=mavlink.MAV_FRAME_LOCAL_NED):
        handle(ep, link, received(mavlink.MAVLink_set_position_target_local_ned_message(
            time_boot_ms, FC_SYSTEM_ID, 1, frame, TYPE_MASK_POSITION_ONLY, x, 1.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)))

    target(ep.gcs, 3.0)
    assert ep.counters["refused_setpoints"] == 1 and ep.core.legit_setpoint[0] == 1.0
    assert ep.gcs.only("STATUSTEXT")[-1].text.startswith("setpoint refused: position targets need GUIDED")
    assert ep.ack_tick == -1  # a GCS target acks nothing
    arm_in_guided(ep)
    target(ep.companion, 3.0, time_boot_ms=ep.core.time_boot_ms)
    assert ep.core.legit_setpoint[:3].tolist() == [3.0, 1.0, -1.0] and ep.ack_tick == ep.core.tick
    target(ep.gcs, 0.5, frame=mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
    assert ep.core.legit_setpoint[0] == pytest.approx(1.5)  # an offset from the estimate (at 1 m)


@pytest.mark.parametrize("mask, followed", [
    (0x0DF8, True), (0x09F8, True),  # position only; position and yaw
    (0x0FF8, True), (0x0BF8, True),  # the force bit with accelerations ignored: still position only (as ArduCopter)
    (0x0DE8, True), (0x0D78, True),  # any velocity / acceleration bit ignores the whole vector (as ArduCopter)
    (0x0DC7, False), (0x0DC0, False),  # velocity only; position with velocity
    (0x0C38, False), (0x0E38, False),  # accelerations used; forces (force bit, accelerations used)
    (0x0DF9, False),  # one position bit: position ignored
])
def test_position_targets_follow_arducopters_type_mask_rule(ep, mask, followed):
    arm_in_guided(ep)
    handle(ep, ep.gcs, received(mavlink.MAVLink_set_position_target_local_ned_message(
        0, FC_SYSTEM_ID, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, 4.0, 1.0, -2.0, 0, 0, 0, 0, 0, 0, 0.5, 0)))
    assert (ep.core.legit_setpoint[:3].tolist() == [4.0, 1.0, -2.0]) == followed
    assert ep.counters["refused_setpoints"] == (0 if followed else 1)
    if followed:
        assert ep.core.legit_setpoint[8] == (0.5 if not mask & 0x0400 else 0.0)  # yaw used when bit 0x400 is clear
    else:
        assert ep.gcs.only("STATUSTEXT")[-1].text.startswith(f"setpoint refused: type_mask {mask:#06x}")


def test_position_target_local_ned_echoes_the_held_setpoint_on_request(ep):
    target = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
    assert ep.periods["gcs"]["POSITION_TARGET_LOCAL_NED"] == 0  # off by default, as ArduCopter
    assert command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, target, 100_000) == mavlink.MAV_RESULT_ACCEPTED
    assert ep.periods["gcs"]["POSITION_TARGET_LOCAL_NED"] == 10
    assert command(ep, mavlink.MAV_CMD_REQUEST_MESSAGE, target) == mavlink.MAV_RESULT_ACCEPTED
    echo = ep.gcs.only("POSITION_TARGET_LOCAL_NED")[-1]
    assert (echo.coordinate_frame, echo.type_mask) == (mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_ONLY)
    assert [echo.x, echo.y, echo.z] == ep.core.legit_setpoint[:3].tolist()


def test_heartbeat_base_mode_is_arducopters(ep):
    assert heartbeat(ep).base_mode == 81  # CUSTOM | STABILIZE | MANUAL_INPUT, disarmed in STABILIZE
    assert command(ep, mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED) == mavlink.MAV_RESULT_ACCEPTED
    assert heartbeat(ep).base_mode == 81 | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED  # 89, disarmed in GUIDED
    assert command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert heartbeat(ep).base_mode == 81 | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert command(ep, mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["ALT_HOLD"]) == mavlink.MAV_RESULT_ACCEPTED
    assert heartbeat(ep).base_mode == 81 | mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_param_set_of_an_unknown_name_is_told_and_not_echoed(ep):
    msg = mavlink.MAVLink_param_set_message(FC_SYSTEM_ID, 1, b"NO_SUCH", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    handle(ep, ep.gcs, received(msg))
    assert ep.gcs.types() == ["STATUSTEXT"] and ep.gcs.sent[0].text == "unknown parameter NO_SUCH"
    assert ep.companion.types() == ["STATUSTEXT"]


def test_param_set_of_a_read_only_or_a_bad_value_echoes_the_unchanged_value(ep):
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_set_message(FC_SYSTEM_ID, 1, b"SIM_SEED", 5.0,
                                                                  mavlink.MAV_PARAM_TYPE_INT32)))
    assert ep.gcs.types() == ["STATUSTEXT", "PARAM_VALUE"] and ep.gcs.sent[-1].param_value == 0.0
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_set_message(FC_SYSTEM_ID, 1, b"SR_COMP_TMO", -3.0,
                                                                  mavlink.MAV_PARAM_TYPE_INT32)))
    assert ep.gcs.sent[-2].text == "SR_COMP_TMO: bad value -3.0" and ep.gcs.sent[-1].param_value == 100.0
    assert ep.core.companion_timeout_ticks == 100


def test_param_set_of_a_live_parameter_retunes_the_core(ep):
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_set_message(FC_SYSTEM_ID, 1, b"SR_COMP_TMO", 50.7,
                                                                  mavlink.MAV_PARAM_TYPE_INT32)))
    echo = ep.gcs.sent[-1]
    assert ep.core.companion_timeout_ticks == 50 and ep.params["SR_COMP_TMO"].value == 50
    assert (echo.param_id, echo.param_value, echo.param_index, echo.param_count) == ("SR_COMP_TMO", 50.0, 7, 12)
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_set_message(FC_SYSTEM_ID, 1, b"SR_PROT_MARGIN", 5.0,
                                                                  mavlink.MAV_PARAM_TYPE_INT32)))
    assert ep.core.protected_margin_ticks == 0 and ep.gcs.sent[-2].text == "SR_PROT_MARGIN is read-only"


def test_param_list_and_read_by_name_or_index(ep):
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_request_list_message(FC_SYSTEM_ID, 1)))
    values = ep.gcs.only("PARAM_VALUE")
    assert [v.param_id for v in values] == list(ep.params) and [v.param_index for v in values] == list(range(12))
    ep.gcs.sent.clear()
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_request_read_message(FC_SYSTEM_ID, 1, b"SR_RHO_M", -1)))
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_request_read_message(FC_SYSTEM_ID, 1, b"", 0)))
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_request_read_message(FC_SYSTEM_ID, 1, b"", 12)))
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_request_read_message(FC_SYSTEM_ID, 1, b"NO_SUCH", -1)))
    assert [(v.param_id, v.param_index) for v in ep.gcs.sent] == [("SR_RHO_M", 5), ("SYSID_THISMAV", 0)]


def test_no_missions_no_files_and_timesync_answers_requests_only(ep):
    handle(ep, ep.gcs, received(mavlink.MAVLink_mission_request_list_message(FC_SYSTEM_ID, 1, 0)))
    count = ep.gcs.sent[-1]
    assert (count.get_type(), count.count, count.target_system) == ("MISSION_COUNT", 0, GCS_SYSTEM)
    request = [7, 0, 3, 4] + [0] * 247  # seq 7, session 3, opcode 4 (OpenFileRO)
    handle(ep, ep.gcs, received(mavlink.MAVLink_file_transfer_protocol_message(0, FC_SYSTEM_ID, 1, request)))
    nak = bytes(ep.gcs.sent[-1].payload)
    assert (nak[0:2], nak[2], nak[3], nak[4], nak[5], nak[12]) == (b"\x08\x00", 3, 129, 1, 4, 10)
    handle(ep, ep.gcs, received(mavlink.MAVLink_timesync_message(0, 123)))
    assert ep.gcs.sent[-1].get_type() == "TIMESYNC" and ep.gcs.sent[-1].ts1 == 123 and ep.gcs.sent[-1].tc1 > 0
    sent = len(ep.gcs.sent)
    handle(ep, ep.gcs, received(mavlink.MAVLink_timesync_message(5, 123)))
    handle(ep, ep.gcs, received(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))  # not in the table
    assert len(ep.gcs.sent) == sent


def test_any_message_on_the_companion_link_is_its_sign_of_life(ep):
    ep.core.tick, ep.core.failsafe = 50, True
    handle(ep, ep.gcs, received(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
    assert ep.core.last_companion_tick == 0 and ep.core.failsafe
    handle(ep, ep.companion, received(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3)))
    assert ep.core.last_companion_tick == 50 and not ep.core.failsafe
    assert ep.core.events[-1].kind == "failsafe_cleared"


def test_events_go_out_as_sr_event_codes_and_loud_ones_as_statustext(ep):
    arm_in_guided(ep)
    assert checkpoint(ep, 1) == mavlink.MAV_RESULT_ACCEPTED
    ep.gcs.sent.clear()
    publish_events(ep)
    assert ep.events_seen == len(ep.core.events)
    statustexts = [m.text for m in ep.gcs.only("STATUSTEXT")]
    assert statustexts == ["armed", "mode: GUIDED"]
    named = [(m.name, m.value) for m in ep.gcs.only("NAMED_VALUE_INT")]
    assert named == [("SR_EVENT", 1), ("SR_MODE", 2)]  # the checkpoint, then the mode it put the FC in


def test_a_companion_setpoint_stamped_ahead_grants_the_ticks_through_its_stamp(ep):
    """Lockstep grants (docs/protocol.md): a stamp up to 50 ticks ahead acks every tick through it; a past,
    farther or between-ticks stamp acks nothing, and the GCS link never acks."""
    def target(link, time_boot_ms, system=FC_SYSTEM_ID, x=1.0):
        handle(ep, link, received(mavlink.MAVLink_set_position_target_local_ned_message(
            time_boot_ms, system, 1, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_ONLY, x, 1.0, -1.0,
            0, 0, 0, 0, 0, 0, 0, 0)))

    arm_in_guided(ep)
    core, dt = ep.core, ep.core.dt_ms
    for _ in range(5):
        core.step()
    now = core.time_boot_ms
    for stamp in (now + 51 * dt, now + dt // 2, now - dt, 2**32 - 1):
        target(ep.companion, stamp)
        assert ep.ack_tick == -1, stamp
    target(ep.gcs, now + 10 * dt)
    target(ep.companion, now + 10 * dt, system=7)  # for another vehicle: not ours to follow or to ack
    assert ep.ack_tick == -1
    target(ep.companion, now + 10 * dt, x=float("nan"))  # a refused setpoint still acks, as the one-tick stamp
    assert ep.ack_tick == core.tick + 10 and ep.core.legit_setpoint[0] == 1.0
    target(ep.companion, now + 50 * dt)
    assert ep.ack_tick == core.tick + 50
    target(ep.companion, now)  # an older answer never takes a grant back
    assert ep.ack_tick == core.tick + 50


def test_answers_to_read_only_requests_are_capped_per_link_on_the_tick_clock(ep):
    """A flood of PARAM_REQUEST_LIST costs at most ANSWER_BURST frames, then one per ANSWER_REFILL_TICKS ticks;
    each link has its own budget, and the requests over it are counted, not answered."""
    from sr_mav.mavlink.rate_cap import ANSWER_BURST, ANSWER_REFILL_TICKS

    request = received(mavlink.MAVLink_param_request_list_message(FC_SYSTEM_ID, 1))
    for _ in range(100):
        handle(ep, ep.gcs, request)
    lists = ANSWER_BURST // len(ep.params)
    assert len(ep.gcs.only("PARAM_VALUE")) == lists * len(ep.params)
    assert ep.counters["answers_rate_limited"] == 100 - lists
    handle(ep, ep.gcs, received(mavlink.MAVLink_timesync_message(0, 7)))  # the burst's remainder: 64 - 60 = 4
    assert len(ep.gcs.only("TIMESYNC")) == 1
    handle(ep, ep.companion, request)  # another link, its own budget
    assert len(ep.companion.only("PARAM_VALUE")) == len(ep.params)
    for _ in range(len(ep.params) * ANSWER_REFILL_TICKS):  # the tick clock refills one list's worth
        ep.core.step()
    ep.gcs.sent.clear()
    handle(ep, ep.gcs, request)
    handle(ep, ep.gcs, request)
    assert len(ep.gcs.only("PARAM_VALUE")) == len(ep.params)
    assert ep.counters["answers_rate_limited"] == 100 - lists + 1
