"""What ``sr-mav report`` prints and writes for a companion log: the audit as text, ``audit.csv``, the figures.

The summary and the audit come from :mod:`sr_mav.logs.companion_report`; the figures (drawn here, the log is
already read) are in the project's style (:mod:`sr_mav.logs.plots`): the pnorm on the estimate over time with
rho_s, rho_m and the steps, and the estimated position against the setpoint per axis, in the paper's
altitude-up coordinates. Nothing is ever overwritten without ``--force``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sr_mav.logs.report_output import AUDIT_CSV, SUMMARY_JSON, _flag, _num

FIGURES = ("pnorm_estimate.png", "xyz_estimate.png")
OUTPUT_NAMES = (*FIGURES, AUDIT_CSV, SUMMARY_JSON)
"""The files ``report --out`` writes for a companion log."""
NO_TRUTH = "governor-only audit on the companion's estimate: no ground truth (the autopilot's estimate is trusted)"
WITH_TRUTH = ("governor-only audit on the companion's estimate, the MC windows and cycles also on the simulator's "
              "truth ({})")
FULL_SR = "full SR with the autopilot's sr_fc applet: MC windows from its SR_EVENTs"
FULL_SR_NO_APPLET = "full SR on the autopilot (SR_EVENTs, no sr_fc applet heard): MC windows from its SR_EVENTs"


def format_companion_audit(audit: dict, max_rows: int = 12) -> str:
    """The audit as text: what it is checked on, one row per step (the first ``max_rows`` and every step with a
    finding), the totals, and a one-line verdict. With the autopilot's SR_EVENTs: :func:`format_autopilot_audit`."""
    if audit.get("sr_events"):
        return format_autopilot_audit(audit, max_rows)
    t = audit["timing"]
    lines = [WITH_TRUTH.format(audit.get("truth")) if audit["ground_truth"] else NO_TRUTH,
             (f"{audit['cycles']} steps; checked against T_est {t['n_est']}, T_MC {t['n_mc']}, T_RB {t['n_rb']} "
              f"ticks of {t['dt_control_s'] * 1000:g} ms, rho_s {t['rho_s']:g}, rho_m {t['rho_m']:g}; mission from "
              f"tick {audit['mission_start_tick']} to {audit['mission_end_tick']} ({audit['mission_start_from']})")]
    if audit["sr_commands"]:
        lines.append("the autopilot took the SR commands: what its rollbacks did is in its own log (sr-mav report "
                     "on the FC's log); here only the supervisor's steps")
    if audit["steps_from_wire"]:
        lines.append(f"{audit['steps_from_wire']} steps read from the setpoints on the wire (the log has no "
                     f"'step' records)")
    lines.append(f"{'cycle':>5} {'t_s':>7} {'kind':>10} {'SC s':>5} {'T_est':>5} {'SC test':>8} {'cond':>4} "
                 f"{'B':>8} {'MC max':>8} {'<=rho_m':>7} {'cyc max':>8} {'step m':>7}  findings")
    skipped = 0
    for i, r in enumerate(audit["rows"]):
        if i >= max_rows and not r["findings"]:
            skipped += 1
            continue
        lines.append(f"{r['cycle']:>5} {_num(r['t_s'], '.2f'):>7} {r['kind']:>10} {_num(r['sc_s'], '.2f'):>5} "
                     f"{_flag(r['t_est_ok']):>5} {_num(r['sc_test_pnorm']):>8} {_flag(r['sc_condition_ok']):>4} "
                     f"{_num(r['b_point']):>8} {_num(r['mc_max']):>8} {_flag(r['mc_ok']):>7} {_num(r['cycle_max']):>8} "
                     f"{_num(r['step_m'], '.3f'):>7}  {','.join(r['findings']) or '-'}")
    if skipped:
        lines.append(f"  ... {skipped} more steps without findings (all in --json and audit.csv)")
    lines.append(f"SC test failed: {audit['sc_test_failed']} (T_est {audit['t_est_failed']}, condition "
                 f"{audit['sc_condition_failed']}); no estimate at the step: {audit['no_estimate']}; MC windows "
                 f"above rho_m: {audit['mc_above_rho_m']}; cycles above rho_m after T_MC: "
                 f"{audit['cycles_above_rho_m']} (notice); time outside E(1): {audit['outside_e1_s']:g} s "
                 f"({audit['estimates']} estimates)")
    if audit["ground_truth"]:
        lines.append(f"on truth ({audit['truth']}, EKF origin: {audit['truth_origin']}): MC windows above rho_m: "
                     f"{audit['mc_above_rho_m_truth']}; cycles above rho_m after T_MC: "
                     f"{audit['cycles_above_rho_m_truth']}; largest {_num(audit['max_pnorm_truth'])}; time outside "
                     f"E(1): {audit['outside_e1_truth_s']:g} s ({audit['truth_samples']} samples, every "
                     f"{audit['truth_period_ms']:g} ms)")
    protocol = audit["sc_test_failed"] or audit["no_estimate"]
    safety = audit["mc_above_rho_m"] or audit["outside_e1_ticks"]
    clean = not (protocol or safety)
    kinds = " and ".join(k for k, bad in (("protocol violations", protocol), ("safety violations", safety)) if bad)
    verdict = ("CLEAN on the estimate: every step after T_est with the SC condition held, every MC window within "
               "rho_m" if clean else f"FINDINGS on the estimate (see above): {kinds}")
    if clean and audit["cycles_above_rho_m"]:
        verdict += f" ({audit['cycles_above_rho_m']} cycles above rho_m after T_MC, with no rollback to end them)"
    if audit["ground_truth"]:
        bad = audit["mc_above_rho_m_truth"] or audit["outside_e1_truth_samples"]
        verdict += ("; on truth: FINDINGS (safety violations, see above)" if bad else
                    "; on truth: every MC window within rho_m, never outside E(1)")
    if audit["truncated"]:
        verdict += "; the log is TRUNCATED"
    lines.append(verdict)
    return "\n".join(lines)


