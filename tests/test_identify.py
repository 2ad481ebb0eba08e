"""Closed-loop identification (sr_mav.control.identify) on our own simulated autopilot, and the design file.

The identification flight is flown on the in-process FC core (``sr_mav.sr.identify_flight``): each tick
runs the compiled control loop of the mission's fast path (checked against ``FlightControllerCore.step``).
The reference the fit must find is the loop the FC actually flies: the sampled LQR loop ``Ad - Bd K``
(10 ms, ZOH), whose fast poles differ from the continuous ``A - BK`` by the sampling (-23.1 vs -20.0).
Tolerances: figures measured on seeds 0-4 (``docs/identify.md``), with a margin.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import scipy.linalg
from scipy.optimize import linear_sum_assignment

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.control.design_file import design_document, load_design, read_design, write_design
from sr_mav.control.identify import (
    IdentifyConfig,
    TelemetrySample,
    fit_closed_loop,
    identified_p,
    propose_levels,
    resample_segments,
    step_plan,
)
from sr_mav.control.sets import invariant_ellipsoid
from sr_mav.errors import ConfigError
from sr_mav.sr.governors import make_governor
from sr_mav.sr.identify_flight import armed_core, fast_tick, fly_step_plan
from sr_mav.sr.mission import MissionLoop

IDENT = IdentifyConfig()


def sampled_reference(design) -> np.ndarray:
    """The continuous equivalent of the loop the FC flies, ``logm(Ad - Bd K) / dt_control``."""
    return np.real(scipy.linalg.logm(design.ad - design.bd @ design.k)) / design.ticks.dt_control_s


def worst_pole_error(fitted: np.ndarray, reference: np.ndarray) -> float:
    """Largest relative distance of matched eigenvalue pairs (optimal one-to-one matching)."""
    a, b = np.linalg.eigvals(fitted), np.linalg.eigvals(reference)
    cost = np.abs(a[:, None] - b[None, :]) / np.abs(b[None, :])
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].max())


@pytest.fixture(scope="module")
def noisy():
    config = SRMavConfig()
    design = build_design(config)
    samples = fly_step_plan(design, step_plan(design.start_ned, 0.0, IDENT), seed=0, keep=0.6)
    fit = fit_closed_loop(samples, IDENT)
    return config, design, samples, fit, identified_p(fit, config, IDENT)


@pytest.fixture(scope="module")
def noiseless():
    config = SRMavConfig().replace(noise={"sigma": 0.0})
    design = build_design(config)
    fit = fit_closed_loop(fly_step_plan(design, step_plan(design.start_ned, 0.0, IDENT), seed=0), IDENT)
    return config, design, fit


def test_the_flight_helper_flies_what_the_fc_core_flies():
    design = build_design()
    slow, fast = armed_core(design, 3), armed_core(design, 3)
    target = design.start_state + np.r_[0.5, -0.5, 0.3, np.zeros(9)]
    slow.position_target(target)
    fast.position_target(target)
    for _ in range(150):
        slow.step()
        fast_tick(fast)
    assert np.allclose(fast.estimate, slow.estimate, atol=1e-12)
    assert np.allclose(fast.truth, slow.truth, atol=1e-12)
    assert np.abs(slow.estimate[:3] - design.start_ned).max() > 0.05  # it moved


def test_step_plan_steps_every_axis_both_ways_and_returns_to_hover():
    hover = np.array([1.0, 2.0, -3.0])
    plan = step_plan(hover, 0.5, IdentifyConfig(step_m=0.7, yaw_step_rad=0.1, hold_s=4.0, hover_s=6.0))
    assert len(plan) == 1 + 4 * 4
    assert plan[0][0] == 6.0 and all(h == 4.0 for h, _ in plan[1:])
    sp = np.array([s for _, s in plan])
    assert np.allclose(sp[:, [3, 4, 5, 6, 7, 9, 10, 11]], 0)
    for axis in range(3):
        offsets = sp[1 + 4 * axis: 5 + 4 * axis, axis] - hover[axis]
        assert np.allclose(offsets, [0.7, 0, -0.7, 0])
    assert np.allclose(sp[13:, 8], [0.6, 0.5, 0.4, 0.5])
    assert np.allclose(sp[-1, :3], hover)
    assert len(step_plan(hover, 0.0, IdentifyConfig(yaw_step_rad=0.0))) == 13
    wrapped = np.array([s[8] for _, s in step_plan(hover, math.pi - 0.05, IdentifyConfig(yaw_step_rad=0.1))])
    assert np.all((-math.pi <= wrapped) & (wrapped < math.pi)) and wrapped[13] == pytest.approx(-math.pi + 0.05)
    with pytest.raises(ConfigError):
        step_plan([0.0, 0.0], 0.0)
    with pytest.raises(ConfigError):
        step_plan(hover, 0.0, IdentifyConfig(step_m=0.0))


def test_resampling_splits_at_setpoint_changes_and_gaps_and_interpolates_linearly():
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0.0, 6.0, 400))
    t = t[(t < 3.5) | (t > 3.9)]  # a 0.4 s telemetry dropout
    sp_a, sp_b = np.zeros(12), np.r_[1.0, np.zeros(11)]
    samples = [TelemetrySample(ti, np.full(12, 2.0 * ti), sp_a if ti < 2.0 else sp_b) for ti in t]
    segments, setpoints, n = resample_segments(reversed(samples), dt_s=0.02, max_gap_s=0.2, min_segment_s=1.0)
    assert n == len(samples) and len(segments) == 3
    assert np.array_equal(setpoints[0], sp_a) and np.array_equal(setpoints[1], sp_b)
    first = t[t < 2.0][0]
    grid = first + 0.02 * np.arange(len(segments[0]))
    assert np.allclose(segments[0][:, 3], 2.0 * grid)  # linear data: interpolation is exact
    assert np.allclose(segments[1][:, 0], 2.0 * (t[t >= 2.0][0] + 0.02 * np.arange(len(segments[1]))) - 1.0)
    assert grid[-1] <= t[t < 2.0][-1] + 1e-12
    short = [s for s in samples if s.t_s < 2.0]
    with pytest.raises(ConfigError, match="no constant-setpoint stretch"):
        resample_segments(short, min_segment_s=5.0)


def test_noiseless_fit_recovers_the_sampled_loop(noiseless):
    config, design, fit = noiseless
    reference = sampled_reference(design)
    assert worst_pole_error(fit.a_c, reference) < 0.005  # measured 0.0009
    assert min(fit.one_step_r2.values()) > 0.9999
    assert fit.sim_fit_pct["north"] > 99.9 and fit.sim_fit_pct["east"] > 99.9 and fit.sim_fit_pct["yaw"] > 99.9
    # down: 91.6 %, the tilt-costs-thrust coupling of the horizontal steps, which the linear model lacks
    assert fit.sim_fit_pct["down"] > 85
    box = np.array(config.control.box.half_widths())
    p_fit, p_ref = invariant_ellipsoid(fit.a_c, box), invariant_ellipsoid(reference, box)
    assert np.linalg.norm(p_fit - p_ref) / np.linalg.norm(p_ref) < 1e-3  # measured 3.8e-5


def test_noisy_irregular_fit_is_close_to_the_reference(noisy):
    config, design, samples, fit, ident = noisy
    assert np.max(np.linalg.eigvals(fit.a_c).real) < 0
    assert worst_pole_error(fit.a_c, sampled_reference(design)) < 0.25  # seeds 0-4: 0.03-0.17
    assert fit.n_samples == len(samples) and fit.n_segments == 17
    assert fit.n_grid == pytest.approx(sum(h for h, _ in step_plan(design.start_ned)) / fit.dt_s, rel=0.02)
    assert fit.sim_fit_pct["north"] > 95 and fit.sim_fit_pct["east"] > 95  # seeds 0-4: 97.7-98.2
    assert fit.sim_fit_pct["down"] > 85 and fit.sim_fit_pct["yaw"] > 93  # seeds 0-4: 90.0-92.0, 96.3-96.4
    assert np.linalg.eigvalsh(ident.p).min() > 0
    rel = np.linalg.norm(ident.p - design.p_box_only) / np.linalg.norm(design.p_box_only)
    assert rel < 0.1  # seeds 0-4: 0.019-0.068 (P of the continuous A - BK, box only)
    diagonal = np.r_[np.ones(3) / math.sqrt(3), np.zeros(9)]
    assert math.sqrt(diagonal @ ident.p @ diagonal) == pytest.approx(0.488, abs=0.01)  # seeds 0-4: 0.4858-0.4910


def test_instrumental_variables_remove_the_noise_bias(noisy):
    config, design, samples, fit, ident = noisy
    plain = fit_closed_loop(samples, dataclasses.replace(IDENT, iv_iterations=0))
    reference = sampled_reference(design)
    assert worst_pole_error(fit.a_c, reference) < 0.5 * worst_pole_error(plain.a_c, reference)


def test_noise_floor_and_levels_on_our_sim(noisy):
    config, design, samples, fit, ident = noisy
    floor = ident.noise_floor
    assert 0 < floor["q50"] < floor["q90"] < floor["q99"] <= floor["max"] and floor["n"] > 1000
    assert floor["q90"] < config.sr.rho_s  # seeds 0-4: 4.5e-4 .. 4.8e-4
    levels = ident.levels
    assert levels.valid and (levels.rho_s, levels.rho_m) == (config.sr.rho_s, config.sr.rho_m)
    assert 1.0 < levels.t_est_s < 20.0 and levels.t_est_s == pytest.approx(round(levels.t_est_s / 0.01) * 0.01)
    assert levels.overrides() == {"rho_s": 0.0012, "rho_m": 0.01}
    assert levels.overrides(include_t_est=True)["t_est_s"] == levels.t_est_s


def test_levels_follow_a_noisy_hover_or_say_none_fits(noisy):
    config, design, samples, fit, ident = noisy
    jittery = np.linspace(0.0, 0.01, 1001)  # q90 = 0.009
    levels = propose_levels(jittery, fit.a_c, ident.p, config)
    assert levels.valid and levels.rho_s == pytest.approx(1.2 * 0.009)
    assert levels.rho_m / levels.rho_s == pytest.approx(0.01 / 0.0012)
    hopeless = propose_levels(np.linspace(0.0, 0.2, 1001), fit.a_c, ident.p, config)
    assert not hopeless.valid and "rho_m" in hopeless.reason and hopeless.overrides() == {}


def test_a_plan_without_yaw_steps_is_refused(noisy):
    config, design, samples, fit, ident = noisy
    no_yaw = [s for s in samples if s.x_sp[8] == 0.0]
    with pytest.raises(ConfigError, match="yaw block is not excited"):
        fit_closed_loop(no_yaw, IDENT)


def test_a_loop_that_does_not_settle_is_refused():
    t = np.arange(0.0, 20.0, 0.01)
    samples = []
    for i, sp_x in enumerate([0.0, 1.0, 0.0, 1.0]):  # every block stepped, but the error grows
        for ti in t[i * 500: (i + 1) * 500]:
            e = 0.1 * math.exp(0.2 * (ti - t[i * 500]))
            sp = np.r_[sp_x, sp_x, sp_x, np.zeros(5), sp_x, np.zeros(3)]
            samples.append(TelemetrySample(ti, sp + e, sp))
    with pytest.raises(ConfigError, match="not stable"):
        fit_closed_loop(samples, IDENT)


# --- the design file -----------------------------------------------------------------------------------


@pytest.fixture()
def document(noisy):
    config, design, samples, fit, ident = noisy
    return design_document(fit, ident, {"url": "udpin:0.0.0.0:14550", "autopilot": "sr-mav sim"},
                           sr={"rho_s": 0.002, "rho_m": 0.015, "t_est_s": 2.5},
                           box=config.control.box.half_widths())


def test_design_file_round_trip(tmp_path, noisy, document):
    config, design, samples, fit, ident = noisy
    path = write_design(tmp_path / "d.json", document)
    back = read_design(path)
    assert np.array_equal(back["p"], ident.p) and np.array_equal(back["a_d"], fit.a_d)
    assert back["source"]["autopilot"] == "sr-mav sim" and back["fit"]["sim_fit_pct"] == fit.sim_fit_pct
    loaded = load_design(path, config)
    assert np.allclose(loaded.p, ident.p, rtol=0, atol=1e-12) and loaded.p_box_only is loaded.p
    assert (loaded.config.sr.rho_s, loaded.config.sr.rho_m, loaded.config.sr.t_est_s) == (0.002, 0.015, 2.5)
    assert loaded.ticks.n_est == 250 and loaded.ticks.n_mc == design.ticks.n_mc
    assert np.array_equal(loaded.k, design.k)
    no_sr = write_design(tmp_path / "plain.json", {**document, "sr": {}})
    assert load_design(no_sr, config).config.sr == config.sr


def test_the_mission_flies_with_the_identified_design(tmp_path, noisy):
    config, design, samples, fit, ident = noisy
    path = write_design(tmp_path / "d.json", design_document(fit, ident, {}, sr=ident.levels.overrides()))
    loaded = load_design(path, config)
    governor, loop = make_governor("baseline"), MissionLoop(loaded, 0, None, "baseline")
    while (result := loop.advance()) == "decision":
        loop.decide(governor.alpha(loop.pending))
    summary = loop.summary(0.0)
    assert result == "done" and summary.safety_violations == 0 and not summary.left_safe_set
    assert 100 < summary.mission_time_s < 180  # measured 135.47 s (reference P: 139.01 s)


def test_a_source_that_is_not_strings_is_refused(noisy):
    config, design, samples, fit, ident = noisy
    with pytest.raises(ConfigError, match="source must map strings to strings"):
        design_document(fit, ident, {"url": 14550})


def test_design_file_is_never_overwritten_unless_forced(tmp_path, document):
    path = tmp_path / "d.json"
    path.write_text("keep me")
    with pytest.raises(ConfigError, match="exists"):
        write_design(path, document)
    assert path.read_text() == "keep me"
    write_design(path, document, force=True)
    assert read_design(path)["format"] == "sr-mav-design"


def _edit(doc, key, value):
    out = json.loads(json.dumps(doc))
    if value is _DELETE:
        del out[key]
    else:
        out[key] = value
    return out


def _with_p00(doc, literal: str) -> str:
    p = np.array(doc["p"])
    p[0, 0] = 12345.5
    return json.dumps(_edit(doc, "p", p.tolist())).replace("12345.5", literal)


_DELETE = object()
_NOT_SYM = np.eye(12)
_NOT_SYM[0, 1] = 0.5


@pytest.mark.parametrize(("change", "message"), [
    (lambda d: "{not json", "not valid JSON"),
    (lambda d: "[1, 2]", "must be a JSON object"),
    (lambda d: _edit(d, "format", "other"), "unknown format"),
    (lambda d: _edit(d, "version", 2), "unsupported version"),
    (lambda d: _edit(d, "version", True), "unsupported version"),
    (lambda d: _edit(d, "p", _DELETE), "missing p"),
    (lambda d: _edit(d, "dt_s", -0.02), "dt_s must be a positive number"),
    (lambda d: _edit(d, "state_order", ["x"] * 12), "state_order"),
    (lambda d: _edit(d, "a_d", np.eye(11).tolist()), "a_d must be 12x12"),
    (lambda d: _edit(d, "a_c", [["a"] * 12] * 12), "a_c must be a 12x12 matrix"),
    (lambda d: _with_p00(d, "1e999"), "p holds a non-finite number"),  # JSON reads 1e999 as inf
    (lambda d: _with_p00(d, "NaN"), "not valid JSON"),
    (lambda d: _edit(d, "p", _NOT_SYM.tolist()), "not symmetric"),
    (lambda d: _edit(d, "p", (-np.eye(12)).tolist()), "not positive definite"),
    (lambda d: _edit(d, "a_c", np.eye(12).tolist()), "not Hurwitz"),
    (lambda d: _edit(d, "sr", {"rho_s": 0.02, "rho_m": 0.01}), "0 < rho_s < rho_m < 1"),
    (lambda d: _edit(d, "sr", {"rho_s": 0.5, "rho_m": 1.5}), "0 < rho_s < rho_m < 1"),
    (lambda d: _edit(d, "sr", {"rho_s": 0.02}), "do not fit the configuration"),  # above the config's rho_m
    (lambda d: _edit(d, "sr", {"t_est_s": 1.234}), "do not fit the configuration"),  # off the 10 ms grid
    (lambda d: _edit(d, "sr", {"rho_x": 0.1}), "unknown sr setting rho_x"),
    (lambda d: _edit(d, "sr", {"rho_s": "small"}), "sr.rho_s must be a positive number"),
])
def test_bad_design_files_are_refused_with_one_clear_error(tmp_path, document, change, message):
    text = change(document)
    path = tmp_path / "bad.json"
    path.write_text(text if isinstance(text, str) else json.dumps(text))
    with pytest.raises(ConfigError, match=message):
        load_design(path, SRMavConfig())


def test_a_missing_design_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read design file"):
        load_design(tmp_path / "none.json")



def test_a_design_file_from_another_safety_box_is_refused(tmp_path, document):
    """P is the largest invariant ellipsoid in the box it was derived in: elsewhere it means nothing."""
    config = SRMavConfig()
    path = write_design(tmp_path / "d.json", {**document, "box": list(config.control.box.half_widths())})
    wider = config.replace(control={"box": {"position_xy_m": 4.0}})
    with pytest.raises(ConfigError, match="derived in the safety box"):
        load_design(path, wider)
    assert load_design(path, config).p.shape == (12, 12)
