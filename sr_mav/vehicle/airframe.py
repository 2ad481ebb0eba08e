"""Airframes are data: a JSON file per vehicle, turned here into mass properties and a rotor mixer."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from sr_mav.config import Bound
from sr_mav.config.files import read_document
from sr_mav.errors import ConfigError

_SPIN_SIGN = {"ccw": 1.0, "cw": -1.0}


@dataclass(frozen=True)
class Rotor:
    """A rotor in the body frame (FRD: x forward, y right), thrust along -z_body."""

    x_m: float
    y_m: float
    spin: str
    """Propeller spin seen from above; a ccw propeller pushes the body clockwise (positive NED yaw)."""


@dataclass(frozen=True)
class Airframe:
    """Mass properties and actuator limits of a quadrotor; ``source`` says where each number comes from."""

    name: str
    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    gravity_m_s2: float
    drag_n_s_per_m: float
    rotor_max_thrust_n: float
    rotor_max_torque_nm: float
    rotors: tuple[Rotor, ...]
    rotor_time_constant_s: float = 0.0
    description: str = ""
    source: str = ""

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def yaw_moment_per_thrust_m(self) -> float:
        """Reaction torque per newton of thrust (rotor torque / thrust at full throttle)."""
        return self.rotor_max_torque_nm / self.rotor_max_thrust_n

    def mixer(self) -> np.ndarray:
        """M with ``u = M f``: rotor thrusts f (N) to body wrench u = [F, tau_phi, tau_theta, tau_psi]."""
        k = self.yaw_moment_per_thrust_m
        cols = [[1.0, -r.y_m, r.x_m, _SPIN_SIGN[r.spin] * k] for r in self.rotors]
        return np.array(cols).T

    def hover_rotor_thrusts(self) -> np.ndarray:
        return np.linalg.solve(self.mixer(), np.array([self.hover_thrust_n, 0.0, 0.0, 0.0]))

    def wrench_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel extremes of ``u = M f`` over rotor thrusts in [0, f_max] (the box around the polytope)."""
        mixer = self.mixer()
        u_max = np.clip(mixer, 0.0, None).sum(axis=1) * self.rotor_max_thrust_n
        u_min = np.clip(mixer, None, 0.0).sum(axis=1) * self.rotor_max_thrust_n
        return u_min, u_max

    def params_vector(self) -> np.ndarray:
        """Packed parameters for the compiled dynamics: [m, g, Jx, Jy, Jz, drag]."""
        jx, jy, jz = self.inertia_kg_m2
        return np.array([self.mass_kg, self.gravity_m_s2, jx, jy, jz, self.drag_n_s_per_m])


BOUNDS = {
    "mass_kg": Bound(0.01, 500.0, "kg"),
    "inertia_kg_m2": Bound(1e-7, 1000.0, "kg m^2"),
    "gravity_m_s2": Bound(0.1, 100.0, "m/s^2"),
    "drag_n_s_per_m": Bound(0.0, 1000.0, "N s/m"),
    "rotor_max_thrust_n": Bound(0.01, 1e5, "N"),
    "rotor_max_torque_nm": Bound(1e-6, 1e4, "N m"),
    "rotor_time_constant_s": Bound(0.0, 10.0, "s"),
    "rotor_position_m": Bound(-100.0, 100.0, "m"),
}
"""The physical range of each number of an airframe file (a 10-g to 500-kg quadrotor, Mars to 10 g)."""

AIRFRAMES_PACKAGE = "sr_mav.vehicle.airframes"
"""Where the bundled airframe JSON files live."""


def bundled_airframes() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(AIRFRAMES_PACKAGE).iterdir() if p.name.endswith(".json"))


