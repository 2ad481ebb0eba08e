"""Validation by flight of an identified SR design: the governors' own cycles, judged against rho_m and E(1).

An identified P describes the fitted model, not the autopilot: what the fit leaves out (a vertical fit of
78 %, a horizontal wander) shows as overshoot after a governor's step. So ``sr-mav identify`` flies the
mission with the derived design before it writes it, one flight per validating governor, and judges every
cycle: the largest ``||x - x_sp||_P^2`` in the T_MC window after the step must stay within rho_m, and the
largest until the next step within 1 (E(1)), on ground truth where the autopilot gives it. A failure widens
the margin of what failed, and the flights are flown again with it:

- the governors clipped to ``E((1 - step_margin) rho_m)`` (analytic, and through the shield rl and the
  early-exit rules): ``[sr] step_margin``;
- the paper's rules (baseline, conservative), which step to ``E(rho_m)``: ``[sr] paper_rule_margin`` (0, the
  paper's own rule, on our loop), so that they step to ``E((1 - margin) rho_m)``.

Pure: the flights are :mod:`companion.validation_flight`'s; the record goes into the design file
(:mod:`sr_mav.control.design_file`). docs/identify.md, Validation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from sr_mav.control.validation_config import ValidationConfig  # noqa: F401 (the flights' settings)

VALIDATED_BY: dict[str, str] = {
    "conservative": "baseline", "baseline": "baseline",
    "analytic": "analytic", "rl": "analytic", "early-exit": "analytic", "rl-early-exit": "analytic",
}
"""Which validation flight covers each governor. Conservative's step is never longer than baseline's (its
alpha is baseline's worst case); rl and the early-exit rules are clipped to analytic's bound
``E((1 - step_margin) rho_m)`` (the shield, ``sr_mav/sr/governors.py``)."""

FAMILIES = ("baseline", "analytic")
"""The governors that are flown: one per entry of :data:`VALIDATED_BY`'s values."""
MARGIN_KEY = {"baseline": "paper_rule_margin", "analytic": "step_margin"}
"""The ``[sr]`` margin each family's steps follow, the one its validation widens."""


@dataclass(frozen=True)
class FlightMeasure:
    """One validation flight (or the flights of one round for one governor, pooled)."""

    governor: str
    rho_m: float
    margin: float
    """The family's margin (:data:`MARGIN_KEY`) it was flown with."""
    cycles: int
    mc_max: float
    """Largest ``||x - x_sp||_P^2`` in any T_MC window after a step."""
    cycle_max: float
    """Largest ``||x - x_sp||_P^2`` from any step to the next."""
    mc_above_rho_m: int
    cycles_outside_e1: int
    on: str
    """``truth`` (SIM_STATE) or ``estimate`` (the autopilot's own: no ground truth)."""
    logs: list[str] = field(default_factory=list)
    mc_max_estimate: float = 0.0
    """The same maxima on the estimate the governor steps on: ``mc_max_estimate / step_level`` is the
    loop's own overshoot, squared."""
    cycle_max_estimate: float = 0.0
    estimation_error: float = 0.0
    """``||x_hat - x||_P`` (estimate against truth) in the flights, its :data:`ERROR_QUANTILE`; 0 without truth."""
    samples: ErrorSamples | None = field(default=None, compare=False, repr=False)
    """Per truth sample, what :meth:`predicted` scales (None: a flight without them, the worst-case form)."""

    @property
    def step_level(self) -> float:
        """The level the governor steps to on the estimate: ``(1 - margin) rho_m``."""
        return (1.0 - self.margin) * self.rho_m

    def mc_bound(self, cfg: ValidationConfig) -> float:
        """What its MC windows must stay within: rho_m / headroom; the paper's baseline's, rho_m (``headroom``)."""
        return self.rho_m if self.governor == "baseline" and self.margin == 0 else self.rho_m / cfg.headroom

    def within_bounds(self, cfg: ValidationConfig) -> bool:
        """Every MC window within :meth:`mc_bound` and every cycle within 1 / headroom."""
        return self.mc_max <= self.mc_bound(cfg) and self.cycle_max <= 1.0 / cfg.headroom

    def predicted(self, cfg: ValidationConfig, margin: float | None = None,
                  rho_m: float | None = None) -> tuple[float, float]:
        """The worst MC window and cycle another boot may see (at ``margin`` and ``rho_m``, default these),
        with ``error_factor`` times the estimation error: per truth sample (:class:`ErrorSamples`) where the
        flight has them, else the worst case ``(sqrt(overshoot^2 L) + k e)^2`` in the P-norm."""
        margin = self.margin if margin is None else margin
        rho_m = self.rho_m if rho_m is None else rho_m
        level, new_level = self.step_level, (1.0 - margin) * rho_m
        k = cfg.error_factor
        if self.samples is not None and len(self.samples.est):
            return self.samples.predicted(new_level / level, k)
        k_e = k * self.estimation_error
        return tuple((math.sqrt(max(w, 0.0) * new_level / level) + k_e) ** 2
                     for w in (self.mc_max_estimate, self.cycle_max_estimate))

    def predicted_ok(self, cfg: ValidationConfig) -> bool:
        mc, cycle = self.predicted(cfg)
        return mc <= self.mc_bound(cfg) and cycle <= 1.0 / cfg.headroom

    def passed(self, cfg: ValidationConfig) -> bool:
        """Within bounds over at least ``cfg.cycles`` cycles, and so predicted for another boot's estimate."""
        return self.cycles >= cfg.cycles and self.within_bounds(cfg) and self.predicted_ok(cfg)

    def record(self) -> dict:
        """The figures for the design file (the samples stay out: no copy of them is made)."""
        values = ((f.name, getattr(self, f.name)) for f in fields(self) if f.name != "samples")
        return {k: (round(v, 9) if isinstance(v, float) else list(v) if isinstance(v, list) else v) for k, v in values}


@dataclass(frozen=True)
class ErrorSamples:
    """Each truth sample of a flight split as ``||x - x_sp||_P^2 = est + 2 cross + err``, with ``e = x_hat - x_sp``
    and ``d = x - x_hat``: ``est = e'Pe``, ``cross = e'Pd``, ``err = d'Pd``; ``in_mc``: in an MC window.

    Another boot with an error ``k d`` at a step level scaled by ``s`` sees ``s est + 2 k sqrt(s) |cross| +
    k^2 err``: the overshoot scales with the step, the error with ``k``, and their alignment is the measured
    one, its sign unknown (the triangle inequality would take them as aligned everywhere: PX4's yaw error is
    not along a position step's overshoot).
    """

    est: np.ndarray
    cross: np.ndarray
    err: np.ndarray
    in_mc: np.ndarray

    def predicted(self, scale: float, k: float) -> tuple[float, float]:
        values = scale * self.est + 2 * k * math.sqrt(scale) * np.abs(self.cross) + k * k * self.err
        mc = values[self.in_mc]
        return (float(mc.max()) if len(mc) else 0.0), float(values.max())

    @staticmethod
    def joined(parts: list[ErrorSamples]) -> ErrorSamples | None:
        if not parts or any(p is None for p in parts):
            return None
        return ErrorSamples(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("est", "cross", "err",
                                                                                        "in_mc")))


