"""Lockstep grants that end near the setpoint (docs/protocol.md, Clocks, item 5): the FC's rule, hostile
levels, and the supervisor's half (which grants carry a level, and when the companion answers inside one)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hostile import HOSTILE, make_endpoint, received, wire_packable, with_field
from test_companion_handlers import MemoryLink
from test_companion_handlers import received as from_autopilot

from sr_mav.control.sets import pnorm2
from sr_mav.mavlink import validate
from sr_mav.mavlink.companion_handlers import FLIGHT_HANDLERS, dispatch
from sr_mav.mavlink.companion_link import CompanionLink
from sr_mav.mavlink.fc_messages import handle
from sr_mav.mavlink.fc_telemetry import publish_tick
from sr_mav.mavlink.lockstep_grant import level_message, level_name
from sr_mav.mavlink.protocol import FC_SYSTEM_ID, TYPE_MASK_POSITION_ONLY, mavlink
from sr_mav.sr.governors import make_governor
from sr_mav.sr.state_machine import SRMode
from sr_mav.sr.supervisor import Supervisor
from sr_mav.sr.wire import GUIDED, wire_round

FAR_X = 4.0
"""A setpoint 3 m from the start (1, 1, -1): the estimate closes on it over a few hundred ticks."""


def _command(ep, cmd, *params):
    p = list(params) + [0.0] * (7 - len(params))
    handle(ep, ep.gcs, received(mavlink.MAVLink_command_long_message(FC_SYSTEM_ID, 1, cmd, 0, *p)))


def _flying(design):
    """An armed FC in GUIDED, following a setpoint 3 m away (from the companion link)."""
    ep = make_endpoint(design)
    _command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _command(ep, mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)
    _answer(ep, ep.core.time_boot_ms)
    assert ep.core.legit_setpoint[0] == FAR_X and ep.ack_tick == ep.core.tick
    return ep


def _answer(ep, stamp_ms, level=None, answered_ms=None, name=None, quiet=False):
    """The companion's datagram: its level (if any), then its setpoint stamped ``stamp_ms``."""
    if level is not None:
        answered = ep.core.time_boot_ms if answered_ms is None else answered_ms
        msg = level_message(answered, level, ep.design.p, quiet) if name is None else \
            mavlink.MAVLink_named_value_float_message(answered, name, level)
        handle(ep, ep.companion, received(msg))
    handle(ep, ep.companion, received(mavlink.MAVLink_set_position_target_local_ned_message(
        stamp_ms, FC_SYSTEM_ID, 1, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_ONLY, FAR_X, 1.0, -1.0,
        0, 0, 0, 0, 0, 0, 0, 0)))


def _pnorm2(ep) -> float:
    core = ep.core
    return pnorm2(wire_round(core.estimate) - core.legit_setpoint, ep.design.p)


def _fly_grant(ep) -> list[float]:
    """Step through the running grant as the FC's loop does; the pnorm of every tick stepped to."""
    seen = []
    while ep.ack_tick >= ep.core.tick:
        ep.core.step()
        seen.append(_pnorm2(ep))
        publish_tick(ep, lockstep=True)
    return seen


def test_a_grant_with_a_level_runs_while_far_and_stops_at_the_first_tick_within_it(design):
    dry = _flying(design)  # the same seeded flight, to learn the pnorm 30 ticks from now
    _answer(dry, dry.core.time_boot_ms + 50 * dry.core.dt_ms)
    far = _fly_grant(dry)
    assert len(far) == 51 and far[0] > far[30]  # closing on the setpoint
    level = float(np.float32(far[30]))  # as the wire carries it

    ep = _flying(design)
    start = ep.core.tick
    _answer(ep, ep.core.time_boot_ms + 50 * ep.core.dt_ms, level)
    assert ep.ack_tick == start + 50 and ep.grant_level == level
    seen = _fly_grant(ep)
    first = next(i for i, p in enumerate(far) if p <= level)
    assert seen == far[:first + 1]  # every tick before it ran without an answer, this one waits
    assert ep.core.tick == start + first + 1 and ep.ack_tick == ep.core.tick - 1 and ep.grant_level is None


