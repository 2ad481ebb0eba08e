"""A campaign's figures, from its results lines and per-cell rows (:func:`sr_mav.campaign.report.cell_rows`).

:func:`plot_campaign` writes, into ``out_dir``:

* ``mission_times.png``: mission time per cell (missions that reached the goal; the others counted);
* ``violation_rate_t_mc.png`` (only when the grid varies ``t_mc_s``): the share of violating missions over
  T_MC, with its Clopper-Pearson interval, one line per group of the other grid values; a violation is
  against the criterion of the cell (without attack a window above rho_m, under attack leaving E(1));
* ``max_pnorm_mc.png``: each mission's largest ``||x - x_sp||_P^2`` in MC windows per cell, against rho_m
  and the edge of E(1).

Each figure is built by a ``*_figure`` function that returns the ``Figure`` unsaved (the tests read its
artists). matplotlib is imported at the first figure (:func:`sr_mav.logs.plots.new_figure`), so importing
this module, like the report's path, stays free of it. Pure: no processes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sr_mav.campaign.report import CRITERION_E1, CRITERION_RHO_M
from sr_mav.campaign.spec import CampaignSpec
from sr_mav.logs.plots import DPI, PNORM, RHO_M, fixed_layout, new_figure, save

if TYPE_CHECKING:  # the annotations only: matplotlib comes with the first figure
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

MISSION_TIMES, VIOLATION_RATE, MAX_PNORM = "mission_times.png", "violation_rate_t_mc.png", "max_pnorm_mc.png"
T_MC = "t_mc_s"
_CHAR_IN = 0.064  # about one character's width at 9 pt, in inches: the label margins follow the labels
_VIOLATION = {CRITERION_RHO_M: f"had a window above {RHO_M}", CRITERION_E1: "left E(1)"}
_FIELDS = (("airframe", ""), ("governor", ""), ("attack", ""), ("noise_sigma", "σ "))


def _parts(cell: dict, skip: tuple[str, ...] = ()) -> dict[str, str]:
    """A cell's values as short texts, keyed by field (``sr.NAME`` for the [sr] grid values)."""
    parts = {k: f"{prefix}{cell[k]:g}" if k == "noise_sigma" else f"{prefix}{cell[k]}" for k, prefix in _FIELDS}
    parts |= {f"sr.{k}": f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in cell["sr"].items()}
    return {k: v for k, v in parts.items() if k not in skip}


def cell_labels(cells: list[dict], skip: tuple[str, ...] = ()) -> tuple[list[str], str]:
    """(one compact label per cell with only what varies between them, what all of them share): a grid of
    one governor need not say it on every row."""
    parts = [_parts(c, skip) for c in cells]
    keys = list(parts[0]) if parts else []
    same = [k for k in keys if len({p[k] for p in parts}) == 1]
    labels = [" · ".join(p[k] for k in keys if k not in same) or "all missions" for p in parts]
    return labels, " · ".join(parts[0][k] for k in same) if parts else ""


def _by_cell(results: list[dict]) -> dict[str, list[dict]]:
    grouped: dict[str, list[dict]] = {}
    for r in results:
        grouped.setdefault(r["cell"], []).append(r)
    return grouped


def _runs(rows: list[dict], results: list[dict]) -> list[list[dict]]:
    """Each row's results lines (a row's cell dumped as the spec's ``Cell.key`` is the results' ``cell``)."""
    grouped = _by_cell(results)
    return [grouped.get(json.dumps(row["cell"], sort_keys=True), []) for row in rows]


def _box_figure(values: list[list[float]], labels: list[str], title: str, xlabel: str) -> tuple[Figure, Axes]:
    """Horizontal boxes, the first cell on top, each mission a dot over its box (a box of three seeds
    alone would hide how few they are). Cells without values keep their row, empty."""
    n, left = len(labels), 0.4 + _CHAR_IN * max(map(len, labels), default=0)
    fig = new_figure(figsize=(max(10.0, left + 6.5), 1.5 + 0.42 * max(n, 3)), dpi=DPI)
    ax = fig.subplots()
    pos = [i for i, v in enumerate(values) if len(v)]
    if pos:
        ax.boxplot([values[i] for i in pos], positions=pos, orientation="horizontal", widths=0.6,
                   patch_artist=True, showfliers=False, manage_ticks=False,
                   boxprops=dict(facecolor="tab:blue", alpha=0.35), medianprops=dict(color="black"))
    for i in pos:
        ax.plot(values[i], np.full(len(values[i]), i), ".", color="tab:blue", ms=4, alpha=0.7)
    ax.set_yticks(range(n), labels, fontsize=9)
    ax.set_ylim(n - 0.5, -0.5)
    ax.set_xlabel(xlabel)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    fixed_layout(fig, left=left, bottom=0.6, top=0.45, right=0.3)
    return fig, ax


def mission_time_figure(rows: list[dict], results: list[dict]) -> Figure:
    """Mission time per cell of the missions that reached the goal: one stopped short (``max_time_s``, or
    terminated) has no time to compare, so it is counted on its row instead of drawn."""
    labels, common = cell_labels([r["cell"] for r in rows])
    times, marked, per_row = [], [], _runs(rows, results)
    for label, runs in zip(labels, per_row):
        times.append([r["mission_time_s"] for r in runs if r["reached_goal"]])
        missed = len(runs) - len(times[-1])
        marked.append(f"{label} ({missed} of {len(runs)} not at goal)" if missed else label)
    total = sum(map(len, per_row))
    missed = total - sum(map(len, times))
    note = f"{missed} of {total} missions not at goal, left out" if missed else f"all {total} missions at goal"
    title = f"Mission time per cell{': ' + common if common else ''} ({note})"
    return _box_figure(times, marked, title, "mission time (s)")[0]


