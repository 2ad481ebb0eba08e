"""The validation of an identified design (sr_mav/control/validation.py): its judgement, its narrowing, its
record in the design file, the companion's gate, and the policy's shield following a validated margin."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sr_mav.config import SRMavConfig
from sr_mav.control.design_file import UnvalidatedDesign, design_document, load_design, read_design, write_design
from sr_mav.control.validation import (
    NO_CYCLE,
    VALIDATED_BY,
    FlightMeasure,
    ValidationConfig,
    estimation_error,
    initial_margin,
    measure_from_audit,
    pooled,
    validated_for,
    widened,
)
from sr_mav.errors import ConfigError
from sr_mav.sr.governors import Shield, governor_input, governor_names
from tests.sitl import free_port, run_sr_mav

CFG = ValidationConfig(cycles=20)
RHO_S, RHO_M = 0.0012, 0.01


def measure(governor: str, mc: float, cycle: float, cycles: int = 40, margin: float = 0.2,
            rho_m: float = RHO_M, est: tuple[float, float] = (0.0, 0.0), error: float = 0.0) -> FlightMeasure:
    """A flight's figures: on truth ``mc``, ``cycle``; on the estimate ``est``; the estimation error."""
    return FlightMeasure(governor, rho_m, margin, cycles, mc, cycle, int(mc > rho_m), int(cycle > 1), "truth",
                         ["x.mcap"], est[0], est[1], error)


def test_every_registered_governor_is_covered_by_a_validation_flight():
    assert set(VALIDATED_BY) == set(governor_names())


def test_a_flight_passes_only_within_its_bounds_and_with_enough_cycles():
    assert measure("analytic", 0.0090, 0.5).passed(CFG)
    assert not measure("analytic", 0.0092, 0.5).passed(CFG)  # above rho_m / 1.1
    assert not measure("analytic", 0.0050, 0.95).passed(CFG)  # a cycle above 1 / 1.1
    assert not measure("analytic", 0.0050, 0.5, cycles=19).passed(CFG)
    # the paper's baseline steps to the edge of E(rho_m) on the estimate: its MC bound is rho_m itself
    assert measure("baseline", 0.0099, 0.5, margin=0.0).passed(CFG)
    assert not measure("baseline", 0.0101, 0.5, margin=0.0).passed(CFG)
    assert not measure("baseline", 0.0095, 0.5, margin=0.1).passed(CFG)  # a widened one: with the headroom


def test_a_failure_widens_the_familys_margin_in_proportion_to_its_overshoot():
    m = measure("analytic", 0.0098, 0.011, est=(0.0098, 0.011))
    (margin, rho_m), note = widened(m, CFG)
    assert rho_m == RHO_M and "step_margin 0.2 -> " in note
    mc, _ = m.predicted(CFG, margin, rho_m)  # the smallest margin on the 0.01 grid that puts it at rho_m / 1.21
    assert mc <= RHO_M / 1.21 < m.predicted(CFG, margin - 0.01, rho_m)[0]
    # the paper's baseline (margin 0) overshooting its MC windows gets a paper_rule_margin
    (margin, _), note = widened(measure("baseline", 0.0105, 0.5, margin=0.0, est=(0.0105, 0.011)), CFG)
    assert margin > 0 and "paper_rule_margin 0 -> " in note


def test_a_flight_with_no_cycle_is_refused_with_the_reason_not_widened():
    """The reference design on PX4 SIH: the SC condition never holds, nothing is measured, nothing to widen."""
    levels, note = widened(measure("baseline", 0.0, 0.0, cycles=0, margin=0.0), CFG)
    assert levels is None and note == NO_CYCLE and "rho_s" in note
    levels, note = widened(measure("analytic", 0.0, 0.0, cycles=3), CFG)
    assert levels is None and note == "only 3 cycles flown (fewer than 20)"


def test_an_estimation_error_that_leaves_no_room_under_rho_m_widens_rho_m():
    """The yaw of a fresh ArduCopter boot's EKF: 0.089 in the P-norm, against sqrt(rho_m) = 0.1."""
    m = measure("analytic", 0.0095, 0.011, est=(0.0085, 0.009), error=0.04)
    assert not m.predicted_ok(CFG)  # (sqrt(0.0085) + 2 x 0.04)^2 = 0.0296 > rho_m
    (margin, rho_m), note = widened(m, CFG)
    assert rho_m > RHO_M and "rho_m 0.01 -> " in note and margin <= CFG.max_margin
    mc, cycle = m.predicted(CFG, margin, rho_m)
    assert mc <= rho_m / 1.21 and cycle <= 1 / 1.21
    # an error that fills even the widest rho_m: refused
    levels, why = widened(measure("analytic", 0.0095, 0.011, est=(0.0085, 0.009), error=0.4), CFG)
    assert levels is None and "no margin up to 0.8 with rho_m up to 0.5" in why
    # within bounds and predicted so, but too few cycles: refused as too short a test
    levels, why = widened(measure("baseline", 0.005, 0.5, cycles=3), CFG)
    assert levels is None and "only 3 cycles" in why


