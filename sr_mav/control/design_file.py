"""The SR design file ``sr-mav identify`` writes and ``sr-mav companion --design FILE`` reads (JSON).

It carries the identified closed loop (A_d, A_c, dt), the P derived from it, the fit quality and hover
noise floor as evidence, and optional ``sr`` overrides. :func:`load_design` checks all of it and hands the
companion an ordinary :class:`~sr_mav.control.design.Design` with P replaced, so the supervisor and the
governors run unchanged. Format: ``docs/identify.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from sr_mav.config import SRConfig, SRMavConfig, checked_number, show
from sr_mav.config.files import read_document
from sr_mav.control.design import Design, build_design
from sr_mav.control.identify import ClosedLoopFit, IdentifiedDesign
from sr_mav.control.validation import FAMILIES, validated_for
from sr_mav.errors import ConfigError
from sr_mav.vehicle.state import N_STATES, STATE_NAMES

FORMAT = "sr-mav-design"
VERSION = 1
SR_KEYS = ("rho_s", "rho_m", "t_est_s", "step_margin", "paper_rule_margin")
"""The ``sr`` settings a design file may override."""
MAX_REASON_CHARS = 1000
"""Longest text a validation record's reason may have (it is printed in a one-line refusal)."""


class UnvalidatedDesign(ConfigError):
    """A design file whose validation does not cover the governor asked for."""
REQUIRED = ("format", "version", "source", "state_order", "dt_s", "a_d", "a_c", "p")
P_EIGENVALUE_RANGE = (1e-6, 1e6)
"""P's eigenvalues (SI units): E(1)'s semi-axes 1/sqrt(lambda) between 1 mm and 1 km. The reference, identified
and the paper authors' P: 0.038 to 9.0."""
P_MAX_CONDITION = 1e6
"""P's largest over smallest eigenvalue: E(1)'s axes within a factor 1000 (the reference P: 229, PX4's: 135)."""
MAX_ENTRY = 1e6
"""Largest magnitude of an entry of a_d, a_c and p (a closed loop faster than 1e6 1/s is no quadrotor's)."""
DT_RANGE_S = (1e-4, 1.0)
"""The identified loop's sample period."""


