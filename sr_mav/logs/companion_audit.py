"""The SR audit of a companion log, from one :class:`~sr_mav.logs.companion_report.CompanionPass` (the mission
summary from it: :func:`sr_mav.logs.companion_report.build_summary`).

Per step (a ``checkpoint`` or ``step`` record, or a setpoint change on the wire in a log that predates
``step`` records): its SC duration since the previous cycle's end and whether T_est had passed, the SC test
``||x_hat - x_sp||_P^2 <= rho_s`` on the estimate of the step's tick (the one the supervisor decided on), the
B point against the new setpoint, the largest pnorm on the estimate in the T_MC window after it (ticks
``tick .. tick + T_MC``), the largest until the next step (``cycle_max``: governor-only, no rollback ends
the window at T_MC, so the state keeps converging on the new setpoint for the whole cycle), and the step
length. Everything is on the estimate: there is no ground truth.

With the autopilot's rx ``SR_EVENT``s in the log (full SR onboard: ArduCopter's ``sr_fc.lua`` applet, or
``sr-mav sim``), each step's MC window is the autopilot's own instead (:class:`AutopilotWindows`): from its
``checkpoint`` event to its ``rollback`` or ``protected_timer`` event on its clock, with the largest pnorm on
the estimate in it, and on truth (SIM_STATE) where the log has it.
"""

from __future__ import annotations

from array import array

import numpy as np

from sr_mav.logs.truth_audit import governor_only_truth, last_before, max_in, truth_totals
from sr_mav.mavlink.protocol import SR_EVENT_CODES, version_text

AUDIT_COLUMNS = ("cycle", "kind", "tick", "t_s", "sc_start_tick", "sc_ticks", "sc_s", "t_est_ok", "sc_test_pnorm",
                 "sc_condition_ok", "b_point", "b_ok", "mc_max", "mc_samples", "mc_ok", "cycle_max", "complete",
                 "step_m", "alpha", "findings")
"""The columns of a companion log's ``audit.csv`` (one row per step)."""
WINDOW_COLUMNS = ("cp_ms", "rb_ms", "resume_ms", "mc_ms", "cp_age_ms", "rollback_by", "attack", "truth_pnorm_at_cp",
                  "mc_max_truth", "mc_truth_samples", "mc_truth_ok", "cycle_max_truth")
"""The keys an autopilot's MC window adds to a step's row (``--json``; ``audit.csv`` keeps :data:`AUDIT_COLUMNS`)."""

EVENT_KINDS = {code: kind for kind, code in SR_EVENT_CODES.items()}
"""``SR_EVENT`` codes (docs/protocol.md; ``sr_fc.lua``'s ``EVENT``) and their names."""
_MAX_MS = 2 ** 32  # time_boot_ms is a uint32
TRUTH_AT_CP_MS = 50  # point A on truth: the last SIM_STATE at most this much before the checkpoint
_CHUNK = 65536  # samples whose pnorm is computed at once (float64 copies of their states)
PLAUSIBLE = 1e7  # a state's field or an altitude (m) beyond this is garbage (and its square would overflow)


