"""``sr-mav identify``: fly step responses on an autopilot and write the SR design that fits its closed loop.

The companion's take-over (:mod:`companion.phases`: ready, mode, arm, take-off), then a hover point and
the step plan of :func:`sr_mav.control.identify.step_plan` (north, east, down and yaw steps, each held on the
autopilot's clock), every estimate kept as a :class:`~sr_mav.control.identify.TelemetrySample` with the
setpoint then in force. The fit, P and the SR levels are :mod:`sr_mav.control.identify`'s. Before the landing,
the validation flights (:mod:`companion.validation_flight`) fly the mission with the derived design and narrow
its levels until they hold. The file is :mod:`sr_mav.control.design_file`'s, read back by ``sr-mav companion
--design FILE``. docs/identify.md.
"""

from __future__ import annotations

import json
import math
import sys
from contextlib import suppress
from pathlib import Path

import numpy as np

from companion.options import CompanionOptions
from companion.process import CompanionProcess
from companion.validation_flight import ValidationFlights
from sr_mav.config import SRMavConfig
from sr_mav.control.design_file import check_box, design_document, read_design, write_design
from sr_mav.control.identify import (
    ClosedLoopFit,
    IdentifiedDesign,
    IdentifyConfig,
    TelemetrySample,
    fit_closed_loop,
    identified_p,
    step_plan,
)
from sr_mav.control.validation import FAMILIES, ValidationConfig, initial_margin
from sr_mav.errors import SRMavError, UsageError
from sr_mav.mavlink.companion_handlers import checked_estimate
from sr_mav.mavlink.companion_link import CompanionError
from sr_mav.mavlink.protocol import paired
from sr_mav.mavlink.validate import Refused
from sr_mav.sr.governors import make_governor
from sr_mav.vehicle.frames import paper_to_ned