def test_a_level_of_zero_runs_to_the_stamp_and_a_grant_without_one_has_no_level(design):
    ep = _flying(design)
    start = ep.core.tick
    _answer(ep, ep.core.time_boot_ms + 20 * ep.core.dt_ms, 0.0)
    assert len(_fly_grant(ep)) == 21 and ep.core.tick == start + 21  # waits at the tick after the stamp
    _answer(ep, ep.core.time_boot_ms + 5 * ep.core.dt_ms, 1e9)
    _answer(ep, ep.core.time_boot_ms + 10 * ep.core.dt_ms)  # the next grant has none: the level is gone
    assert ep.grant_level is None and len(_fly_grant(ep)) == 11


def test_a_quiet_grant_shows_the_companion_only_the_tick_it_waits_at_and_the_gcs_every_tick(design):
    ep = _flying(design)
    start = ep.core.tick
    ep.gcs.clear(), ep.companion.clear()
    _answer(ep, ep.core.time_boot_ms + 20 * ep.core.dt_ms, 0.0, quiet=True)
    assert ep.quiet_grant and ep.grant_level is None
    _fly_grant(ep)
    dt = ep.core.dt_ms
    gcs = [(m.get_type(), m.time_boot_ms) for m in ep.gcs.sent if m.get_type() in ("LOCAL_POSITION_NED", "ATTITUDE")]
    assert gcs == [(kind, (start + k) * dt) for k in range(1, 22) for kind in ("LOCAL_POSITION_NED", "ATTITUDE")]
    companion = [(m.get_type(), m.time_boot_ms) for m in ep.companion.sent
                 if m.get_type() in ("LOCAL_POSITION_NED", "ATTITUDE")]
    assert companion == [("LOCAL_POSITION_NED", (start + 21) * dt), ("ATTITUDE", (start + 21) * dt)]
    assert ep.companion.only("HEARTBEAT") or ep.companion.only("NAMED_VALUE_INT")  # the rest still flows
    _answer(ep, ep.core.time_boot_ms + 5 * dt)  # a grant without a level message is loud again
    ep.companion.clear()
    _fly_grant(ep)
    assert len(ep.companion.only("LOCAL_POSITION_NED")) == 6 and not ep.quiet_grant


def test_a_quiet_grant_with_a_level_shows_the_tick_it_stops_at(design):
    ep = _flying(design)
    _answer(ep, ep.core.time_boot_ms + 50 * ep.core.dt_ms, 1e9, quiet=True)  # near at once
    ep.companion.clear()
    _fly_grant(ep)
    assert [m.time_boot_ms for m in ep.companion.only("LOCAL_POSITION_NED")] == [ep.core.time_boot_ms]
    assert ep.ack_tick == ep.core.tick - 1


def test_a_stale_answer_releases_a_tick_waiting_near_the_setpoint_only_if_its_level_says_far(design):
    """An answer made before the tick the FC waits at (the companion answered inside its grant, from its
    wider margin) must not release a tick the companion will decide on itself."""
    ep = _flying(design)
    for _ in range(30):
        ep.core.step()
    here = _pnorm2(ep)
    ep.ack_tick = ep.core.tick - 1  # waiting at this tick, near the setpoint under the level below
    earlier = ep.core.time_boot_ms - ep.core.dt_ms
    _answer(ep, ep.core.time_boot_ms + 40 * ep.core.dt_ms, here * 1.01, answered_ms=earlier)
    assert ep.ack_tick == ep.core.tick - 1  # still waiting
    _answer(ep, ep.core.time_boot_ms + 40 * ep.core.dt_ms, here * 0.99, answered_ms=earlier)
    assert ep.ack_tick == ep.core.tick + 40  # the tick is not near under that level: nothing to decide
    ep.ack_tick = ep.core.tick - 1
    _answer(ep, ep.core.time_boot_ms + 40 * ep.core.dt_ms, here * 1.01)  # made on this very tick
    assert ep.ack_tick == ep.core.tick + 40 and ep.grant_level == pytest.approx(here * 1.01)