def test_the_estimation_error_is_the_q99_gap_to_the_latest_estimate():
    t_truth, t_est = np.arange(200) * 10 + 5, np.arange(200) * 10
    x_est, x_truth = np.zeros((200, 12)), np.zeros((200, 12))
    x_truth[:, 0] = 0.01 * np.arange(200) / 199  # 0 to 1 cm off, evenly
    x_truth[77, 0] = 0.5  # one truth sample against a stale estimate
    got = estimation_error(t_truth, x_truth, t_est, x_est, 4 * np.eye(12))
    gaps = np.sort(np.abs(x_truth[:, 0]))
    assert got == pytest.approx(2 * np.sqrt(np.quantile(gaps ** 2, 0.99))) and got < 2 * 0.02  # not the 0.5
    x_est[1:, 0] = 9.0  # stamped after: a truth sample is paired with the estimate at or before it
    assert estimation_error(t_truth[:1], x_truth[:1], t_est, x_est, np.eye(12)) == pytest.approx(0.0)
    assert estimation_error(t_truth[:0], x_truth[:0], t_est, x_est, np.eye(12)) == 0.0


def test_pooled_flights_keep_the_worst_and_sum_the_counts():
    a, b = measure("analytic", 0.008, 0.3, cycles=12), measure("analytic", 0.011, 0.2, cycles=9)
    p = pooled([a, b])
    assert (p.cycles, p.mc_max, p.cycle_max, p.mc_above_rho_m, len(p.logs)) == (21, 0.011, 0.3, 1, 2)


def test_the_measure_of_an_audit_is_on_truth_when_every_step_has_it():
    rows = [{"mc_max": 0.004, "cycle_max": 0.006, "mc_max_truth": 0.005, "cycle_max_truth": 0.007},
            {"mc_max": 0.011, "cycle_max": 0.012, "mc_max_truth": 0.009, "cycle_max_truth": 1.2}]
    m = measure_from_audit("baseline", RHO_M, 0.2, {"rows": rows}, "l.mcap")
    assert (m.on, m.cycles, m.mc_max, m.cycle_max, m.mc_above_rho_m, m.cycles_outside_e1) == \
        ("truth", 2, 0.009, 1.2, 0, 1)
    rows[1]["mc_max_truth"] = None
    m = measure_from_audit("baseline", RHO_M, 0.2, {"rows": rows}, "l.mcap")
    assert (m.on, m.mc_max, m.mc_above_rho_m) == ("estimate", 0.011, 1)


def test_the_first_margin_is_what_the_position_fit_leaves_out():
    assert initial_margin({"north": 96.8, "east": 96.1, "down": 78.3, "yaw": 10.0}, 0.15) == 0.217
    assert initial_margin({"north": 99.0, "east": 99.5, "down": 98.0}, 0.15) == 0.15  # our own loop: the floor
    assert initial_margin({"north": 27.0, "east": None, "down": float("nan")}, 0.15) == 0.6  # capped


@pytest.fixture(scope="module")
def fitted():
    """One fit of our own simulated loop (as tests/test_identify.py flies it)."""
    from sr_mav.control.design import build_design
    from sr_mav.control.identify import fit_closed_loop, identified_p, step_plan
    from sr_mav.sr.identify_flight import fly_step_plan
    from tests.test_identify import IDENT

    config = SRMavConfig()
    design = build_design(config)
    fit = fit_closed_loop(fly_step_plan(design, step_plan(design.start_ned, 0.0, IDENT), seed=0, keep=0.6), IDENT)
    return fit, identified_p(fit, config, IDENT)


@pytest.fixture()
def design_path(tmp_path, fitted):
    """A function writing a design file of that fit with the given validation record."""
    return lambda validation: _design(tmp_path, fitted, validation)


def _design(tmp_path, fitted, validation):
    fit, ident = fitted
    doc = design_document(fit, ident, {"url": "udpin:0.0.0.0:14550", "autopilot": "sr-mav sim"},
                          sr={"rho_s": RHO_S, "rho_m": RHO_M, "step_margin": 0.3}, validation=validation)
    return write_design(tmp_path / "d.json", doc)


