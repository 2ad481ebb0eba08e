"""Property-based: any value in any field of any handled message, FC and companion; nothing raises.

Hypothesis draws floats (NaN, infinities, float32 and float64 extremes), integers of any size and values
of the wrong type for every field of a valid message, seeded and derandomized so the suite is
reproducible; each handler gets a bounded number of examples to keep the suite fast.
"""

from __future__ import annotations

import numpy as np
import pytest
from hostile import make_endpoint, received, state_is_sane
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_companion_handlers import MemoryLink
from test_companion_handlers import received as from_autopilot
from test_hostile_input import COMMANDS, MESSAGES, _setup

from sr_mav.mavlink import validate
from sr_mav.mavlink.autopilot_profiles import PROFILES
from sr_mav.mavlink.companion_handlers import FLIGHT_HANDLERS, MESSAGE_HANDLERS, dispatch
from sr_mav.mavlink.companion_link import CompanionError, CompanionLink
from sr_mav.mavlink.fc_messages import handle
from sr_mav.mavlink.mocap import MocapConfig, MocapFeed
from sr_mav.mavlink.protocol import CMD_SR_CHECKPOINT, SR_PROTOCOL_TAG, mavlink
from sr_mav.sr.governors import make_governor
from sr_mav.sr.supervisor import Supervisor

ANY_VALUE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(width=32, allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([None, "", "SR_T_MC", b"\xff", [1.0], True, 1e38, -1e38]),
)
FAST = settings(max_examples=120, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _fields(msg) -> st.SearchStrategy:
    """A dict of 1-3 of ``msg``'s fields set to any values."""
    return st.dictionaries(st.sampled_from(list(msg.fieldnames)), ANY_VALUE, min_size=1, max_size=3)


@pytest.mark.parametrize("name", sorted(k for k, v in MESSAGES.items() if v is not None))
def test_any_values_in_any_message_leave_the_fc_running_and_sane(design, name):
    state, base, _ = MESSAGES[name]

    @FAST
    @given(_fields(base))
    def check(changes):
        ep = make_endpoint(design)
        _setup(ep, state)
        msg = received(base)
        for field, value in changes.items():
            setattr(msg, field, value)
        handle(ep, ep.gcs, msg)
        assert state_is_sane(ep)
        assert set(ep.refusals) <= set(validate.REASONS)

    check()


def _fuzz_command(design, base, state: str, fields: list[str], link: str = "gcs", prepare=None) -> None:
    """Any values in 1 to all of ``fields`` of the COMMAND_LONG ``base``, sent on ``link`` after ``_setup(state)``
    (and ``prepare(ep)``): answered by exactly one COMMAND_ACK, and the FC stays sane."""

    @FAST
    @given(st.dictionaries(st.sampled_from(fields), ANY_VALUE, min_size=1, max_size=len(fields)))
    def check(changes):
        ep = make_endpoint(design)
        _setup(ep, state)
        if prepare is not None:
            prepare(ep)
        port = getattr(ep, link)
        port.clear()
        msg = received(base)
        for field, value in changes.items():
            setattr(msg, field, value)
        handle(ep, port, msg)
        assert len(port.only("COMMAND_ACK")) == 1
        assert state_is_sane(ep)

    check()


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_any_params_of_any_command_are_answered_once_and_leave_the_fc_sane(design, cmd):
    state, params, _ = COMMANDS[cmd]
    base = mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
    _fuzz_command(design, base, state, [f"param{i}" for i in range(1, 8)])


def _companion(design):
    sup = Supervisor(design, make_governor("baseline"))
    return CompanionLink(MemoryLink(), sup, 10, 10**6, log=lambda text: None), sup


def _sup_state(sup) -> tuple:
    return (sup.setpoint.tolist(), sup.machine.cycle, sup.start_tick)


COMPANION_MESSAGES = {
    "COMMAND_ACK": mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_DENIED),
    "TIMESYNC": mavlink.MAVLink_timesync_message(5, 7),
    "STATUSTEXT": mavlink.MAVLink_statustext_message(4, b"hello"),
    "LOCAL_POSITION_NED": mavlink.MAVLink_local_position_ned_message(10, 1, 1, -1, 0, 0, 0),
    "ATTITUDE": mavlink.MAVLink_attitude_message(10, 0, 0, 0, 0, 0, 0),
    "HEARTBEAT": mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                   mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 4, 4, 3),
    "SYS_STATUS": mavlink.MAVLink_sys_status_message(0, 0, 0x10000000, 0, 0, -1, -1, 0, 0, 0, 0, 0, 0),
    "NAMED_VALUE_INT": mavlink.MAVLink_named_value_int_message(10, b"SR_APPLET", 10000),
    "GPS_GLOBAL_ORIGIN": mavlink.MAVLink_gps_global_origin_message(454671136, -737578368, 32799, 644000),
    "HIL_STATE_QUATERNION": mavlink.MAVLink_hil_state_quaternion_message(
        0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 454671160, -737578370, 32339, 0, 0, 0, 0, 0, 0, 0, 0),
}