def time_ms(value, default: int | None = None) -> int | None:
    """A ``time_boot_ms`` from a log's JSON as an int, or ``default`` if it is not a whole number in uint32."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < _MAX_MS:
        return default  # (NaN fails the range too)
    return int(value) if value == int(value) else default


def finite_fields(rec: dict, names: tuple[str, ...], bound: float = PLAUSIBLE) -> list[float] | None:
    """The fields as floats, or None if one is missing, not a number or beyond ``bound`` (the JSON is hostile)."""
    out = []
    for name in names:
        v = rec.get(name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not abs(v) <= bound:
            return None
        out.append(float(v))
    return out


def degrees_e7(rec: dict, lat: str, lon: str) -> tuple[int, int] | None:
    """A latitude and longitude in degE7 (whole numbers within +-90 and +-180 degrees), or None."""
    values = finite_fields(rec, (lat, lon), 2e9)
    if values is None or values[0] != int(values[0]) or values[1] != int(values[1]):
        return None
    if abs(values[0]) > 900_000_000 or abs(values[1]) > 1_800_000_000 or values == [0.0, 0.0]:
        return None  # (0, 0): the MAVLink 2 extension fields left out
    return int(values[0]), int(values[1])


class AutopilotWindows:
    """The autopilot's SR timeline on its own clock, from its rx ``SR_EVENT``s, and the pnorm of every estimate
    and truth sample against the setpoint the autopilot held at that moment: the start setpoint, then from each
    ``checkpoint`` event on the checkpointed one (the applet restores that same target at the rollback).

    Fed in file order; judged in ``time_boot_ms`` order at the end (:meth:`measure`), so an event logged after
    samples stamped later than it (the applet sends it from its own loop) still comes first. One window per
    ``checkpoint`` event: ``cp_ms``, ``rb_ms`` (its ``rollback`` or ``protected_timer``; None: open),
    ``resume_ms`` (``restored``). Kept: the events and each sample's time and state (float32: the wire's).

    :param p: the design's P
    :param start_sp: the 12-state setpoint before the first checkpoint (the mission start)
    """

    def __init__(self, p: np.ndarray, start_sp: np.ndarray):
        self.p = p
        self.start_sp = start_sp.copy()
        self.windows: list[dict] = []
        self.counts = {"events": 0, "unknown_events": 0, "malformed_events": 0, "out_of_order_events": 0,
                       "rollback_without_checkpoint": 0, "restored_without_rollback": 0, "failsafe": 0}
        self.applet_version: str | None = None
        self._events: list[tuple] = []  # (time, kind, setpoint or None, step or None), in file order
        self._last_event_ms = -1
        self.est_t, self.est_x = array("q"), array("f")
        self.truth_t, self.truth_x = array("q"), array("f")
        self.est_trace: tuple = ()    # (time, pnorm) in time order, once measured
        self.truth_trace: tuple = ()  # (time, pnorm, position)

    def event(self, rec: dict, step: dict | None) -> None:
        """One rx ``SR_EVENT``; ``step``: the companion's checkpoint record it may answer (claimed if it is one)."""
        self.counts["events"] += 1
        t, code = time_ms(rec.get("time_boot_ms")), rec.get("value")
        if t is None or isinstance(code, bool) or not isinstance(code, int):
            self.counts["malformed_events"] += 1
            return
        kind = EVENT_KINDS.get(code)
        if kind is None:
            self.counts["unknown_events"] += 1
            return
        self.counts["out_of_order_events"] += t < self._last_event_ms
        self._last_event_ms = max(self._last_event_ms, t)
        step = step if kind == "checkpoint" else None
        if step is not None:
            step["claimed"] = True
        self._events.append((t, kind, None if step is None else step["sp"], step))

    def applet(self, code) -> None:
        """``SR_APPLET``: the applet's version (``major * 10000 + minor * 100 + patch``)."""
        if isinstance(code, int) and not isinstance(code, bool) and 0 <= code < 1_000_000:
            self.applet_version = version_text(code)

    def estimate(self, t_ms: int, x: np.ndarray) -> None:
        self.est_t.append(t_ms)
        self.est_x.frombytes(x.astype(np.float32).tobytes())

    def truth(self, t_ms: int, x: np.ndarray) -> None:
        self.truth_t.append(t_ms)
        self.truth_x.frombytes(x.astype(np.float32).tobytes())

    # --- at the end, in time order ------------------------------------------------------------------
    def _timeline(self) -> tuple[np.ndarray, np.ndarray]:
        """The windows from the events in time order (same-time events in file order); the checkpoints' times
        and the setpoint held from each (row 0: the start's)."""
        self.windows, open_w, cp_t, sps = [], None, [], [self.start_sp]
        counts = self.counts
        for t, kind, sp, step in sorted(self._events, key=lambda e: e[0]):
            if kind == "checkpoint":
                if open_w is not None:
                    open_w["findings"].append("checkpoint_in_mc")  # its rollback never came: it stays open
                open_w = {"cp_ms": t, "rb_ms": None, "resume_ms": None, "rollback_by": None, "attack": None,
                          "claimed": step is not None, "findings": []}
                if step is not None:
                    step["window"] = open_w
                self.windows.append(open_w)
                cp_t.append(t)
                sps.append(sps[-1] if sp is None else sp)
            elif kind in ("rollback", "protected_timer"):
                if open_w is None:
                    counts["rollback_without_checkpoint"] += 1
                    continue
                open_w["rb_ms"], open_w["rollback_by"] = t, "command" if kind == "rollback" else kind
                open_w = None
            elif kind == "restored":
                last = self.windows[-1] if self.windows else None
                if last is None or last["rb_ms"] is None or last["resume_ms"] is not None:
                    counts["restored_without_rollback"] += 1
                else:
                    last["resume_ms"] = t
            elif kind == "failsafe":
                counts["failsafe"] += 1
                if self.windows:
                    self.windows[-1]["findings"].append("failsafe")
            elif kind == "attack_start" and open_w is not None:
                open_w["attack"] = "attack"
        return np.array(cp_t, dtype=np.int64), np.array(sps)

    def _pnorms(self, t: array, x: array, cp_t: np.ndarray, sps: np.ndarray) -> tuple[np.ndarray, ...]:
        """Time (sorted), pnorm against the setpoint held then (an event at a sample's time comes first), state."""
        t_np = np.frombuffer(t, dtype=np.int64)
        order = np.argsort(t_np, kind="stable")
        t_np, states = t_np[order], np.frombuffer(x, dtype=np.float32).reshape(-1, 12)[order]
        held = np.searchsorted(cp_t, t_np, side="right")
        pn = np.empty(len(t_np))
        for lo in range(0, len(t_np), _CHUNK):
            e = states[lo:lo + _CHUNK].astype(np.float64) - sps[held[lo:lo + _CHUNK]]
            pn[lo:lo + _CHUNK] = np.einsum("ij,jk,ik->i", e, self.p, e)
        return t_np, pn, states

    def measure(self, rho_m: float, mission_end_ms: int | None) -> None:
        """The windows, and their maxima: ``mc_max`` / ``mc_max_truth`` in ``cp_ms .. rb_ms`` (an open window:
        until the next checkpoint), ``cycle_max_truth`` from ``cp_ms`` to the next checkpoint (the last: the
        mission's end); and ``truth_pnorm_at_cp``, the last truth before the checkpoint against the setpoint then
        (the FC audit's point A: the SC condition on truth)."""
        cp_t, sps = self._timeline()
        est_t, est_pn, _ = self._pnorms(self.est_t, self.est_x, cp_t, sps)
        tr_t, tr_pn, tr_x = self._pnorms(self.truth_t, self.truth_x, cp_t, sps)
        self.est_trace, self.truth_trace = (est_t, est_pn), (tr_t, tr_pn, tr_x[:, :3].astype(np.float64))
        for i, w in enumerate(self.windows):
            nxt = self.windows[i + 1]["cp_ms"] if i + 1 < len(self.windows) else None
            last_ms = mission_end_ms if nxt is None else nxt - 1
            hi = w["rb_ms"] if w["rb_ms"] is not None else last_ms
            w["mc_ms"] = None if w["rb_ms"] is None else w["rb_ms"] - w["cp_ms"]
            w["mc_max"], w["mc_samples"] = max_in(est_t, est_pn, w["cp_ms"], hi)
            w["mc_max_truth"], w["mc_truth_samples"] = max_in(tr_t, tr_pn, w["cp_ms"], hi)
            w["cycle_max_truth"], _ = max_in(tr_t, tr_pn, w["cp_ms"], last_ms)
            w["truth_pnorm_at_cp"] = last_before(tr_t, tr_pn, w["cp_ms"], TRUTH_AT_CP_MS)
            w["mc_truth_ok"] = None if w["mc_max_truth"] is None else w["mc_max_truth"] <= rho_m
            if w["rb_ms"] is None:
                w["findings"].append("open_window")


