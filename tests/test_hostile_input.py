"""Every FC handler against NaN, infinities, 1e38, huge ints, negative and wrong-typed values.

Each case starts from a valid message that would change the vehicle's state, replaces one field, and
checks: no exception, the documented refusal (COMMAND_ACK result, counted reason class), and a core left as
it was. Values a float32 can carry go over the wire (packed with a valid CRC, decoded again); the others
are set on the decoded message, as a broken decoder or a bug would.
"""

from __future__ import annotations

import numpy as np
import pytest
from hostile import HOSTILE, WIRE_FLOATS, make_endpoint, received, snapshot, state_is_sane, wire_packable, with_field

from sr_mav.mavlink import validate
from sr_mav.mavlink.fc_commands import COMMAND_HANDLERS
from sr_mav.mavlink.fc_messages import MESSAGE_HANDLERS, handle
from sr_mav.mavlink.fc_telemetry import TELEMETRY, autopilot_version, publish_events
from sr_mav.mavlink.protocol import CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, mavlink
from sr_mav.mavlink.rate_cap import BURST, REFILL_TICKS
from sr_mav.sr.wire import GUIDED

DENIED, UNSUPPORTED, ACCEPTED = mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_ACCEPTED


def _command(ep, cmd, params, field=None, value=None, kind="long"):
    p = list(params) + [0.0] * (7 - len(params))
    if kind == "long":
        msg = mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p)
    else:
        msg = mavlink.MAVLink_command_int_message(1, 1, 0, cmd, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6])
    if field is not None and wire_packable(value) and kind == "long":
        setattr(msg, field, value)
        msg = received(msg)
    elif field is not None:
        msg = with_field(msg, field, value)
    else:
        msg = received(msg)
    link = ep.companion if cmd in (CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK) else ep.gcs  # SR: the companion's role
    link.clear()
    handle(ep, link, msg)
    acks = link.only("COMMAND_ACK")
    assert len(acks) == 1, "every command is answered once"
    return acks[0].result


def _setup(ep, state: str) -> None:
    if state in ("guided", "mc"):
        assert _command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == ACCEPTED
        assert _command(ep, mavlink.MAV_CMD_DO_SET_MODE, [1, GUIDED]) == ACCEPTED
    if state == "mc":
        assert _command(ep, CMD_SR_CHECKPOINT, [SR_PROTOCOL_TAG, 7, 0, 0, 1, 1, -1]) == ACCEPTED  # decided at tick 0
        for _ in range(ep.core.design.ticks.n_mc):  # to the window's last tick: a rollback now is on time
            ep.core.step()


_TAG = SR_PROTOCOL_TAG
#: command: (state before, params that change the state, {param index read: result when it is hostile})
COMMANDS = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: ("fresh", [1], {0: DENIED}),
    mavlink.MAV_CMD_DO_SET_MODE: ("fresh", [1, GUIDED], {1: DENIED}),
    mavlink.MAV_CMD_NAV_TAKEOFF: ("guided", [0, 0, 0, 0, 0, 0, 5], {6: DENIED}),
    CMD_SR_CHECKPOINT: ("guided", [_TAG, 7, 0, 0, 1.5, 1, -2], {0: UNSUPPORTED, 1: DENIED, 2: DENIED, 3: DENIED,
                                                               4: DENIED, 5: DENIED, 6: DENIED}),
    CMD_SR_ROLLBACK: ("mc", [_TAG, 7, 1], {0: UNSUPPORTED, 1: DENIED}),
    mavlink.MAV_CMD_REQUEST_MESSAGE: ("fresh", [33], {0: DENIED}),
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: ("fresh", [33, 50000], {0: DENIED, 1: DENIED}),
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: ("fresh", [], {}),
    mavlink.MAV_CMD_GET_HOME_POSITION: ("fresh", [], {}),
}
#: The checkpoint's yaw: NaN and infinities read as 0 (documented), only a finite yaw beyond a turn is refused.
YAW_AS_ZERO = {3}


def test_the_table_covers_every_command():
    assert set(COMMANDS) == set(COMMAND_HANDLERS)


