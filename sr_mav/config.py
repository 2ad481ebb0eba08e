"""Configuration dataclasses: every default of the paper and of the reference design lives here, once.

A run is fully described by one :class:`SRMavConfig`. Overrides come from a TOML or JSON file whose
top-level tables are named like the fields of :class:`SRMavConfig` (``[sr]``, ``[control]``, ...).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sr_mav.errors import ConfigError, UsageError

#: The protected timer rolls back on its own this many control ticks after T_MC if no rollback command
#: has come (parameter ``SR_PROT_MARGIN``, read-only; the log's ``run`` metadata records the flight's value).
#: 0: the FC ends every MC window at exactly T_MC. The rollback command of tick k_cp + n_mc is handled
#: before that tick's step, so it is still the normal trigger; the timer fires in that same step without it.
#: Not a config field: a test of the audit sets it on the FC core to make late windows.
DEFAULT_PROTECTED_MARGIN_TICKS = 0


@dataclass(frozen=True)
class SRConfig:
    """Software-rejuvenation timing and levels (paper, section "Simulation Environment")."""

    t_mc_s: float = 0.200
    """Mission-control window: the FC is connected and vulnerable."""
    t_rb_s: float = 0.010
    """Rollback: the clean image is loaded, the control output is held."""
    t_est_s: float = 1.700
    """Minimum secure-control time after a refresh, for the observer to converge."""
    rho_s: float = 0.0012
    """SC exit level, eq. ``setpoint_condition``: ``||x_hat - x_sp||_P^2 <= rho_s``."""
    rho_m: float = 0.01
    """MC safety level: the state must stay in E(rho_m, x_sp)."""
    rho_terminate: float = 10.0
    """The paper's instability rule: the episode ends if ``||x - x_sp||_P^2`` exceeds this on ground truth."""
    cp_max_age_s: float = 0.500
    """Not in the paper (a link over UDP): the FC refuses a checkpoint decided on an estimate older than this,
    so a step is never taken on a state the vehicle has long left (docs/protocol.md, late checkpoints)."""
    step_margin: float = 0.15
    """The analytic governor's and the shield's margin: a step keeps the estimate in E((1 - margin) rho_m)
    around the new setpoint, the margin absorbing the estimation error (docs/sr.md, governors)."""
    sc_exit: str = "paper"
    """When SC may end (docs/sr.md, the SC exit rules): ``"paper"``, after T_est once
    ``||x_hat - x_sp||_P^2 <= rho_s`` (eq. ``setpoint_condition``); ``"governed"``, after T_est whenever a
    step of at least ``min_step_fraction`` of the conservative step keeps the estimate in
    E((1 - step_margin) rho_m) around the new setpoint, at the moment the governor chooses."""
    min_step_fraction: float = 0.5
    """``"governed"``: a checkpoint must step at least this fraction of the conservative step
    ``sqrt(rho_m) - sqrt(rho_s)`` (the last one may stop short at the goal), so that no MC window, an
    attacker's chance, is spent on next to no progress (exits at T_est alone stalled under attack)."""


@dataclass(frozen=True)
class SafetyBox:
    """Half-widths of the box the safe set E(1) must lie in (the authors' ``b``, SI units)."""

    position_xy_m: float = 2.0
    position_z_m: float = 3.0
    velocity_m_s: float = 2.0
    angle_rad: float = math.radians(30.0)
    rate_rad_s: float = 5.0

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

    q_weight: float = 1.0
    """Q = q_weight * I12 (reference configuration: Q = I)."""
    r_weight: float = 100.0
    """R = r_weight * I4 (reference configuration: R = 100 I)."""
    dt_plant_s: float = 0.001
    """Integration step of the nonlinear plant (RK4)."""
    dt_control_s: float = 0.010
    """Period of the flight software: sensors, observer, LQR, SR ticks."""
    box: SafetyBox = field(default_factory=SafetyBox)
    actuator_constraints: bool = True
    """Add the rotor-thrust limits to the safe-set program, so that u = u_hover - K e is feasible on E(1)."""
    actuator_margin: float = 1.0
    """Fraction of each rotor's thrust headroom E(1) may use (1.0 = all of it)."""