def _record(baseline: bool, analytic: bool) -> dict:
    return {"passed": baseline or analytic, "governors": {
        "baseline": {"passed": baseline, "reason": "" if baseline else "its MC windows reach 0.0105"},
        "analytic": {"passed": analytic, "reason": ""}}}


def test_the_companion_gate_follows_the_record(design_path):
    path = design_path(_record(baseline=False, analytic=True))
    for name in ("analytic", "rl", "early-exit", "rl-early-exit"):
        assert load_design(path, governor=name).p.shape == (12, 12)
    for name in ("baseline", "conservative"):
        with pytest.raises(UnvalidatedDesign, match=f"not validated for {name}: .*0.0105"):
            load_design(path, governor=name)
    assert load_design(path).config.sr.step_margin == 0.3  # no governor named, no gate (the validation flights)
    assert validated_for(None, "analytic")[0] is False


def test_the_companion_refuses_an_unvalidated_design_in_one_line(design_path):
    path = design_path(None)
    out = run_sr_mav("companion", "--design", str(path), "--governor", "analytic", "--connect-timeout", "1")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    line = out.stderr.strip()
    assert "\n" not in line and "has no validation record" in line and "--allow-unvalidated" in line
    out = run_sr_mav("companion", "--design", str(path), "--allow-unvalidated", "--connect-timeout", "1",
                     "--connect", f"udpin:127.0.0.1:{free_port()}")
    assert out.returncode == 2 and "no autopilot heartbeat" in out.stderr  # past the gate, to the link


@pytest.mark.parametrize("validation, fragment", [
    ([], "validation must be an object"),
    ({"governors": []}, "validation must be an object"),
    ({"governors": {"warp": {"passed": True}}}, "unknown 'warp'"),
    ({"governors": {"baseline": {"passed": 1}}}, "true/false passed"),
    ({"governors": {"baseline": {"passed": False, "reason": "x" * 2000}}}, "at most 1000"),
    ({"governors": {"baseline": {"passed": False, "reason": "a\x1b[2Jb"}}}, "printable"),
])
def test_a_crafted_validation_record_is_one_clear_error(design_path, validation, fragment):
    path = design_path(_record(True, True))
    doc = json.loads(path.read_text())
    doc["validation"] = validation
    path.write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match=fragment):
        read_design(path)


@pytest.mark.parametrize("value, ok", [(0.0, True), (0.4, True), (-0.1, False), (1.0, False),
                                       (float("nan"), False), (True, False), ("0.2", False)])
def test_the_design_files_step_margin_is_checked(design_path, value, ok):
    path = design_path(_record(True, True))
    doc = json.loads(path.read_text())
    doc["sr"]["step_margin"] = value
    path.write_text(json.dumps(doc))  # (NaN as Python's json writes it: the reader must refuse it)
    if ok:
        assert read_design(path)["sr"]["step_margin"] == value
    else:
        with pytest.raises(ConfigError, match="step_margin|NaN is not a number"):
            read_design(path)


def test_a_policys_shield_follows_a_validated_margin_wider_than_its_own():
    config = SRMavConfig()
    p = np.eye(12)
    goal, sp = np.zeros(12), np.zeros(12)
    goal[0] = 10.0
    est = sp.copy()
    est[0] = 0.01
    trained = Shield(0.15, widen_to_design=True)
    plain = Shield(0.15)
    at_default = governor_input(est, sp, goal, p, config.sr)
    assert trained(1.0, at_default) == plain(1.0, at_default)  # the default margin: the same bits
    wide = governor_input(est, sp, goal, p, config.replace(sr={"step_margin": 0.4}).sr)
    assert trained(1.0, wide) < plain(1.0, wide)
    assert trained(1.0, wide) == Shield(0.4)(1.0, wide)


def test_the_paper_rule_margin_shrinks_baseline_and_conservative_and_is_zero_by_default():
    from sr_mav.sr.governors import BaselineGovernor, ConservativeGovernor

    config = SRMavConfig()
    assert config.sr.paper_rule_margin == 0.0
    p, goal, sp, est = np.eye(12), np.zeros(12), np.zeros(12), np.zeros(12)
    goal[0], est[1] = 10.0, 0.02
    inp = governor_input(est, sp, goal, p, config.sr)
    assert BaselineGovernor().alpha(inp) == np.sqrt(config.sr.rho_m) - np.linalg.norm(est)  # the paper's, bit for bit
    assert ConservativeGovernor().alpha(inp) == np.sqrt(config.sr.rho_m) - np.sqrt(config.sr.rho_s)
    wide = governor_input(est, sp, goal, p, config.replace(sr={"paper_rule_margin": 0.36}).sr)
    assert BaselineGovernor().alpha(wide) == pytest.approx(np.sqrt(0.64 * config.sr.rho_m) - 0.02)
    assert ConservativeGovernor().alpha(wide) == pytest.approx(np.sqrt(0.64 * config.sr.rho_m) - np.sqrt(0.0012))


