import numpy as np
import pytest

from sr_mav.control.design import attack_input_vertices, certified_attack_authority, reach_bound_curve
from sr_mav.errors import UsageError
from sr_mav.sr.attacks import FreezeAttack, HijackAttack, SpoofAttack, make_attack
from sr_mav.sr.mission import run_mission


@pytest.fixture(scope="module")
def attacked():
    return {name: run_mission("baseline", 0, attack=name, record=True) for name in ("hijack", "freeze", "spoof")}


@pytest.mark.parametrize("name", ["hijack", "freeze", "spoof"])
def test_sr_keeps_every_attack_inside_e1_and_the_mission_completes(attacked, name):
    s, _ = attacked[name]
    assert s.attack == name and s.reached_goal and not s.terminated
    assert not s.left_safe_set
    assert all(v < 1.0 for v in s.max_pnorm_by_phase.values())
    assert set(s.max_pnorm_by_phase) == {"SC", "MC", "RB"}


def test_attacks_act_in_mc_windows_only(attacked, design):
    _, trace = attacked["hijack"]
    u = np.array(trace.wrench)
    modes = np.array(trace.mode)
    attack = HijackAttack(design)
    vertices = attack_input_vertices(design, attack.authority) + design.u_hover
    mc = np.nonzero(modes == "MC")[0]
    sc = np.nonzero(modes == "SC")[0]
    # every MC output is a vertex of the attacker's input set; SC outputs are the controller's own
    assert all(np.min(np.abs(vertices - u[i]).max(axis=1)) < 1e-9 for i in mc[:200])
    assert sum(np.min(np.abs(vertices - u[i]).max(axis=1)) < 1e-9 for i in sc) == 0


def test_hijack_is_bounded_by_the_certified_authority(design):
    a = certified_attack_authority(design)
    assert 0 < a < 1
    sr = design.config.sr
    t, bound = reach_bound_curve(design, horizon_s=sr.t_mc_s + sr.t_rb_s, authority=a)
    assert bound[-1] == pytest.approx(1.0, rel=1e-9)  # T_MC is exactly certified for that attacker
    f = np.linalg.solve(design.airframe.mixer(), (attack_input_vertices(design, a) + design.u_hover).T)
    f_hover = design.airframe.hover_rotor_thrusts()[:, None]
    assert np.abs(f - f_hover).max() <= a * f_hover.min() + 1e-9


def test_freeze_holds_the_output_and_spoof_moves_the_setpoint_sideways(design):
    freeze = FreezeAttack(design)
    u0 = design.u_hover + 0.1
    freeze.begin(u0)
    assert np.array_equal(freeze.output(design.u_hover, design.start_state, design.start_state), u0)
    spoof = SpoofAttack(design)
    sp = spoof.setpoint(design.start_state)
    offset = sp[:3] - design.start_state[:3]
    assert np.linalg.norm(offset) == pytest.approx(5.0)
    assert abs(offset @ (design.goal_ned - design.start_ned)) < 1e-9
    big = design.u_hover + np.array([5.0, 0.5, 0.5, 0.05])
    f = np.linalg.solve(design.airframe.mixer(), spoof.output(big, sp, sp))
    hover = design.airframe.hover_rotor_thrusts()
    assert np.abs(f - hover).max() <= spoof.authority * hover.min() + 1e-9


def test_unknown_attack_is_a_usage_error(design):
    assert make_attack("none", design) is None
    with pytest.raises(UsageError, match="unknown attack 'emp'"):
        make_attack("emp", design)
