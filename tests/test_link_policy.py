"""Link roles and SR integrity (issue 11, point 3), through the FC's and the companion's handler tables.

The FC tests reuse the in-memory endpoint of ``test_fc_handlers``: real pymavlink messages, no socket.
"""

from __future__ import annotations

import numpy as np
import pytest

from sr_mav.logs.audit import SRAudit
from sr_mav.mavlink.clock_guard import MAX_TIME_JUMP_MS
from sr_mav.mavlink.companion_handlers import FLIGHT_HANDLERS, dispatch
from sr_mav.mavlink.fc_messages import handle
from sr_mav.mavlink.link_policy import OVERRIDE, POLICY, REFUSE, decide
from sr_mav.mavlink.protocol import (
    CMD_SR_ROLLBACK,
    FC_SYSTEM_ID,
    SR_PROTOCOL_TAG,
    SR_PROTOCOL_VERSION,
    mavlink,
)
from sr_mav.sr.wire import COPTER_MODES, GUIDED
from tests.test_audit import TIMING, _cycle, _stream
from tests.test_companion_handlers import attitude, local_position
from tests.test_companion_handlers import companion as companion  # noqa: F401 - the fixture
from tests.test_companion_handlers import lines as lines  # noqa: F401 - the fixture
from tests.test_fc_handlers import arm_in_guided, checkpoint, command, received, through_mc
from tests.test_fc_handlers import ep as ep  # noqa: F401 - the fixture

ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE


def rollback(ep, cycle, link=None):
    return command(ep, CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, cycle, SR_PROTOCOL_VERSION, link=link)


def in_mission(ep):
    arm_in_guided(ep)
    assert checkpoint(ep, 1, 1.0, 1.0, -1.2) == ACCEPTED and ep.core.sr_mission


def setpoint(ep, link, x, y, z):
    handle(ep, link, received(mavlink.MAVLink_set_position_target_local_ned_message(
        0, FC_SYSTEM_ID, 1, mavlink.MAV_FRAME_LOCAL_NED, 3576, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0)))


def test_the_table_names_every_class_for_both_links():
    kinds = {k for k, _ in POLICY}
    assert {(k, link) for k in kinds for link in ("gcs", "companion")} == set(POLICY)
    assert all(set(rule) == {"idle", "mission"} for rule in POLICY.values())
    assert all(rule["idle"] == "accept" for rule in POLICY.values())  # the policy binds only in a mission
    assert not decide("disarm", "gcs", True) and decide("disarm", "gcs", True, override=True)
    assert not decide("disarm", "companion", True, override=True)
    assert POLICY[("setpoint", "gcs")]["mission"] == REFUSE and POLICY[("mode", "gcs")]["mission"] == OVERRIDE


@pytest.mark.parametrize("link_name", ["gcs", "companion"])
def test_disarm_forced_or_not_is_refused_in_a_mission_unsigned(ep, link_name):
    in_mission(ep)
    link = getattr(ep, link_name)
    assert command(ep, ARM, 0, 21196, link=link) == DENIED and ep.core.armed
    assert command(ep, ARM, 0, link=link) == DENIED and ep.core.armed
    assert ep.counters["policy_refused"] == 2


def test_a_signed_forced_disarm_from_the_gcs_is_the_override(ep):
    in_mission(ep)
    ep.msg_signed = True  # what fc_messages.handle sets for a good signature; here by hand, on the handler
    from sr_mav.mavlink.fc_commands import run_command
    assert run_command(ep, ep.gcs, ARM, [0, 21196, 0, 0, 0, 0, 0]) == ACCEPTED and not ep.core.armed
    assert not ep.core.sr_mission


@pytest.mark.parametrize("link_name", ["gcs", "companion"])
def test_mode_changes_are_refused_in_a_mission(ep, link_name):
    in_mission(ep)
    link = getattr(ep, link_name)
    assert command(ep, SET_MODE, 1, COPTER_MODES["LOITER"], link=link) == DENIED
    handle(ep, link, received(mavlink.MAVLink_set_mode_message(FC_SYSTEM_ID, 1, COPTER_MODES["BRAKE"])))
    assert ep.core.mode == GUIDED and ep.counters["policy_refused"] == 2


def test_before_a_mission_the_gcs_commands_as_before(ep):
    arm_in_guided(ep)
    assert command(ep, SET_MODE, 1, COPTER_MODES["LOITER"]) == ACCEPTED
    assert command(ep, SET_MODE, 1, GUIDED) == ACCEPTED
    setpoint(ep, ep.gcs, 1.5, 1.0, -1.0)
    assert ep.core.legit_setpoint[:3].tolist() == [1.5, 1.0, -1.0] and ep.counters["policy_refused"] == 0


