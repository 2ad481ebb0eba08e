"""Configuration dataclasses: every default of the paper and of the reference design lives here, once.

A run is fully described by one :class:`SRMavConfig`. Overrides come from a TOML or JSON file whose
top-level tables are named like the fields of :class:`SRMavConfig` (``[sr]``, ``[control]``, ...). Each
numeric field states its physical range next to it (:class:`Bound`, in the field's metadata), and
:func:`apply_overrides` is the one place every value from outside is checked against it (docs/config.md).
Files are read by :mod:`sr_mav.config.files`.

May import: ``sr_mav.errors``. Nothing else of sr-mav (every subpackage imports this one).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sr_mav.config.files import read_document
from sr_mav.errors import ConfigError, UsageError

#: The protected timer rolls back on its own this many control ticks after T_MC if no rollback command
#: has come (parameter ``SR_PROT_MARGIN``, read-only; the log's ``run`` metadata records the flight's value).
#: 0: the FC ends every MC window at exactly T_MC. The rollback command of tick k_cp + n_mc is handled
#: before that tick's step, so it is still the normal trigger; the timer fires in that same step without it.
#: Not a config field: a test of the audit sets it on the FC core to make late windows.
DEFAULT_PROTECTED_MARGIN_TICKS = 0

MAX_MISSION_PLANT_STEPS = 10_000_000
"""Work bound of one mission: ``mission.max_time_s / control.dt_plant_s`` plant steps at most (the reference
600 s at 1 ms is 600,000; ten million take about 15 s of one core)."""


@dataclass(frozen=True)
class Bound:
    """The physical range of one numeric field: every value a file or an override gives is checked against it."""

    lo: float
    hi: float
    unit: str = ""
    open_lo: bool = False
    open_hi: bool = False
    why: str = ""

    def holds(self, value: float) -> bool:
        """``value`` in range; False for NaN. Exact for ints of any size (Python compares int and float exactly)."""
        above = value > self.lo if self.open_lo else value >= self.lo
        below = value < self.hi if self.open_hi else value <= self.hi
        return bool(above and below)

    def text(self) -> str:
        """The range as written in messages and docs, e.g. ``[0.001, 10] s``."""
        unit = f" {self.unit}" if self.unit else ""
        return f"{'(' if self.open_lo else '['}{self.lo:g}, {self.hi:g}{')' if self.open_hi else ']'}{unit}"


def _bounded(default: Any, lo: float, hi: float, unit: str = "", *, open_lo: bool = False, open_hi: bool = False,
             why: str = "") -> Any:
    """A dataclass field whose range is stated next to it (``metadata["bound"]``), the one source of that limit."""
    return field(default=default, metadata={"bound": Bound(lo, hi, unit, open_lo, open_hi, why)})


_HALF_WIDTH = "a safety-box half-width"


@dataclass(frozen=True)
class SRConfig:
    """Software-rejuvenation timing and levels (paper, section "Simulation Environment")."""

    t_mc_s: float = _bounded(0.200, 0.001, 10.0, "s")
    """Mission-control window: the FC is connected and vulnerable."""
    t_rb_s: float = _bounded(0.010, 0.001, 10.0, "s")
    """Rollback: the clean image is loaded, the control output is held."""
    t_est_s: float = _bounded(1.700, 0.001, 100.0, "s")
    """Minimum secure-control time after a refresh, for the observer to converge."""
    rho_s: float = _bounded(0.0012, 1e-6, 1.0, open_hi=True, why="inside E(1)")
    """SC exit level, eq. ``setpoint_condition``: ``||x_hat - x_sp||_P^2 <= rho_s``."""
    rho_m: float = _bounded(0.01, 1e-6, 1.0, open_hi=True, why="inside E(1)")
    """MC safety level: the state must stay in E(rho_m, x_sp)."""
    rho_terminate: float = _bounded(10.0, 1.0, 1e6, open_lo=True, why="outside E(1)")
    """The paper's instability rule: the episode ends if ``||x - x_sp||_P^2`` exceeds this on ground truth."""
    cp_max_age_s: float = _bounded(0.500, 0.001, 60.0, "s")
    """Not in the paper (a link over UDP): the FC refuses a checkpoint decided on an estimate older than this,
    so a step is never taken on a state the vehicle has long left (docs/protocol.md, late checkpoints)."""
    step_margin: float = _bounded(0.15, 0.0, 1.0, open_hi=True)
    """The analytic governor's and the shield's margin: a step keeps the estimate in E((1 - margin) rho_m)
    around the new setpoint, the margin absorbing the estimation error (docs/sr.md, governors)."""
    paper_rule_margin: float = _bounded(0.0, 0.0, 1.0, open_hi=True)
    """The paper's rules' margin (baseline, conservative): they step to E((1 - margin) rho_m) instead of E(rho_m).
    0, the paper's rule, on our own loop; ``sr-mav identify``'s validation sets it in a design file for a foreign
    autopilot whose loop overshoots a baseline step inside the MC window (docs/identify.md, Validation)."""
    sc_exit: str = "paper"
    """When SC may end (docs/sr.md, the SC exit rules): ``"paper"``, after T_est once
    ``||x_hat - x_sp||_P^2 <= rho_s`` (eq. ``setpoint_condition``); ``"governed"``, after T_est whenever a
    step of at least ``min_step_fraction`` of the conservative step keeps the estimate in
    E((1 - step_margin) rho_m) around the new setpoint, at the moment the governor chooses."""
    min_step_fraction: float = _bounded(0.5, 0.0, 1.0, open_lo=True)
    """``"governed"``: a checkpoint must step at least this fraction of the conservative step
    ``sqrt(rho_m) - sqrt(rho_s)`` (the last one may stop short at the goal), so that no MC window, an
    attacker's chance, is spent on next to no progress (exits at T_est alone stalled under attack)."""


