"""``sr-mav identify``'s validation flights: the mission flown with the derived design, each governor family.

Each flight is an ordinary SR mission on the link identify already holds (back to the mission start, the SR
loop of :class:`companion.process.CompanionProcess`, its own companion log), judged by ``sr-mav report``'s
audit of that log (:mod:`sr_mav.logs.companion_report`: on SIM_STATE truth where the autopilot sends it).
What is flown, and how the levels narrow after a failure, is :mod:`sr_mav.control.validation`'s.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import TypeVar

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.design_file import design_with_p
from sr_mav.control.validation import (
    FAMILIES,
    MARGIN_KEY,
    FlightMeasure,
    ValidationConfig,
    error_samples,
    estimation_error,
    measure_from_audit,
    pooled,
    widened,
)
from sr_mav.mavlink.protocol import mavlink
from sr_mav.sr.governors import make_governor
from sr_mav.sr.supervisor import Supervisor
from sr_mav.vehicle.frames import paper_to_ned

T = TypeVar("T")
BACKGROUND_TIMEOUT_S = 600.0
"""Autopilot seconds a background computation may take before the wait gives up."""


class ValidationFlights:
    """A mixin of :class:`companion.identify.IdentifyProcess` (it needs the process's link, phases and ``fly``)."""

    stalled = False
    """The last flight was stopped for want of an SR cycle (``cycle_timeout_s``): its family flies no more."""
    _cycle_seen: tuple[int, int] | None = None
    """(the flight's SR cycle count, the FC tick it was first seen at): the stall's clock."""

    def _stop_a_stalled_flight(self) -> None:
        """End a validation flight whose next SR cycle has not come for ``cycle_timeout_s`` of mission time."""
        a, sup = self.autopilot, self.supervisor
        if sup.start_tick is None or a.time_limit_reached:
            return
        if self._cycle_seen is None or self._cycle_seen[0] != sup.machine.cycle:
            self._cycle_seen = (sup.machine.cycle, a.fc_tick)
        elif a.fc_tick - self._cycle_seen[1] >= round(self.validation.cycle_timeout_s / self.design.ticks.dt_control_s):
            a.time_limit_reached = self.stalled = True
            self.log(f"validation: no SR cycle for {self.validation.cycle_timeout_s:g} s of the mission "
                     f"({sup.machine.cycle} so far): flight stopped")

    def in_background(self, work: Callable[..., T], what: str, *args, process: bool = False) -> T:
        """``work(*args)`` on a worker thread (``process``: in a process of its own, for work that holds the
        interpreter) while this one keeps the link alive and the hold setpoint streaming: a fit or a log's
        audit takes seconds on a loaded machine, and PX4 leaves OFFBOARD after one without setpoints
        (COM_OF_LOSS_T)."""
        pool = (ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) if process
                else ThreadPoolExecutor(max_workers=1))
        with pool:
            future = pool.submit(work, *args)
            self._wait_for(future.done, BACKGROUND_TIMEOUT_S, what, progress=False)
            return future.result()

    def _validation_flight(self, config: SRMavConfig, p: np.ndarray, sr: dict[str, float], family: str,
                           log: Path) -> FlightMeasure:
        """One mission with ``family``'s governor: to the start, the SR loop, the audit of its log."""
        from sr_mav.logs.companion_log import open_companion_log

        def prepare():
            design = design_with_p(config, p, sr)
            return design, open_companion_log(str(log), config.replace(sr=sr), design, family, self.link.url,
                                              self.options.profile, paper_to_ned(self.options.origin))

        design, recorder = self.in_background(prepare, "preparing a validation flight")
        self.design, self.supervisor = design, Supervisor(design, make_governor(family))
        self.autopilot.new_mission(self.supervisor)
        self.stalled, self._cycle_seen = False, None  # this flight's own stall clock
        self.recorder = recorder
        self.link.recorder = self.autopilot.recorder = self.recorder
        self._idle = self._idle_work
        self.autopilot.request_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)  # this log's truth frame
        try:
            self.go_to_start()
            self.fly()
            self.autopilot.report_mission()
        finally:
            self.hold_target = self.supervisor.setpoint.copy()  # held while the log is closed and audited
            self.recorder.close()
            self.recorder = self.link.recorder = self.autopilot.recorder = None
            self._idle = None
        return self.in_background(audit_flight, "auditing a validation flight", str(log), family, sr["rho_m"],
                                  sr[MARGIN_KEY[family]], process=True)

    def validate(self, config: SRMavConfig, p: np.ndarray, sr: dict[str, float], cfg: ValidationConfig,
                 log_dir: Path) -> tuple[dict, dict[str, float]]:
        """Rounds of flights until every family passes or is refused; the record and the final ``sr`` levels
        (``sr`` holds rho_s, rho_m and each family's margin of :data:`MARGIN_KEY`)."""
        log_dir.mkdir(parents=True, exist_ok=True)
        sr, initial = dict(sr), dict(sr)
        refused: dict[str, str] = {}
        rounds: list[list[dict]] = []
        notes: list[str] = []
        results: dict[str, FlightMeasure] = {}
        for rnd in range(1, cfg.max_rounds + 1):
            flown = []
            for family in FAMILIES:
                if family in refused:
                    continue
                kept = results.get(family)
                if kept is not None and kept.passed(cfg):
                    continue  # passed at the levels it flies with (the families' margins do not touch each other)
                results[family] = self._fly_family(config, p, sr, family, cfg, log_dir, rnd)
                flown.append(results[family].record())
            rounds.append(flown)
            failing = [f for f, m in results.items() if f not in refused and not m.passed(cfg)]
            if not failing or rnd == cfg.max_rounds:
                break
            rho_m = sr["rho_m"]
            for family, (levels, note) in {f: widened(results[f], cfg) for f in failing}.items():
                if levels is None:
                    refused[family] = note
                    self.log(f"validation: {family} refused: {note}")
                    continue
                sr[MARGIN_KEY[family]] = levels[0]
                rho_m = max(rho_m, levels[1])
                notes.append(note)
                self.log(f"validation: {note}")
            if rho_m > sr["rho_m"]:  # a wider rho_m moves every family's steps: all fly again
                sr["rho_m"] = rho_m
                results = {f: m for f, m in results.items() if f in refused}
            if all(f in refused for f in failing):
                break
        governors = {}
        for family in FAMILIES:
            m = results.get(family)
            if m is not None and m.passed(cfg):
                governors[family] = {"passed": True, "reason": "", **_figures(m, cfg)}
            else:
                why = refused.get(family) or (_failure(m, cfg) if m is not None else "not flown")
                governors[family] = {"passed": False, "reason": why, **(_figures(m, cfg) if m is not None else {})}
        on = {m.on for m in results.values()}
        record = {"passed": any(g["passed"] for g in governors.values()), "governors": governors,
                  "on": "truth" if on == {"truth"} else "estimate", "rho_s": sr["rho_s"], "rho_m": sr["rho_m"],
                  **{key: sr[key] for key in MARGIN_KEY.values()}, "initial": initial, "rounds": rounds,
                  "notes": notes,
                  "criteria": {"cycles_per_governor": cfg.cycles, "headroom": cfg.headroom,
                               "mc_max_at_most": f"rho_m / {cfg.headroom:g} (the paper's baseline: rho_m)",
                               "cycle_max_at_most": f"1 / {cfg.headroom:g}"}}
        return record, sr

    def _fly_family(self, config: SRMavConfig, p: np.ndarray, sr: dict[str, float], family: str,
                    cfg: ValidationConfig, log_dir: Path, rnd: int) -> FlightMeasure:
        """The mission again and again until ``cfg.cycles`` cycles, or a flight already fails."""
        measures: list[FlightMeasure] = []
        key = MARGIN_KEY[family]
        while sum(m.cycles for m in measures) < cfg.cycles:
            n = len(measures) + 1
            self.log(f"validation round {rnd}: {family}, flight {n} (rho_m {sr['rho_m']:.4g}, {key} {sr[key]:.3g})")
            m = self._validation_flight(config, p, sr, family, log_dir / f"round{rnd}-{family}-{n}.mcap")
            measures.append(m)
            if m.cycles == 0 or self.stalled or not (m.within_bounds(cfg) and m.predicted_ok(cfg)):
                break
        total = pooled(measures)
        verdict = "passed" if total.passed(cfg) else "FAILED"
        mc, cycle = total.predicted(cfg)
        self.log(f"validation round {rnd}: {family} {verdict}: {total.cycles} cycles on {total.on}, MC windows up "
                 f"to {total.mc_max:.4g} (rho_m {total.rho_m:.4g}), cycles up to {total.cycle_max:.4g} (E(1): 1); "
                 f"estimation error {total.estimation_error:.3g}, another boot's worst predicted {mc:.4g} / "
                 f"{cycle:.4g}")
        return total


