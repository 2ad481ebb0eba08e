import math

import numpy as np
import pytest

from sr_mav.control.sets import pnorm, pnorm2
from sr_mav.errors import UsageError
from sr_mav.sr.governors import (
    AnalyticGovernor,
    BaselineGovernor,
    ConservativeGovernor,
    governor_input,
    make_governor,
    next_setpoint,
)

RHO_S, RHO_M = 0.0012, 0.01


def make_input(design, error):
    sp = design.start_state
    return governor_input(sp + error, sp, design.goal_state, design.p, design.config.sr)


def random_errors(design, n=200, level=RHO_S, seed=0):
    rng = np.random.default_rng(seed)
    root_inv = np.linalg.inv(np.linalg.cholesky(design.p).T)
    for _ in range(n):
        z = rng.standard_normal(12)
        yield root_inv @ (z / np.linalg.norm(z)) * math.sqrt(level) * rng.uniform(0, 1)


def test_conservative_formula(design):
    assert ConservativeGovernor().alpha(make_input(design, np.zeros(12))) == pytest.approx(
        math.sqrt(RHO_M) - math.sqrt(RHO_S))


def test_baseline_formula(design):
    for e in random_errors(design, 20):
        assert BaselineGovernor().alpha(make_input(design, e)) == pytest.approx(math.sqrt(RHO_M) - pnorm(e, design.p))


def test_analytic_formula_puts_the_estimate_on_the_target_level(design):
    gov = AnalyticGovernor(margin=0.0)
    for e in random_errors(design, 50):
        inp = make_input(design, e)
        alpha = gov.alpha(inp)
        assert pnorm2(e - alpha * inp.direction, design.p) == pytest.approx(RHO_M, rel=1e-9)
    gov = AnalyticGovernor(margin=0.15)
    inp = make_input(design, np.zeros(12))
    assert gov.alpha(inp) == pytest.approx(math.sqrt(0.85 * RHO_M))


def test_alphas_are_ordered_conservative_baseline_analytic_within_the_sc_ball(design):
    for e in random_errors(design, 200):
        inp = make_input(design, e)
        c, b, a = (g.alpha(inp) for g in (ConservativeGovernor(), BaselineGovernor(), AnalyticGovernor(0.0)))
        assert c <= b + 1e-12 <= a + 2e-12
        # every step keeps the estimate in E(rho_m) around the new setpoint
        for alpha in (c, b, a):
            assert pnorm2(e - alpha * inp.direction, design.p) <= RHO_M * (1 + 1e-9)


def test_direction_is_p_unit_and_last_step_is_clamped_at_the_goal(design):
    inp = make_input(design, np.zeros(12))
    assert pnorm(inp.direction, design.p) == pytest.approx(1.0)
    goal = design.goal_state
    near = goal - 0.01 * inp.direction
    sp, alpha = next_setpoint(near, goal, 0.5, design.p)
    assert np.array_equal(sp, goal) and alpha == pytest.approx(0.01)
    sp, alpha = next_setpoint(design.start_state, goal, 0.05, design.p)
    assert pnorm(sp - design.start_state, design.p) == pytest.approx(0.05)
    with pytest.raises(ValueError):
        next_setpoint(design.start_state, goal, float("nan"), design.p)


def test_unknown_governor_is_a_usage_error():
    with pytest.raises(UsageError, match="unknown governor 'fast'"):
        make_governor("fast")