@pytest.mark.parametrize("kind", ["long", "int"])
@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_a_hostile_param_is_refused_and_changes_nothing(design, cmd, kind):
    state, params, read = COMMANDS[cmd]
    for index in range(7):
        field = f"param{index + 1}" if kind == "long" or index < 4 else "xyz"[index - 4]
        for value in HOSTILE:
            ep = make_endpoint(design)
            _setup(ep, state)
            before = snapshot(ep)
            result = _command(ep, cmd, params, field, value, kind)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                assert result == DENIED, (cmd, field, value)
            elif index in read and not (cmd == CMD_SR_CHECKPOINT and index in YAW_AS_ZERO
                                        and not np.isfinite(float(value))):
                assert result == read[index], (cmd, field, value, result)
            else:
                assert state_is_sane(ep)
                continue
            assert snapshot(ep) == before, (cmd, field, value)
            assert set(ep.refusals) <= set(validate.REASONS)


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_the_valid_base_command_does_change_the_state(design, cmd):
    """So that 'changes nothing' above is not vacuous (the requests change what is sent instead)."""
    state, params, _ = COMMANDS[cmd]
    ep = make_endpoint(design)
    _setup(ep, state)
    before = snapshot(ep)
    assert _command(ep, cmd, params) == ACCEPTED
    if cmd in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
               mavlink.MAV_CMD_GET_HOME_POSITION):
        assert len(ep.gcs.sent) == 2
    else:
        assert snapshot(ep) != before


#: message: (state before, a message that changes it (or is answered), fields the handler does not read)
MESSAGES = {
    "COMMAND_LONG": None, "COMMAND_INT": None,  # the command table above
    "SET_MODE": ("fresh", mavlink.MAVLink_set_mode_message(1, 1, GUIDED), {"base_mode"}),
    "SET_POSITION_TARGET_LOCAL_NED": ("guided", mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 2552, 2.0, 1.0, -3.0, 0, 0, 0, 0, 0, 0, 0.5, 0),
        {"time_boot_ms", "target_component", "vx", "vy", "vz", "afx", "afy", "afz", "yaw_rate"}),
    "PARAM_SET": ("fresh", mavlink.MAVLink_param_set_message(1, 1, b"SR_PROT_MARGIN", 5.0, 6),
                  {"target_component", "param_type"}),
    "PARAM_REQUEST_READ": ("fresh", mavlink.MAVLink_param_request_read_message(1, 1, b"SR_T_MC", -1), set()),
    "PARAM_REQUEST_LIST": ("fresh", mavlink.MAVLink_param_request_list_message(1, 1), set()),
    "MISSION_REQUEST_LIST": ("fresh", mavlink.MAVLink_mission_request_list_message(1, 1, 0), set()),
    "FILE_TRANSFER_PROTOCOL": ("fresh", mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, [0] * 251), set()),
    "TIMESYNC": ("fresh", mavlink.MAVLink_timesync_message(0, 12345), set()),
    "NAMED_VALUE_FLOAT": None,  # the companion's lockstep level: tests/test_lockstep_grant.py
}


def test_the_message_table_covers_every_handler():
    assert set(MESSAGES) == set(MESSAGE_HANDLERS)


@pytest.mark.parametrize("name", sorted(k for k, v in MESSAGES.items() if v is not None))
def test_a_hostile_field_of_any_message_raises_nothing_and_changes_nothing(design, name):
    state, base, ignored = MESSAGES[name]
    changes = _changes_state(design, state, base)
    for field in base.fieldnames:
        for value in HOSTILE:
            ep = make_endpoint(design)
            _setup(ep, state)
            before = snapshot(ep)
            if wire_packable(value) and isinstance(getattr(base, field), float):
                msg = received(_copy_with(base, field, value))
            else:
                msg = with_field(base, field, value)
            handle(ep, ep.gcs, msg)
            assert state_is_sane(ep), (name, field, value)
            if changes and field not in ignored:
                assert snapshot(ep) == before, (name, field, value)
            assert set(ep.refusals) <= set(validate.REASONS)