_ENDED_BY = {"command": "rollback", "protected_timer": "protected_timer"}
"""Who ended an MC window, as the text names it (``rollback_by``: the FC audit's values)."""


def _autopilot_header(audit: dict) -> str:
    head = FULL_SR if audit["sr_applet"] else FULL_SR_NO_APPLET
    if audit["ground_truth"]:
        return head + f"; truth from {audit['truth']} (EKF origin: {audit['truth_origin']})"
    if audit["truth"]:
        return head + f"; {audit['truth']} logged, none in the mission window: every maximum on the estimate"
    return head + "; no ground truth (no SIM_STATE or HIL_STATE_QUATERNION in the log): every maximum on the estimate"


def format_autopilot_audit(audit: dict, max_rows: int = 12) -> str:
    """The audit of a flight with SR onboard: the supervisor's SC decisions per step, each with the autopilot's
    MC window (its length, who ended it, its maxima on the estimate and on truth), the totals, a verdict."""
    t = audit["timing"]
    applet = f" (applet {audit['sr_applet']})" if audit["sr_applet"] else ""
    lines = [_autopilot_header(audit),
             (f"{audit['cycles']} steps, {audit['mc_windows']} MC windows{applet}; checked against T_est {t['n_est']}, "
              f"T_MC {t['n_mc']}, T_RB {t['n_rb']} ticks of {t['dt_control_s'] * 1000:g} ms, rho_s {t['rho_s']:g}, "
              f"rho_m {t['rho_m']:g}; mission from tick {audit['mission_start_tick']} to {audit['mission_end_tick']} "
              f"({audit['mission_start_from']})"),
             (f"{'cycle':>5} {'t_s':>7} {'SC s':>5} {'T_est':>5} {'SC test':>8} {'cond':>4} {'B':>8} {'MC ms':>5} "
              f"{'ended by':>15} {'MC max':>8} {'MC truth':>8} {'cyc truth':>9} {'step m':>6}  findings")]
    skipped = 0
    for i, r in enumerate(audit["rows"]):
        if i >= max_rows and not r["findings"]:
            skipped += 1
            continue
        lines.append(_autopilot_row(r))
    if skipped:
        lines.append(f"  ... {skipped} more steps without findings (all in --json and audit.csv)")
    lines += _autopilot_totals(audit)
    lines.append(_autopilot_verdict(audit))
    return "\n".join(lines)