def error_samples(truth_t: np.ndarray, truth_x: np.ndarray, est_t: np.ndarray, est_x: np.ndarray, p: np.ndarray,
                  step_ms: np.ndarray, setpoints: np.ndarray, mc_ms: int, end_ms: int | None) -> ErrorSamples:
    """The split of every truth sample from the first step to ``end_ms`` against the setpoint held then
    (``setpoints[0]`` before ``step_ms[0]``, ``setpoints[i + 1]`` from ``step_ms[i]``) and the latest estimate
    at or before it; ``in_mc``: within ``mc_ms`` after a step."""
    i = np.searchsorted(est_t, truth_t, side="right") - 1
    held = np.searchsorted(step_ms, truth_t, side="right")
    keep = (i >= 0) & (held > 0) & (truth_t <= (end_ms if end_ms is not None else truth_t.max(initial=0)))
    x, x_hat, sp = truth_x[keep], est_x[i[keep]], setpoints[held[keep]]
    e, d = x_hat - sp, x - x_hat
    since = truth_t[keep] - step_ms[held[keep] - 1]
    return ErrorSamples(np.einsum("ij,jk,ik->i", e, p, e), np.einsum("ij,jk,ik->i", e, p, d),
                        np.einsum("ij,jk,ik->i", d, p, d), since <= mc_ms)