def max_pnorm_figure(rows: list[dict], results: list[dict], rho_m: list[float]) -> Figure:
    """Each mission's largest MC-window ``||x - x_sp||_P^2`` per cell, on a log scale (missions under attack
    go a decade or two past rho_m), with rho_m per cell (one line when all cells share it) and 1.0, the edge
    of E(1) that a safe mission never reaches."""
    labels, common = cell_labels([r["cell"] for r in rows])
    values = [[float(r["max_pnorm_mc"]) for r in runs] for runs in _runs(rows, results)]
    flat = np.array([v for vs in values for v in vs] + list(rho_m) + [1.0])
    floor = max(flat[flat > 0].min(initial=1.0) / 2.0, 1e-9)
    values = [list(np.maximum(vs, floor)) for vs in values]  # a zero (no MC window) on the log axis' edge
    title = f"Largest {PNORM} in MC windows per mission{': ' + common if common else ''}"
    fig, ax = _box_figure(values, labels, title, f"max {PNORM} in MC windows (log)")
    ax.set_xscale("log")
    ax.set_xlim(floor, 2.0 * flat.max())
    if len(set(rho_m)) == 1:
        ax.axvline(rho_m[0], color="red", ls="--", lw=1, label=f"{RHO_M} = {rho_m[0]:g}")
    else:  # rho_m is a grid value: each cell's own, across its row
        i = np.arange(len(rho_m))
        ax.vlines(rho_m, i - 0.45, i + 0.45, color="red", ls="--", lw=1, label=f"{RHO_M} (per cell)")
    ax.axvline(1.0, color="black", ls=":", lw=1.2, label="1 (edge of E(1))")
    ax.legend(fontsize=8, loc="best", framealpha=0.9)
    return fig


def violation_rate_figure(rows: list[dict]) -> Figure:
    """The share of violating missions over T_MC, one line per group of the other grid values, with the 95%
    Clopper-Pearson interval (with 0 of n seen, the upper bound is the claim). Each row's violation is the
    criterion of its cell (``cell_rows``): a window above rho_m without attack, leaving E(1) under attack;
    when the lines mix both, each line's label names its own."""
    rows = [r for r in rows if r["missions"] and T_MC in r["cell"]["sr"]]
    labels, common = cell_labels([r["cell"] for r in rows], skip=(f"sr.{T_MC}",))
    criteria = {r["criterion"] for r in rows}
    if len(criteria) > 1:
        labels = [f"{label} ({_VIOLATION[r['criterion']]})" for label, r in zip(labels, rows)]
    groups: dict[str, list[dict]] = {}
    for label, row in zip(labels, rows):
        groups.setdefault(label, []).append(row)
    t = sorted({float(r["cell"]["sr"][T_MC]) for r in rows})
    # Groups sit side by side around each T_MC (6% of the spacing apart, a third of it at most), or their
    # bars would cover one another; the ticks stay on the grid values.
    spacing = min(np.diff(t)) if len(t) > 1 else 0.1
    gap = min(0.06 * spacing, 0.35 * spacing / max(len(groups) - 1, 1))
    offsets = (np.arange(len(groups)) - (len(groups) - 1) / 2) * gap
    fig = new_figure(figsize=(10.0, 5.0), dpi=DPI)
    ax = fig.subplots()
    for dx, (label, group) in zip(offsets, groups.items()):
        group = sorted(group, key=lambda r: r["cell"]["sr"][T_MC])
        x = np.array([r["cell"]["sr"][T_MC] for r in group], dtype=float) + dx
        y = np.array([r["violation_rate"] for r in group])
        ci = np.array([r["violation_rate_ci"] for r in group])
        ax.errorbar(x, y, yerr=[y - ci[:, 0], ci[:, 1] - y], marker="o", ms=5, capsize=3, lw=1.3, label=label)
    ax.set_xticks(t, [f"{v:g}" for v in t])
    ax.set_ylim(-0.03, 1.03)  # 0 to 1, a little over so that a rate of 0 or 1 is not drawn on the frame
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    ax.set_xlabel("T_MC (s)")
    # one criterion: the axis names it; both: each line's label does (no attack: a window above rho_m)
    ax.set_ylabel(f"share of missions that {_VIOLATION[criteria.pop()]}" if len(criteria) == 1 else
                  "share of violating missions")
    n = sorted({r["missions"] for r in rows})
    ax.set_title(f"Violating missions over T_MC (95% Clopper-Pearson)"
                 f"{': ' + common if common else ''} ({'/'.join(map(str, n))} missions per cell)", fontsize=10)
    ax.grid(alpha=0.3)
    longest = max(map(len, groups), default=0)
    if groups:  # a campaign with no mission finished yet has nothing to name
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), framealpha=0.9)
    fixed_layout(fig, left=0.8, bottom=0.6, top=0.45, right=0.7 + 0.9 * _CHAR_IN * longest)
    return fig


def plot_campaign(spec: CampaignSpec, results: list[dict], rows: list[dict], out_dir: str | Path) -> list[str]:
    """Write the campaign's figures into ``out_dir`` (created); returns the paths of the PNGs written.
    ``rows`` are ``cell_rows(spec, results)``, in spec order."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rho_m = [spec.cell_config(cell).sr.rho_m for cell in spec.cells()]  # per cell: rho_m may be a grid value
    figures = [(MISSION_TIMES, mission_time_figure(rows, results))]
    if T_MC in spec.sr_grid:
        figures.append((VIOLATION_RATE, violation_rate_figure(rows)))
    figures.append((MAX_PNORM, max_pnorm_figure(rows, results, rho_m)))
    for name, fig in figures:
        save(fig, out / name)
    return [str(out / name) for name, _ in figures]