class IdentifyProcess(ValidationFlights, CompanionProcess):
    """The companion process, with the step plan flown instead of the SR mission, then the validation flights.

    :param validation: how much the validation flies (None: no validation, the design is written unvalidated)
    :param log_dir: where the validation flights' companion logs go
    :param given: a design file's checked content (:func:`~sr_mav.control.design_file.read_design`) to validate
        instead of identifying one: no step flight
    """

    def __init__(self, config: SRMavConfig, options: CompanionOptions, hover: tuple[float, float, float],
                 ident: IdentifyConfig, validation: ValidationConfig | None = None, log_dir: Path | None = None,
                 given: dict | None = None):
        super().__init__(config, make_governor("baseline"), options)  # replaced by each validation flight's
        self.validating = False
        """True once the steps are flown: :meth:`fly` is then the SR mission of a validation flight."""
        self.config = config
        self.ident = ident
        self.validation = validation
        self.log_dir = log_dir
        self.given = given
        self.next_job = "identifying"
        self.plan = step_plan(paper_to_ned(hover), 0.0, ident)
        self.samples: list[TelemetrySample] = []
        self._lpos = None
        self._x_sp: np.ndarray | None = None
        """The setpoint of the hold being flown (None: not collecting)."""

    def _collect(self, msgs: list, x_sp: np.ndarray) -> None:
        """Each ATTITUDE with the latest LOCAL_POSITION_NED at most the pairing tolerance older: one sample."""
        a = self.autopilot
        for msg in msgs:
            if (msg.get_srcSystem(), msg.get_srcComponent()) != a.target:
                continue
            kind = msg.get_type()
            if kind == "LOCAL_POSITION_NED":
                self._lpos = msg
            elif kind == "ATTITUDE" and self._lpos is not None:
                if paired(self._lpos.time_boot_ms, msg.time_boot_ms, a.pair_tolerance_ms):
                    try:
                        x_hat = checked_estimate(self._lpos, msg)
                    except Refused:  # a non-finite or absurd estimate is no sample
                        continue
                    x_hat[:3] -= a.origin_ned
                    self.samples.append(TelemetrySample(msg.time_boot_ms / 1000, x_hat, x_sp.copy()))

    def _receive(self, timeout_s: float, spin_s: float = 0.0) -> list:
        """During the holds, every batch also feeds the samples and the setpoint stream; during a validation
        flight, a mission whose next SR cycle does not come ends there."""
        msgs = super()._receive(timeout_s, spin_s)
        if self._x_sp is not None:
            self._collect(msgs, self._x_sp)
            self._stream_setpoint(always=True)
        elif self.validating and self.validation is not None:
            self._stop_a_stalled_flight()
        return msgs

    def fly_steps(self) -> None:
        """The hover point, settled, then each hold of the plan for its time on the autopilot's clock."""
        hover = self.plan[0][1]
        self.go_to_start(hover, "flying to the hover point")
        total_s = sum(hold for hold, _ in self.plan)
        self.log(f"flying {len(self.plan)} holds ({total_s:g} s of autopilot time): steps of "
                 f"{self.ident.step_m:g} m and {math.degrees(self.ident.yaw_step_rad):g} deg")
        try:
            for i, (hold_s, x_sp) in enumerate(self.plan):
                self.hold_target = self._x_sp = x_sp
                self._last_stream_ms = -1  # the new setpoint goes out now
                self.log(f"hold {i + 1}/{len(self.plan)}: {_describe(x_sp - hover)} for {hold_s:g} s")
                self._pass_time(hold_s, f"hold {i + 1}/{len(self.plan)}")
        finally:
            self._x_sp = None
        self.hold_target = hover

    def fly(self) -> None:
        """The step plan, or (once a validation flight has set its supervisor) the SR mission."""
        if self.validating:
            super().fly()
        else:
            self.fly_steps()

    def run(self) -> tuple[ClosedLoopFit | None, IdentifiedDesign | None, dict[str, float], dict | None]:
        """Take-over, the steps, the fit and the validation flights, then the landing (or the hold)."""
        try:
            self.wait_for_autopilot()
            self.prepare()
            if self.given is None:
                self.fly()
            try:
                result = self.derive() if self.given is None else self.revalidate()
            except SRMavError:
                with suppress(SRMavError):
                    self.land_or_hold()
                raise
            self.land_or_hold()
        finally:
            self.link.close()
            if self.recorder is not None:
                self.recorder.close()
        return result

    def derive(self) -> tuple[ClosedLoopFit, IdentifiedDesign, dict[str, float], dict | None]:
        """The fit, P and levels from the samples; then, with valid levels, the validation flights."""
        if len(self.samples) < 100:
            raise CompanionError(f"only {len(self.samples)} estimates were received during the step flight: "
                                 "nothing to fit")
        def work():
            fit = fit_closed_loop(self.samples, self.ident)
            return fit, identified_p(fit, self.config, self.ident)

        fit, identified = self.in_background(work, "fitting the closed loop")
        sr = identified.levels.overrides()
        if self.validation is None:
            return fit, identified, sr, None
        if not sr:
            why = f"nothing to validate: {identified.levels.reason}"
            return fit, identified, sr, {"passed": False, "governors": {f: {"passed": False, "reason": why}
                                                                        for f in FAMILIES}}
        sr["step_margin"] = initial_margin(fit.sim_fit_pct, self.config.sr.step_margin)
        sr["paper_rule_margin"] = self.config.sr.paper_rule_margin
        self.log(f"validating the design: the mission with {', '.join(FAMILIES)} (at least "
                 f"{self.validation.cycles} cycles each), analytic's step margin {sr['step_margin']:.3g} from the "
                 f"fit, baseline's {sr['paper_rule_margin']:.3g} (the paper's rule)")
        self.validating = True
        self.hold_target = None
        record, sr = self.validate(self.config, identified.p, sr, self.validation, self.log_dir)
        return fit, identified, sr, record

    def revalidate(self) -> tuple[None, None, dict[str, float], dict]:
        """The validation flights of a given design: its P, its levels (the configuration's where it has none)."""
        defaults = self.config.sr
        sr = {key: float(getattr(defaults, key)) for key in ("rho_s", "rho_m", "step_margin", "paper_rule_margin")}
        sr.update(self.given["sr"])
        self.log(f"validating the given design: the mission with {', '.join(FAMILIES)} (at least "
                 f"{self.validation.cycles} cycles each), rho_s {sr['rho_s']:.4g}, rho_m {sr['rho_m']:.4g}, "
                 f"step margin {sr['step_margin']:.3g}, paper rule margin {sr['paper_rule_margin']:.3g}")
        self.validating = True
        self.hold_target = None
        record, sr = self.validate(self.config, self.given["p"], sr, self.validation, self.log_dir)
        return None, None, sr, record


def _describe(offset: np.ndarray) -> str:
    """A hold's setpoint as the user reads it: the step from the hover point, or the hover point itself."""
    names = {0: "north", 1: "east", 2: "down"}
    for i, name in names.items():
        if offset[i]:
            return f"{name} {offset[i]:+g} m"
    if offset[8]:
        return f"yaw {math.degrees(offset[8]):+g} deg"
    return "the hover point"


def validation_log_dir(out: str | Path) -> Path:
    """Where the validation flights' logs go: beside the design file, ``NAME-validation/``."""
    out = Path(out)
    return out.with_name(f"{out.stem}-validation")


