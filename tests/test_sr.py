import numpy as np
import pytest

from sr_mav.control.design import SRTicks
from sr_mav.control.flight_software import FlightSoftware
from sr_mav.control.image import ImageStore, SoftwareImage
from sr_mav.sr.mission import run_mission
from sr_mav.sr.state_machine import SRAction, SRMode, SRStateMachine

TICKS = SRTicks(dt_control_s=0.01, n_mc=20, n_rb=1, n_est=170)


def drive(machine, ticks, sc_ok=lambda t: True, at_goal=lambda t: False):
    return [(t, a) for t in range(ticks) if (a := machine.update(t, sc_ok(t), at_goal(t))) is not None]


def test_cycle_is_timed_to_the_tick():
    machine = SRStateMachine(TICKS)
    events = drive(machine, 400)
    assert events[:4] == [(170, SRAction.CHECKPOINT), (190, SRAction.ROLLBACK), (191, SRAction.RESUME),
                          (361, SRAction.CHECKPOINT)]
    assert machine.cycle == 2


def test_sc_waits_for_the_condition_after_t_est():
    machine = SRStateMachine(TICKS)
    events = drive(machine, 300, sc_ok=lambda t: t >= 250)
    assert events[0] == (250, SRAction.CHECKPOINT)
    # the condition alone is not enough before T_est
    machine = SRStateMachine(TICKS)
    assert drive(machine, 170, sc_ok=lambda t: True) == []


def test_finish_only_at_goal_with_the_condition():
    machine = SRStateMachine(TICKS)
    events = drive(machine, 400, sc_ok=lambda t: t != 361, at_goal=lambda t: t > 200)
    assert events[-1] == (362, SRAction.FINISH)
    assert machine.mode is SRMode.DONE


def test_mission_transitions_are_timed_to_the_tick(design):
    _, trace = run_mission("baseline", 1, record=True)
    events = trace.events
    t = design.ticks
    assert events[0][1] == "checkpoint" and events[0][0] >= t.n_est
    for (t0, a0), (t1, a1) in zip(events, events[1:]):
        if a0 == "checkpoint":
            assert a1 == "rollback" and t1 - t0 == t.n_mc
        elif a0 == "rollback":
            assert a1 == "resume" and t1 - t0 == t.n_rb
        elif a0 == "resume":
            assert a1 in ("checkpoint", "finish") and t1 - t0 >= t.n_est
    assert events[-1][1] == "finish"
    # the recorded mode of each tick interval agrees with the events
    modes = trace.mode
    cp = events[0][0]
    assert modes[cp - 1] == "SC" and set(modes[cp:cp + t.n_mc]) == {"MC"} and modes[cp + t.n_mc] == "RB"


def test_rollback_holds_u_and_restores_the_checkpointed_image(design):
    fsw = FlightSoftware(design, design.start_state)
    y = np.zeros(9)
    y[:3] = design.start_ned
    for _ in range(5):
        fsw.tick(y)
    setpoint = design.start_state.copy()
    setpoint[0] += 0.1
    fsw.set_setpoint(setpoint)
    fsw.checkpoint()
    saved = fsw.image().copy()
    for _ in range(design.ticks.n_mc):  # MC: the software runs on, the estimate moves
        y[0] += 0.002
        fsw.tick(y)
    assert not np.allclose(fsw.estimate, saved.estimate)
    fsw.set_setpoint(setpoint + 5.0)  # e.g. a corrupted setpoint during MC
    u_last = fsw.last_input.copy()
    fsw.begin_rollback()
    for _ in range(design.ticks.n_rb):
        assert fsw.in_rollback
        assert np.array_equal(fsw.tick(y + 1.0), u_last)  # held, whatever is measured
    assert not fsw.in_rollback
    assert np.array_equal(fsw.estimate, saved.estimate)
    assert np.array_equal(fsw.setpoint, saved.setpoint)
    assert np.array_equal(fsw.last_input, saved.last_input)


def test_image_store_keeps_a_private_copy():
    store = ImageStore()
    with pytest.raises(RuntimeError):
        store.load()
    image = SoftwareImage(np.ones(12), np.zeros(12), np.ones(4))
    store.save(image)
    image.estimate[:] = 7.0
    assert np.array_equal(store.load().estimate, np.ones(12))


def test_the_ticks_a_lockstep_grant_covers_never_read_the_estimate(monkeypatch):
    """``Supervisor.quiet_through``: replaying a mission's updates, every tick of each grant gives no command
    and the same state with a nonsense estimate as with the real one (docs/protocol.md, grants)."""
    import copy

    import numpy as np

    from sr_mav.sr.mission import run_mission
    from sr_mav.sr.supervisor import Supervisor

    calls: list[tuple[int, np.ndarray]] = []
    original = Supervisor.update

    def recording(self, tick, estimate):
        calls.append((tick, estimate.copy()))
        return original(self, tick, estimate)

    monkeypatch.setattr(Supervisor, "update", recording)
    summary, _ = run_mission("baseline", seed=0, attack="hijack")
    monkeypatch.setattr(Supervisor, "update", original)
    from sr_mav.config import SRMavConfig
    from sr_mav.control.design import build_design
    from sr_mav.sr.governors import make_governor

    sup = Supervisor(build_design(SRMavConfig()), make_governor("baseline"))
    nonsense = np.full(12, 1e3)
    granted = checked = 0
    i = 0
    while i < len(calls):
        tick, estimate = calls[i]
        sup.update(tick, estimate)
        through = sup.quiet_through(tick, 50)
        assert tick <= through <= tick + 50
        i += 1
        if through > tick:  # (the in-process loop skips some SC ticks' updates: take the calls by tick)
            blind = copy.deepcopy(sup)
            while i < len(calls) and calls[i][0] <= through:
                t, e = calls[i]
                assert blind.update(t, nonsense) == [] and sup.update(t, e) == []
                checked, i = checked + 1, i + 1
            assert (blind.machine.mode, blind.machine.mode_start_tick, blind.machine.cycle) == (
                sup.machine.mode, sup.machine.mode_start_tick, sup.machine.cycle)
            assert np.array_equal(blind.setpoint, sup.setpoint)
            granted += 1
    assert sup.machine.cycle == summary.cycles and granted > 2 * summary.cycles
    assert checked > len(calls) / 3  # most ticks of a mission fall in a grant
