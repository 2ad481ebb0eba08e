"""``--clock realtime`` at speed-ups the machine cannot keep: the flight still ends, with its summary, and says
what it could not keep; a companion that fell behind the autopilot's clock follows it again."""

from __future__ import annotations

import json

import numpy as np
from sitl import run_sr_mav, short_mission
from test_companion_handlers import MemoryLink
from test_companion_handlers import received as from_autopilot

from sr_mav.cli.commands import realtime_warnings
from sr_mav.mavlink import validate
from sr_mav.mavlink.clock_guard import MAX_TIME_JUMP_MS, RESYNC_IN_A_ROW
from sr_mav.mavlink.companion_handlers import FLIGHT_HANDLERS, MESSAGE_HANDLERS, dispatch
from sr_mav.mavlink.companion_link import CompanionLink
from sr_mav.mavlink.protocol import mavlink
from sr_mav.sr.governors import make_governor
from sr_mav.sr.supervisor import Supervisor


def test_a_speed_up_beyond_the_machine_ends_with_its_summary_and_says_what_it_could_not_keep():
    """1000x real time is 10 us a tick: no FC here keeps it. Before, the FC starved its links while it caught
    up (no ACK for the mode change) and a companion 5 s behind refused every estimate for ever."""
    out = run_sr_mav("fly", "--clock", "realtime", "--speedup", "1000", "--log", "none", "--json", "--timeout", "60",
                     "--config", short_mission())  # the goal in 36.5 s, 3,650 ticks (the mission time: 12,000)
    assert out.returncode in (0, 1), out.stderr[-2000:]  # 1: the goal not reached in the mission time
    fly = json.loads(out.stdout)
    factor = fly["timing"]["flight_loop_realtime_factor"]
    assert factor < 950 and f"real time asked 1000x and achieved {factor:.1f}x" in out.stderr
    assert "--clock lockstep gives the exact flight" in out.stderr
    assert fly["fc"]["fc_ticks"] > 3_000  # it flew the mission time (or to the goal), not stuck at the start


def _summary(factor: float, late: int = 0, protected: int = 0) -> dict:
    return {"timing": {"flight_loop_realtime_factor": factor}, "protected_timer_rollbacks": protected,
            "fc": {"tick_lateness_ms": {"p99": 0.4}, "counters": {"late_checkpoints": late}}}


def test_realtime_warnings_name_the_speed_and_the_sr_schedule_and_nothing_when_both_were_kept():
    assert realtime_warnings(_summary(49.9), 50) == []
    slow = realtime_warnings(_summary(40.0), 50)
    assert slow[0].startswith("real time asked 50x and achieved 40.0x") and "lockstep" in slow[-1]
    slipped = realtime_warnings(_summary(50.0, late=3, protected=2), 50)
    assert len(slipped) == 2 and "3 checkpoint(s) refused" in slipped[0] and "2 rollback(s)" in slipped[0]


def _estimate(c, t_ms: int) -> None:
    x = np.zeros(12)
    x[:3] = c.supervisor.setpoint[:3] + [3.0, 0.0, 0.0]  # far: SC never ends
    dispatch(c, [from_autopilot(mavlink.MAVLink_local_position_ned_message(t_ms, *x[:6].tolist())),
                 from_autopilot(mavlink.MAVLink_attitude_message(t_ms, *x[6:12].tolist()))], FLIGHT_HANDLERS)


def test_a_companion_behind_the_autopilots_clock_follows_it_after_estimates_in_a_row_carry_on(design):
    lines: list[str] = []
    c = CompanionLink(MemoryLink(), Supervisor(design, make_governor("baseline")), 10, max_ticks=100_000,
                      log=lines.append)
    c.autopilot_found = True
    _estimate(c, 1000)
    ahead = 1000 + MAX_TIME_JUMP_MS + 10
    _estimate(c, ahead)  # one far ahead: refused (a stranger's, or a replay)
    _estimate(c, 1000 + 3 * MAX_TIME_JUMP_MS)  # another, not carrying on from it: a new run starts
    assert c.last_t_ms == 1000 and c.refusals == {validate.OUT_OF_RANGE: 2}
    start = 1000 + 3 * MAX_TIME_JUMP_MS
    for i in range(1, RESYNC_IN_A_ROW - 1):
        _estimate(c, start + 10 * i)
        assert c.last_t_ms == 1000, i  # still refused
    _estimate(c, start + 10 * (RESYNC_IN_A_ROW - 1))  # the tenth in a row
    assert c.last_t_ms == start + 10 * (RESYNC_IN_A_ROW - 1) and c.estimate_clock.resyncs == 1
    assert c.supervisor.last_tick == c.last_t_ms // 10 and "following it" in lines[-1]
    assert c.summary()["clock_resyncs"] == 1


def test_the_autopilots_clock_of_every_message_follows_the_same_rule(design):
    """``autopilot_ms`` (the pre-mission waits, PX4's setpoint stream) was stuck for ever after a 5-s jump."""
    c = CompanionLink(MemoryLink(), Supervisor(design, make_governor("baseline")), 10, max_ticks=100_000,
                      log=lambda _: None)
    c.autopilot_found = True

    def tick(t_ms: int) -> None:  # LOCAL_POSITION_NED and ATTITUDE of one tick: one time, twice
        dispatch(c, [from_autopilot(mavlink.MAVLink_local_position_ned_message(t_ms, 1, 1, -1, 0, 0, 0)),
                     from_autopilot(mavlink.MAVLink_attitude_message(t_ms, 0, 0, 0, 0, 0, 0))], MESSAGE_HANDLERS)

    tick(1000)
    start = 1000 + 2 * MAX_TIME_JUMP_MS
    for i in range(RESYNC_IN_A_ROW - 1):
        tick(start + 10 * i)
        assert c.autopilot_ms == 1000, i
    tick(start + 10 * (RESYNC_IN_A_ROW - 1))
    assert c.autopilot_ms == start + 10 * (RESYNC_IN_A_ROW - 1) and c.autopilot_clock.resyncs == 1
    tick(c.autopilot_ms + 10)
    assert c.autopilot_ms == start + 10 * RESYNC_IN_A_ROW