def pooled(measures: list[FlightMeasure]) -> FlightMeasure:
    """The flights of one governor in one round as one measure: the worst values, the counts summed."""
    first = measures[0]
    return FlightMeasure(first.governor, first.rho_m, first.margin, sum(m.cycles for m in measures),
                         max(m.mc_max for m in measures), max(m.cycle_max for m in measures),
                         sum(m.mc_above_rho_m for m in measures), sum(m.cycles_outside_e1 for m in measures),
                         "truth" if all(m.on == "truth" for m in measures) else "estimate",
                         [log for m in measures for log in m.logs], max(m.mc_max_estimate for m in measures),
                         max(m.cycle_max_estimate for m in measures), max(m.estimation_error for m in measures),
                         ErrorSamples.joined([m.samples for m in measures]))


def measure_from_audit(governor: str, rho_m: float, margin: float, audit: dict, log: str,
                       estimation_error: float = 0.0, samples: ErrorSamples | None = None) -> FlightMeasure:
    """The figures of one flight from ``sr-mav report``'s audit of its companion log: on truth where every
    step has truth in its window, else on the estimate (and the estimate's beside them)."""
    rows = [r for r in audit["rows"] if r.get("mc_max") is not None]
    truth = bool(rows) and all(r.get("mc_max_truth") is not None and r.get("cycle_max_truth") is not None
                               for r in rows)
    mc_key, cycle_key = ("mc_max_truth", "cycle_max_truth") if truth else ("mc_max", "cycle_max")
    mc = [float(r[mc_key]) for r in rows]
    cyc = [float(r[cycle_key]) for r in rows]
    return FlightMeasure(governor, rho_m, margin, len(rows), max(mc, default=0.0), max(cyc, default=0.0),
                         sum(v > rho_m for v in mc), sum(v > 1.0 for v in cyc), "truth" if truth else "estimate",
                         [log], max((float(r["mc_max"]) for r in rows), default=0.0),
                         max((float(r["cycle_max"]) for r in rows), default=0.0), estimation_error if truth else 0.0,
                         samples if truth else None)


ERROR_QUANTILE = 0.99
"""The estimation error of a flight is this quantile of ``||x_hat - x||_P`` over its truth samples, not the
largest: one truth sample paired with a stale estimate (the companion behind a burst of telemetry) is no
property of the estimator (PX4 SIH, one flight: q99 0.22, max 0.57)."""


def estimation_error(truth_t: np.ndarray, truth_x: np.ndarray, est_t: np.ndarray, est_x: np.ndarray,
                     p: np.ndarray) -> float:
    """:data:`ERROR_QUANTILE` of ``||x_hat - x||_P`` over the truth samples, each against the latest estimate
    at or before it (0 without both)."""
    if not len(truth_t) or not len(est_t):
        return 0.0
    i = np.searchsorted(est_t, truth_t, side="right") - 1
    ok = i >= 0
    d = truth_x[ok] - est_x[i[ok]]
    return float(np.sqrt(np.quantile(np.einsum("ij,jk,ik->i", d, p, d), ERROR_QUANTILE))) if len(d) else 0.0


NO_CYCLE = ("no SR cycle: the estimate never stayed within rho_s of the setpoint (the SC condition), so no step "
            "was taken; rho_s is below what this autopilot's hover holds (sr-mav identify derives rho_s from it)")
"""Why a family whose flight completed no cycle is refused (widening rho_m and the margins cannot help)."""