def design_document(fit: ClosedLoopFit, identified: IdentifiedDesign, source: dict[str, str],
                    sr: dict[str, float] | None = None, box: list[float] | None = None,
                    validation: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON object of a design file.

    :param fit: the fitted closed loop
    :param identified: its P, noise floor and proposed levels
    :param source: where the data came from, e.g. ``{"url": ..., "profile": ..., "autopilot": ...}``
    :param sr: overrides the companion applies (a subset of :data:`SR_KEYS`), e.g. ``levels.overrides()``
    :param box: the safety box half-widths P was derived in (recorded for the reader)
    :param validation: the record of the validation flights (:mod:`sr_mav.control.validation`), or None: a
        design the companion flies only with ``--allow-unvalidated``
    """
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in source.items()):
        raise ConfigError("design file: source must map strings to strings")
    levels = identified.levels
    return {
        "format": FORMAT,
        "version": VERSION,
        "source": dict(source),
        "state_order": list(STATE_NAMES),
        "dt_s": fit.dt_s,
        "a_d": fit.a_d.tolist(),
        "a_c": fit.a_c.tolist(),
        "c": fit.c.tolist(),
        "p": identified.p.tolist(),
        "box": box,
        "fit": _finite_or_none(fit.report()),
        "noise_floor": _finite_or_none(identified.noise_floor),
        "recommended": _finite_or_none({"rho_s": levels.rho_s, "rho_m": levels.rho_m, "t_est_s": levels.t_est_s,
                                        "valid": levels.valid, "reason": levels.reason}),
        "sr": dict(sr or {}),
        "validation": _finite_or_none(validation),
    }


def _expm(a: np.ndarray) -> np.ndarray:
    import scipy.linalg  # here: a companion that reads a design file starts without scipy

    return scipy.linalg.expm(a)


def reference_document(design: Design, source: dict[str, str]) -> dict[str, Any]:
    """A configuration's own design (our FC's closed loop, its P and SR levels) as a design file: what
    ``sr-mav design --out FILE`` writes, so that ``sr-mav identify --design FILE`` can validate it on another
    autopilot (where it was never derived: the validation widens or refuses it)."""
    dt = design.ticks.dt_control_s
    sr_cfg = design.config.sr
    return {
        "format": FORMAT,
        "version": VERSION,
        "source": {"model": "reference (sr-mav design)", **source},
        "state_order": list(STATE_NAMES),
        "dt_s": dt,
        "a_d": _expm(design.a_cl * dt).tolist(),
        "a_c": design.a_cl.tolist(),
        "c": design.c.tolist(),
        "p": design.p.tolist(),
        "box": list(design.config.control.box.half_widths()),
        "fit": None,
        "noise_floor": None,
        "recommended": None,
        "sr": {key: float(getattr(sr_cfg, key)) for key in SR_KEYS},
        "validation": None,
    }


def write_design(path: str | Path, document: dict[str, Any], force: bool = False) -> Path:
    """Write a design file; an existing file is kept (``ConfigError``) unless ``force``."""
    path = Path(path)
    _check_sr(document.get("sr", {}), path)
    text = json.dumps(document, indent=1, allow_nan=False) + "\n"
    try:
        with open(path, "w" if force else "x", encoding="utf-8") as out:
            out.write(text)
    except FileExistsError:
        raise ConfigError(f"design file {path} exists (use --force to overwrite it)") from None
    except OSError as exc:
        raise ConfigError(f"cannot write design file {path}: {exc.strerror or exc}") from None
    return path


def read_design(path: str | Path) -> dict[str, Any]:
    """The checked content of a design file: matrices as arrays, ``sr`` as a dict of floats."""
    path = Path(path)
    doc = read_document(path, "design file", syntax="JSON")
    if doc.get("format") != FORMAT:
        raise ConfigError(f"design file {path}: unknown format {show(doc.get('format'))} (expected {FORMAT!r})")
    if isinstance(doc.get("version"), bool) or doc.get("version") != VERSION:
        raise ConfigError(f"design file {path}: unsupported version {show(doc.get('version'))} (this sr-mav reads "
                          f"version {VERSION})")
    missing = [k for k in REQUIRED if k not in doc]
    if missing:
        raise ConfigError(f"design file {path}: missing {', '.join(missing)}")
    if doc["state_order"] != list(STATE_NAMES):
        raise ConfigError(f"design file {path}: state_order must be {list(STATE_NAMES)}")
    if not isinstance(doc["source"], dict):
        raise ConfigError(f"design file {path}: source must be an object")
    dt = doc["dt_s"]
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not DT_RANGE_S[0] <= dt <= DT_RANGE_S[1]:
        raise ConfigError(f"design file {path}: dt_s must be a positive number in [{DT_RANGE_S[0]:g}, "
                          f"{DT_RANGE_S[1]:g}] s, got {show(dt)}")
    out = {**doc, "dt_s": float(dt)}
    for key in ("a_d", "a_c", "p"):
        out[key] = _matrix(doc[key], key, path)
    _check_p(out["p"], path)
    if np.max(np.linalg.eigvals(out["a_c"]).real) >= 0:
        raise ConfigError(f"design file {path}: a_c is not Hurwitz (the identified loop is not stable)")
    out["sr"] = _check_sr(doc.get("sr", {}), path)
    out["validation"] = _check_validation(doc.get("validation"), path)
    return out


def load_design(path: str | Path, config: SRMavConfig | None = None, governor: str | None = None) -> Design:
    """The config's :class:`Design` with the file's ``sr`` overrides applied and P replaced by the file's.

    ``governor``: refuse (:class:`UnvalidatedDesign`) a file whose validation flights do not cover it.

    ``p_box_only`` is replaced too (the identified P is box-only: the autopilot's gains are not known), so
    anything comparing the two sees no actuator constraint. ``a``, ``b``, ``k`` and ``l`` stay the reference
    model's: on a foreign autopilot they describe our own FC, not the vehicle governed.
    """
    doc = read_design(path)
    if governor is not None:
        ok, why = validated_for(doc["validation"], governor)
        if not ok:
            raise UnvalidatedDesign(f"design file {path} is not validated for {governor}: {why}")
    config = config or SRMavConfig()
    check_box(doc, config, path)
    try:
        return design_with_p(config, doc["p"], doc["sr"])
    except ConfigError as exc:
        raise ConfigError(f"design file {path}: its sr settings do not fit the configuration: {exc}") from None


def check_box(doc: dict[str, Any], config: SRMavConfig, path: str | Path) -> None:
    """A design file's P is the largest invariant ellipsoid in its safety box: in another box it means nothing."""
    box = doc.get("box")
    if box is None:
        return
    ours = config.control.box.half_widths()
    try:
        same = np.allclose(np.asarray(box, dtype=float), ours, rtol=1e-9, atol=0.0)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"design file {path}: box must be {len(ours)} numbers") from None
    if not same:
        raise ConfigError(f"design file {path}: its P was derived in the safety box {show(box)}, the "
                          f"configuration's is {ours}: fly with the --config it was identified with")


def design_with_p(config: SRMavConfig, p: np.ndarray, sr: dict[str, float]) -> Design:
    """The config's design with the ``sr`` overrides and an identified P (the file's, or one being validated)."""
    design = build_design(config.replace(sr=sr) if sr else config)  # checks 0 < rho_s < rho_m < 1, T_est's grid
    p = 0.5 * (p + p.T)
    return dataclasses.replace(design, p=p, p_box_only=p)