def _autopilot_row(r: dict) -> str:
    return (f"{r['cycle']:>5} {_num(r['t_s'], '.2f'):>7} {_num(r['sc_s'], '.2f'):>5} {_flag(r['t_est_ok']):>5} "
            f"{_num(r['sc_test_pnorm']):>8} {_flag(r['sc_condition_ok']):>4} {_num(r['b_point']):>8} "
            f"{_num(r['mc_ms'], 'd'):>5} {_ENDED_BY.get(r['rollback_by'], '-'):>15} {_num(r['mc_max']):>8} "
            f"{_num(r['mc_max_truth']):>8} {_num(r['cycle_max_truth']):>9} {_num(r['step_m'], '.3f'):>6}  "
            f"{','.join(r['findings']) or '-'}")


def _autopilot_totals(audit: dict) -> list[str]:
    t, a = audit["timing"], audit
    lengths = "-" if a["mc_ms_min"] is None else f"{a['mc_ms_min']}/{a['mc_ms_median']:g}/{a['mc_ms_max']} ms"
    closed = ("every checkpoint followed by a rollback" if a["all_rolled_back"] else
              f"{a['open_windows']} OPEN (a checkpoint without its rollback)")
    above = f"{a['mc_above_rho_m_truth']} on truth, " if a["ground_truth"] else ""
    effect, effect_truth = attack_effect(a)
    if effect or effect_truth:
        above_note = (f" (of them attacked, the attack's expected effect: {effect_truth} on truth, {effect} on the "
                      f"estimate; under attack the criterion is E(1))")
    else:
        above_note = ""
    outside = (f"on truth {a['outside_e1_truth_s']:g} s ({a['truth_samples']} samples, every "
               f"{a['truth_period_ms']:g} ms), " if a["ground_truth"] else "")
    after = (f"; on truth, above rho_s just before the checkpoint (point A): {a['sc_above_rho_s_truth']}, above "
             f"rho_m after the window: {a['cycles_above_rho_m_truth']} (notices: the supervisor sees the estimate)"
             if a["ground_truth"] else "")
    return [
        f"SC test failed: {a['sc_test_failed']} (T_est {a['t_est_failed']}, condition {a['sc_condition_failed']}); "
        f"no estimate at the step: {a['no_estimate']}; checkpoints the autopilot did not take: {a['not_taken']}",
        f"MC windows on the autopilot's clock: {a['mc_windows']} ({a['rollbacks_by_command']} ended by the rollback "
        f"command, {a['protected_timer_firings']} by the protected timer; {closed}); length min/median/max "
        f"{lengths} (T_MC {t['n_mc'] * t['dt_control_s'] * 1000:g} ms; {a['mc_longer_than_t_mc']} longer)",
        f"MC windows above rho_m: {above}{a['mc_above_rho_m']} on the estimate{above_note}; time outside E(1): "
        f"{outside}on the "
        f"estimate {a['outside_e1_s']:g} s ({a['estimates']} estimates){after}",
        f"SR events: {a['events']} ({a['unknown_events']} with an unknown code, {a['malformed_events']} malformed, "
        f"{a['out_of_order_events']} out of order; rollbacks without a checkpoint "
        f"{a['rollback_without_checkpoint']}, failsafes {a['failsafe']}); windows no step claims: "
        f"{a['unmatched_windows']}",
    ]


PROTOCOL_KEYS = ("sc_test_failed", "no_estimate", "not_taken", "open_windows", "unknown_events", "malformed_events",
                 "rollback_without_checkpoint", "failsafe")
