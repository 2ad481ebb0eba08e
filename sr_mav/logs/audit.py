"""The SR audit of one flight: every cycle's SC, MC and RB on the tick clock, checked against the protocol.

Pure logic, fed record by record (``sr-mav report`` streams a log into it; tests feed hand-built
streams). Memory stays flat: one row per SR cycle, a reorder buffer of a few ticks, capped findings.

What is checked, per cycle (``docs/sr.md`` has the timeline, ``docs/logs.md`` the columns):

* the setpoint moved (CP) only after at least T_est of SC since the refresh (the first cycle counts from the
  mission start) and, under ``sc_exit = "paper"``, while ``||x_hat - x_sp||_P^2 <= rho_s`` held on the float32
  estimate of the decision (as the supervisor tests it); under ``"governed"``, with the estimate inside
  E(rho_m) around the new setpoint (``mc_start_pnorm``, ``sr_mav/sr/sc_exit.py``);
* the B point (ground truth, new setpoint) and the MC window's maximum against rho_m; the state against E(1);
* MC lasted T_MC (``n_mc`` ticks; any longer window is a protocol violation, whatever the protected-timer
  margin), RB lasted T_RB (``n_rb``), the rollback came by command or by the protected timer;
* the setpoint changed at no other tick than a checkpoint (or the failsafe hold); checkpoint, rollback
  and restore came in that order; the per-tick phase channel agrees with the events.

Inputs. Events: dicts with ``tick``, ``kind``, ``detail``, ``value`` as on ``/sr/events`` (an event at
tick k happens at the start of tick k). Samples: one per control tick k, recorded at its end
(``t_s = (k + 1) dt``): the FC's SR mode after the tick (``phase``), ``pnorm`` on ground truth, the
legitimate setpoint's position, and the FC's estimate after the tick (the one the supervisor sees at
tick k + 1). The FC writes a tick's events after that tick's sample, so samples are held back
``REORDER_TICKS`` ticks and merged with the events in tick order.

Output: :class:`~sr_mav.logs.audit_rows.CycleRow` per cycle and :class:`~sr_mav.logs.audit_rows.Finding` per
finding (``audit_rows``, the data model), returned by :meth:`SRAudit.finish` as one JSON-ready dict.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from sr_mav.logs.audit_rows import SAFETY_KINDS, VIOLATIONS, AuditTiming, CycleRow, Finding, relabel_after

REORDER_TICKS = 8
"""Samples are held back this many ticks so that the events of their tick, written later, come first."""

MAX_FINDINGS = 200
"""Findings kept with their detail; every finding is counted."""

_OPEN = object()


class SRAudit:
    """Feed :meth:`event` and :meth:`sample` in file order, then call :meth:`finish` once.

    :param timing: SR timing and levels
    :param p: the design's P (12 x 12); without it the SC condition on the estimate is not checked
    :param setpoint_yaw_rad: yaw of the setpoint (samples carry its position only; sr-mav flies at yaw 0)
    """

    def __init__(self, timing: AuditTiming, p: np.ndarray | None = None, setpoint_yaw_rad: float = 0.0):
        self.timing = timing
        self._margin = timing.protected_margin_ticks
        self._p = None if p is None else np.asarray(p, dtype=np.float64)
        self._sp_full = np.zeros(12)
        self._sp_full[8] = setpoint_yaw_rad
        self.rows: list[CycleRow] = []
        self._open: CycleRow | None = None
        self._mode = "SC"                # the FC's SR mode during the tick being processed
        self._restored_now = False       # a restore happened in this tick: SC after it
        self._sc_start: int | None = None  # tick the current SC began (None: the mission start, known at the end)
        self._armed_tick: int | None = None
        self._guided_tick: int | None = None
        self._samples: deque = deque()
        self._events: list[tuple[int, int, dict]] = []  # a heap by (tick, arrival): a far-future tick costs log n
        self._arrivals = 0
        self._sp_moves: set[int] = set()    # ticks at which an event moved the setpoint (checkpoint, failsafe)
        # setpoint moves before the first CP: set-up or not, decided at the end
        self._early_sp: list[tuple[int, str]] = []
        self._early_sp_overflow = 0
        self._last_tick: int | None = None   # last sample processed
        self._last_sp: tuple | None = None
        self._last_pnorm: tuple[int, float] | None = None
        self._test: tuple[int, float | None] | None = None   # (tick, SC test value on the estimate at that tick)
        self._recent_tests: deque = deque(maxlen=1024)         # for the finish check
        self._recent_estimates: deque = deque(maxlen=64)  # governed: (tick, estimate); the CP judged on its tick:
        self._mc_start: tuple[CycleRow, np.ndarray] | None = None
        self._hold = 0
        self._first_eligible: int | None = None  # first tick of this SC at which a CP was allowed
        self.findings: list[Finding] = []
        self.counts: dict[str, int] = {}
        self.samples = 0
        self.events = 0
        self.missing_samples = 0
        self.late_events = 0
        self.max_pnorm = 0.0
        self._finished = False

    # --- input ------------------------------------------------------------------------------
    def event(self, event: dict) -> None:
        """One ``/sr/events`` record."""
        self.events += 1
        if self._last_tick is not None and event["tick"] <= self._last_tick:
            self.late_events += 1  # its tick's samples are already processed: handle it now
            self._on_event(event)
            return
        self._push(event)

    def parameter(self, tick: int, name: str, value: float) -> None:
        """A parameter the FC reported (``PARAM_VALUE``); ``SR_PROT_MARGIN`` changes the margin from ``tick`` on."""
        if name == "SR_PROT_MARGIN":  # merged with the events in tick order, not counted as one
            self._push({"tick": tick, "kind": "_margin", "detail": "", "value": int(value)})

    def _push(self, event: dict) -> None:
        self._arrivals += 1
        heapq.heappush(self._events, (event["tick"], self._arrivals, event))

    def sample(self, tick: int, phase: str, pnorm: float, setpoint_xyz: Sequence[float],
               estimate: Sequence[float] | None = None) -> None:
        """The end of tick ``tick``: the FC's SR mode after it, ground-truth pnorm, setpoint position
        (NED), and the estimate after it (12, NED) if recorded."""
        self._samples.append((tick, phase, pnorm, tuple(setpoint_xyz), estimate))
        self._drain(tick - REORDER_TICKS)

    # --- processing in tick order -------------------------------------------------------------
    def _drain(self, upto: float) -> None:
        while self._samples and self._samples[0][0] <= upto:
            s = self._samples.popleft()
            self._events_upto(s[0])
            self._on_sample(*s)
        self._events_upto(upto)

    def _events_upto(self, tick: float) -> None:
        events = self._events
        while events and events[0][0] <= tick:  # in tick order; same-tick events in the order they came
            self._on_event(heapq.heappop(events)[2])

    def _find(self, tick: int, kind: str, detail: str = "", row=_OPEN) -> None:
        """Count a finding and keep it (up to MAX_FINDINGS); ``row``: the cycle it belongs to (default the open one)."""
        self.counts[kind] = self.counts.get(kind, 0) + 1
        row = self._open if row is _OPEN else row
        if row is not None and kind not in row.findings:
            row.findings.append(kind)
        if len(self.findings) < MAX_FINDINGS:
            self.findings.append(Finding(tick, kind, detail, None if row is None else row.cycle))

    def _on_event(self, e: dict) -> None:
        tick, kind, value = int(e["tick"]), e["kind"], e.get("value")
        detail = e.get("detail") or ""
        t = self.timing
        if kind in ("checkpoint", "failsafe"):
            self._sp_moves.add(tick)
        if kind == "checkpoint":
            if self._open is not None and self._open.rb_tick is None:
                self._find(tick, "checkpoint_outside_sc", f"cycle {self._open.cycle} still in MC")
            elif self._mode != "SC":
                self._find(tick, "checkpoint_outside_sc", f"during {self._mode}")
            row = CycleRow(cycle=len(self.rows) + 1, cp_tick=tick, sc_start_tick=self._sc_start,
                           b_point=None if value is None else float(value), attack=None)
            decided = e.get("decided_tick")
            decided = tick if decided is None else int(decided)  # the SC test is judged where it was made
            row.cp_age_ticks = tick - decided
            if self._test is not None and self._test[0] == decided:
                row.sc_test_pnorm = self._test[1]
                row.sc_hold_ticks = self._hold
            elif decided < tick:
                row.sc_test_pnorm = next((value for k, value in reversed(self._recent_tests) if k == decided), None)
            if t.sc_exit == "governed":  # the governor chooses the moment: no delay, the MC start is judged
                est = next((x for k, x in reversed(self._recent_estimates) if k == decided), None)
                self._mc_start = None if est is None else (row, est)
            elif self._sc_start is not None and self._p is not None and self._first_eligible is not None:
                row.cp_delay_ticks = decided - self._first_eligible
            if self._last_pnorm is not None and self._last_pnorm[0] == tick - 1:
                row.truth_pnorm_at_cp = self._last_pnorm[1]
            self.rows.append(row)
            self._open = row
            self._mode = "MC"
            self._check_cp(row)
        elif kind in ("rollback", "protected_timer"):
            row = self._open
            if row is None or row.rb_tick is not None or self._mode != "MC":
                self._find(tick, "rollback_without_checkpoint", f"{kind} in {self._mode}", None)
                self._mode = "RB"
                return
            row.rb_tick = tick
            row.rollback_by = "command" if kind == "rollback" else "protected_timer"
            row.mc_max_fc = None if value is None else float(value)
            self._mode = "RB"
            mc = tick - row.cp_tick
            if kind == "protected_timer":
                self._find(tick, "protected_timer", f"MC {mc} ticks")
            if mc > t.n_mc:  # the certified window, whatever the flight's protected-timer margin was
                self._find(tick, "mc_too_long", f"MC {mc} ticks, T_MC {t.n_mc} (margin {self._margin})")
            if mc < t.n_mc:
                self._find(tick, "mc_short", f"MC {mc} ticks, T_MC {t.n_mc}")
            if (row.mc_max_fc is not None and row.mc_max_samples is not None
                    and not math.isclose(row.mc_max_fc, max(row.mc_max_samples, row.b_point or 0.0),
                                         rel_tol=1e-9, abs_tol=1e-15)):
                self._find(tick, "mc_max_mismatch", f"event {row.mc_max_fc:.6g}, samples {row.mc_max_samples:.6g}")
            self._check_mc_max(row)
        elif kind == "restored":
            row = self._open
            if self._mode != "RB" or row is None or row.rb_tick is None:
                self._find(tick, "restored_without_rollback", f"in {self._mode}", None)
            else:
                row.resume_tick = tick + 1
                if row.rb_ticks != t.n_rb:
                    self._find(tick, "rb_duration", f"RB {row.rb_ticks} ticks, T_RB {t.n_rb}")
                self._open = None
            self._restored_now = True
            self._sc_start = tick + 1
            self._hold = 0
            self._first_eligible = None
        elif kind == "attack_start":
            if self._open is not None:
                self._open.attack = detail or "attack"
        elif kind == "failsafe":  # before the first checkpoint no SR mission runs: the FC only holds its setpoint
            self._find(tick, "failsafe" if self.rows else "failsafe_before_mission", detail)
        elif kind in ("refused", "failsafe_cleared", "disarmed"):
            self._find(tick, kind, detail)
        elif kind == "armed":
            self._armed_tick = tick
        elif kind == "mode":
            if detail == "GUIDED":
                self._guided_tick = tick
            elif self.rows:
                self._find(tick, "mode", detail)
        elif kind == "_margin":
            self._margin = int(value)

    def _check_cp(self, row: CycleRow) -> None:
        t = self.timing
        if row.sc_start_tick is not None:
            self._check_t_est(row)
        if row.b_point is not None and row.b_point > t.rho_m:
            self._find(row.cp_tick, "b_point", f"B {row.b_point:.6g} > rho_m {t.rho_m:g}", row)
        if self._p is not None:
            if row.sc_test_pnorm is None:
                self._find(row.cp_tick, "no_estimate", "", row)
            elif t.sc_exit == "paper" and row.sc_test_pnorm > t.rho_s:
                self._find(row.cp_tick, "sc_condition", f"{row.sc_test_pnorm:.6g} > rho_s {t.rho_s:g}", row)
        if row.cp_delay_ticks:
            allowed = row.cp_tick - (row.cp_age_ticks or 0) - row.cp_delay_ticks
            self._find(row.cp_tick, "cp_delayed", f"allowed from tick {allowed}", row)

    def _check_t_est(self, row: CycleRow) -> None:
        if row.sc_ticks is not None and row.sc_ticks < self.timing.n_est:
            self._find(row.cp_tick, "t_est", f"SC {row.sc_ticks} ticks, T_est {self.timing.n_est}", row)

    def _on_sample(self, tick: int, phase: str, pnorm: float, sp: tuple, estimate) -> None:
        if self._last_tick is not None and tick <= self._last_tick:
            return  # a repeated sample
        if self._last_tick is not None and tick > self._last_tick + 1:
            self.missing_samples += tick - self._last_tick - 1
        self.samples += 1
        during = self._mode
        after = "SC" if self._restored_now else during
        if phase != after:
            self._find(tick, "phase_mismatch", f"phase {phase}, events say {after}")
        if self._last_sp is not None and sp != self._last_sp and tick not in self._sp_moves:
            detail = f"during {during}: {self._last_sp} -> {sp}"
            if self.rows:
                self._find(tick, "setpoint_outside_cp", detail)
            elif len(self._early_sp) < MAX_FINDINGS:
                self._early_sp.append((tick, detail))
            else:
                self._early_sp_overflow += 1
        if self._sp_moves:
            self._sp_moves = {k for k in self._sp_moves if k > tick}
        if self._mc_start is not None and self._mc_start[0].cp_tick == tick:  # this sample has the new setpoint
            (row, est), self._mc_start, self._sp_full[:3] = self._mc_start, None, sp
            row.mc_start_pnorm = float((est - self._sp_full) @ self._p @ (est - self._sp_full))
            if not self.timing.cp_condition_ok(None, row.mc_start_pnorm):
                self._find(tick, "mc_start", f"{row.mc_start_pnorm:.6g} > rho_m {self.timing.rho_m:g}", row)
        if during == "MC" and self._open is not None:
            row = self._open
            row.mc_max_samples = pnorm if row.mc_max_samples is None else max(row.mc_max_samples, pnorm)
        if pnorm > self.max_pnorm:
            if pnorm > 1.0 >= self.max_pnorm:
                self._find(tick, "left_safe_set", f"{pnorm:.6g} > 1")
            self.max_pnorm = pnorm
        # the SC test the supervisor makes at the next tick, on the estimate as the wire carries it (float32)
        value = None
        if after == "SC" and estimate is not None and self._p is not None:
            self._sp_full[:3] = sp
            err = np.asarray(estimate, dtype=np.float32).astype(np.float64) - self._sp_full
            value = float(err @ self._p @ err)
            if self.timing.sc_exit == "governed":
                self._recent_estimates.append((tick + 1, err + self._sp_full))
            self._hold = self._hold + 1 if value <= self.timing.rho_s else 0
            if (self._hold and self._first_eligible is None and self._sc_start is not None
                    and tick + 1 - self._sc_start >= self.timing.n_est):
                self._first_eligible = tick + 1
        else:
            self._hold = 0
        self._test = (tick + 1, value)
        self._recent_tests.append(self._test)
        self._last_pnorm = (tick, pnorm)
        self._last_sp = sp
        self._last_tick = tick
        self._mode = after
        self._restored_now = False

    def _check_mc_max(self, row: CycleRow) -> None:
        if row.cp_tick is not None and row.mc_max is not None and row.mc_max > self.timing.rho_m:
            effect = row.attack and (row.b_point is None or row.b_point <= self.timing.rho_m)  # criterion E(1)
            self._find(row.rb_tick if row.rb_tick is not None else row.cp_tick, "mc_max_attacked" if effect else
                       "mc_max", f"{row.mc_max:.6g} > rho_m {self.timing.rho_m:g}", row)

    # --- result -----------------------------------------------------------------------------
    def finish(self, truncated: bool = False, mission_start_tick: int | None = None,
               mission_end_tick: int | None = None, reached_goal: bool | None = None) -> dict:
        """Process what is still held back and return the audit (JSON-ready).

        :param truncated: the log was cut; a cycle still open at the cut is incomplete, not a violation
        :param mission_start_tick: the companion's first tick (``SR_START``); without it the first SC is
            counted from the tick the FC was armed in GUIDED (a bound that can only lengthen it)
        :param mission_end_tick: the companion's last tick (``SR_END``)
        :param reached_goal: the companion declared the mission done at ``mission_end_tick``
        """
        if self._finished:
            raise RuntimeError("finish() was already called")
        self._finished = True
        self._drain(math.inf)
        t = self.timing
        if mission_start_tick is not None:
            start, start_from = int(mission_start_tick), "companion"
        elif self._armed_tick is not None:
            start, start_from = max(self._armed_tick, self._guided_tick or 0), "armed"
        else:
            start, start_from = 0, "boot"
        if self.rows and self.rows[0].sc_start_tick is None:
            self.rows[0].sc_start_tick = start
            self._check_t_est(self.rows[0])
        # setpoint moves before the first CP are the mission's set-up if they came before its start
        for tick, detail in self._early_sp:
            if tick > start:
                self._find(tick, "setpoint_outside_cp", detail, None)
        for _ in range(self._early_sp_overflow):
            self._find(self._last_tick or 0, "setpoint_outside_cp", "", None)
        if mission_end_tick is not None:
            relabel_after(self, "failsafe", "failsafe_after_mission", mission_end_tick)
        last = self.rows[-1] if self.rows else None
        if last is not None and last.rb_tick is None:
            self._check_mc_max(last)  # a window still open at the end: what was recorded of it
        if last is not None and not last.complete and not truncated:
            self._find(last.cp_tick, "cycle_incomplete", "log ends before the image was restored", last)
        if truncated and self._last_tick is not None:
            if last is not None and not last.complete:
                last.cut_at_tick = self._last_tick
            else:  # cut in the SC of the next cycle: that cycle is there, without its CP
                sc_start = self._sc_start if self._sc_start is not None else start
                if self._last_tick >= sc_start:
                    self.rows.append(CycleRow(cycle=len(self.rows) + 1, cp_tick=None, sc_start_tick=sc_start,
                                              b_point=None, cut_at_tick=self._last_tick))
            last = self.rows[-1] if self.rows else None
        finish = None
        if reached_goal and mission_end_tick is not None:
            sc_start = self._sc_start if self._sc_start is not None else start
            if last is not None and not last.complete:
                sc_start = None
            tests = dict(self._recent_tests)
            value = tests.get(int(mission_end_tick))
            sc_ticks = None if sc_start is None else int(mission_end_tick) - sc_start
            finish = {"tick": int(mission_end_tick), "sc_ticks": sc_ticks,
                      "t_est_ok": None if sc_ticks is None else sc_ticks >= t.n_est,
                      "sc_test_pnorm": value, "sc_condition_ok": None if value is None else value <= t.rho_s}
            if finish["t_est_ok"] is False:
                self._find(int(mission_end_tick), "finish_t_est", f"SC {sc_ticks} ticks, T_est {t.n_est}", None)
            if finish["sc_condition_ok"] is False:
                self._find(int(mission_end_tick), "finish_condition", f"{value:.6g} > rho_s {t.rho_s:g}", None)
        self.findings.sort(key=lambda f: f.tick)
        counts = {k: v for k, v in self.counts.items() if v}
        violations = {k: v for k, v in counts.items() if k in VIOLATIONS}
        notices = {k: v for k, v in counts.items() if k not in VIOLATIONS}
        rows = [r.to_dict(t) for r in self.rows]
        b = [r["b_point"] for r in rows if r["b_point"] is not None]
        mc = [r["mc_max"] for r in rows if r["mc_max"] is not None]
        return {
            "ok": not violations,
            "protocol_ok": not set(violations) - SAFETY_KINDS,
            "safety_ok": not set(violations) & SAFETY_KINDS,
            "clean": not counts,
            "truncated": bool(truncated),
            "cycles": sum(r["cp_tick"] is not None for r in rows),
            "complete_cycles": sum(r["complete"] for r in rows),
            "last_cycle_incomplete": bool(rows) and not rows[-1]["complete"],
            "violations": violations,
            "notices": notices,
            "protected_timer_firings": sum(r["rollback_by"] == "protected_timer" for r in rows),
            "b_point_max": max(b, default=None),
            "mc_max": max(mc, default=None),
            "timing": {"dt_control_s": t.dt_ms / 1000, "n_est": t.n_est, "n_mc": t.n_mc, "n_rb": t.n_rb,
                       "protected_margin_ticks": self._margin, "rho_s": t.rho_s, "rho_m": t.rho_m,
                       "sc_exit": t.sc_exit},
            "mission_start_tick": start, "mission_start_from": start_from,
            "finish": finish,
            "samples": self.samples, "missing_samples": self.missing_samples, "events": self.events,
            "late_events": self.late_events,
            "findings": [{"tick": f.tick, "t_s": t.seconds(f.tick), "cycle": f.cycle, "kind": f.kind,
                          "severity": f.severity, "detail": f.detail} for f in self.findings],
            "findings_total": sum(counts.values()),
            "rows": rows,
        }