def load_airframe(name_or_path: str) -> Airframe:
    """Load a bundled airframe by name (``jmavsim``, ``iris``) or any airframe JSON file by path."""
    if name_or_path.endswith(".json") or "/" in name_or_path:  # a user's file: read bounded, like a config
        return airframe_from_dict(read_document(Path(name_or_path), "airframe", syntax="JSON"), name_or_path)
    if name_or_path not in bundled_airframes():
        raise ConfigError(f"unknown airframe {name_or_path[:60]!r} (bundled: {', '.join(bundled_airframes())}; "
                          f"or give a .json path)")
    text = resources.files(AIRFRAMES_PACKAGE).joinpath(f"{name_or_path}.json").read_text(encoding="utf-8")
    return airframe_from_dict(json.loads(text), name_or_path)


def airframe_from_dict(data: dict, where: str = "airframe") -> Airframe:
    """Validate and build an :class:`Airframe`; every problem is a one-line :class:`ConfigError`."""
    try:
        rotors = tuple(Rotor(float(r["x_m"]), float(r["y_m"]), str(r["spin"])) for r in data["rotors"])
        airframe = Airframe(
            name=str(data.get("name", where)),
            mass_kg=float(data["mass_kg"]),
            inertia_kg_m2=tuple(float(v) for v in data["inertia_kg_m2"]),  # type: ignore[arg-type]
            gravity_m_s2=float(data.get("gravity_m_s2", 9.81)),
            drag_n_s_per_m=float(data.get("drag_n_s_per_m", 0.0)),
            rotor_max_thrust_n=float(data["rotor_max_thrust_n"]),
            rotor_max_torque_nm=float(data["rotor_max_torque_nm"]),
            rotor_time_constant_s=float(data.get("rotor_time_constant_s", 0.0)),
            rotors=rotors,
            description=str(data.get("description", "")),
            source=str(data.get("source", "")),
        )
    except KeyError as exc:
        raise ConfigError(f"airframe {where} lacks the field {exc.args[0]!r}") from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise ConfigError(f"airframe {where} has a malformed field: {exc}") from None
    _validate(airframe, where)
    return airframe


def _validate(a: Airframe, where: str) -> None:
    numbers = [a.mass_kg, *a.inertia_kg_m2, a.gravity_m_s2, a.rotor_max_thrust_n, a.rotor_max_torque_nm]
    if not all(math.isfinite(v) and v > 0 for v in numbers):
        raise ConfigError(f"airframe {where}: mass, inertia, gravity and rotor limits must be positive and finite")
    if len(a.inertia_kg_m2) != 3:
        raise ConfigError(f"airframe {where}: inertia_kg_m2 needs 3 values (Jx, Jy, Jz)")
    if len(a.rotors) != 4:
        raise ConfigError(f"airframe {where}: a quadrotor needs exactly 4 rotors, got {len(a.rotors)}")
    if any(r.spin not in _SPIN_SIGN for r in a.rotors):
        raise ConfigError(f"airframe {where}: rotor spin must be 'cw' or 'ccw'")
    if a.drag_n_s_per_m < 0 or not math.isfinite(a.drag_n_s_per_m):
        raise ConfigError(f"airframe {where}: drag_n_s_per_m must be >= 0")
    values = {name: [getattr(a, name)] for name in BOUNDS if hasattr(a, name)}
    values["inertia_kg_m2"] = list(a.inertia_kg_m2)
    values["rotor_position_m"] = [v for r in a.rotors for v in (r.x_m, r.y_m)]
    for name, numbers in values.items():
        outside = [v for v in numbers if not BOUNDS[name].holds(v)]
        if outside:
            raise ConfigError(f"airframe {where}: {name} must be in {BOUNDS[name].text()}, got {outside[0]:g}")
    if abs(np.linalg.det(a.mixer())) < 1e-9:
        raise ConfigError(f"airframe {where}: the rotor layout cannot produce independent thrust, roll, pitch and yaw")
    hover = a.hover_rotor_thrusts()
    if np.any(hover <= 0) or np.any(hover >= a.rotor_max_thrust_n):
        raise ConfigError(
            f"airframe {where}: cannot hover: needs rotor thrusts {np.round(hover, 3).tolist()} N "
            f"with a limit of {a.rotor_max_thrust_n} N"
        )