@dataclass(frozen=True)
class SafetyBox:
    """Half-widths of the box the safe set E(1) must lie in (the authors' ``b``, SI units)."""

    position_xy_m: float = _bounded(2.0, 0.01, 1000.0, "m", why=_HALF_WIDTH)
    position_z_m: float = _bounded(3.0, 0.01, 1000.0, "m", why=_HALF_WIDTH)
    velocity_m_s: float = _bounded(2.0, 0.01, 100.0, "m/s", why=_HALF_WIDTH)
    angle_rad: float = _bounded(math.radians(30.0), 0.001, 1.5, "rad", why=_HALF_WIDTH)
    rate_rad_s: float = _bounded(5.0, 0.01, 100.0, "rad/s", why=_HALF_WIDTH)

    def half_widths(self) -> list[float]:
        """Per-state bounds in the state order of :mod:`sr_mav.vehicle.dynamics`."""
        return (
            [self.position_xy_m, self.position_xy_m, self.position_z_m]
            + [self.velocity_m_s] * 3
            + [self.angle_rad] * 3
            + [self.rate_rad_s] * 3
        )


@dataclass(frozen=True)
class ControlConfig:
    """LQR weights, rates and the safe-set design."""

    q_weight: float = _bounded(1.0, 1e-6, 1e6, why="Q and R positive definite")
    """Q = q_weight * I12 (reference configuration: Q = I)."""
    r_weight: float = _bounded(100.0, 1e-6, 1e6, why="Q and R positive definite")
    """R = r_weight * I4 (reference configuration: R = 100 I)."""
    dt_plant_s: float = _bounded(0.001, 1e-4, 0.01, "s")
    """Integration step of the nonlinear plant (RK4)."""
    dt_control_s: float = _bounded(0.010, 1e-4, 0.5, "s")
    """Period of the flight software: sensors, observer, LQR, SR ticks."""
    box: SafetyBox = field(default_factory=SafetyBox)
    actuator_constraints: bool = True
    """Add the rotor-thrust limits to the safe-set program, so that u = u_hover - K e is feasible on E(1)."""
    actuator_margin: float = _bounded(1.0, 0.01, 1.0)
    """Fraction of each rotor's thrust headroom E(1) may use (1.0 = all of it)."""


