"""A campaign: a grid of in-process missions (governors x attacks x noise x ``[sr]`` timings x seeds).

A spec is a TOML file::

    [campaign]
    governors = ["baseline", "analytic", "early-exit@governed"]
    attacks = ["none", "hijack"]
    noise_sigma = [0.005, 0.01]
    airframes = ["jmavsim", "iris"]  # bundled names or .json paths (default: the configuration's)
    seeds = "0-99"                 # A-B, N, or a list

    [grid.sr]                      # any [sr] field, one list each: every combination is a cell
    t_mc_s = [0.2, 0.3]

    [config.mission]               # fixed overrides of the configuration (optional)
    goal = [2.0, 2.0, 2.0]

Each mission has a stable id (its cell and seed), so a campaign streams its results, resumes after a kill
and gives the same results whatever runs it. Pure: no processes here (``sr_mav.campaign.run`` runs it).
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from sr_mav.config import SRMavConfig, load_spec, show
from sr_mav.errors import ConfigError, UsageError
from sr_mav.rl.evaluate import seed_list
from sr_mav.sr.attacks import ATTACKS
from sr_mav.sr.governors import make_governor
from sr_mav.sr.sc_exit import check_entry_rule, parse_entry
from sr_mav.vehicle.airframe import load_airframe

MAX_CELLS = 10_000
"""Cells a campaign may have (each is checked before anything flies: 10,000 take 2.9 s here)."""
MAX_MISSIONS = 100_000
"""Missions (cells x seeds) a campaign may fly: their ids alone take about 33 MB and 10 s to build here."""


@dataclass(frozen=True)
class Cell:
    """One combination of the grid: what every seed of it flies."""

    governor: str  # as written: NAME or NAME@RULE
    attack: str
    noise_sigma: float
    sr: tuple[tuple[str, object], ...] = ()
    airframe: str = "jmavsim"

    @property
    def key(self) -> str:
        """A stable text key (the results file's ``cell``)."""
        return json.dumps({"governor": self.governor, "attack": self.attack, "noise_sigma": self.noise_sigma,
                           "sr": dict(self.sr), "airframe": self.airframe}, sort_keys=True)


@dataclass(frozen=True)
class Mission:
    cell: Cell
    seed: int

    @property
    def id(self) -> str:
        return f"{self.cell.key}#{self.seed}"


@dataclass
class CampaignSpec:
    governors: list[str]
    attacks: list[str] = field(default_factory=lambda: ["none"])
    noise_sigma: list[float] = field(default_factory=list)  # empty: the configuration's
    airframes: list[str] = field(default_factory=list)  # empty: the configuration's
    seeds: list[int] = field(default_factory=lambda: [0])
    sr_grid: dict[str, list] = field(default_factory=dict)
    config: SRMavConfig = field(default_factory=SRMavConfig)

    @classmethod
    def load(cls, path: str | Path) -> CampaignSpec:
        """Read and check a spec; every mistake is one :class:`UsageError` line."""
        return cls.from_dict(load_spec(path, "campaign spec"), str(path))

    @classmethod
    def from_dict(cls, doc: dict, where: str = "spec") -> CampaignSpec:
        unknown = set(doc) - {"campaign", "grid", "config"}
        if unknown:
            raise UsageError(f"{where}: unknown table(s) {show(sorted(map(str, unknown)))} "
                             f"(use [campaign], [grid.sr], [config.*])")
        c, grid, overrides = (_table(doc, name, where) for name in ("campaign", "grid", "config"))
        known = {"governors", "attacks", "noise_sigma", "airframes", "seeds"}
        if set(c) - known:
            raise UsageError(f"{where}: unknown [campaign] key(s) {show(sorted(map(str, set(c) - known)))} "
                             f"(known: {sorted(known)})")
        try:
            config = SRMavConfig().replace(**overrides)
        except ConfigError as exc:
            raise UsageError(f"{where}: [config]: {exc}") from None
        if set(grid) - {"sr"}:
            raise UsageError(f"{where}: only [grid.sr] is a grid table, got {show(sorted(map(str, grid)))}")
        spec = cls(governors=_list(c.get("governors"), "governors", where, str),
                   attacks=_list(c.get("attacks", ["none"]), "attacks", where, str),
                   noise_sigma=_list(c.get("noise_sigma", []), "noise_sigma", where, float, empty_ok=True),
                   airframes=_list(c.get("airframes", []), "airframes", where, str, empty_ok=True),
                   seeds=seed_list(c.get("seeds", 0), f"{where}: seeds"),
                   sr_grid={k: _list(v, f"grid.sr.{k}", where, None) for k, v in _table(grid, "sr", where).items()},
                   config=config)
        spec.check_size(where)
        spec.check_values(where)
        spec.check(where)
        return spec

    def cell_count(self) -> int:
        """The number of cells, by arithmetic: nothing is expanded."""
        return math.prod([len(self.airframes) or 1, len(self.governors), len(self.attacks), len(self.noise_sigma) or 1,
                          *(len(values) for values in self.sr_grid.values())])

    def check_size(self, where: str = "spec") -> None:
        """Refuse a grid of more than :data:`MAX_CELLS` cells or :data:`MAX_MISSIONS` missions before any is built."""
        cells = self.cell_count()
        if cells > MAX_CELLS:
            raise UsageError(f"{where}: the grid has {cells:,} cells, more than the {MAX_CELLS:,} a campaign may "
                             f"have: split it into several specs")
        missions = cells * len(self.seeds)
        if missions > MAX_MISSIONS:
            raise UsageError(f"{where}: {cells:,} cells x {len(self.seeds):,} seeds = {missions:,} missions, more than "
                             f"the {MAX_MISSIONS:,} a campaign may fly: split it into several specs")

    def check_values(self, where: str = "spec") -> None:
        """Each noise level and ``[grid.sr]`` value checked once against its configuration field's bound, so
        that every cell is built of numbers and strings the configuration takes."""
        for sigma in self.noise_sigma:
            self._checked(f"[campaign] noise_sigma: {show(sigma)}", where, noise={"sigma": sigma})
        for key, values in self.sr_grid.items():
            for value in values:
                self._checked(f"[grid.sr] {key} = {show(value)}", where, sr={key: value})

    def _checked(self, what: str, where: str, **override) -> None:
        try:
            self.config.replace(**override)
        except ConfigError as exc:
            raise UsageError(f"{where}: {what}: {exc}") from None

    def check(self, where: str = "spec") -> None:
        """Fail before anything flies: unknown governors or attacks, a governor that times the SC exit under
        the paper rule, an [sr] grid value the configuration refuses."""
        for entry in self.governors:
            _, name, _ = parse_entry(entry, self.config)
            make_governor(name)
        for attack in self.attacks:
            if attack != "none" and attack not in ATTACKS:
                raise UsageError(f"{where}: unknown attack {attack!r} (choose from: none, {', '.join(ATTACKS)})")
        for airframe in self.airframes:
            try:
                load_airframe(airframe)
            except ConfigError as exc:
                raise UsageError(f"{where}: {exc}") from None
        for cell in self.cells():
            try:
                config = self.cell_config(cell)
            except ConfigError as exc:
                raise UsageError(f"{where}: cell {cell.key}: {exc}") from None
            _, name, rule = parse_entry(cell.governor, config)
            try:
                check_entry_rule(make_governor(name), rule)
            except UsageError as exc:
                raise UsageError(f"{where}: {exc}") from None

    def cells(self) -> list[Cell]:
        sigmas = self.noise_sigma or [self.config.noise.sigma]
        airframes = self.airframes or [self.config.airframe]
        keys = sorted(self.sr_grid)
        combos = list(itertools.product(*(self.sr_grid[k] for k in keys))) if keys else [()]
        return [Cell(g, a, float(s), tuple(zip(keys, combo)), frame)
                for frame, g, a, s, combo in itertools.product(airframes, self.governors, self.attacks, sigmas, combos)]

    def missions(self) -> list[Mission]:
        return [Mission(cell, seed) for cell in self.cells() for seed in self.seeds]

    def cell_config(self, cell: Cell) -> SRMavConfig:
        return self.config.replace(airframe=cell.airframe, noise={"sigma": cell.noise_sigma}, sr=dict(cell.sr))


def _table(doc: dict, name: str, where: str) -> dict:
    value = doc.get(name, {})
    if not isinstance(value, dict):
        raise UsageError(f"{where}: {name} must be a table, got {show(value)}")
    return value


def _list(value, name: str, where: str, kind, empty_ok: bool = False) -> list:
    if value is None:
        raise UsageError(f"{where}: [campaign] {name} is missing")
    values = value if isinstance(value, list) else [value]
    if not values and not empty_ok:
        raise UsageError(f"{where}: {name} is empty: the grid has no missions")
    if kind is not None:
        try:
            values = [kind(v) for v in values]
        except (TypeError, ValueError, OverflowError):
            raise UsageError(f"{where}: {name} must hold {kind.__name__} values, got {show(value)}") from None
    return values