def _finite_or_none(value: Any) -> Any:
    """The evidence sections with NaN and inf as null (an unexcited R^2, an unreachable T_est): strict JSON."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _matrix(value: Any, key: str, path: Path) -> np.ndarray:
    try:
        m = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"design file {path}: {key} must be a {N_STATES}x{N_STATES} matrix of numbers") from None
    if m.shape != (N_STATES, N_STATES):
        raise ConfigError(f"design file {path}: {key} must be {N_STATES}x{N_STATES}, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ConfigError(f"design file {path}: {key} holds a non-finite number")
    if np.max(np.abs(m)) > MAX_ENTRY:
        raise ConfigError(f"design file {path}: {key} holds an entry of magnitude {np.max(np.abs(m)):.3g}, above "
                          f"{MAX_ENTRY:g}")
    return m


def _check_p(p: np.ndarray, path: Path) -> None:
    """P symmetric positive definite, its eigenvalues in :data:`P_EIGENVALUE_RANGE` and its condition number
    at most :data:`P_MAX_CONDITION`."""
    if not np.allclose(p, p.T, rtol=1e-9, atol=1e-12 * np.max(np.abs(p))):
        raise ConfigError(f"design file {path}: p is not symmetric")
    eigenvalues = np.linalg.eigvalsh(0.5 * (p + p.T))
    lo, hi = float(eigenvalues[0]), float(eigenvalues[-1])
    if lo <= 0:
        raise ConfigError(f"design file {path}: p is not positive definite (smallest eigenvalue {lo:.3g})")
    if lo < P_EIGENVALUE_RANGE[0] or hi > P_EIGENVALUE_RANGE[1]:
        raise ConfigError(f"design file {path}: p's eigenvalues span [{lo:.3g}, {hi:.3g}], outside "
                          f"[{P_EIGENVALUE_RANGE[0]:g}, {P_EIGENVALUE_RANGE[1]:g}] (E(1)'s semi-axes between 1 mm "
                          f"and 1 km, in SI units)")
    if hi / lo > P_MAX_CONDITION:
        raise ConfigError(f"design file {path}: p's condition number {hi / lo:.3g} is above {P_MAX_CONDITION:g} "
                          f"(E(1)'s longest semi-axis more than {P_MAX_CONDITION ** 0.5:g} times its shortest)")


def _check_sr(sr: Any, path: Path) -> dict[str, float]:
    if not isinstance(sr, dict):
        raise ConfigError(f"design file {path}: sr must be an object")
    unknown = sorted(set(sr) - set(SR_KEYS))
    if unknown:
        raise ConfigError(f"design file {path}: unknown sr setting "
                          f"{', '.join(k if k.isidentifier() else show(k) for k in unknown[:5])} "
                          f"(known: {', '.join(SR_KEYS)})")
    for key, value in sr.items():
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        margin = key.endswith("margin")  # the settings that may be 0 (NaN fails both comparisons)
        if not (number and (value >= 0 if margin else value > 0)):
            kind = "a number >= 0" if margin else "a positive number"
            raise ConfigError(f"design file {path}: sr.{key} must be {kind}, got {show(value)}")
    rho_s, rho_m = sr.get("rho_s"), sr.get("rho_m")
    if rho_s is not None and rho_m is not None and not rho_s < rho_m < 1:
        raise ConfigError(f"design file {path}: need 0 < rho_s < rho_m < 1, got rho_s={show(rho_s)}, "
                          f"rho_m={show(rho_m)}")
    out = {}
    for key, value in sr.items():
        try:
            out[key] = checked_number(SRConfig, key, value, f"sr.{key}")
        except ConfigError as exc:
            raise ConfigError(f"design file {path}: {exc}") from None
    return out


def _check_validation(validation: Any, path: Path) -> dict[str, Any] | None:
    """None, or a record whose ``governors`` entries (what the companion's gate reads) are well formed."""
    if validation is None:
        return None
    if not isinstance(validation, dict) or not isinstance(validation.get("governors"), dict):
        raise ConfigError(f"design file {path}: validation must be an object with a governors object")
    governors = validation["governors"]
    unknown = sorted(str(k)[:40] for k in governors if k not in FAMILIES)
    if unknown:
        raise ConfigError(f"design file {path}: validation.governors: unknown {', '.join(map(show, unknown[:5]))} "
                          f"(known: {', '.join(FAMILIES)})")
    for name, entry in governors.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("passed"), bool):
            raise ConfigError(f"design file {path}: validation.governors.{name} must be an object with a "
                              "true/false passed")
        reason = entry.get("reason", "")
        if not isinstance(reason, str) or len(reason) > MAX_REASON_CHARS or not reason.isprintable():
            raise ConfigError(f"design file {path}: validation.governors.{name}.reason must be printable text of "
                              f"at most {MAX_REASON_CHARS} characters")
    return validation