def _window(state) -> tuple[int | None, int | None, str]:
    """The mission's first and last FC tick: the companion's SR_START/SR_END, else the steps and the log's end."""
    rep = state.report
    if "SR_START" in rep and "SR_END" in rep:
        return int(rep["SR_START"]), int(rep["SR_END"]), "companion report"
    ticks = state.ticks
    first = min((s["tick"] for s in state.steps + state.wire_steps), default=None)
    return first, (ticks[-1] if len(ticks) else None), "first step (no companion report)"


def mission_steps(state, start: int | None, end: int | None) -> list[dict]:
    """The recorded steps; in a log without ``step`` records (governor-only before they existed), with the
    setpoint changes on the wire that no record covers."""
    steps = list(state.steps)
    if not state.kinds.get("step") and not state.kinds.get("rollback"):
        recorded = {s["tick"] for s in steps}
        steps += [s for s in state.wire_steps if s["tick"] not in recorded]
        steps.sort(key=lambda s: s["tick"])
    if start is None:
        return steps
    return [s for s in steps if start < s["tick"] and (end is None or s["tick"] <= end)]


def build_audit(state, truncated: bool) -> dict:
    t = state.timing
    dt = t.dt_ms / 1000
    start, end, start_from = _window(state)
    rows = []
    sc_start = start if start_from == "companion report" else None
    last_tick = state.ticks[-1] if len(state.ticks) else -1
    steps = mission_steps(state, start, end)
    for i, s in enumerate(steps):
        sc_ticks = None if sc_start is None else s["tick"] - sc_start
        findings = []
        row = {"cycle": s["cycle"] if s["cycle"] is not None else i + 1, "kind": s["kind"], "tick": s["tick"],
               "t_s": None if start is None else round((s["tick"] - start) * dt, 9), "sc_start_tick": sc_start,
               "sc_ticks": sc_ticks, "sc_s": None if sc_ticks is None else round(sc_ticks * dt, 9),
               "t_est_ok": None if sc_ticks is None else sc_ticks >= t.n_est,
               "sc_test_pnorm": s["sc_test_pnorm"],
               "sc_condition_ok": t.cp_condition_ok(s["sc_test_pnorm"], s["b_point"]),  # governed: the MC start
               "b_point": s["b_point"], "b_ok": None if s["b_point"] is None else s["b_point"] <= t.rho_m,
               "mc_max": s["mc_max"], "mc_samples": s["mc_samples"],
               "mc_ok": None if s["mc_max"] is None else s["mc_max"] <= t.rho_m,
               "complete": last_tick >= s["tick"] + t.n_mc, "step_m": s["step_m"], "alpha": s["alpha"]}
        for name, key in (("t_est", "t_est_ok"), ("sc_condition", "sc_condition_ok"), ("b_point", "b_ok"),
                          ("mc_max", "mc_ok")):
            if row[key] is False:
                findings.append(name)
        if s["sc_test_pnorm"] is None:
            findings.append("no_estimate")
        row["findings"] = findings
        rows.append(row)
        sc_start = s["resume_tick"]
    ticks = np.frombuffer(state.ticks, dtype=np.int64)
    pn = np.frombuffer(state.pnorms, dtype=np.float64)
    inside = np.ones(len(ticks), dtype=bool) if start is None else (ticks >= start) & (ticks <= (end or ticks[-1]))
    pn_in = pn[inside]
    _cycle_maxima(rows, ticks[inside], pn_in, t.rho_m)
    outside_ticks = int(np.sum(pn_in > 1.0))
    audit = {
        "ground_truth": False,
        "source": "estimate",
        "sr_commands": bool(state.kinds.get("rollback")) and not state.kinds.get("step"),
        "timing": {"dt_control_s": dt, "n_est": t.n_est, "n_mc": t.n_mc, "n_rb": t.n_rb, "rho_s": t.rho_s,
                   "rho_m": t.rho_m, "sc_exit": t.sc_exit},
        "mission_start_tick": start, "mission_end_tick": end, "mission_start_from": start_from,
        "cycles": len(rows),
        "steps_from_wire": sum(r["kind"] == "setpoint" for r in rows),
        "sc_test_failed": sum(r["t_est_ok"] is False or r["sc_condition_ok"] is False for r in rows),
        "t_est_failed": sum(r["t_est_ok"] is False for r in rows),
        "sc_condition_failed": sum(r["sc_condition_ok"] is False for r in rows),
        "no_estimate": sum(r["sc_test_pnorm"] is None for r in rows),
        "b_above_rho_m": sum(r["b_ok"] is False for r in rows),
        "mc_above_rho_m": sum(r["mc_ok"] is False for r in rows),
        "cycles_above_rho_m": sum("cycle_max" in r["findings"] for r in rows),
        "estimates": int(len(pn_in)),
        "max_pnorm": float(pn_in.max()) if len(pn_in) else 0.0,
        "outside_e1_ticks": outside_ticks,
        "outside_e1_s": round(outside_ticks * dt, 9),
        "final_position_ned": _last_position(state, inside),
        "truncated": truncated,
        "rows": rows,
    }
    if state.autopilot.counts["events"]:
        _autopilot_audit(state, audit, steps)
    elif len(state.autopilot.truth_t):
        governor_only_truth(state, audit, steps)
    return audit