def test_a_design_files_paper_rule_margin_reaches_the_governors(design_path):
    path = design_path(_record(True, True))
    doc = json.loads(path.read_text())
    doc["sr"]["paper_rule_margin"] = 0.25
    path.write_text(json.dumps(doc))
    assert load_design(path, governor="baseline").config.sr.paper_rule_margin == 0.25


def test_another_boot_is_predicted_per_truth_sample_with_the_errors_measured_alignment():
    """A step along x, an estimation error along yaw: they do not add up as the triangle inequality would."""
    from sr_mav.control.validation import error_samples

    p = np.eye(12)
    t = np.arange(0, 1000, 20)
    sp0, sp1 = np.zeros(12), np.zeros(12)
    sp1[0] = 1.0
    est = np.zeros((len(t), 12))
    est[:, 0] = 1.0 + 0.1 * np.exp(-t / 200.0)  # overshoot along x after the step at t = 0 ms
    truth = est.copy()
    truth[:, 8] = 0.05  # the estimator's yaw 0.05 rad off
    s = error_samples(t, truth, t, est, p, np.array([0]), np.array([sp0, sp1]), 200, None)
    assert s.in_mc.sum() == 11 and np.allclose(s.cross, 0.0) and np.allclose(s.err, 0.0025)
    mc, cycle = s.predicted(1.0, 2.0)
    assert mc == pytest.approx(0.01 + 4 * 0.0025) and cycle == mc  # 0.1^2 + (2 x 0.05)^2: in quadrature
    mc_scaled, _ = s.predicted(0.25, 2.0)
    assert mc_scaled == pytest.approx(0.25 * 0.01 + 0.01)
    truth[:, 0] += 0.05  # an error along the overshoot: the cross term counts, whatever its sign
    aligned = error_samples(t, truth, t, est, p, np.array([0]), np.array([sp0, sp1]), 200, None)
    assert aligned.predicted(1.0, 2.0)[0] == pytest.approx((0.1 + 2 * 0.05) ** 2 + 4 * 0.0025, rel=1e-6)


def test_the_reference_design_file_is_the_configurations_own_design(tmp_path):
    """``sr-mav design --out``: our loop's P and levels as a design file, unvalidated, that loads back as the
    same design (what ``identify --design`` validates on another autopilot)."""
    from sr_mav.control.design import build_design

    path = tmp_path / "reference.json"
    out = run_sr_mav("design", "--out", str(path), "--json")
    assert out.returncode == 0 and "identify --design" in out.stderr, out.stderr
    assert "rho_m" in json.loads(out.stdout)  # the report is still the one JSON object on stdout
    doc = read_design(path)
    ours = build_design()
    assert doc["validation"] is None and doc["sr"]["rho_m"] == ours.config.sr.rho_m
    assert np.allclose(doc["p"], ours.p, rtol=0, atol=1e-12) and np.allclose(doc["a_c"], ours.a_cl)
    assert np.allclose(load_design(path).p, ours.p, rtol=0, atol=1e-12)
    with pytest.raises(UnvalidatedDesign):
        load_design(path, governor="baseline")
    again = run_sr_mav("design", "--out", str(path))
    assert again.returncode == 2 and "exists" in again.stderr.strip().splitlines()[-1]


def test_identify_design_refuses_what_it_cannot_validate_before_it_connects(tmp_path):
    path = tmp_path / "reference.json"
    assert run_sr_mav("design", "--out", str(path)).returncode == 0
    port = f"udpin:127.0.0.1:{free_port()}"
    cases = [
        (("--design", str(path), "--out", str(tmp_path / "v.json"), "--no-validate"), "cannot go with --no-validate"),
        (("--design", str(path), "--out", str(path)), "is the --design file"),
        (("--design", str(tmp_path / "none.json"), "--out", str(tmp_path / "v.json")), "none.json"),
    ]
    wide = tmp_path / "wide.toml"
    wide.write_text("[control.box]\nposition_xy_m = 4.0\n")
    cases.append((("--design", str(path), "--out", str(tmp_path / "v.json"), "--config", str(wide)), "safety box"))
    for args, fragment in cases:
        out = run_sr_mav("identify", "--connect", port, "--connect-timeout", "1", *args)
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2 and "Traceback" not in out.stderr and len(lines) == 1, out.stderr
        assert fragment in lines[0], lines[0]
