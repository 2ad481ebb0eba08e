"""``sr-mav identify``'s validation flights: the mission flown with the derived design, each governor family.

Each flight is an ordinary SR mission on the link identify already holds (back to the mission start, the SR
loop of :class:`companion.process.CompanionProcess`, its own companion log), judged by ``sr-mav report``'s
audit of that log (:mod:`sr_mav.logs.companion_report`: on SIM_STATE truth where the autopilot sends it).
What is flown, and how the levels narrow after a failure, is :mod:`sr_mav.control.validation`'s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.design_file import design_with_p
from sr_mav.control.validation import (
    FAMILIES,
    FlightMeasure,
    ValidationConfig,
    measure_from_audit,
    narrow,
    pooled,
)
from sr_mav.sr.governors import make_governor
from sr_mav.sr.supervisor import Supervisor
from sr_mav.vehicle.frames import paper_to_ned


class ValidationFlights:
    """A mixin of :class:`companion.identify.IdentifyProcess` (it needs the process's link, phases and ``fly``)."""

    def _validation_flight(self, config: SRMavConfig, p: np.ndarray, sr: dict[str, float], family: str,
                           log: Path) -> FlightMeasure:
        """One mission with ``family``'s governor: to the start, the SR loop, the audit of its log."""
        from sr_mav.logs.companion_log import open_companion_log
        from sr_mav.logs.companion_report import companion_report

        design = design_with_p(config, p, sr)
        governor = make_governor(family)
        self.design, self.supervisor = design, Supervisor(design, governor)
        self.autopilot.new_mission(self.supervisor)
        self.recorder = open_companion_log(str(log), config.replace(sr=sr), design, family, self.link.url,
                                           self.options.profile, paper_to_ned(self.options.origin))
        self.link.recorder = self.autopilot.recorder = self.recorder
        self._idle = self._idle_work
        try:
            self.go_to_start()
            self.fly()
            self.autopilot.report_mission()
        finally:
            self.recorder.close()
            self.recorder = self.link.recorder = self.autopilot.recorder = None
            self._idle = None
        _, audit, _ = companion_report(log)
        return measure_from_audit(family, sr["rho_m"], sr.get("step_margin", config.sr.step_margin), audit, str(log))

    def validate(self, config: SRMavConfig, p: np.ndarray, sr: dict[str, float], cfg: ValidationConfig,
                 log_dir: Path) -> tuple[dict, dict[str, float]]:
        """Rounds of flights until every family passes or is refused; the record and the final ``sr`` levels."""
        log_dir.mkdir(parents=True, exist_ok=True)
        sr = dict(sr)
        initial = dict(sr)
        refused: dict[str, str] = {}
        rounds: list[list[dict]] = []
        notes: list[str] = []
        results: dict[str, FlightMeasure] = {}
        for rnd in range(1, cfg.max_rounds + 1):
            last, results = results, {}
            for family in (f for f in FAMILIES if f not in refused):
                kept = last.get(family)
                if kept is not None and kept.passed(cfg) and _levels(kept) == _levels_of(family, sr):
                    results[family] = kept  # passed at the levels it flies with now: not flown again
                    continue
                results[family] = self._fly_family(config, p, sr, family, cfg, log_dir, rnd)
            rounds.append([m.record() for m in results.values() if m is not last.get(m.governor)])
            if all(m.passed(cfg) for m in results.values()) or rnd == cfg.max_rounds:
                break
            step = narrow(sr["rho_s"], sr["rho_m"], sr["step_margin"], results, cfg, refused)
            refused, notes = step.refused, notes + step.notes
            for line in step.notes + [f"{f}: refused, {why}" for f, why in step.refused.items()]:
                self.log(f"validation: {line}")
            if not step.notes:  # nothing left to narrow: what failed is refused
                break
            sr.update(rho_m=round(step.rho_m, 9), step_margin=round(step.step_margin, 6))
        governors = {}
        for family in FAMILIES:
            m = results.get(family)
            if m is not None and m.passed(cfg):
                governors[family] = {"passed": True, "reason": "", **_figures(m)}
            else:
                why = refused.get(family) or (_failure(m, cfg) if m is not None else "not flown")
                governors[family] = {"passed": False, "reason": why, **(_figures(m) if m is not None else {})}
        on = {m.on for m in results.values()}
        record = {"passed": any(g["passed"] for g in governors.values()), "governors": governors,
                  "on": "truth" if on == {"truth"} else "estimate", "rho_s": sr["rho_s"], "rho_m": sr["rho_m"],
                  "step_margin": sr["step_margin"], "initial": initial, "rounds": rounds, "notes": notes,
                  "criteria": {"cycles_per_governor": cfg.cycles, "headroom": cfg.headroom,
                               "mc_max_at_most": f"rho_m / {cfg.headroom:g}",
                               "cycle_max_at_most": f"1 / {cfg.headroom:g}"}}
        return record, sr

    def _fly_family(self, config: SRMavConfig, p: np.ndarray, sr: dict[str, float], family: str,
                    cfg: ValidationConfig, log_dir: Path, rnd: int) -> FlightMeasure:
        """The mission again and again until ``cfg.cycles`` cycles, or a flight already fails."""
        measures: list[FlightMeasure] = []
        while sum(m.cycles for m in measures) < cfg.cycles:
            n = len(measures) + 1
            self.log(f"validation round {rnd}: {family}, flight {n} (rho_m {sr['rho_m']:.4g}, step margin "
                     f"{sr['step_margin']:.3g})")
            m = self._validation_flight(config, p, sr, family, log_dir / f"round{rnd}-{family}-{n}.mcap")
            measures.append(m)
            if m.cycles == 0 or not m.within_bounds(cfg):
                break
        total = pooled(measures)
        verdict = "passed" if total.passed(cfg) else "FAILED"
        self.log(f"validation round {rnd}: {family} {verdict}: {total.cycles} cycles on {total.on}, MC windows up "
                 f"to {total.mc_max:.4g} (rho_m {total.rho_m:.4g}), cycles up to {total.cycle_max:.4g} (E(1): 1)")
        return total


def _levels(m: FlightMeasure) -> tuple[float, ...]:
    """What a family's steps depend on: rho_m, and for analytic the step margin."""
    return (m.rho_m, m.step_margin) if m.governor == "analytic" else (m.rho_m,)


def _levels_of(family: str, sr: dict[str, float]) -> tuple[float, ...]:
    return (sr["rho_m"], sr["step_margin"]) if family == "analytic" else (sr["rho_m"],)


def _figures(m: FlightMeasure) -> dict:
    return {k: v for k, v in m.record().items() if k in ("cycles", "mc_max", "cycle_max", "mc_above_rho_m",
                                                          "cycles_outside_e1", "on")}


def _failure(m: FlightMeasure, cfg: ValidationConfig) -> str:
    if m.within_bounds(cfg):
        return f"only {m.cycles} cycles flown (fewer than {cfg.cycles})"
    return (f"after the last round its MC windows reach {m.mc_max:.4g} (rho_m {m.rho_m:.4g}) and its cycles "
            f"{m.cycle_max:.4g} (headroom {cfg.headroom:g})")