def test_sr_commands_and_takeoff_from_the_gcs_are_refused_in_a_mission(ep):
    in_mission(ep)
    assert rollback(ep, 1, link=ep.gcs) == DENIED and ep.core.sr_mode == "MC"
    assert command(ep, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == DENIED
    through_mc(ep)
    assert rollback(ep, 1) == ACCEPTED and ep.core.sr_mode == "RB"  # the companion's
    assert ep.counters["policy_refused"] == 2


def test_a_gcs_setpoint_in_a_mission_is_refused_and_the_companion_only_sends_the_checkpointed_one(ep):
    in_mission(ep)
    checkpointed = ep.core.legit_setpoint.copy()
    setpoint(ep, ep.gcs, 1.0, 1.0, -1.2)  # even the same position: not the GCS's role
    setpoint(ep, ep.companion, 1.0, 1.0, -3.0)  # a step with no checkpoint
    assert np.array_equal(ep.core.legit_setpoint, checkpointed) and ep.counters["refused_setpoints"] == 2
    setpoint(ep, ep.companion, 1.0, 1.0, -1.2)  # the checkpointed setpoint: followed
    assert ep.counters["refused_setpoints"] == 2


def test_cycle_ids_strictly_increase(ep):
    arm_in_guided(ep)
    assert rollback(ep, 0) == DENIED and ep.counters["stale_cycle_ids"] == 1  # no checkpoint yet
    assert ep.core.sr_rollback(-1) == DENIED  # the core refuses it too (validation stops it on the wire)
    for cycle in (1, 2, 3):
        assert checkpoint(ep, cycle) == ACCEPTED
        through_mc(ep)
        assert rollback(ep, cycle) == ACCEPTED
        ep.core.step()  # the restore
    assert checkpoint(ep, 3) == ACCEPTED and ep.core.sr_mode == "SC"  # a retry: nothing done
    assert checkpoint(ep, 1) == DENIED and ep.core.sr_mode == "SC"  # a replay is no new MC window
    assert rollback(ep, 2) == DENIED
    assert ep.counters["stale_cycle_ids"] == 3 and ep.core.stale_cycle_ids == 4  # -1: direct, not on the wire
    assert checkpoint(ep, 4) == ACCEPTED and ep.core.sr_mode == "MC"


def test_the_mc_window_ends_at_exactly_t_mc_without_a_rollback(ep):
    in_mission(ep)
    cp = ep.core.cp_tick
    while ep.core.sr_mode == "MC":
        ep.core.step()
    assert [e for e in ep.core.events if e.kind == "protected_timer"][0].tick == cp + ep.design.ticks.n_mc


def param_set(ep, name, value):
    handle(ep, ep.gcs, received(mavlink.MAVLink_param_set_message(FC_SYSTEM_ID, 1, name.encode(), value,
                                                                  mavlink.MAV_PARAM_TYPE_INT32)))
    return ep.gcs.sent[-1].param_value


def test_sr_safety_parameters_are_bounded_and_read_only_while_armed(ep):
    assert param_set(ep, "SR_PROT_MARGIN", 1e9) == 0 and ep.core.protected_margin_ticks == 0  # read-only
    assert param_set(ep, "SR_COMP_TMO", 0) == 100 and ep.core.companion_timeout_ticks == 100
    assert param_set(ep, "SR_COMP_TMO", 501) == 100
    assert param_set(ep, "SR_COMP_TMO", 200) == 200
    command(ep, ARM, 1)
    assert param_set(ep, "SR_COMP_TMO", 50) == 200 and ep.core.companion_timeout_ticks == 200
    assert ep.gcs.sent[-2].text == "SR_COMP_TMO is read-only while armed"


def test_the_companion_ignores_a_strangers_telemetry_and_a_time_jump(companion):  # noqa: F811
    dispatch(companion, [local_position(100), attitude(100)], FLIGHT_HANDLERS)
    assert companion.last_t_ms == 100
    stranger = [local_position(110), attitude(110)]
    for msg in stranger:
        msg._header.srcSystem = 66
    dispatch(companion, stranger, FLIGHT_HANDLERS)
    assert companion.last_t_ms == 100 and companion.foreign_source == 2
    jump = 100 + MAX_TIME_JUMP_MS + 10
    dispatch(companion, [local_position(jump), attitude(jump)], FLIGHT_HANDLERS)
    assert companion.last_t_ms == 100 and companion.refusals == {"out of range": 1}
    dispatch(companion, [local_position(110), attitude(110)], FLIGHT_HANDLERS)
    assert companion.last_t_ms == 110


def test_the_audit_counts_an_mc_window_longer_than_t_mc():
    audit = SRAudit(TIMING)
    _stream(audit, [*_cycle(170, mc=21)], 300)
    result = audit.finish(mission_start_tick=0)
    assert not result["ok"] and result["violations"] == {"mc_too_long": 1}
