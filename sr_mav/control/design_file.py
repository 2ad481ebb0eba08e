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

from sr_mav.config import SRMavConfig
from sr_mav.control.design import Design, build_design
from sr_mav.control.identify import ClosedLoopFit, IdentifiedDesign
from sr_mav.errors import ConfigError
from sr_mav.vehicle.dynamics import N_STATES, STATE_NAMES

FORMAT = "sr-mav-design"
VERSION = 1
SR_KEYS = ("rho_s", "rho_m", "t_est_s")
"""The ``sr`` settings a design file may override."""
REQUIRED = ("format", "version", "source", "state_order", "dt_s", "a_d", "a_c", "p")


def design_document(fit: ClosedLoopFit, identified: IdentifiedDesign, source: dict[str, str],
                    sr: dict[str, float] | None = None, box: list[float] | None = None) -> dict[str, Any]:
    """The JSON object of a design file.

    :param fit: the fitted closed loop
    :param identified: its P, noise floor and proposed levels
    :param source: where the data came from, e.g. ``{"url": ..., "profile": ..., "autopilot": ...}``
    :param sr: overrides the companion applies (a subset of :data:`SR_KEYS`), e.g. ``levels.overrides()``
    :param box: the safety box half-widths P was derived in (recorded for the reader)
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
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read design file {path}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text, parse_constant=_no_constant)
    except ValueError as exc:
        raise ConfigError(f"design file {path} is not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"design file {path}: the top level must be a JSON object")
    if doc.get("format") != FORMAT:
        raise ConfigError(f"design file {path}: unknown format {doc.get('format')!r} (expected {FORMAT!r})")
    if isinstance(doc.get("version"), bool) or doc.get("version") != VERSION:
        raise ConfigError(f"design file {path}: unsupported version {doc.get('version')!r} (this sr-mav reads "
                          f"version {VERSION})")
    missing = [k for k in REQUIRED if k not in doc]
    if missing:
        raise ConfigError(f"design file {path}: missing {', '.join(missing)}")
    if doc["state_order"] != list(STATE_NAMES):
        raise ConfigError(f"design file {path}: state_order must be {list(STATE_NAMES)}")
    if not isinstance(doc["source"], dict):
        raise ConfigError(f"design file {path}: source must be an object")
    dt = doc["dt_s"]
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
        raise ConfigError(f"design file {path}: dt_s must be a positive number, got {dt!r}")
    out = {**doc, "dt_s": float(dt)}
    for key in ("a_d", "a_c", "p"):
        out[key] = _matrix(doc[key], key, path)
    p = out["p"]
    if not np.allclose(p, p.T, rtol=1e-9, atol=1e-12 * np.max(np.abs(p))):
        raise ConfigError(f"design file {path}: p is not symmetric")
    if np.min(np.linalg.eigvalsh(0.5 * (p + p.T))) <= 0:
        raise ConfigError(f"design file {path}: p is not positive definite")
    if np.max(np.linalg.eigvals(out["a_c"]).real) >= 0:
        raise ConfigError(f"design file {path}: a_c is not Hurwitz (the identified loop is not stable)")
    out["sr"] = _check_sr(doc.get("sr", {}), path)
    return out


def load_design(path: str | Path, config: SRMavConfig | None = None) -> Design:
    """The config's :class:`Design` with the file's ``sr`` overrides applied and P replaced by the file's.

    ``p_box_only`` is replaced too (the identified P is box-only: the autopilot's gains are not known), so
    anything comparing the two sees no actuator constraint. ``a``, ``b``, ``k`` and ``l`` stay the reference
    model's: on a foreign autopilot they describe our own FC, not the vehicle governed.
    """
    doc = read_design(path)
    config = config or SRMavConfig()
    box = doc.get("box")
    if box is not None:  # P is the largest invariant ellipsoid in that box: in another box it means nothing
        ours = config.control.box.half_widths()
        try:
            same = np.allclose(np.asarray(box, dtype=float), ours, rtol=1e-9, atol=0.0)
        except (TypeError, ValueError):
            raise ConfigError(f"design file {path}: box must be {len(ours)} numbers") from None
        if not same:
            raise ConfigError(f"design file {path}: its P was derived in the safety box {box}, the configuration's "
                              f"is {ours}: fly with the --config it was identified with")
    if doc["sr"]:
        config = config.replace(sr=doc["sr"])
    try:
        design = build_design(config)  # checks 0 < rho_s < rho_m < 1 and T_est on the tick grid
    except ConfigError as exc:
        raise ConfigError(f"design file {path}: its sr settings do not fit the configuration: {exc}") from None
    p = 0.5 * (doc["p"] + doc["p"].T)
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


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")


def _matrix(value: Any, key: str, path: Path) -> np.ndarray:
    try:
        m = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"design file {path}: {key} must be a {N_STATES}x{N_STATES} matrix of numbers") from None
    if m.shape != (N_STATES, N_STATES):
        raise ConfigError(f"design file {path}: {key} must be {N_STATES}x{N_STATES}, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ConfigError(f"design file {path}: {key} holds a non-finite number")
    return m


def _check_sr(sr: Any, path: Path) -> dict[str, float]:
    if not isinstance(sr, dict):
        raise ConfigError(f"design file {path}: sr must be an object")
    unknown = sorted(set(sr) - set(SR_KEYS))
    if unknown:
        raise ConfigError(f"design file {path}: unknown sr setting {', '.join(unknown)} (known: {', '.join(SR_KEYS)})")
    out = {}
    for key, value in sr.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ConfigError(f"design file {path}: sr.{key} must be a positive number, got {value!r}")
        out[key] = float(value)
    rho_s, rho_m = out.get("rho_s"), out.get("rho_m")
    if rho_s is not None and rho_m is not None and not rho_s < rho_m < 1:
        raise ConfigError(f"design file {path}: need 0 < rho_s < rho_m < 1, got rho_s={rho_s:g}, rho_m={rho_m:g}")
    return out
