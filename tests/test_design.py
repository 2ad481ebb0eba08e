import numpy as np
import pytest

from sr_mav.config import SRMavConfig
from sr_mav.control.design import (
    build_design,
    longest_safe_t_mc_s,
    min_mission_cycles,
    min_mission_time_s,
    reach_bound_curve,
    required_t_est_s,
    rotor_constraint_rows,
)
from sr_mav.control.reference import authors_design, compare_with_authors
from sr_mav.control.sets import support
from sr_mav.errors import ConfigError


def test_closed_loop_and_observer_are_stable(design):
    assert np.linalg.eigvals(design.a_cl).real.max() < 0
    assert np.abs(np.linalg.eigvals(design.ad - design.l @ design.c)).max() < 1


def test_lyapunov_residual_of_p_is_negative_semidefinite(design):
    # E(1) is invariant: (A-BK)' P + P (A-BK) <= 0 (up to solver tolerance)
    lyap = design.a_cl.T @ design.p + design.p @ design.a_cl
    assert np.linalg.eigvalsh(0.5 * (lyap + lyap.T)).max() < 1e-6
    assert np.linalg.eigvalsh(design.p).min() > 0


def test_e1_lies_in_the_safety_box(design):
    box = np.array(design.config.control.box.half_widths())
    reach = np.array([support(design.p, 1.0, e) for e in np.eye(12)])
    assert np.all(reach <= box * (1 + 1e-6))


def test_e1_respects_the_input_bounds(design):
    """On E(1), u = u_hover - K e keeps every rotor in [0, f_max] and every channel in [u_min, u_max]."""
    rows, headroom = rotor_constraint_rows(design.airframe, design.k, 1.0)
    f_hover = design.airframe.hover_rotor_thrusts()
    reach = np.array([support(design.p, 1.0, r) for r in rows])
    assert np.all(f_hover - reach >= -1e-6)
    assert np.all(f_hover + reach <= design.airframe.rotor_max_thrust_n + 1e-6)
    # sampled boundary points, exactly on E(1)
    rng = np.random.default_rng(0)
    root_inv = np.linalg.inv(np.linalg.cholesky(design.p).T)
    for _ in range(2000):
        z = rng.standard_normal(12)
        e = root_inv @ (z / np.linalg.norm(z))
        assert e @ design.p @ e == pytest.approx(1.0)
        u = design.u_hover - design.k @ e
        f = np.linalg.solve(design.airframe.mixer(), u)
        assert f.min() >= -1e-6 and f.max() <= design.airframe.rotor_max_thrust_n + 1e-6
        assert np.all(u >= design.u_min - 1e-6) and np.all(u <= design.u_max + 1e-6)


def test_box_only_p_violates_rotor_limits_which_is_why_they_are_constraints(design):
    rows, _ = rotor_constraint_rows(design.airframe, design.k, 1.0)
    reach = max(support(design.p_box_only, 1.0, r) for r in rows)
    assert reach > design.airframe.rotor_max_thrust_n  # far beyond the 1.96 N headroom


def test_reproduces_the_authors_k_and_p():
    result = compare_with_authors(build_design().airframe, 1.0, 100.0)
    assert result["k_rel_error"] < 1e-9
    assert result["p_rel_error"] < 1e-5
    _, p_ref, _ = authors_design()
    d = np.zeros(12)
    d[:3] = np.array([1.0, 1.0, -1.0]) / np.sqrt(3)
    assert np.sqrt(d @ p_ref @ d) == pytest.approx(0.488, abs=5e-4)


def test_min_mission_time_formula(design):
    t = design.ticks
    assert (t.n_est, t.n_mc, t.n_rb) == (170, 20, 1)
    alpha_max = np.sqrt(0.0012) + np.sqrt(0.01)
    n = int(np.ceil(design.mission_distance_p / alpha_max))
    assert min_mission_cycles(design) == n
    assert min_mission_time_s(design) == pytest.approx(1.7 + n * 1.91)