def _autopilot_audit(state, audit: dict, steps: list[dict]) -> None:
    """Full SR onboard: each step's MC window becomes the autopilot's (its SR_EVENTs), truth joins where
    SIM_STATE was logged, and the audit gains the windows' counts, lengths and maxima."""
    ap, t = state.autopilot, state.timing
    start, end = audit["mission_start_tick"], audit["mission_end_tick"]
    ap.measure(t.rho_m, None if end is None else (end + 1) * t.dt_ms - 1)
    for row, step in zip(audit["rows"], steps):
        _window_row(row, step, step.get("window"), t)
    windows = ap.windows
    lengths = sorted(w["mc_ms"] for w in windows if w["mc_ms"] is not None)
    open_windows = sum(w["rb_ms"] is None for w in windows)
    audit.update({
        "source": "estimate and truth" if len(ap.truth_t) else "estimate",
        "sr_events": True, "sr_applet": ap.applet_version,
        "mc_windows": len(windows),
        "rollbacks_by_command": sum(w["rollback_by"] == "command" for w in windows),
        "protected_timer_firings": sum(w["rollback_by"] == "protected_timer" for w in windows),
        "open_windows": open_windows, "all_rolled_back": open_windows == 0,
        "mc_ms_min": lengths[0] if lengths else None,
        "mc_ms_median": float(np.median(lengths)) if lengths else None,
        "mc_ms_max": lengths[-1] if lengths else None,
        "mc_longer_than_t_mc": sum(n > t.n_mc * t.dt_ms for n in lengths),
        "mc_above_rho_m": sum(w["mc_max"] is not None and w["mc_max"] > t.rho_m for w in windows),
        "mc_above_rho_m_truth": sum(w["mc_truth_ok"] is False for w in windows),
        "cycles_above_rho_m_truth": sum(w["cycle_max_truth"] is not None and w["cycle_max_truth"] > t.rho_m
                                        for w in windows),
        "sc_above_rho_s_truth": sum(w["truth_pnorm_at_cp"] is not None and w["truth_pnorm_at_cp"] > t.rho_s
                                    for w in windows),
        "not_taken": sum("not_taken" in r["findings"] for r in audit["rows"]),
        "unmatched_windows": sum(not w["claimed"] for w in windows),
        **ap.counts,
    })
    audit.update(truth_totals(state, start, end))