@dataclass(frozen=True)
class NoiseConfig:
    """Measurement noise ``y = C x + n``, n zero-mean Gaussian, independent per output and tick.

    ``sigma`` is the position std in metres (``--noise``); attitude and gyro stds follow by fixed
    ratios, so one number sets the level of the whole sensor suite.
    """

    sigma: float = _bounded(0.005, 0.0, 10.0, "m")
    """Position std (m): 5 mm, a good RTK-GNSS or a coarse motion-capture fix."""
    attitude_per_position: float = _bounded(0.2, 0.0, 100.0, "rad/m")
    """Attitude std in rad per metre of ``sigma`` (default 1 mrad, an AHRS)."""
    rate_per_position: float = _bounded(1.0, 0.0, 100.0, "rad/s/m")
    """Gyro std in rad/s per metre of ``sigma`` (default 0.005 rad/s; jMAVSim's gyro noise is 0.01)."""
    sensors: str = "pose_rates"
    """Measured outputs: ``pose_rates`` = x, y, z, roll, pitch, yaw, p, q, r (an FC with position fix and
    AHRS); ``position_yaw`` = x, y, z, yaw only (the authors' MATLAB model)."""


@dataclass(frozen=True)
class ObserverConfig:
    """Steady-state Kalman design of the Luenberger gain L.

    The gain is designed for the default sensor noise (``NoiseConfig()`` scaled to ``design_sigma``),
    so running with ``--noise 0`` or more noise changes the sensors, not the flight software.
    """

    design_sigma: float = _bounded(0.005, 1e-6, 10.0, "m")
    """Position std (m) the gain is designed for (attitude and gyro by the NoiseConfig ratios)."""
    accel_sigma: float = _bounded(0.1, 1e-6, 1000.0, "m/s^2/sqrt(s)")
    """Unmodelled acceleration, m/s^2/sqrt(s), driving the velocity states."""
    angular_accel_sigma: float = _bounded(0.3, 1e-6, 1000.0, "rad/s^2/sqrt(s)")
    """Unmodelled angular acceleration, rad/s^2/sqrt(s), driving the body rates."""
    drift_sigma: float = _bounded(0.001, 1e-9, 10.0, "m or rad")
    """Random walk per control period on positions (m) and angles (rad)."""


@dataclass(frozen=True)
class MissionConfig:
    """The paper's mission, in the paper's frame (x north, y east, altitude up), metres."""

    start: tuple[float, float, float] = _bounded((1.0, 1.0, 1.0), -1e4, 1e4, "m")
    goal: tuple[float, float, float] = _bounded((5.0, 5.0, 5.0), -1e4, 1e4, "m")
    max_time_s: float = _bounded(600.0, 0.0, 86400.0, "s", open_lo=True)
    """Flight time after which a mission that has not reached the goal is stopped."""


@dataclass(frozen=True)
class SRMavConfig:
    """Everything a flight needs; ``SRMavConfig()`` is the paper's reference configuration."""

    airframe: str = "jmavsim"
    """Name of a bundled airframe (``sr_mav/vehicle/airframes/NAME.json``) or a path to one."""
    sr: SRConfig = field(default_factory=SRConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)

    def replace(self, **sections: Any) -> SRMavConfig:
        """A copy with whole sections or fields of sections replaced, e.g. ``noise={"sigma": 0}``; every value
        is checked as a file's would be (:func:`apply_overrides`)."""
        return apply_overrides(self, sections)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def apply_overrides(config: SRMavConfig, overrides: Any, where: str = "config") -> SRMavConfig:
    """The one place where values enter a configuration (files, ``--noise``, specs, design files, logs): each
    is checked against its field's :class:`Bound`, then the mission's work against
    :data:`MAX_MISSION_PLANT_STEPS`; a bad value is one :class:`ConfigError` line naming field, value and range."""
    merged = _merge(config, overrides, where)
    steps = merged.mission.max_time_s / merged.control.dt_plant_s
    if steps > MAX_MISSION_PLANT_STEPS:
        mission, control = merged.mission, merged.control
        raise ConfigError(f"{where}.mission.max_time_s / {where}.control.dt_plant_s = {mission.max_time_s:g} s / "
                          f"{control.dt_plant_s:g} s = {steps:.4g} plant steps, above the {MAX_MISSION_PLANT_STEPS:,} "
                          f"a mission may take: shorten max_time_s or lengthen dt_plant_s")
    return merged