def test_a_level_for_another_design_grants_nothing_past_the_tick_and_is_counted(design):
    ep = _flying(design)
    other = b"LS" + b"0" * 8 if level_name(ep.design.p) != b"LS" + b"0" * 8 else b"LS" + b"1" * 8
    _answer(ep, ep.core.time_boot_ms + 30 * ep.core.dt_ms, 1.0, name=other)
    assert ep.ack_tick == ep.core.tick and ep.grant_level is None and ep.counters["foreign_levels"] == 1


def test_a_level_from_the_ground_station_or_for_a_future_tick_does_nothing(design):
    ep = _flying(design)
    handle(ep, ep.gcs, received(level_message(ep.core.time_boot_ms, 1.0, ep.design.p)))
    assert ep.pending_level is None
    handle(ep, ep.companion, received(level_message(ep.core.time_boot_ms + 10, 1.0, ep.design.p)))
    assert ep.pending_level is None and ep.refusals == {validate.OUT_OF_RANGE: 1}
    handle(ep, ep.companion, received(mavlink.MAVLink_named_value_float_message(0, b"CP_ALPHA", 0.5)))
    assert ep.pending_level is None and not ep.refusals.get(validate.NON_FINITE)  # the log's, not ours


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_a_hostile_level_field_raises_nothing_and_never_leaves_a_bad_level(design):
    base = level_message(0, 0.5, make_endpoint(design).design.p)
    for field in ("time_boot_ms", "name", "value"):
        for value in HOSTILE:
            ep = _flying(design)
            msg = received(base)
            if field == "value" and wire_packable(value):
                msg.value = value
                msg = received(msg)
            else:
                msg = with_field(base, field, value)
            handle(ep, ep.companion, msg)
            _answer(ep, ep.core.time_boot_ms + 10 * ep.core.dt_ms)
            assert ep.core.tick <= ep.ack_tick <= ep.core.tick + 10, (field, value)
            level = ep.grant_level
            assert level is None or (isinstance(level, float) and 0.0 <= level < float("inf")), (field, value)
            assert set(ep.refusals) <= set(validate.REASONS)


# --- the supervisor's half ---------------------------------------------------------------------------
def _supervisor_in_sc_after_t_est(design):
    sup = Supervisor(design, make_governor("baseline"))
    n_est = design.ticks.n_est
    far = design.start_state.copy()
    far[0] += 3.0  # never near: SC cannot end
    for tick in range(n_est + 1):
        sup.update(tick, far)
    return sup, far


def test_sc_after_t_est_is_granted_to_the_limit_with_the_exit_hint_as_its_level(design):
    sup, far = _supervisor_in_sc_after_t_est(design)
    tick = sup.last_tick
    assert sup.mode is SRMode.SC and sup.quiet_through(tick, 50) == tick  # every tick may end SC ...
    assert sup.grant(tick, 50) == (tick + 50, sup.exit_hint())  # ... but not while the estimate is far
    assert not sup.near_exit(far, sup.exit_hint())
    assert sup.near_exit(sup.setpoint, 0.0)
    assert sup.grant(tick, 0) == (tick, None)


def test_sc_before_t_est_mc_and_rb_grants_have_no_level(design):
    sup = Supervisor(design, make_governor("baseline"))
    sup.update(0, design.start_state)
    through, level = sup.grant(0, 50)
    assert level is None and through == min(50, design.ticks.n_est - 1)
    tick = design.ticks.n_est
    sup.update(tick, design.start_state)  # at the setpoint: the checkpoint
    assert sup.mode is SRMode.MC
    through, level = sup.grant(tick, 50)
    assert level is None and through == tick + design.ticks.n_mc - 1
    assert not sup.near_exit(sup.setpoint, np.inf)  # outside SC nothing ends a grant


# --- the companion's half ----------------------------------------------------------------------------
def _companion(design, quiet: bool):
    c = CompanionLink(MemoryLink(), Supervisor(design, make_governor("baseline")), 10, max_ticks=100_000,
                      log=lambda _: None, grant_ticks=50, grant_mode="quiet" if quiet else "level")
    c.autopilot_found = True
    return c


