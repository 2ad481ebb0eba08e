"""The SR audit's data model: the finding kinds, the timing checked against, one row per cycle, ``audit.csv``.

:class:`~sr_mav.logs.audit.SRAudit` fills these as it reads a flight; ``sr-mav report`` prints and writes
them (:mod:`sr_mav.logs.report_output`). Kept apart from the checks so that what a finding or a cycle row
*is* (and the columns of ``audit.csv``, ``docs/logs.md``) reads in one place.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from sr_mav.config import DEFAULT_PROTECTED_MARGIN_TICKS
from sr_mav.sr.sc_exit import CHECK_TOLERANCE

VIOLATIONS = {
    "t_est": "setpoint updated (CP) less than T_est after the refresh",
    "sc_condition": "setpoint updated while ||x_hat - x_sp||_P^2 > rho_s on the estimate",
    "mc_start": "sc_exit governed: the CP started MC with ||x_hat - x_sp'||_P^2 > rho_m on the decision's estimate",
    "b_point": "B point above rho_m",
    "mc_max": "MC window above rho_m",
    "mc_too_long": "MC longer than T_MC (the certified window)",
    "rb_duration": "RB did not last T_RB",
    "setpoint_outside_cp": "the setpoint moved at a tick without a checkpoint",
    "checkpoint_outside_sc": "checkpoint while the previous cycle was not rolled back",
    "rollback_without_checkpoint": "rollback with no MC window open",
    "restored_without_rollback": "image restored with no rollback under way",
    "failsafe": "the companion fell silent: the FC held the last checkpointed setpoint",
    "left_safe_set": "the state left E(1, x_sp)",
    "finish_t_est": "mission declared done less than T_est after the refresh",
    "finish_condition": "mission declared done while ||x_hat - x_sp||_P^2 > rho_s on the estimate",
    "phase_mismatch": "the per-tick phase disagrees with the events (log inconsistent)",
    "mc_max_mismatch": "the rollback event's MC maximum disagrees with the samples (log inconsistent)",
}
"""Finding kinds that break the SR protocol (protocol violations) or concern the state (:data:`SAFETY_KINDS`);
``ok`` is False if any occurred."""

SAFETY_KINDS = frozenset({"b_point", "mc_max", "left_safe_set"})
"""The findings about the state (safety), not about the protocol's steps. Which of them is a violation depends
on the criterion that applies (``docs/sr.md``, "Safety vocabulary"): without attack an MC window above rho_m
is; in an attacked window (``CycleRow.attack``) from a B point within rho_m it is the attack's expected effect,
recorded as the notice ``mc_max_attacked``, and only leaving E(1) is a violation, so ``ok`` and ``safety_ok``
follow the criterion that applies."""

NOTICES = {
    "protected_timer": "the FC's protected timer rolled back: no rollback command within T_MC + margin",
    "mc_short": "rollback before T_MC had elapsed",
    "refused": "the FC refused a command",
    "failsafe_cleared": "the companion was heard again",
    "failsafe_after_mission": "failsafe after the mission had ended",
    "failsafe_before_mission": "failsafe before the first checkpoint (no SR mission yet: the setpoint is held)",
    "mode": "flight mode changed during the mission",
    "disarmed": "disarmed",
    "no_estimate": "no estimate recorded for the CP tick: the SC condition could not be checked",
    "cycle_incomplete": "the log ends inside a cycle although it is not truncated",
    "cp_delayed": "the CP came later than the first tick at which T_est had elapsed and the SC condition held",
    "mc_max_attacked": "an attacked MC window above rho_m: the attack's expected effect (under attack the criterion "
                       "is E(1))",
}
"""Finding kinds worth a look that do not break the protocol."""

CSV_COLUMNS = ("cycle", "complete", "t_start_s", "sc_start_tick", "cp_tick", "rb_tick", "resume_tick", "cut_at_tick",
               "sc_s", "mc_s", "rb_s", "sc_ticks", "mc_ticks", "rb_ticks", "t_est_ok", "sc_test_pnorm",
               "mc_start_pnorm", "sc_condition_ok", "sc_hold_ticks", "cp_delay_ticks", "cp_age_ticks",
               "truth_pnorm_at_cp", "b_point", "b_ok", "mc_max", "mc_ok", "rollback_by", "attack", "findings")


def _ticks_of(seconds: float, dt_s: float, name: str) -> int:
    n = round(seconds / dt_s)
    if abs(n * dt_s - seconds) > 1e-9:
        raise ValueError(f"{name} = {seconds} s is not a whole number of {dt_s} s ticks")
    return int(n)


@dataclass(frozen=True)
class AuditTiming:
    """The SR timing and levels the audit checks against, in control ticks.

    :param dt_ms: control tick in milliseconds (the FC's ``time_boot_ms`` grid)
    :param n_est: T_est in ticks
    :param n_mc: T_MC in ticks
    :param n_rb: T_RB in ticks
    :param rho_s: SC exit level (eq. ``setpoint_condition``)
    :param rho_m: MC safety level
    :param protected_margin_ticks: the protected timer fires ``n_mc`` plus this many ticks after a CP
    :param sc_exit: the flight's SC exit rule (``[sr] sc_exit``; logs from before it: ``paper``)
    """

    dt_ms: int
    n_est: int
    n_mc: int
    n_rb: int
    rho_s: float
    rho_m: float
    protected_margin_ticks: int = DEFAULT_PROTECTED_MARGIN_TICKS
    sc_exit: str = "paper"

    def cp_condition_ok(self, sc_test_pnorm: float | None, mc_start_pnorm: float | None) -> bool | None:
        """The state half of a CP's SC exit: ``paper``, the SC test within rho_s; ``governed``, MC started with
        the estimate inside E(rho_m) around the new setpoint (sr_mav/sr/sc_exit.py; None: not known)."""
        if self.sc_exit == "governed":
            return None if mc_start_pnorm is None else mc_start_pnorm <= self.rho_m * (1.0 + CHECK_TOLERANCE)
        return None if sc_test_pnorm is None else sc_test_pnorm <= self.rho_s

    @classmethod
    def from_metadata(cls, run: dict, design: dict) -> AuditTiming:
        """From a log's ``run`` and ``design`` metadata (values as the recorder stores them, strings)."""
        dt_s = float(run["dt_control_s"])
        dt_ms = _ticks_of(dt_s, 0.001, "dt_control_s")
        get = {k: json.loads(design[k]) for k in ("T_est", "T_MC", "T_RB", "rho_s", "rho_m")}
        # the flight's protected-timer margin at take-off (logs before it was recorded: the default);
        # a change in flight comes as a PARAM_VALUE the FC sent (SRAudit.parameter)
        margin = int(run.get("protected_margin_ticks", DEFAULT_PROTECTED_MARGIN_TICKS))
        sc_exit = json.loads(design["sc_exit"]) if "sc_exit" in design else "paper"
        return cls(dt_ms=dt_ms, n_est=_ticks_of(get["T_est"], dt_s, "T_est"),
                   n_mc=_ticks_of(get["T_MC"], dt_s, "T_MC"), n_rb=_ticks_of(get["T_RB"], dt_s, "T_RB"),
                   rho_s=float(get["rho_s"]), rho_m=float(get["rho_m"]), protected_margin_ticks=margin,
                   sc_exit="governed" if sc_exit == "governed" else "paper")

    def seconds(self, ticks: int | None) -> float | None:
        """Ticks as seconds, exact to the millisecond grid (170 ticks of 10 ms -> 1.7)."""
        return None if ticks is None else ticks * self.dt_ms / 1000

    def sample_tick(self, t_s: float) -> int:
        """The tick a per-tick sample belongs to: it is stamped at the tick's end, ``(k + 1) dt``."""
        return round(t_s * 1000) // self.dt_ms - 1


@dataclass
class Finding:
    tick: int
    kind: str
    detail: str = ""
    cycle: int | None = None

    @property
    def severity(self) -> str:
        return "violation" if self.kind in VIOLATIONS else "notice"


@dataclass
class CycleRow:
    """One SR cycle: SC (from ``sc_start_tick``) -> CP at ``cp_tick`` -> MC -> RB at ``rb_tick`` -> SC at
    ``resume_tick``."""

    cycle: int
    cp_tick: int | None
    """None: the log was cut in this cycle's SC, before its CP."""
    sc_start_tick: int | None
    b_point: float | None
    sc_test_pnorm: float | None = None
    mc_start_pnorm: float | None = None
    """``||x_hat - x_sp'||_P^2`` on the decision's estimate and the new setpoint (``governed`` flights)."""
    sc_hold_ticks: int | None = None
    cp_delay_ticks: int | None = None
    """From the first tick a CP was allowed to the tick it was decided on (the companion's delay)."""
    cp_age_ticks: int | None = None
    """From the decision to the FC taking the checkpoint (the link's delay)."""
    truth_pnorm_at_cp: float | None = None
    rb_tick: int | None = None
    resume_tick: int | None = None
    rollback_by: str | None = None
    mc_max_fc: float | None = None
    mc_max_samples: float | None = None
    attack: str | None = None
    cut_at_tick: int | None = None
    """An incomplete cycle of a truncated log: the last tick recorded."""
    findings: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return self.resume_tick is not None

    @property
    def sc_ticks(self) -> int | None:
        return None if self.sc_start_tick is None or self.cp_tick is None else self.cp_tick - self.sc_start_tick

    @property
    def mc_ticks(self) -> int | None:
        return None if self.rb_tick is None else self.rb_tick - self.cp_tick

    @property
    def rb_ticks(self) -> int | None:
        return None if self.resume_tick is None or self.rb_tick is None else self.resume_tick - self.rb_tick

    @property
    def mc_max(self) -> float | None:
        values = [v for v in (self.mc_max_fc, self.mc_max_samples, self.b_point) if v is not None]
        return max(values) if values else None

    def to_dict(self, timing: AuditTiming) -> dict:
        mc_max = self.mc_max
        sc_ticks = self.sc_ticks
        return {
            "cycle": self.cycle, "complete": self.complete,
            "t_start_s": timing.seconds(self.sc_start_tick), "sc_start_tick": self.sc_start_tick,
            "cp_tick": self.cp_tick, "rb_tick": self.rb_tick, "resume_tick": self.resume_tick,
            "cut_at_tick": self.cut_at_tick,
            "sc_s": timing.seconds(sc_ticks), "mc_s": timing.seconds(self.mc_ticks),
            "rb_s": timing.seconds(self.rb_ticks),
            "sc_ticks": sc_ticks, "mc_ticks": self.mc_ticks, "rb_ticks": self.rb_ticks,
            "t_est_ok": None if sc_ticks is None else sc_ticks >= timing.n_est,
            "sc_test_pnorm": self.sc_test_pnorm, "mc_start_pnorm": self.mc_start_pnorm,
            "sc_condition_ok": timing.cp_condition_ok(self.sc_test_pnorm, self.mc_start_pnorm),
            "sc_hold_ticks": self.sc_hold_ticks, "cp_delay_ticks": self.cp_delay_ticks,
            "cp_age_ticks": self.cp_age_ticks,
            "truth_pnorm_at_cp": self.truth_pnorm_at_cp,
            "b_point": self.b_point, "b_ok": None if self.b_point is None else self.b_point <= timing.rho_m,
            "mc_max": mc_max, "mc_ok": None if mc_max is None else mc_max <= timing.rho_m,
            "rollback_by": self.rollback_by, "attack": self.attack, "findings": list(self.findings),
        }


def csv_value(value) -> str:
    """A cell of ``audit.csv``: booleans as true/false, None empty, lists joined with ';'."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ";".join(map(str, value))
    return repr(value) if isinstance(value, float) else str(value)


def relabel_after(audit, kind: str, new: str, after_tick: int) -> None:
    """An :class:`~sr_mav.logs.audit.SRAudit`'s findings of ``kind`` after ``after_tick`` become ``new`` (its counts
    and the cycles' finding lists follow): a failsafe after the mission's end is not the mission's."""
    for f in audit.findings:
        if f.kind == kind and f.tick > after_tick:
            f.kind = new
            audit.counts[kind] -= 1
            audit.counts[new] = audit.counts.get(new, 0) + 1
            if f.cycle is not None:
                kinds = audit.rows[f.cycle - 1].findings
                kinds[kinds.index(kind)] = new