def test_reach_bound_grows_and_limits_t_mc(design):
    t, bound = reach_bound_curve(design, horizon_s=0.3)
    assert bound[0] == pytest.approx(np.sqrt(design.config.sr.rho_m))
    assert np.all(np.diff(bound) >= -1e-12)
    t_mc = longest_safe_t_mc_s(design)
    i = int(round((t_mc + design.config.sr.t_rb_s) / design.config.control.dt_plant_s))
    assert bound[i] <= 1.0 < bound[i + 1]


def test_t_est_is_where_the_observer_error_has_shrunk(design):
    t_est = required_t_est_s(design)
    assert 0 < t_est < np.inf
    # a weaker requirement needs less time
    loose = build_design(SRMavConfig().replace(sr={"rho_s": 0.005}))
    assert required_t_est_s(loose) <= t_est


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"sr": {"rho_s": 0.02}}, "rho_s < rho_m"),
        ({"sr": {"t_mc_s": 0.205}}, "whole number"),
        ({"control": {"r_weight": -1.0}}, "positive definite"),
        ({"control": {"box": {"velocity_m_s": 0.0}}}, "half-width"),
        ({"noise": {"sensors": "sonar"}}, "unknown sensor suite"),
        ({"mission": {"goal": [1.0, 1.0, 1.0]}}, "same point"),
    ],
)
def test_inconsistent_configs_are_refused(overrides, message):
    with pytest.raises(ConfigError, match=message):
        build_design(SRMavConfig().replace(**overrides))


def test_unknown_config_keys_are_refused():
    with pytest.raises(ConfigError, match="unknown setting config.sr.t_mx_s"):
        SRMavConfig().replace(sr={"t_mx_s": 1.0})


def test_iris_airframe_designs_too():
    d = build_design(SRMavConfig(airframe="iris"))
    assert d.airframe.mass_kg == 1.5
    assert np.linalg.eigvals(d.a_cl).real.max() < 0


def test_zero_order_hold_is_scipy_signals_to_the_bit():
    import numpy as np
    import scipy.signal

    from sr_mav.config import SRMavConfig
    from sr_mav.control.design import build_design
    from sr_mav.control.lqr import discretize

    design = build_design(SRMavConfig())
    rng = np.random.default_rng(0)
    for a, b, dt in [(design.a, design.b, 0.01), (rng.normal(size=(5, 5)), rng.normal(size=(5, 2)), 0.037)]:
        ad, bd = discretize(a, b, dt)
        ref_a, ref_b, *_ = scipy.signal.cont2discrete((a, b, np.eye(a.shape[0]), np.zeros_like(b)), dt, method="zoh")
        assert np.array_equal(ad, ref_a) and np.array_equal(bd, ref_b)


def test_design_text_names_the_attacker_t_mc_is_certified_against(design):
    from sr_mav.control.design_report import design_report, format_design

    text = format_design(design_report(design, reference_check=False))
    assert "NOT safe" not in text and "SAFE" not in text
    line = next(ln for ln in text.splitlines() if ln.startswith("T_MC = 200 ms"))
    assert "keeps the state in E(1) against an attacker limited to 4.06 % of each rotor's headroom" in line
    assert "against full actuator authority T_MC would have to be <= 8.0 ms" in line


@pytest.mark.parametrize("authority, expected", [
    (1.0, "T_MC = 5 ms keeps the state in E(1) against an attacker with full actuator authority; "
          "the longest T_MC certified against it is 8.0 ms"),
    (0.0, "T_MC = 5 ms is certified against no attacker"),
])
def test_design_text_at_the_ends_of_the_authority_range(authority, expected):
    from sr_mav.control.design_report import t_mc_lines

    lines = t_mc_lines({"T_MC": 0.005, "t_mc_max_s": 0.008, "certified_attack_authority": authority})
    assert lines[0].startswith(expected)