def run_identify(config: SRMavConfig, options: CompanionOptions, out: str, force: bool = False,
                 hover: tuple[float, float, float] | None = None, ident: IdentifyConfig | None = None,
                 as_json: bool = False, validation: ValidationConfig | None = None,
                 design: str | None = None) -> int:
    """Entry point of ``sr-mav identify``: fly, fit, validate, write the design file, print the figures.

    ``validation`` None writes the design unvalidated (``sr-mav companion`` then flies it only with
    ``--allow-unvalidated``). ``design``: validate that design file instead (no step flight); ``out`` gets it
    with the validated levels and the new record."""
    ident = ident or IdentifyConfig()
    given = None
    if design is not None:
        if validation is None:
            raise UsageError("--design validates a design file: it cannot go with --no-validate")
        given = read_design(design)
        check_box(given, config, design)
        if Path(out).resolve() == Path(design).resolve():
            raise UsageError(f"--out {out} is the --design file: the validated design goes to a new file")
    if Path(out).exists() and not force:
        raise UsageError(f"{out} exists: not overwritten (--force to replace it)")
    log_dir = validation_log_dir(out)
    old_logs = sorted(log_dir.glob("round*.mcap")) if log_dir.is_dir() else []
    if old_logs and validation is not None:
        if not force:
            raise UsageError(f"{log_dir} holds validation logs of an earlier run: not overwritten (--force to "
                             "replace them)")
        for old in old_logs:
            old.unlink()
    if hover is None:  # the mission's midpoint: room for the +/- steps on every axis
        hover = tuple(float(v) for v in (np.array(config.mission.start) + np.array(config.mission.goal)) / 2)
    if given is None and hover[2] - ident.step_m < 1.0:
        raise UsageError(f"the hover point's altitude {hover[2]:g} m leaves less than 1 m under the "
                         f"{ident.step_m:g} m down step (--at X,Y,Z)")
    process = IdentifyProcess(config, options, hover, ident, validation, log_dir, given)
    fit, identified, sr, record = process.run()
    if given is not None:
        path = write_design(out, revalidated_document(given, design, options, sr, record), force=force)
        result = {"design_file": str(path), "validated_from": str(design), "sr": sr, "validation": record}
    else:
        source = {"url": options.url, "profile": options.profile, "hover": json.dumps(list(hover)),
                  "samples": str(len(process.samples))}
        doc = design_document(fit, identified, source, sr=sr, box=list(config.control.box.half_widths()),
                              validation=record)
        path = write_design(out, doc, force=force)
        result = {"design_file": str(path), "samples": len(process.samples), "fit": doc["fit"],
                  "noise_floor": doc["noise_floor"], "recommended": doc["recommended"], "sr": doc["sr"],
                  "validation": doc["validation"]}
    if as_json:
        print(json.dumps(result))
    else:
        if given is None:
            _print_fit(result)
        _print_validation(result)
    return 0


def revalidated_document(given: dict, design: str, options: CompanionOptions, sr: dict[str, float],
                         record: dict) -> dict:
    """A given design file's content with the validated levels and the new record; its source says where the
    validation was flown."""
    doc = {key: (value.tolist() if isinstance(value, np.ndarray) else value) for key, value in given.items()}
    source = {**doc["source"], "validated_from": str(design), "validated_on": options.url,
              "validated_profile": options.profile}
    return {**doc, "source": source, "sr": sr, "validation": record}


def _print_fit(result: dict) -> None:
    fit, floor, rec = result["fit"], result["noise_floor"], result["recommended"]
    sim = ", ".join(f"{k} {v:.1f} %" for k, v in fit["sim_fit_pct"].items())
    r2 = [v for v in fit["one_step_r2"].values() if v is not None]
    print(f"identified from {result['samples']} estimates on {fit['n_grid']} grid points, {fit['n_segments']} segments")
    print(f"  simulation fit: {sim}")
    print(f"  one-step R^2: min {min(r2):.3f}, median {float(np.median(r2)):.3f}")
    print("  poles (1/s): " + ", ".join(f"{re:.3g}{'+' if im >= 0 else '-'}{abs(im):.3g}j" if im else f"{re:.3g}"
                                       for re, im in fit["poles_c"]))
    print(f"  hover ||e||_P^2: q50 {floor['q50']:.3g}, q90 {floor['q90']:.3g}, max {floor['max']:.3g}")
    levels = "none" if not result["sr"] else ", ".join(f"{k} = {v:.4g}" for k, v in result["sr"].items())
    print(f"  SR levels: {levels} ({rec['reason']})" if rec.get("reason") else f"  SR levels: {levels}")


def _print_validation(result: dict) -> None:
    validation = result["validation"]
    if "validated_from" in result:
        initial = validation.get("initial", {})
        print(f"validated {result['validated_from']}")
        print("  SR levels: " + ", ".join(f"{k} {initial[k]:.4g} -> {v:.4g}" if k in initial and initial[k] != v
                                          else f"{k} {v:.4g}" for k, v in result["sr"].items()))
    if validation is None:
        print("  validation: not flown (--no-validate): sr-mav companion flies this design only with "
              "--allow-unvalidated")
    else:
        for family, g in validation["governors"].items():
            figures = (f"{g['cycles']} cycles on {g['on']}, MC windows up to {g['mc_max']:.4g}, cycles up to "
                       f"{g['cycle_max']:.4g}" if "cycles" in g else "")
            verdict = "passed" if g["passed"] else f"REFUSED ({g['reason']})"
            print(f"  validation, {family}: {verdict}" + (f"; {figures}" if figures else ""))
    print(f"wrote {result['design_file']}; fly with: sr-mav companion --design {result['design_file']}",
          file=sys.stderr)
