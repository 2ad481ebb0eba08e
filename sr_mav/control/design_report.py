"""``sr-mav design``: the design of a configuration as a JSON-ready dict and as text."""

from __future__ import annotations

import numpy as np

from sr_mav.control.design import (
    Design,
    certified_attack_authority,
    longest_safe_t_mc_s,
    max_safe_step_p,
    min_mission_cycles,
    min_mission_time_s,
    required_t_est_s,
    rotor_constraint_rows,
    step_response,
)
from sr_mav.control.reference import authors_design, compare_with_authors, rel_error
from sr_mav.control.sets import support
from sr_mav.vehicle.state import INPUT_NAMES, STATE_NAMES


def design_report(design: Design, reference_check: bool = True) -> dict:
    """Every number ``sr-mav design --json`` prints (keys of DESIGN.md plus the derived bounds).

    ``reference_check=False`` leaves out the comparison with the paper authors' matrices (a semidefinite
    program, about half the time of the whole report): a flight log does not need it to be reproduced."""
    cfg = design.config
    sr, ctl = cfg.sr, cfg.control
    rows, headroom = rotor_constraint_rows(design.airframe, design.k, 1.0)
    f_hover = design.airframe.hover_rotor_thrusts()
    rotor_reach = np.array([support(design.p, 1.0, r) for r in rows])
    u_reach = np.array([support(design.p, 1.0, r) for r in design.k])
    t_mc_max = longest_safe_t_mc_s(design)
    t_est_req = required_t_est_s(design)
    report = {
        "airframe": design.airframe.name,
        "frame": "state in local NED (z down); mission points below in the paper's frame (altitude up)",
        "state_order": list(STATE_NAMES),
        "input_order": list(INPUT_NAMES),
        "sensors": cfg.noise.sensors,
        "noise_sigma": cfg.noise.sigma,
        "A": design.a, "B": design.b, "C": design.c,
        "K": design.k, "L": design.l, "P": design.p, "Q": design.q, "R": design.r,
        "u_hover": design.u_hover,
        "u_min": design.u_min, "u_max": design.u_max,
        "u_reach_on_E1": u_reach,
        "rotor_thrust_range_on_E1_n": [f_hover - rotor_reach, f_hover + rotor_reach],
        "actuator_constraints": ctl.actuator_constraints,
        "rho_s": sr.rho_s, "rho_m": sr.rho_m, "sc_exit": sr.sc_exit, "step_margin": sr.step_margin,
        "min_step_fraction": sr.min_step_fraction,
        "T_MC": sr.t_mc_s, "T_RB": sr.t_rb_s, "T_est": sr.t_est_s,
        "dt_plant": ctl.dt_plant_s, "dt_control": ctl.dt_control_s,
        "closed_loop_poles": _complex(np.linalg.eigvals(design.a_cl)),
        "observer_poles_z": _complex(np.linalg.eigvals(design.ad - design.l @ design.c)),
        "step_response": step_response(design),
        "mission_start": list(cfg.mission.start), "mission_goal": list(cfg.mission.goal),
        "mission_distance_p": design.mission_distance_p,
        "max_safe_step_p": max_safe_step_p(design),
        "min_mission_cycles": min_mission_cycles(design),
        "min_mission_time_s": min_mission_time_s(design),
        "t_mc_max_s": t_mc_max,
        "certified_attack_authority": certified_attack_authority(design),
        "t_est_required_s": t_est_req,
        "paper_defaults_safe": {"T_MC": bool(sr.t_mc_s <= t_mc_max), "T_est": bool(sr.t_est_s >= t_est_req)},
    }
    if reference_check and design.airframe.name == "jmavsim":
        k_ref, p_ref, _ = authors_design()
        same_model = compare_with_authors(design.airframe, ctl.q_weight, ctl.r_weight)
        report["reference_check"] = {
            "authors_assumptions_k_rel_error": same_model["k_rel_error"],
            "authors_assumptions_p_rel_error": same_model["p_rel_error"],
            "this_design_k_rel_error": rel_error(design.k, k_ref),
            "this_design_p_rel_error": rel_error(design.p, p_ref),
            "authors_p_rotor_thrust_range_n": float(max(support(p_ref, 1.0, r) for r in rows)),
            "authors_p_mission_distance": float(np.sqrt((design.goal_state - design.start_state) @ p_ref
                                                        @ (design.goal_state - design.start_state))),
        }
    return report


def _complex(values: np.ndarray) -> list:
    return [[float(v.real), float(v.imag)] for v in sorted(values, key=lambda z: (z.real, z.imag))]


def to_jsonable(obj):
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj


def format_design(report: dict) -> str:
    """The human-readable design report."""
    np_opts = {"precision": 4, "suppress_small": True, "max_line_width": 140}
    out = []

    def section(title):
        out.append(f"\n== {title} ==")

    out.append(f"sr-mav design: airframe {report['airframe']}, sensors {report['sensors']}, "
               f"noise sigma {report['noise_sigma']:g} m")
    out.append(f"state order (NED): {', '.join(report['state_order'])}; inputs: {', '.join(report['input_order'])}")
    for name in ("K", "L", "P"):
        section(name)
        out.append(np.array2string(np.asarray(report[name]), **np_opts))
    section("Inputs")
    out.append(f"u_hover        {np.array2string(np.asarray(report['u_hover']), **np_opts)}")
    out.append(f"u_min / u_max  {np.array2string(np.asarray(report['u_min']), **np_opts)} / "
               f"{np.array2string(np.asarray(report['u_max']), **np_opts)}")
    out.append(f"|u - u_hover| reaches on E(1): {np.array2string(np.asarray(report['u_reach_on_E1']), **np_opts)}")
    lo, hi = report["rotor_thrust_range_on_E1_n"]
    out.append(f"rotor thrust on E(1): {min(lo):.3f} .. {max(hi):.3f} N "
               f"(actuator constraints {'on' if report['actuator_constraints'] else 'off'})")
    section("Closed loop")
    poles = report["closed_loop_poles"]
    out.append(f"slowest closed-loop pole {max(p[0] for p in poles):.4f} rad/s; "
               f"slowest observer pole |z| = {max(abs(complex(*p)) for p in report['observer_poles_z']):.4f}")
    sr_ = report["step_response"]
    out.append(f"1 m step in {sr_['axis']}: rise (10-90%) {sr_['rise_time_10_90_s']:.2f} s, "
               f"settling (2%) {sr_['settling_time_2pct_s']:.2f} s, overshoot {sr_['overshoot_pct']:.2f} %")
    section("SR timing and bounds")
    out.append(f"rho_s {report['rho_s']:g}, rho_m {report['rho_m']:g}; T_MC {report['T_MC']:g} s, "
               f"T_RB {report['T_RB']:g} s, T_est {report['T_est']:g} s; dt_plant {report['dt_plant']:g} s, "
               f"dt_control {report['dt_control']:g} s")
    out.append(f"mission {report['mission_start']} -> {report['mission_goal']} m (altitude up): "
               f"{report['mission_distance_p']:.4f} in P-norm")
    out.append(f"largest safe step sqrt(rho_s) + sqrt(rho_m) = {report['max_safe_step_p']:.4f} -> "
               f">= {report['min_mission_cycles']} cycles -> min_mission_time_s = {report['min_mission_time_s']:.2f} s")
    out.extend(t_mc_lines(report))
    safe = report["paper_defaults_safe"]
    out.append(f"observer time T_est needed after a rollback: {report['t_est_required_s']:.2f} s "
               f"-> T_est = {report['T_est']:g} s is {'enough' if safe['T_est'] else 'too short'}")
    if "reference_check" in report:
        ref = report["reference_check"]
        section("Against the authors' design")
        out.append(f"under their assumptions (no drag, box only): "
                   f"K rel. error {ref['authors_assumptions_k_rel_error']:.1e}, "
                   f"P rel. error {ref['authors_assumptions_p_rel_error']:.1e}")
        out.append(f"this design vs theirs: K {ref['this_design_k_rel_error']:.1e}, "
                   f"P {ref['this_design_p_rel_error']:.2f}; "
                   f"their E(1) asks rotors for +-{ref['authors_p_rotor_thrust_range_n']:.2f} N around hover; "
                   f"their mission length {ref['authors_p_mission_distance']:.4f} in P-norm")
    return "\n".join(out)


def t_mc_lines(report: dict) -> list[str]:
    """What ``design`` certifies about T_MC, and against which attacker (``docs/sr.md``, "Safety vocabulary"):
    the state stays in E(1) through T_MC + T_RB from any start in E(rho_m), whatever the attacker sends
    within its authority (a fraction of each rotor's headroom around hover)."""
    t_mc_ms, full_ms = report["T_MC"] * 1000, report["t_mc_max_s"] * 1000
    authority = report["certified_attack_authority"]
    head = f"T_MC = {t_mc_ms:g} ms"
    full = (f"against full actuator authority T_MC would have to be <= {full_ms:.1f} ms" if full_ms > 0 else
            "against full actuator authority no T_MC keeps the state in E(1)")
    if authority >= 1.0:
        certified = f"{head} keeps the state in E(1) against an attacker with full actuator authority"
        full = f"the longest T_MC certified against it is {full_ms:.1f} ms"
    elif authority > 0.0:
        certified = (f"{head} keeps the state in E(1) against an attacker limited to {authority * 100:.2f} % "
                     f"of each rotor's headroom (the attack model of --attack)")
    else:
        certified = (f"{head} is certified against no attacker: from the edge of E(rho_m) the state may leave "
                     f"E(1) within T_MC + T_RB even without one")
    return [f"{certified}; {full}",
            "(certified: from any start in E(rho_m), through T_MC + T_RB, the state stays in the safe set E(1); "
            "see docs/sr.md, Safety vocabulary)"]
