"""The metadata of a flight log checked before any tool uses it: the fields ``report`` and the what-if read,
their types, shapes, finiteness and ranges (:mod:`sr_mav.logs.hostile_log` holds the limits).

The recorder writes three records first (``run``, ``config``, ``design``); a log cut before one of them, or a
crafted one, gets one :class:`~sr_mav.logs.hostile_log.LogRejected` line naming the field, instead of the
``KeyError``, ``ZeroDivisionError`` or shape error it would cause further on.
"""

from __future__ import annotations

from pathlib import Path

from sr_mav.logs.hostile_log import (
    STATE_DIM,
    LogRejected,
    is_number,
    metadata_json,
    metadata_matrix,
    metadata_number,
    metadata_section,
    metadata_vector,
)

MAX_SECONDS = 3600.0
"""Longest SR timing (T_est, T_MC, T_RB) a log may declare."""
MAX_LEVEL = 1e9
"""Largest SR level (rho_s, rho_m, rho_terminate) or noise sigma a log may declare."""
MAX_BOOT_NS = 2**63 - 1
MAX_MARGIN_TICKS = 10**6


def check_run(path: Path, run: dict[str, str]) -> None:
    """The ``run`` fields every reader may use: ``boot_epoch_ns`` and ``protected_margin_ticks`` whole numbers in
    range, ``dt_control_s`` a whole number of milliseconds in (0, 1] s (where present)."""
    if "boot_epoch_ns" in run:
        metadata_number(run, "run", "boot_epoch_ns", 0, MAX_BOOT_NS, whole=True)
    if "protected_margin_ticks" in run:
        metadata_number(run, "run", "protected_margin_ticks", 0, MAX_MARGIN_TICKS, whole=True)
    if "dt_control_s" in run:
        dt = metadata_number(run, "run", "dt_control_s", 0.001, 1.0)
        if abs(round(dt * 1000) - dt * 1000) > 1e-6:
            raise LogRejected(f"the log's run.dt_control_s = {dt!r} is not a whole number of milliseconds")


def check_flight_metadata(path: Path, metadata: dict, companion: bool = False) -> None:
    """Everything ``sr-mav report`` reads of the metadata (the FC's log, or with ``companion`` the companion's):
    run (seed, attack, the tick), design (SR timing, levels, P) and config (goal, start, noise, rho_terminate)."""
    run = metadata_section(metadata, "run", path)
    design = metadata_section(metadata, "design", path)
    config = metadata_section(metadata, "config", path)
    check_run(path, run)
    metadata_number(run, "run", "dt_control_s", 0.001, 1.0)
    if not companion:
        metadata_number(run, "run", "seed", -(2**63), 2**63 - 1, whole=True)
        if "attack" not in run:
            raise LogRejected("the log's run metadata has no 'attack'")
    else:
        if "origin_ned" in run:
            metadata_vector({"origin_ned": metadata_json(run, "run", "origin_ned")}, "run", "origin_ned", 3)
    for key in ("T_est", "T_MC", "T_RB"):
        metadata_number(design, "design", key, 0.0, MAX_SECONDS)
    for key in ("rho_s", "rho_m"):
        metadata_number(design, "design", key, 0.0, MAX_LEVEL)
    metadata_matrix(design, "design", "P", STATE_DIM)
    if "sc_exit" in design and not isinstance(metadata_json(design, "design", "sc_exit"), str):
        raise LogRejected("the log's design.sc_exit is not a string")
    sections = config_sections(config)
    mission = sections.get("mission", {})
    for key in ("start", "goal"):
        if key in mission or not companion:
            metadata_vector(mission, "config.mission", key, 3)
    sr = sections.get("sr", {})
    if "rho_terminate" in sr or not companion:
        _number_in(sr, "config.sr", "rho_terminate")
    if not companion:
        _number_in(sections.get("noise", {}), "config.noise", "sigma")


def config_sections(config: dict[str, str]) -> dict[str, dict]:
    """The ``config`` metadata as sections: each a JSON object (the top-level ``airframe`` a string)."""
    sections = {}
    for key in config:
        value = metadata_json(config, "config", key)
        if not isinstance(value, dict) and not (key == "airframe" and isinstance(value, str)):
            raise LogRejected(f"the log's config.{key} is not a table of settings")
        sections[key] = value
    return sections


def _number_in(section: dict, name: str, key: str) -> None:
    value = section.get(key)
    if not is_number(value) or not 0 <= value <= MAX_LEVEL:
        raise LogRejected(f"the log's {name}.{key} is not a number in [0, {MAX_LEVEL:g}]")