def _tick(c, tick: int, x: np.ndarray) -> list:
    """The autopilot's estimate of ``tick``; what the companion sent back."""
    c.link.datagrams.clear()
    t_ms = tick * 10
    dispatch(c, [from_autopilot(mavlink.MAVLink_local_position_ned_message(t_ms, *x[:6].tolist())),
                 from_autopilot(mavlink.MAVLink_attitude_message(t_ms, *x[6:12].tolist()))], FLIGHT_HANDLERS)
    return c.link.sent()


def test_the_companion_answers_every_tick_a_quiet_grant_shows_it_with_the_grant_level_in_front(design):
    c = _companion(design, quiet=True)
    far = design.start_state.copy()
    far[0] += 3.0  # SC never ends
    n_est, hint = design.ticks.n_est, c.supervisor.exit_hint()
    tick, through = 0, -1
    while through < n_est - 1:  # SC before T_est: quiet grants without a level, the FC waits after each
        level, answer = _tick(c, tick, far)
        assert (level.name, level.value, level.time_boot_ms) == (level_name(design.p, True).decode(), 0.0, tick * 10)
        through = answer.time_boot_ms // 10
        assert c.supervisor.last_tick == tick and through == min(tick + 50, n_est - 1)
        tick = through + 1
    level, answer = _tick(c, tick, far)  # T_est: the level grants begin
    assert level.value == pytest.approx(hint * 1.01) and answer.time_boot_ms == (tick + 50) * 10
    near = c.supervisor.setpoint.copy()
    near[0] += math.sqrt(hint * 1.01 / design.p[0, 0])  # within the FC's level, above the exit hint
    level, answer = _tick(c, tick + 7, near)  # where the FC stopped: answered, the ticks before moved over
    assert c.supervisor.last_tick == tick + 7 and answer.time_boot_ms == (tick + 57) * 10
    assert c.supervisor.mode is SRMode.SC


def test_a_loud_companion_answers_inside_its_grant_only_near_the_exit(design):
    c = _companion(design, quiet=False)
    far = design.start_state.copy()
    far[0] += 3.0
    for tick in range(design.ticks.n_est):
        _tick(c, tick, far)
    sent = _tick(c, design.ticks.n_est, far)
    assert sent and sent[0].name == level_name(design.p).decode()  # a level grant, loud
    assert _tick(c, design.ticks.n_est + 1, far) == []  # far: the FC runs on, no answer
    assert _tick(c, design.ticks.n_est + 2, design.start_state)  # at the setpoint: the checkpoint and an answer
    assert c.supervisor.mode is SRMode.MC


# --- end to end --------------------------------------------------------------------------------------
def test_a_ground_station_watching_a_lockstep_flight_gets_every_ticks_estimate_in_order():
    """Quiet grants spare the companion's link, not the GCS link: a plain UDP client of ``fly --gcs`` receives
    LOCAL_POSITION_NED for every tick of the flight, in order (over real UDP, decoded by pymavlink after)."""
    import socket
    import threading

    from sitl import free_port, run_sr_mav, short_mission

    port = free_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", socket.SO_RCVBUF), 64 << 20)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.2)
    datagrams: list[bytes] = []
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            try:
                datagrams.append(sock.recv(65536))
            except TimeoutError:
                continue

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        out = run_sr_mav("fly", "--seed", "1", "--log", "none", "--gcs", f"udpout:127.0.0.1:{port}", "--json",
                         "--config", short_mission())  # tick by tick: the short mission's 3,700 ticks will do
    finally:
        done.set()
        reader.join()
        sock.close()
    assert out.returncode == 0, out.stderr[-2000:]
    parser = mavlink.MAVLink(None)
    times = [m.time_boot_ms for d in datagrams for m in parser.parse_buffer(d) or []
             if m.get_type() == "LOCAL_POSITION_NED"]
    assert times == sorted(times)  # in order (a re-sent tick while the FC waits repeats it)
    ticks = sorted({t // 10 for t in times})
    flown = json.loads(out.stdout)["mission_time_s"] / 0.01
    assert len(ticks) == ticks[-1] - ticks[0] + 1 > flown  # every tick, none missing