def audit_flight(log: str, family: str, rho_m: float, margin: float) -> FlightMeasure:
    """A validation flight's figures from its log: ``sr-mav report``'s audit and the estimation error. Run in
    a process of its own: reading a log holds the interpreter for seconds, which a thread of the companion's
    would take from the loop that keeps the autopilot's link alive."""
    from sr_mav.logs.companion_audit import mission_steps
    from sr_mav.logs.companion_report import companion_report

    _, audit, state = companion_report(log)
    ap = state.autopilot
    truth_t, est_t = np.frombuffer(ap.truth_t, dtype=np.int64), np.frombuffer(ap.est_t, dtype=np.int64)
    truth_x = np.frombuffer(ap.truth_x, dtype=np.float32).reshape(-1, 12).astype(float)
    est_x = np.frombuffer(ap.est_x, dtype=np.float32).reshape(-1, 12).astype(float)
    error = estimation_error(truth_t, truth_x, est_t, est_x, state.p)
    samples = None
    steps = mission_steps(state, audit["mission_start_tick"], audit["mission_end_tick"])
    if steps and not audit.get("sr_events"):  # governor-only: each step's window is T_MC after it
        t = state.timing
        end = audit["mission_end_tick"]
        samples = error_samples(truth_t, truth_x, est_t, est_x, state.p,
                                np.array([s["tick"] * t.dt_ms for s in steps], dtype=np.int64),
                                np.array([steps[0]["old_sp"]] + [s["sp"] for s in steps]), t.n_mc * t.dt_ms,
                                None if end is None else (end + 1) * t.dt_ms - 1)
    return measure_from_audit(family, rho_m, margin, audit, log, error, samples)


def _figures(m: FlightMeasure, cfg: ValidationConfig) -> dict:
    mc, cycle = m.predicted(cfg)
    return {**{k: v for k, v in m.record().items() if k in ("cycles", "mc_max", "cycle_max", "mc_above_rho_m",
                                                             "cycles_outside_e1", "on", "mc_max_estimate",
                                                             "estimation_error")},
            "predicted_mc_max": round(mc, 9), "predicted_cycle_max": round(cycle, 9)}


def _failure(m: FlightMeasure, cfg: ValidationConfig) -> str:
    if m.within_bounds(cfg) and m.predicted_ok(cfg):
        return f"only {m.cycles} cycles flown (fewer than {cfg.cycles})"
    mc, cycle = m.predicted(cfg)
    return (f"after the last round its MC windows reach {m.mc_max:.4g} (rho_m {m.rho_m:.4g}) and its cycles "
            f"{m.cycle_max:.4g}, another boot's predicted {mc:.4g} / {cycle:.4g} (headroom {cfg.headroom:g})")