def widened(m: FlightMeasure, cfg: ValidationConfig) -> tuple[tuple[float, float] | None, str]:
    """The next (margin, rho_m) of a family that failed, or None and why it is refused.

    The narrowest change that brings :meth:`FlightMeasure.predicted` within bound / headroom (the worst of
    the next flight is other noise): the margin first (the loop's overshoot scales with the step level),
    and rho_m wider where the estimation error alone leaves no room under rho_m, up to ``max_rho_m``. A
    flight over bounds on truth that the prediction does not explain gets the margin that puts its worst
    value there too.
    """
    if m.cycles == 0:
        return None, NO_CYCLE
    if m.within_bounds(cfg) and m.predicted_ok(cfg):
        return None, f"only {m.cycles} cycles flown (fewer than {cfg.cycles})"
    h = cfg.headroom
    shrink = min(m.mc_bound(cfg) / (h * m.mc_max) if m.mc_max > 0 else 1.0,  # what truth itself asks for
                 1.0 / (h ** 2 * m.cycle_max) if m.cycle_max > 0 else 1.0, 1.0)
    floor = 1.0 - shrink * m.step_level / m.rho_m
    for step in range(0, 101):
        margin = round(max(m.margin, floor) + step * 0.01, 4)
        if margin > cfg.max_margin:
            break
        for rho_m in _rho_grid(m.rho_m, cfg.max_rho_m):
            mc, cycle = m.predicted(cfg, margin, rho_m)
            bound = rho_m if m.governor == "baseline" and margin == 0 else rho_m / h
            if mc <= bound / h and cycle <= 1.0 / h ** 2:
                what = f"{MARGIN_KEY[m.governor]} {m.margin:.3g} -> {margin:.3g}"
                if rho_m != m.rho_m:
                    what += f", rho_m {m.rho_m:.4g} -> {rho_m:.4g}"
                return (margin, rho_m), (f"{m.governor}: MC windows {m.mc_max:.4g} on {m.on} ({m.mc_max_estimate:.4g} "
                                         f"estimate), cycles {m.cycle_max:.4g}, estimation error "
                                         f"{m.estimation_error:.3g}: {what}")
    return None, (f"its MC windows reach {m.mc_max:.4g} (rho_m {m.rho_m:.4g}), its cycles {m.cycle_max:.4g}, the "
                  f"estimation error {m.estimation_error:.3g} (x {cfg.error_factor:g} for another boot): no margin "
                  f"up to {cfg.max_margin:g} with rho_m up to {cfg.max_rho_m:g} keeps them within bounds")


def _rho_grid(rho_m: float, top: float) -> list[float]:
    """rho_m itself, then wider by factors of 1.25, then ``top``."""
    out = [rho_m]
    while out[-1] * 1.25 < top:
        out.append(round(out[-1] * 1.25, 9))
    return out + [top] if out[-1] < top else out


def initial_margin(sim_fit_pct: dict[str, float | None], floor: float) -> float:
    """The first step margin: the part of the position response the fit leaves out (1 - the worst of the
    north, east and down simulation fits), at least ``floor`` (``[sr] step_margin``: 15 %, tuned on our own
    loop, whose fit is near 100 %)."""
    fits = [sim_fit_pct.get(axis) for axis in ("north", "east", "down")]
    worst = min((f for f in fits if f is not None and math.isfinite(f)), default=0.0)
    return round(max(floor, min(1.0 - worst / 100.0, 0.6)), 4)


def validated_for(validation: dict | None, governor: str) -> tuple[bool, str]:
    """Whether a design file's validation record covers ``governor``; the reason in one phrase if not."""
    if not validation:
        return False, "it has no validation record (sr-mav identify flies one before it writes a design)"
    family = VALIDATED_BY.get(governor)
    if family is None:
        return False, f"no validation flight covers the governor {governor!r}"
    families = validation.get("governors", {})
    entry = families.get(family)
    if not isinstance(entry, dict) or entry.get("passed") is not True:
        why = entry.get("reason") if isinstance(entry, dict) and isinstance(entry.get("reason"), str) else "failed"
        return False, f"its validation of {family} (which covers {governor}) did not pass: {why}"
    return True, ""
