import numpy as np
import pytest
from sitl import mission_section

from sr_mav.config import SRMavConfig
from sr_mav.control.design import min_mission_time_s
from sr_mav.errors import UsageError
from sr_mav.sr.mission import run_mission

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def missions():
    return {(g, s): run_mission(g, s)[0] for g in ("conservative", "baseline", "analytic") for s in SEEDS}


@pytest.mark.parametrize("seed", SEEDS)
def test_baseline_mission_is_safe_and_reaches_the_goal(missions, seed):
    s = missions[("baseline", seed)]
    assert s.reached_goal and not s.terminated
    assert not s.left_safe_set and s.max_pnorm < 1.0
    assert s.safety_violations == 0 and s.max_pnorm_mc <= 0.01
    assert s.final_error_m < 0.15
    assert s.max_pnorm >= s.max_pnorm_mc >= s.b_point_max >= s.b_point_mean > 0


@pytest.mark.parametrize("seed", SEEDS)
def test_cycle_counts_follow_the_alpha_ordering(missions, seed):
    c, b, a = (missions[(g, seed)].cycles for g in ("conservative", "baseline", "analytic"))
    assert c >= b >= a


def test_no_mission_beats_the_bound(missions, design):
    bound = min_mission_time_s(design)
    for s in missions.values():
        assert s.reached_goal
        assert s.mission_time_s >= bound
        assert s.cycles >= 27


def test_analytic_governor_with_its_margin_stays_below_rho_m(missions):
    for seed in SEEDS:
        assert missions[("analytic", seed)].safety_violations == 0


def test_same_seed_same_result():
    a, _ = run_mission("baseline", 5)
    b, _ = run_mission("baseline", 5)
    c, _ = run_mission("baseline", 6)
    da, db = a.to_dict(), b.to_dict()
    da.pop("wall_s"), db.pop("wall_s")
    assert da == db
    assert c.max_pnorm != a.max_pnorm


def test_noise_free_mission_is_deterministic_and_safe():
    s, _ = run_mission("baseline", 0, SRMavConfig().replace(noise={"sigma": 0.0}))
    assert s.reached_goal and s.safety_violations == 0


def test_bad_seed_is_a_usage_error():
    with pytest.raises(UsageError):
        run_mission("baseline", -3)


@pytest.mark.parametrize("seed, attack", [(0, None), (3, None), (1, "hijack")])
def test_compiled_sc_ticks_equal_the_per_tick_path(seed, attack):
    """Recording a trace forces the per-tick path; without it SC ticks run compiled. Same numbers, tick by tick:
    the short mission of tests/sitl.py (13-14 SC phases) shows it as well as the reference path."""
    config = SRMavConfig().replace(mission=mission_section())
    fast, _ = run_mission("analytic", seed, config, attack=attack)
    slow, trace = run_mission("analytic", seed, config, attack=attack, record=True)
    a, b = fast.to_dict(), slow.to_dict()
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b
    assert len(trace.t_s) == round(slow.mission_time_s / 0.01)  # every tick went through the slow path


@pytest.mark.parametrize("noise", [None, 0.02])
def test_the_fc_cores_compiled_tick_equals_its_five_call_path(noise):
    """An armed FC core steps an ordinary tick in one compiled call (``ControlTick``); with it switched off
    the same core runs sensors, LQR, observer, rotors and plant call by call. 3,000 ticks through setpoint
    steps and a rollback: state, estimate, output, noise row and monitor agree bit for bit at every tick."""
    from sr_mav.control.design import build_design
    from sr_mav.sr.fc_core import FlightControllerCore

    config = SRMavConfig() if noise is None else SRMavConfig().replace(noise={"sigma": noise})
    design = build_design(config)
    cores = [FlightControllerCore(design, seed=7, companion_timeout_ticks=None) for _ in range(2)]
    cores[1].control_tick.usable = False
    for core in cores:
        core.arm(True)
        core.set_mode(4)
    assert cores[0].control_tick.usable
    for tick in range(3000):
        if tick % 500 == 100:
            for core in cores:
                core.sr_checkpoint(tick // 500 + 1, core.legit_setpoint + np.array([0.3, -0.2, -0.25] + [0.0] * 9))
        for core in cores:
            core.step()
        a, b = cores
        assert np.array_equal(a.truth, b.truth) and np.array_equal(a.estimate, b.estimate), tick
        assert np.array_equal(a.last_output, b.last_output) and a.sensors.row == b.sensors.row, tick
        assert a.monitor.last == b.monitor.last and a.sr_mode == b.sr_mode, tick
    restored = [sum(e.kind == "restored" for e in core.events) for core in cores]
    assert restored[0] == restored[1] == 6  # each checkpoint's window ended in a rollback (the five-call path)


def test_a_goal_float32_cannot_hold_is_still_reached():
    """Setpoints go out as float32 rounded never past the step: a 1.4 m goal used to stay one float32 step
    away for ever (the mission ran to its time limit). The goal is now the float32 the wire carries."""
    from sr_mav.sr.wire import wire_round

    assert float(wire_round([1.4])[0]) != 1.4  # the point of the test: 1.4 is not a float32
    config = SRMavConfig().replace(mission={"start": [1.0, 1.0, 1.0], "goal": [1.4, 1.4, 1.4], "max_time_s": 30.0})
    summary, _ = run_mission("baseline", 0, config)
    assert summary.reached_goal and summary.mission_time_s < 30.0
    assert abs(summary.final_error_m) < 0.2


def test_the_cycle_maximum_holds_its_mc_window_b_point_included():
    """r_mpn (the env's reward) is the cycle's largest ||x - x_sp||_P^2: never below its MC window's maximum,
    whose first sample is the B point taken at the checkpoint itself."""
    from sr_mav.control.design import build_design
    from sr_mav.sr.governors import AnalyticGovernor
    from sr_mav.sr.mission import MissionLoop

    loop, governor, cycles = MissionLoop(build_design(), 0, None, "analytic"), AnalyticGovernor(margin=0.0), 0
    while loop.advance() == "decision" and cycles < 15:
        if loop.fc.monitor.mc_max:
            assert loop.cycle_max_pnorm >= loop.fc.monitor.mc_max[-1]
            cycles += 1
        loop.decide(governor.alpha(loop.pending))
    assert cycles == 15