"""The autopilot audit's counts that are protocol violations (the SR steps), not safety (the state)."""


def attack_effect(audit: dict) -> tuple[int, int]:
    """(attacked MC windows above rho_m on the estimate, on truth): the attack's expected effect, not violations
    (under attack the criterion is E(1): ``docs/sr.md``, "Safety vocabulary")."""
    rows = [r for r in audit.get("rows", ()) if r.get("attack")]
    return sum(r.get("mc_ok") is False for r in rows), sum(r.get("mc_truth_ok") is False for r in rows)


def _autopilot_verdict(audit: dict) -> str:
    """CLEAN or FINDINGS, and where: findings on truth alone (the estimate the supervisor sees was clean) are
    the autopilot's estimation error, not a step the supervisor got wrong. Protocol violations and safety
    violations are named apart; an attacked window above rho_m is the attack's effect, not a violation."""
    a = audit
    on = "on truth and the estimate" if a["ground_truth"] else "on the estimate"
    effect, effect_truth = attack_effect(a)
    protocol = any(a[k] for k in PROTOCOL_KEYS)
    safety = a["mc_above_rho_m"] > effect or a["outside_e1_ticks"]
    safety_truth = a["mc_above_rho_m_truth"] > effect_truth or a["outside_e1_truth_samples"]
    on_estimate = protocol or safety
    kinds = " and ".join(k for k, bad in (("protocol violations", protocol),
                                          ("safety violations", safety or safety_truth)) if bad)
    if safety_truth and not on_estimate:
        verdict = "FINDINGS on truth only, the estimate the supervisor sees is clean (see above): safety violations"
    elif on_estimate or safety_truth:
        verdict = f"FINDINGS {on} (see above): {kinds}"
    else:
        verdict = (f"CLEAN {on}: every step after T_est with the SC condition held, every MC window of the "
                   f"autopilot closed by a rollback and " +
                   ("within rho_m" if not max(effect, effect_truth) else
                    f"the state in E(1) under attack ({max(effect, effect_truth)} attacked MC windows above rho_m, "
                    f"the attack's expected effect)"))
    if a["truncated"]:
        verdict += "; the log is TRUNCATED"
    return verdict


#: The estimate's distance in plain Unicode (as :data:`sr_mav.logs.plots.PNORM`: no mathtext).
PNORM_ESTIMATE = "‖x̂ − xₛₚ‖²ₚ"


def _mc_spans(audit: dict, t0_tick: int, dt: float, end_s: float) -> list[tuple[float, float]]:
    """The MC windows in mission seconds: the autopilot's own (an open one to the end), else T_MC after a step."""
    if audit.get("sr_events"):
        return [(r["cp_ms"] / 1000 - t0_tick * dt, end_s if r["rb_ms"] is None else r["rb_ms"] / 1000 - t0_tick * dt)
                for r in audit["rows"] if r["cp_ms"] is not None]
    n_mc = audit["timing"]["n_mc"]
    return [((r["tick"] - t0_tick) * dt, (r["tick"] - t0_tick + n_mc) * dt) for r in audit["rows"]]