def field_bounds(obj: Any = None, prefix: str = "") -> list[tuple[str, Any, Bound]]:
    """``(dotted name, default, bound)`` of every bounded field of :class:`SRMavConfig`, in declaration order."""
    obj = SRMavConfig() if obj is None else obj
    rows: list[tuple[str, Any, Bound]] = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            rows += field_bounds(value, f"{prefix}{f.name}.")
        elif "bound" in f.metadata:
            rows.append((prefix + f.name, value, f.metadata["bound"]))
    return rows


def bounds_markdown() -> str:
    """The table of fields, defaults and ranges in ``docs/config.md`` (a test keeps the two equal)."""
    lines = ["| field | default | range | |", "| --- | --- | --- | --- |"]
    for name, default, bound in field_bounds():
        shown = ", ".join(f"{v:g}" for v in default) if isinstance(default, tuple) else f"{default:g}"
        lines.append(f"| `{name}` | {shown} | {bound.text()} | {bound.why} |")
    return "\n".join(lines) + "\n"


def checked_number(section: type, name: str, value: Any, where: str) -> float:
    """``value`` for the field ``section.name``, checked against that field's bound (for readers that take a
    few fields on their own, e.g. a design file's ``sr`` levels)."""
    bound = {f.name: f for f in dataclasses.fields(section)}[name].metadata.get("bound")
    return _number(value, where, bound)


def show(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters: a hostile file's value in a one-line message."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _merge(obj: Any, overrides: Any, where: str) -> Any:
    """Return ``obj`` with ``overrides`` applied recursively; unknown keys and bad values are a :class:`ConfigError`."""
    if not isinstance(overrides, dict):
        raise ConfigError(f"{where} must be a table of settings, got {show(overrides)}")
    known = {f.name: f for f in dataclasses.fields(obj)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in known:
            raise ConfigError(f"unknown setting {where}.{key if str(key).isidentifier() else show(key)} "
                              f"(known: {', '.join(known)})")
        current, name, bound = getattr(obj, key), f"{where}.{key}", known[key].metadata.get("bound")
        if dataclasses.is_dataclass(current):
            changes[key] = current if isinstance(value, type(current)) else _merge(current, value, name)
        elif isinstance(current, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(current):
                raise ConfigError(f"{name} must be a list of {len(current)} numbers, got {show(value)}")
            changes[key] = tuple(_number(v, name, bound) for v in value)
        elif isinstance(current, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{name} must be true or false, got {show(value)}")
            changes[key] = value
        elif isinstance(current, (int, float)):
            changes[key] = _number(value, name, bound)
        else:
            if not isinstance(value, str):
                raise ConfigError(f"{name} must be a string, got {show(value)}")
            changes[key] = value
    return dataclasses.replace(obj, **changes)


def _number(value: Any, where: str, bound: Bound | None = None) -> float:
    """A finite number inside ``bound``, compared before any conversion (an int of 4,000 digits is no float)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} must be a finite number, got {show(value)}")
    if bound is not None and not bound.holds(value):
        why = f" ({bound.why})" if bound.why else ""
        raise ConfigError(f"{where} must be in {bound.text()}{why}, got {show(value)}")
    if not -1e300 < value < 1e300 or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {show(value)}")
    return float(value)


def load_config(path: str | Path | None = None) -> SRMavConfig:
    """The reference configuration, with the overrides of a TOML or JSON file if one is given."""
    config = SRMavConfig()
    if path is None:
        return config
    return apply_overrides(config, read_document(path, "config"))


def load_spec(path: str | Path, what: str) -> dict[str, Any]:
    """A spec file's TOML (``what``: "campaign spec", "sweep spec"); every failure is one :class:`UsageError` line."""
    return read_document(path, what, UsageError, syntax="TOML")