def _changes_state(design, state, base) -> bool:
    ep = make_endpoint(design)
    _setup(ep, state)
    before = snapshot(ep)
    handle(ep, ep.gcs, received(base))
    assert ep.gcs.sent or snapshot(ep) != before, "the base message does something"
    return snapshot(ep) != before


def _copy_with(msg, field, value):
    out = received(msg)
    setattr(out, field, value)
    return out


def test_set_mode_with_nan_is_refused_counted_and_told(design):
    ep = make_endpoint(design)
    handle(ep, ep.gcs, with_field(mavlink.MAVLink_set_mode_message(1, 1, GUIDED), "custom_mode", float("nan")))
    assert ep.core.mode == 0 and ep.refusals == {validate.NON_FINITE: 1}
    assert ep.gcs.only("STATUSTEXT")[-1].text.startswith("refused: SET_MODE custom_mode nan")


@pytest.mark.parametrize("value", WIRE_FLOATS)
def test_wire_nan_in_set_message_interval_is_denied_not_fatal(design, value):
    """The issue's measurement: this killed `sr-mav sim` (int(nan)); the real ArduCopter SITL aborts too."""
    ep = make_endpoint(design)
    assert _command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [33, value]) == DENIED
    assert _command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [value, 10000]) == DENIED
    assert ep.periods == make_endpoint(design).periods


def test_set_message_interval_minus_one_is_off_and_minus_two_is_denied_as_ardupilot(design):
    ep = make_endpoint(design)
    assert _command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [33, -1]) == ACCEPTED
    assert ep.periods["gcs"]["GLOBAL_POSITION_INT"] == 0
    assert _command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [33, -2]) == DENIED


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the quaternion of an infinite angle is NaN, as it should be
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), 1e39, -1e39, 400.0, -400.0, 1e6])
def test_telemetry_saturates_whatever_the_estimate_and_the_truth(design, value):
    ep = make_endpoint(design)
    ep.core.fsw.estimate[:] = value
    ep.core.plant.state[:] = value
    for build in TELEMETRY.values():
        ep.gcs.queue(build(ep))
    ep.gcs.queue(autopilot_version())
    gpi = ep.gcs.only("GLOBAL_POSITION_INT")[0]
    if value == 400.0:  # 400 m/s: beyond int16 cm/s, clamped instead of struct.error
        assert gpi.vx == 32767 and ep.gcs.saturated_frames == 0
    if value != value:
        assert gpi.hdg == 65535  # UINT16_MAX: heading unknown


def test_refused_statustexts_are_rate_capped_per_kind_on_the_fc_clock(design):
    ep = make_endpoint(design)
    for _ in range(1000):
        _command(ep, mavlink.MAV_CMD_DO_SET_MODE, [1, float("nan")])
    ep.gcs.clear()
    assert ep.refusals == {validate.NON_FINITE: 1000}
    assert ep.text_cap.dropped_total == 1000 - BURST
    ep.core.tick += REFILL_TICKS
    texts = 0
    for _ in range(3):
        _command(ep, mavlink.MAV_CMD_DO_SET_MODE, [1, float("inf")])
        texts += len(ep.gcs.only("STATUSTEXT"))
    assert texts == 1  # one token per second of simulation time
    ep.core.arm(True)  # another kind is not starved by the flood
    publish_events(ep)
    assert ep.gcs.only("STATUSTEXT")[-1].text == "armed"


def test_frame_errors_are_bounded_classes_never_crc_values():
    reasons = ["invalid MAVLink CRC in msgID 76 0x1a2b should be 0x3c4d", "Bad prefix",
               "invalid MAVLink message length. Got 3 expected 33, msgId=76 headerlen=10", "Invalid signature",
               "invalid incompat_flags 0x4 0xfd 20", "Unable to unpack MAVLink payload type=X", "whatever"]
    assert [validate.frame_error_class(r) for r in reasons] == [
        "bad CRC", "bad prefix", "bad length", "bad signature", "bad flags", "undecodable", "other"]