def _truth_trace(audit: dict, state, t0_tick: int, dt: float, end_s: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Truth's pnorm in the mission window (mission seconds), if the audit has truth."""
    if not audit.get("ground_truth"):
        return None
    t_ms, pn, _ = state.autopilot.truth_trace
    t_s = t_ms / 1000 - t0_tick * dt
    sel = (t_s >= 0) & (t_s <= end_s)
    return t_s[sel], pn[sel]


def write_companion_figures(out_dir: Path, summary: dict, audit: dict, state) -> list[str]:
    """The two figures of the flight on the estimate (and truth's pnorm where the audit has it); none without
    two estimates in the mission window."""
    from sr_mav.logs.plots import DPI, RHO_M, RHO_S, fixed_layout, new_figure, save
    from sr_mav.vehicle.frames import ned_to_paper

    ticks = np.frombuffer(state.ticks, dtype=np.int64)
    start, end = audit["mission_start_tick"], audit["mission_end_tick"]
    sel = np.ones(len(ticks), dtype=bool) if start is None else (ticks >= start) & (ticks <= (end or ticks[-1]))
    if sel.sum() < 2:
        return []
    t = audit["timing"]
    dt = t["dt_control_s"]
    t0 = start if start is not None else int(ticks[sel][0])
    time_s = (ticks[sel] - t0) * dt
    pn = np.frombuffer(state.pnorms, dtype=np.float64)[sel]
    rows = audit["rows"]
    truth = _truth_trace(audit, state, t0, dt, float(time_s[-1]))
    on = f"on the estimate and truth ({audit['truth']})" if truth is not None else "on the estimate (no ground truth)"
    title = (f"{summary['governor']} on {summary['profile']} ({summary['autopilot_url']}): "
             f"{summary['cycles']} cycles, {on}")
    fig = new_figure(figsize=(10.0, 4.5), dpi=DPI)
    ax = fig.subplots()
    ax.plot(time_s, pn, color="tab:blue", lw=1.0, label=f"{PNORM_ESTIMATE} (estimate)")
    if truth is not None:
        ax.plot(*truth, color="black", lw=0.8, label=f"‖x − xₛₚ‖²ₚ (truth, {audit['truth']})")
    steps_t = [(r["tick"] - t0) * dt for r in rows]
    ax.plot(steps_t, [r["b_point"] if r["b_point"] is not None else np.nan for r in rows], "o", color="tab:orange",
            ms=4, label=f"steps: B points (mean {summary['b_point_mean']:.4f})")
    span_label = "the autopilot's MC windows" if audit.get("sr_events") else "T_MC after a step"
    for i, (lo, hi) in enumerate(_mc_spans(audit, t0, dt, float(time_s[-1]))):
        ax.axvspan(lo, hi, color="tab:orange", alpha=0.25, lw=0, label=span_label if i == 0 else None)
    ax.axhline(t["rho_m"], color="red", ls="--", lw=1, label=f"{RHO_M} = {t['rho_m']:g}")
    ax.axhline(t["rho_s"], color="red", ls=":", lw=1, label=f"{RHO_S} = {t['rho_s']:g}")
    top = max(float(pn.max()), float(truth[1].max()) if truth is not None and len(truth[1]) else 0.0, t["rho_m"])
    ax.set_ylim(0, 1.4 * top)
    ax.set_xlim(0, time_s[-1])
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel(PNORM_ESTIMATE)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5, loc="upper right", ncol=3, framealpha=0.9)
    fig.suptitle(title, fontsize=10)
    fixed_layout(fig, left=0.9, bottom=0.62, top=0.4)
    paths = [out_dir / FIGURES[0], out_dir / FIGURES[1]]
    save(fig, paths[0])

    pos = ned_to_paper(np.frombuffer(state.xyz, dtype=np.float64).reshape(-1, 3)[sel])
    sp = ned_to_paper(np.frombuffer(state.sp_xyz, dtype=np.float64).reshape(-1, 3)[sel])
    fig = new_figure(figsize=(10.0, 7.5), dpi=DPI)
    axes = fig.subplots(3, 1, sharex=True)
    for axis, (ax, label) in enumerate(zip(axes, ("x north (m)", "y east (m)", "altitude (m)"))):
        ax.plot(time_s, pos[:, axis], color="tab:blue", lw=1.5, label="estimate")
        ax.step(time_s, sp[:, axis], where="post", color="black", lw=0.8, alpha=0.7, label="setpoint (sent)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper left", framealpha=0.9)
    axes[-1].set_xlabel("mission time (s)")
    axes[-1].set_xlim(0, time_s[-1])
    fig.suptitle(f"Position over time: {title}", fontsize=10)
    fixed_layout(fig, left=0.6, bottom=0.62, top=0.5, hspace=0.1)
    save(fig, paths[1])
    return [str(p) for p in paths]