@dataclass(frozen=True)
class NoiseConfig:
    """Measurement noise ``y = C x + n``, n zero-mean Gaussian, independent per output and tick.

    ``sigma`` is the position std in metres (``--noise``); attitude and gyro stds follow by fixed
    ratios, so one number sets the level of the whole sensor suite.
    """

    sigma: float = 0.005
    """Position std (m): 5 mm, a good RTK-GNSS or a coarse motion-capture fix."""
    attitude_per_position: float = 0.2
    """Attitude std in rad per metre of ``sigma`` (default 1 mrad, an AHRS)."""
    rate_per_position: float = 1.0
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

    design_sigma: float = 0.005
    """Position std (m) the gain is designed for (attitude and gyro by the NoiseConfig ratios)."""
    accel_sigma: float = 0.1
    """Unmodelled acceleration, m/s^2/sqrt(s), driving the velocity states."""
    angular_accel_sigma: float = 0.3
    """Unmodelled angular acceleration, rad/s^2/sqrt(s), driving the body rates."""
    drift_sigma: float = 0.001
    """Random walk per control period on positions (m) and angles (rad)."""


@dataclass(frozen=True)
class MissionConfig:
    """The paper's mission, in the paper's frame (x north, y east, altitude up), metres."""

    start: tuple[float, float, float] = (1.0, 1.0, 1.0)
    goal: tuple[float, float, float] = (5.0, 5.0, 5.0)
    max_time_s: float = 600.0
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
        """A copy with whole sections or fields of sections replaced, e.g. ``noise={"sigma": 0}``."""
        return _merge(self, sections, "config")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _merge(obj: Any, overrides: dict[str, Any], where: str) -> Any:
    """Return ``obj`` with ``overrides`` applied recursively; unknown keys are a :class:`ConfigError`."""
    if not isinstance(overrides, dict):
        raise ConfigError(f"{where} must be a table of settings, got {overrides!r}")
    known = {f.name: f for f in dataclasses.fields(obj)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in known:
            raise ConfigError(f"unknown setting {where}.{key} (known: {', '.join(known)})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = current if isinstance(value, type(current)) else _merge(current, value, f"{where}.{key}")
        elif isinstance(current, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(current):
                raise ConfigError(f"{where}.{key} must be a list of {len(current)} numbers, got {value!r}")
            changes[key] = tuple(_number(v, f"{where}.{key}") for v in value)
        elif isinstance(current, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}.{key} must be true or false, got {value!r}")
            changes[key] = value
        elif isinstance(current, (int, float)):
            changes[key] = _number(value, f"{where}.{key}")
        else:
            if not isinstance(value, str):
                raise ConfigError(f"{where}.{key} must be a string, got {value!r}")
            changes[key] = value
    return dataclasses.replace(obj, **changes)


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def load_config(path: str | Path | None = None) -> SRMavConfig:
    """The reference configuration, with the overrides of a TOML or JSON file if one is given."""
    config = SRMavConfig()
    if path is None:
        return config
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror or exc}") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = load_toml(text)
    except ValueError as exc:  # json.JSONDecodeError and tomllib.TOMLDecodeError are ValueErrors
        raise ConfigError(f"config {path} is not valid {'JSON' if path.suffix.lower() == '.json' else 'TOML'}: "
                          f"{exc}") from None
    return _merge(config, data, "config")


def load_spec(path: str | Path, what: str) -> dict[str, Any]:
    """A spec file's TOML (``what``: "campaign spec", "sweep spec"); a missing or unreadable file is one
    :class:`UsageError` line."""
    path = Path(path)
    try:
        return load_toml(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"{what} {path} does not exist") from None
    except (OSError, ValueError) as exc:  # UnicodeDecodeError and TOMLDecodeError are ValueErrors
        raise UsageError(f"{what} {path} is not readable TOML: {exc}") from None


def load_toml(text: str) -> dict[str, Any]:
    """TOML text as a dict (tomllib; tomli on Python 3.10): configuration files and campaign specs."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    return tomllib.loads(text)