def test_every_message_the_companion_handles_is_fuzzed():
    assert set(COMPANION_MESSAGES) == set(MESSAGE_HANDLERS) | set(FLIGHT_HANDLERS)


@pytest.mark.parametrize("in_flight", [False, True])
@pytest.mark.parametrize("name", sorted(COMPANION_MESSAGES))
def test_any_values_from_the_autopilot_never_stop_the_companion_nor_reach_the_supervisor(design, name, in_flight):
    """A hostile estimate is refused before the supervisor; a hostile ACK for nothing pending is ignored; in
    flight, a heartbeat saying disarmed or another mode ends the companion with its one line, nothing else."""
    base = COMPANION_MESSAGES[name]
    lpos = from_autopilot(COMPANION_MESSAGES["LOCAL_POSITION_NED"])

    @FAST
    @given(_fields(base))
    def check(changes):
        c, sup = _companion(design)
        c.autopilot_found = True
        c.flight_mode = PROFILES["ardupilot"] if in_flight else None
        c.mocap = MocapFeed(MocapConfig())  # --mocap: its handlers run too
        c.mocap.set_origin(454671136, -737578368, 32.8)
        c.autopilot_ms = 10
        before = _sup_state(sup)
        msg = from_autopilot(base)
        for field, value in changes.items():
            setattr(msg, field, value)
        c.lpos = lpos
        c.command(mavlink.MAV_CMD_DO_SET_MODE, [1, 4])  # an ACK has something to answer
        try:
            dispatch(c, [msg], MESSAGE_HANDLERS)  # as the process: every message, then the phase's table
            dispatch(c, [msg], FLIGHT_HANDLERS)
        except CompanionError as exc:  # the autopilot refused the mode, or took the vehicle back: the documented end
            assert name == "COMMAND_ACK" or (name == "HEARTBEAT" and in_flight and "during the mission" in str(exc))
        assert set(c.refusals) <= set(validate.REASONS)
        if c.position_ned is not None:
            assert np.all(np.isfinite(c.position_ned)) and np.all(np.isfinite(c.velocity_ned))
        for pose in c.mocap.due(10**9):  # a pose the feed would send is a finite one
            assert all(np.isfinite([pose.x, pose.y, pose.z, pose.roll, pose.pitch, pose.yaw])), pose
        if name == "ATTITUDE" and _sup_state(sup) != before:  # an accepted estimate: a sane one
            assert all(np.isfinite(sup.setpoint))

    check()


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), 1e38, 3.4e38])
def test_a_non_finite_or_absurd_estimate_is_refused_not_fed_to_the_supervisor(design, value):
    c, sup = _companion(design)
    c.lpos = from_autopilot(mavlink.MAVLink_local_position_ned_message(10, value, 1, -1, 0, 0, 0))
    dispatch(c, [from_autopilot(COMPANION_MESSAGES["ATTITUDE"])], FLIGHT_HANDLERS)
    assert c.last_t_ms == -1 and sup.start_tick is None and c.link.sent() == []
    assert sum(c.refusals.values()) == 1


def test_acks_and_estimates_from_another_sender_are_ignored(design):
    c, sup = _companion(design)
    c.command(mavlink.MAV_CMD_DO_SET_MODE, [1, 4])
    forged = from_autopilot(COMPANION_MESSAGES["COMMAND_ACK"], system=7, component=1)
    dispatch(c, [forged], MESSAGE_HANDLERS)  # a DENIED for a required command would end the companion
    assert mavlink.MAV_CMD_DO_SET_MODE in c.pending and c.foreign_source == 1


def test_a_timesync_answer_counts_only_for_our_own_request(design):
    c, _ = _companion(design)
    dispatch(c, [from_autopilot(mavlink.MAVLink_timesync_message(5, 2**62))], MESSAGE_HANDLERS)
    assert c.rtt_ms == []
    c.keepalive()
    dispatch(c, [from_autopilot(mavlink.MAVLink_timesync_message(5, c.timesync_sent))] * 2, MESSAGE_HANDLERS)
    assert len(c.rtt_ms) == 1


@pytest.fixture(scope="module")
def governed_design():
    from sr_mav.config import SRMavConfig
    from sr_mav.control.design import build_design

    return build_design(SRMavConfig().replace(sr={"sc_exit": "governed"}))


def test_any_params_of_a_checkpoint_under_the_governed_rule_are_answered_once(governed_design):
    """The FC's governed checkpoint check (sr_mav/sr/sc_exit.py) judges the setpoint the command carries after
    T_est of SC: NaN, infinities, absurd or wrong-typed values get one ACK, nothing raises, the FC stays sane."""
    base = mavlink.MAVLink_command_long_message(1, 1, CMD_SR_CHECKPOINT, 0, SR_PROTOCOL_TAG, 1, 0, 0, 1.0, 1.0, -1.0)

    def sc_long_enough(ep) -> None:  # the state checks decide, not T_est
        ep.core.tick = governed_design.ticks.n_est

    _fuzz_command(governed_design, base, "guided", [f"param{i}" for i in range(2, 8)], "companion", sc_long_enough)
