"""The companion audit's truth: maxima in time windows, the truth totals of a mission, and a governor-only
flight's MC windows and cycles on a simulator's truth (SIM_STATE or HIL_STATE_QUATERNION).

Kept apart from :mod:`sr_mav.logs.companion_audit`, which builds the audit and calls these.
"""

from __future__ import annotations

import numpy as np


def last_before(t: np.ndarray, values: np.ndarray, at_ms: int, within_ms: int) -> float | None:
    """The value of the last sample before ``at_ms``, if it is at most ``within_ms`` older."""
    i = int(np.searchsorted(t, at_ms, side="left")) - 1
    return float(values[i]) if i >= 0 and at_ms - t[i] <= within_ms else None


def max_in(t: np.ndarray, values: np.ndarray, lo_ms: int, hi_ms: int | None) -> tuple[float | None, int]:
    """The largest value with ``lo_ms <= t <= hi_ms`` (None: no end) and how many there are."""
    lo = np.searchsorted(t, lo_ms, side="left")
    hi = len(t) if hi_ms is None else np.searchsorted(t, hi_ms, side="right")
    seg = values[lo:hi]
    return (float(seg.max()) if len(seg) else None), int(len(seg))


def truth_totals(state, start: int | None, end: int | None) -> dict:
    """Truth in the mission window: how much, its largest pnorm, the time outside E(1) (samples outside times
    their median spacing), the last position; where the origin of its positions came from."""
    t_ms, pn, xyz = state.autopilot.truth_trace
    ticks = t_ms // state.timing.dt_ms
    inside = np.ones(len(ticks), dtype=bool) if start is None else ticks >= start
    if end is not None:
        inside &= ticks <= end
    t_in, pn_in = t_ms[inside], pn[inside]
    period_ms = float(np.median(np.diff(t_in))) if len(t_in) > 1 else 0.0
    outside = int(np.sum(pn_in > 1.0))
    return {"ground_truth": bool(len(pn_in)), "truth": (state.truth.message or "SIM_STATE") if len(t_ms) else None,
            "truth_origin": state.truth.source, "truth_samples": int(len(pn_in)),
            "truth_period_ms": period_ms, "max_pnorm_truth": float(pn_in.max()) if len(pn_in) else None,
            "outside_e1_truth_samples": outside, "outside_e1_truth_s": round(outside * period_ms / 1000, 9),
            "final_position_ned_truth": [float(v) for v in xyz[inside][-1]] if len(pn_in) else None}


def governor_only_truth(state, audit: dict, steps: list[dict]) -> None:
    """Governor-only (no SR_EVENT: a stock autopilot) with a simulator's truth (SIM_STATE): each step's T_MC
    window (``tick .. tick + T_MC``) and cycle (to the next step) on truth, against the setpoint held then.
    Only when every window has truth in it (ArduCopter SITL sends SIM_STATE every 20 ms when asked; a lockstep
    ``sr-mav sim``, asked for none, a few in a whole flight): else the audit stays on the estimate alone."""
    ap, t = state.autopilot, state.timing
    if not steps:
        return
    cp_t = np.array([s["tick"] * t.dt_ms for s in steps], dtype=np.int64)
    sps = np.array([steps[0]["old_sp"]] + [s["sp"] for s in steps]).reshape(-1, 12)
    tr_t, tr_pn, tr_x = ap._pnorms(ap.truth_t, ap.truth_x, cp_t, sps)
    start, end = audit["mission_start_tick"], audit["mission_end_tick"]
    end_ms = None if end is None else (end + 1) * t.dt_ms - 1
    columns = []
    for i in range(len(audit["rows"])):
        lo = int(cp_t[i])
        last = int(cp_t[i + 1]) - 1 if i + 1 < len(cp_t) else end_ms
        mc_max, samples = max_in(tr_t, tr_pn, lo, lo + t.n_mc * t.dt_ms)
        if not samples:
            return
        columns.append((mc_max, samples, max_in(tr_t, tr_pn, lo, last)[0]))
    ap.truth_trace = (tr_t, tr_pn, tr_x[:, :3].astype(np.float64))
    for row, (mc_max, samples, cycle_max) in zip(audit["rows"], columns):
        row.update(mc_max_truth=mc_max, mc_truth_samples=samples, cycle_max_truth=cycle_max,
                   mc_truth_ok=mc_max <= t.rho_m)
        if not row["mc_truth_ok"]:
            row["findings"].append("mc_max_truth")
    audit.update(truth_totals(state, start, end))
    audit.update({
        "source": "estimate and truth" if audit["ground_truth"] else "estimate",
        "mc_above_rho_m_truth": sum(r["mc_truth_ok"] is False for r in audit["rows"]),
        "cycles_above_rho_m_truth": sum(r["cycle_max_truth"] is not None and r["cycle_max_truth"] > t.rho_m
                                        for r in audit["rows"]),
    })