def _window_row(row: dict, step: dict, w: dict | None, t) -> None:
    """A step's row with the autopilot's window in place of the supervisor's replayed one."""
    findings = [f for f in row["findings"] if f != "mc_max"]  # judged again, on the autopilot's window
    if w is None:  # the autopilot never took this checkpoint (refused, lost, or the log was cut)
        row.update({k: None for k in WINDOW_COLUMNS}, mc_max=None, mc_samples=0, mc_ok=None, complete=False,
                   findings=[*findings, "not_taken"])
        return
    mc_ok = None if w["mc_max"] is None else w["mc_max"] <= t.rho_m
    row.update({k: w[k] for k in WINDOW_COLUMNS if k in w}, cp_age_ms=w["cp_ms"] - step["tick"] * t.dt_ms,
               mc_max=w["mc_max"], mc_samples=w["mc_samples"], mc_ok=mc_ok, complete=w["rb_ms"] is not None)
    for kind, bad in (("mc_max", mc_ok is False), ("mc_max_truth", w["mc_truth_ok"] is False)):
        if bad:
            findings.append(kind)
    row["findings"] = findings + [f for f in w["findings"] if f not in findings]


def _cycle_maxima(rows: list[dict], ticks: np.ndarray, pn: np.ndarray, rho_m: float) -> None:
    """Each row's ``cycle_max``: the largest pnorm from its step to the next step (or the mission's end);
    a finding ``cycle_max`` (a notice: the paper's safety level covers the T_MC window only) above rho_m."""
    for i, r in enumerate(rows):
        lo = np.searchsorted(ticks, r["tick"])
        hi = np.searchsorted(ticks, rows[i + 1]["tick"]) if i + 1 < len(rows) else len(ticks)
        seg = pn[lo + 1:hi]
        r["cycle_max"] = max([float(seg.max()) if len(seg) else 0.0, *([r["b_point"]] if r["b_point"] else [])])
        if r["cycle_max"] > rho_m:
            r["findings"].append("cycle_max")


def _last_position(state, inside: np.ndarray) -> list[float] | None:
    """The last estimated position in the mission window (mission coordinates, NED), or None."""
    idx = np.flatnonzero(inside)
    if not len(idx):
        return None
    i = int(idx[-1])
    return [float(v) for v in state.xyz[3 * i:3 * i + 3]]
