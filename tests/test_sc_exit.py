"""The SC exit rules (``[sr] sc_exit``): one rule for the supervisor, the FC's checkpoint check and the audit."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from sitl import run_sr_mav

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.control.sets import pnorm, pnorm2
from sr_mav.errors import UsageError
from sr_mav.sr.fc_core import ACCEPTED, DENIED, FlightControllerCore
from sr_mav.sr.governors import EarlyExitGovernor, governor_input, next_setpoint
from sr_mav.sr.mission import run_mission
from sr_mav.sr.sc_exit import SCExitRule, admitted_steps
from sr_mav.sr.supervisor import Supervisor
from sr_mav.sr.wire import GUIDED

GOVERNED = SRMavConfig().replace(sr={"sc_exit": "governed"})


@pytest.fixture(scope="module")
def governed_design():
    return build_design(GOVERNED)


def lagging(design, scale: float):
    """An estimate ``scale`` (P-norm) behind the start setpoint, against the direction to the goal."""
    sp = design.start_state
    inp = governor_input(sp, sp, design.goal_state, design.p, design.config.sr)
    return sp - scale * inp.direction


def test_the_paper_rule_is_eq_setpoint_condition(design):
    rule = SCExitRule.from_design(design)
    sp = design.start_state
    for scale in (0.5, 0.99, 1.01, 2.0):
        est = lagging(design, scale * math.sqrt(design.config.sr.rho_s))
        inp = governor_input(est, sp, design.goal_state, design.p, design.config.sr)
        assert rule.exit_ready(inp, level=100.0) is (scale < 1)  # a level changes nothing under paper
        assert rule.bound(0.5, inp) == 0.5 and inp.min_step == 0.0
    assert rule.checkpoint_problem(0, sp, sp, sp + 1.0, design.goal_state, design.p) is None


def test_the_governed_rule_admits_a_step_of_at_least_the_minimum_inside_e_step_level(governed_design):
    d = governed_design
    rule, sr, sp = SCExitRule.from_design(d), d.config.sr, d.start_state
    assert rule.min_step == pytest.approx(0.5 * (math.sqrt(sr.rho_m) - math.sqrt(sr.rho_s)))
    assert rule.step_level == pytest.approx(0.85 * sr.rho_m)
    for lag, ready in ((0.02, True), (0.05, True), (math.sqrt(rule.step_level) - rule.min_step * 1.01, True),
                       (math.sqrt(rule.step_level) - rule.min_step * 0.99, False)):
        inp = governor_input(lagging(d, lag), sp, d.goal_state, d.p, sr)
        assert rule.exit_ready(inp, level=1.0) is ready, lag
        if ready:
            lo, hi = admitted_steps(inp)
            assert lo == pytest.approx(rule.min_step, rel=1e-3)
            assert hi == pytest.approx(math.sqrt(rule.step_level) - lag)
            for asked in (0.0, 0.5 * (lo + hi), 1.0):
                alpha = rule.bound(asked, inp)
                new, _ = next_setpoint(sp, d.goal_state, alpha, d.p)
                assert lo <= alpha <= hi and pnorm2(inp.error + sp - new, d.p) <= rule.step_level * (1 + 1e-9)
    inp = governor_input(lagging(d, 0.05), sp, d.goal_state, d.p, sr)
    assert not rule.exit_ready(inp, level=sr.rho_s)  # the governor's level binds: 0.05^2 > rho_s
    assert rule.exit_ready(inp, level=3 * sr.rho_s)


def fc_in_sc(design, ticks: int) -> FlightControllerCore:
    fc = FlightControllerCore(design, 0, companion_timeout_ticks=None)
    fc.set_mode(GUIDED)
    fc.arm(True)
    fc.tick = ticks  # SC since boot (the vehicle at rest at the start)
    return fc


def test_the_fc_refuses_what_the_governed_rule_does_not_admit(governed_design, design):
    d = governed_design
    sp, n_est = d.start_state, d.ticks.n_est
    rule = SCExitRule.from_design(d)
    inp = governor_input(sp, sp, d.goal_state, d.p, d.config.sr)
    good, _ = next_setpoint(sp, d.goal_state, 0.08, d.p)
    short, _ = next_setpoint(sp, d.goal_state, 0.5 * rule.min_step, d.p)
    far, _ = next_setpoint(sp, d.goal_state, 1.05 * math.sqrt(d.config.sr.rho_m), d.p)
    for setpoint, ticks, reason in ((good, n_est - 1, "T_est"), (short, n_est, "minimum"), (far, n_est, "rho_m")):
        fc = fc_in_sc(d, ticks)
        assert fc.sr_checkpoint(1, setpoint, fc.tick) == DENIED
        assert fc.sr_mode == "SC" and reason in fc.events[-1].detail
        paper = fc_in_sc(design, ticks)  # the paper's FC takes the same checkpoint: the rule is governed only
        assert paper.sr_checkpoint(1, setpoint, paper.tick) == ACCEPTED
    fc = fc_in_sc(d, n_est)
    assert fc.sr_checkpoint(1, good, fc.tick) == ACCEPTED and fc.sr_mode == "MC"
    assert pnorm(good - sp, d.p) == pytest.approx(0.08) and inp.min_step == pytest.approx(rule.min_step)


def test_a_governor_that_times_the_exit_needs_the_governed_rule(design):
    with pytest.raises(UsageError, match="sc_exit = \"governed\""):
        Supervisor(design, EarlyExitGovernor())


def test_the_early_exit_mission_is_faster_and_every_mc_starts_inside_e_step_level(governed_design):
    paper, _ = run_mission("analytic", 0)
    summary, trace = run_mission(EarlyExitGovernor(), 0, GOVERNED, record=True)
    assert summary.reached_goal and summary.safety_violations == 0 and not summary.left_safe_set
    assert summary.mission_time_s < 0.92 * paper.mission_time_s  # 121.55 s against 135.29 s
    d, rule = governed_design, SCExitRule.from_design(governed_design)
    checkpoints = [tick for tick, action in trace.events if action == "checkpoint"]
    assert len(checkpoints) == summary.cycles > paper.cycles
    for tick in checkpoints:  # the estimate the supervisor decided on (the trace's is the tick's end: tick - 1)
        est, new = trace.estimate[tick - 1], trace.setpoint[tick]
        assert pnorm2(np.float32(est).astype(float) - new, d.p) <= rule.step_level * (1 + 1e-6)
        assert pnorm(new - trace.setpoint[tick - 1], d.p) >= rule.min_step * (1 - 1e-4) or np.array_equal(
            new, trace.setpoint[-1])


def test_the_audit_of_a_governed_flight_checks_the_mc_start_not_rho_s(tmp_path):
    log = tmp_path / "governed.mcap"
    out = run_sr_mav("fly", "--governor", "early-exit", "--sc-exit", "governed", "--seed", "3", "--log", str(log),
                     "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    live = json.loads(out.stdout)
    mission = json.loads(run_sr_mav("mission", "--governor", "early-exit", "--sc-exit", "governed", "--seed", "3",
                                    "--json").stdout)
    assert live["cycles"] == mission["cycles"] and abs(live["mission_time_s"] - mission["mission_time_s"]) <= 0.01
    assert live["max_pnorm_mc"] == pytest.approx(mission["max_pnorm_mc"], rel=1e-3)
    report = run_sr_mav("report", str(log), "--json")
    assert report.returncode == 0, report.stderr[-2000:]
    audit = json.loads(report.stdout)["audit"]
    assert audit["ok"] and audit["timing"]["sc_exit"] == "governed", audit["violations"]
    rows = audit["rows"]
    assert audit["cycles"] == live["cycles"] and all(r["mc_start_pnorm"] is not None for r in rows if r["cp_tick"])
    assert max(r["mc_start_pnorm"] for r in rows if r["cp_tick"]) <= 0.0085 * (1 + 1e-6)
    assert any(r["sc_test_pnorm"] > 0.0012 for r in rows if r["sc_test_pnorm"] is not None)  # not the paper's exit
