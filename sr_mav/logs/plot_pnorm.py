"""The ``||x - x_sp||_P^2`` figures of ``report --out`` and ``eval --plots`` (ground truth, Agg, no pyplot).

* ``pnorm_time.png``: per governor, the whole mission in one panel (the curve, the B points, rho_s and
  rho_m, every MC window as a tick on the strip along the bottom, the zoomed cycles shaded and numbered),
  and below it up to three SR cycles zoomed: [1] the marked cycle with its A, B, C, D points, [2] the
  cycle with the highest ``||x - x_sp||_P^2`` in its MC window, [3] the last cycle.
* ``pnorm_cycle.png``: the first seconds of the first governor's mission, with the marked cycle's A, B,
  C, D and the next A.

The A-D callouts are placed by the data (:func:`place_callouts`): each goes to the nearest free spot
around its point, away from the other callouts, the marked points and the curve, inside the axes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.logs.plot_style import (
    PNORM,
    RHO_M,
    RHO_S,
    Run,
    caption,
    legend_name,
    new_figure,
    save,
    styles,
)
from sr_mav.logs.plot_traces import (
    MARKED_CYCLE,
    CyclePoints,
    event_ticks,
    mc_windows,
    pnorm_with_b_points,
    sr_cycle_points,
)

CALLOUT_GID = "sr-cycle-callout"
"""The gid of every A-D callout (the tests find them by it)."""
MC_COLOUR, ZOOM_COLOUR = "tab:orange", "0.55"
A_TO_D = ("A: last sample before the CP, where the setpoint is updated.   B: first sample with the new "
          "setpoint (the B point).\nC: rollback, the end of the MC window.   D: highest value in the SC "
          "that follows (the state may leave E(ρₘ) there).")
_HEADROOM = 0.8
"""The curve stays in the lower 80 % of a panel: the legend goes above it."""


def cycle_points(trace, dt: float, cycle: int = MARKED_CYCLE) -> CyclePoints | None:
    """The A-D points of ``cycle`` (else of the first cycle); None when the trace has no complete cycle."""
    for c in (cycle, 0):
        try:
            return sr_cycle_points(trace, dt, c)
        except ValueError:
            continue
    return None


def _limits(values: np.ndarray, sr, e1: bool) -> tuple[str, float, float]:
    """(scale, bottom, top): linear while the curve stays near rho_m, else log (an attack pushed the state
    far out, down to rho_s / 20: the hover before the first CP may go below); the curve (and the edge of
    E(1), ``e1``) in the lower :data:`_HEADROOM` of the panel."""
    top = max(float(values.max(initial=0.0)), sr.rho_m, 1.0 if e1 else 0.0)
    if top <= 3 * sr.rho_m:
        return "linear", 0.0, top * 1.05 / _HEADROOM
    positive = values[values > 0]
    lo = np.log10(max(float(positive.min()) if len(positive) else 0.0, sr.rho_s / 20) / 1.5)
    hi = np.log10(top * 1.5)
    return "log", 10 ** lo, 10 ** (lo + (hi - lo) / _HEADROOM)


def _scale(ax, scale: str) -> None:
    """The y scale, with four or five labelled ticks on a linear one (each tick costs its own lines and text)."""
    ax.set_yscale(scale)
    if scale == "linear":
        from matplotlib.ticker import MaxNLocator

        ax.yaxis.set_major_locator(MaxNLocator(nbins=4))


def _levels(ax, sr, e1: bool, labels: bool) -> None:
    """rho_s, rho_m (and the edge of E(1)) as lines, named at the right edge of the panel."""
    levels = [(sr.rho_m, "--", f"{RHO_M} = {sr.rho_m:g}"), (sr.rho_s, ":", f"{RHO_S} = {sr.rho_s:g}")]
    if e1:
        levels.append((1.0, "-.", "edge of E(1)"))
    for level, ls, text in levels:
        ax.axhline(level, color="red", ls=ls, lw=1.0)
        if labels:
            ax.annotate(text, (1.0, level), xycoords=ax.get_yaxis_transform(), xytext=(4, 0),
                        textcoords="offset points", va="center", fontsize=8, color="red", annotation_clip=False)


def _curve(ax, run: Run, curve: tuple, colour: str, dot: str, t0: float, t1: float, label: bool) -> None:
    """The curve and its B points between ``t0`` and ``t1``; ``curve`` is ``pnorm_with_b_points``'s result."""
    t, v, t_b, b = curve
    sel = (t >= t0) & (t <= t1)
    ax.plot(t[sel], v[sel], color=colour, lw=1.0,
            label=f"{run.name}: {PNORM} (ground truth)" if label else None)
    sel_b = (t_b >= t0) & (t_b <= t1)
    ax.plot(t_b[sel_b], b[sel_b], "o", color=dot, ms=3.5, zorder=4,
            label=f"B points (mean {run.summary.b_point_mean:.4f})" if label else None)


def _mc_shading(ax, windows: list[tuple[float, float]], strip: bool) -> None:
    """MC windows: full-height shading in a zoomed panel; over a whole mission (a window is a pixel or
    two wide there) a tick per window on a strip along the bottom."""
    if strip:
        ax.broken_barh([(s, e - s) for s, e in windows], (0.0, 0.07), transform=ax.get_xaxis_transform(),
                       facecolor=MC_COLOUR, edgecolor=MC_COLOUR, lw=0.8, zorder=1, label="MC windows")
    else:
        for start, end in windows:
            ax.axvspan(start, end, color=MC_COLOUR, alpha=0.35, lw=0)


def _box(cx: float, cy: float, hw: float, hh: float) -> tuple[float, float, float, float]:
    return cx - hw, cy - hh, cx + hw, cy + hh


def _hits(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _crosses(p1, p2, q1, q2) -> bool:
    """Whether segments p1-p2 and q1-q2 cross (not counting a shared end)."""
    def side(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    d1, d2, d3, d4 = side(q1, q2, p1), side(q1, q2, p2), side(p1, p2, q1), side(p1, p2, q2)
    return d1 * d2 < 0 and d3 * d4 < 0


def _curve_pixels(ax) -> np.ndarray:
    """The panel's lines in pixels, resampled every 2 px (a vertical jump is a line too)."""
    out = []
    for line in ax.get_lines():
        xy = line.get_xydata()
        if len(xy) < 2 or line.get_linestyle() in ("None", "", " "):
            continue
        px = ax.transData.transform(xy)
        px = px[np.isfinite(px).all(axis=1)]
        if len(px) < 2:
            continue
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(px, axis=0).T))])
        at = np.arange(0.0, s[-1], 2.0)
        out.append(np.column_stack([np.interp(at, s, px[:, 0]), np.interp(at, s, px[:, 1])]))
    return np.concatenate(out) if out else np.zeros((0, 2))


def place_callouts(ax, points: list[tuple[str, float, float]], fontsize: float = 10.0,
                   avoid: tuple[tuple[float, float], ...] = ()) -> list:
    """Boxed letters for ``(label, x, y)`` data points, each on the free spot nearest its point: no box
    over another box, over a marked point (or one of ``avoid``, data coordinates) or outside the axes,
    and the fewest curve pixels under it. Call it after the panel's limits and position are final (it
    works in pixels)."""
    fig = ax.figure
    pt = fig.dpi / 72.0
    hw, hh, gap = 0.62 * fontsize * pt, 0.78 * fontsize * pt, 2.0 * pt
    frame = ax.get_window_extent()
    inside = (frame.x0 + 1, frame.y0 + 1, frame.x1 - 1, frame.y1 - 1)
    marks = [ax.transData.transform((x, y)) for _, x, y in points]
    ax.plot([p[1] for p in points], [p[2] for p in points], "o", ms=7, mfc="none", mec="black", mew=1.5,
            zorder=5)
    extra = [ax.transData.transform(p) for p in avoid]
    curve = _curve_pixels(ax)
    dirs = [(np.cos(a), np.sin(a)) for a in np.radians([45, 135, -45, -135, 90, -90, 0, 180, 22, 158, -22, -158])]
    placed, leaders, out = [], [], []
    for (label, x, y), (mx, my) in zip(points, marks):
        best, best_cost = None, np.inf
        for ri, radius in enumerate((22.0, 34.0, 48.0, 64.0)):
            for di, (cx, cy) in enumerate(dirs):
                px, py = mx + radius * pt * cx, my + radius * pt * cy
                b = _box(px, py, hw + gap, hh + gap)
                if any(_hits(b, o) for o in placed):
                    continue
                cost = 10.0 * ri + 0.1 * di
                cost += 1000.0 * any(_hits(b, _box(m[0], m[1], 5 * pt, 5 * pt)) for m in marks + extra)
                own = np.hypot(px - mx, py - my)  # nearer another point than its own: it would name that one
                cost += 500.0 * any(np.hypot(px - m[0], py - m[1]) < own for m in marks if (m[0], m[1]) != (mx, my))
                cost += 200.0 * sum(_crosses((mx, my), (px, py), *seg) for seg in leaders)
                cost += 1000.0 * (b[0] < inside[0] or b[1] < inside[1] or b[2] > inside[2] or b[3] > inside[3])
                if len(curve):
                    cost += 3.0 * np.count_nonzero((curve[:, 0] > b[0]) & (curve[:, 0] < b[2])
                                                   & (curve[:, 1] > b[1]) & (curve[:, 1] < b[3]))
                if cost < best_cost:
                    best, best_cost = (px - mx, py - my, b), cost
        if best is None:  # every spot taken (cannot happen with five points): next to the point
            best = (0.0, 3 * hh, _box(mx, my + 3 * hh, hw, hh))
        placed.append(best[2])
        leaders.append(((mx, my), (mx + best[0], my + best[1])))
        out.append(ax.annotate(
            label, (x, y), xytext=(best[0] / pt, best[1] / pt), textcoords="offset points", fontsize=fontsize,
            fontweight="bold", ha="center", va="center", gid=CALLOUT_GID, zorder=6,
            bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="black", lw=0.8),
            arrowprops=dict(arrowstyle="-", color="black", lw=0.8, shrinkA=0, shrinkB=4)))
    return out


def _cycle_spans(run: Run, dt: float) -> list[tuple[int, float, float]]:
    """(cycle, A time - margin, next A time + margin) of every cycle that has a rollback."""
    trace = run.trace
    cps, n = event_ticks(trace, "checkpoint"), len(trace.pnorm)
    rbs = event_ticks(trace, "rollback")
    spans = []
    for i, cp in enumerate(cps):
        nxt = cps[i + 1] if i + 1 < len(cps) else None
        if cp < 1 or not any(cp < r < (nxt or n + 1) for r in rbs):
            continue
        end = float(trace.t_s[nxt - 1]) if nxt is not None else float(trace.t_s[-1])
        spans.append((i, float(trace.t_s[cp - 1]) - 0.25, min(end + 0.25, float(trace.t_s[-1]))))
    return spans


def zoomed_cycles(run: Run, dt: float) -> list[tuple[str, int, float, float]]:
    """(title, cycle, t0, t1) of the zoomed panels: the marked cycle, the one with the highest value in
    MC (the middle one if that is the marked or the last), the last one; fewer when there are fewer."""
    spans = {c: (t0, t1) for c, t0, t1 in _cycle_spans(run, dt)}
    if not spans:
        return []
    pts = cycle_points(run.trace, dt)
    marked = pts.cycle if pts is not None and pts.cycle in spans else min(spans)
    last = max(spans)
    pnorm = np.asarray(run.trace.pnorm)
    windows = mc_windows(run.trace, dt)
    b_points = list(run.trace.b_points)
    mc_max = {c: max(b_points[c], float(pnorm[round(s / dt):round(e / dt)].max(initial=0.0)))
              for c, (s, e) in enumerate(windows) if c in spans and c < len(b_points)}
    worst = max(mc_max, key=mc_max.get) if mc_max else marked
    chosen = [(f"cycle {marked + 1}: A-D marked", marked)]
    if worst not in (marked, last):
        chosen.append((f"cycle {worst + 1}: highest in MC, {mc_max[worst]:.4f}", worst))
    elif (mid := sorted(spans)[len(spans) // 2]) not in (marked, last):
        chosen.append((f"cycle {mid + 1}: middle", mid))
    if last != marked:
        chosen.append((f"cycle {last + 1}: last", last))
    return [(f"[{i + 1}] {title}", c, *spans[c]) for i, (title, c) in enumerate(chosen)]


def _values(curve: tuple, t0: float = -1.0, t1: float = np.inf) -> np.ndarray:
    t, v, _, _ = curve
    return v[(t >= t0) & (t <= t1)]


# layout of pnorm_time.png, in inches
_W, _LEFT, _RIGHT, _GAP = 10.0, 0.85, 1.05, 0.22
_TOP, _PANEL, _TITLE, _XAXIS, _NOTE, _BLOCK_GAP = 0.45, 1.75, 0.28, 0.5, 0.42, 0.15


def pnorm_time_figure(runs: list[Run], config: SRMavConfig, seed: int, attack: str | None = None):
    """``pnorm_time.png``'s figure, unsaved (the tests read its artists)."""
    dt, sr = config.control.dt_control_s, config.sr
    e1 = bool(attack and attack != "none")
    zooms = [zoomed_cycles(run, dt) for run in runs]
    blocks = [2 * (_TITLE + _PANEL + _XAXIS) + (_NOTE if i == 0 and z else 0.0) + _BLOCK_GAP
              for i, z in enumerate(zooms)]
    height = _TOP + sum(blocks)
    fig = new_figure(figsize=(_W, height), dpi=100)
    width = _W - _LEFT - _RIGHT

    def axes(left: float, top: float, w: float, **kw):
        return fig.add_axes([left / _W, (height - top - _PANEL) / height, w / _W, _PANEL / height], **kw)

    y = _TOP
    for i, (run, (line_c, dot_c), zoom) in enumerate(zip(runs, styles(runs), zooms)):
        end = float(run.trace.t_s[-1])
        ax = axes(_LEFT, y + _TITLE, width)
        curve = pnorm_with_b_points(run.trace, dt)
        scale, lo, hi = _limits(_values(curve), sr, e1)
        _mc_shading(ax, mc_windows(run.trace, dt), strip=True)
        for k, (_, _, t0, t1) in enumerate(zoom):
            ax.axvspan(t0, t1, color=ZOOM_COLOUR, alpha=0.22, lw=0, label="zoomed below" if k == 0 else None)
            ax.text((t0 + t1) / 2, 0.985, str(k + 1), transform=ax.get_xaxis_transform(), ha="center", va="top",
                    fontsize=8, fontweight="bold")
        _curve(ax, run, curve, line_c, dot_c, 0.0, end, label=True)
        _levels(ax, sr, e1, labels=True)
        _scale(ax, scale)
        ax.set_ylim(lo, hi)
        ax.set_xlim(0.0, end)
        ax.set_ylabel(PNORM)
        ax.set_xlabel("time (s)", labelpad=1)
        ax.grid(alpha=0.3)
        ax.set_title(f"{legend_name(run)}: the whole mission", fontsize=10, loc="left", y=1.0, pad=4)
        ax.legend(fontsize=7.5, loc="upper left", bbox_to_anchor=(0.015, 0.93), ncol=4, framealpha=0.9,
                  borderaxespad=0.2)
        y += _TITLE + _PANEL + _XAXIS + _TITLE
        if zoom:
            panel_w = (width - _GAP * (len(zoom) - 1)) / len(zoom)
            values = np.concatenate([_values(curve, t0, t1) for _, _, t0, t1 in zoom])
            zscale, zlo, zhi = _limits(values, sr, e1 and scale == "log")
            first = None
            for k, (title, cycle, t0, t1) in enumerate(zoom):
                zax = axes(_LEFT + k * (panel_w + _GAP), y, panel_w, sharey=first)
                first = first or zax
                _mc_shading(zax, [w for w in mc_windows(run.trace, dt) if w[1] > t0 and w[0] < t1], strip=False)
                _curve(zax, run, curve, line_c, dot_c, t0, t1, label=False)
                _levels(zax, sr, e1 and scale == "log", labels=k == len(zoom) - 1)
                if k == 0:  # shared by the row
                    _scale(zax, zscale)
                zax.set_ylim(zlo, zhi)
                zax.set_xlim(t0, t1)
                zax.set_xticks(_inner_ticks(t0, t1))
                zax.set_xlabel("time (s)", labelpad=1)
                zax.grid(alpha=0.3)
                zax.set_title(title, fontsize=9, loc="left", y=1.0, pad=4)  # y: no search for a free spot
                if k:
                    zax.tick_params(labelleft=False)
                else:
                    zax.set_ylabel(PNORM)
                if k == 0 and (pts := cycle_points(run.trace, dt, cycle)) is not None and pts.cycle == cycle:
                    place_callouts(zax, pts.labelled() + _next_a(run, pts), fontsize=9)
            y += _PANEL + _XAXIS
            if i == 0:
                fig.text(_LEFT / _W, 1 - (y + 0.05) / height, A_TO_D + "  Orange: MC windows.", fontsize=8,
                         va="top", ha="left")
                y += _NOTE
        y += _BLOCK_GAP
    fig.suptitle(f"{PNORM} on ground truth: {caption(config, seed, attack)}", fontsize=11, y=1 - 0.1 / height,
                 va="top")
    return fig


def _inner_ticks(t0: float, t1: float) -> list[float]:
    """Up to four round times, none at the panel's edges (where they would meet the next panel's)."""
    from matplotlib.ticker import MaxNLocator

    margin = 0.1 * (t1 - t0)
    return [t for t in MaxNLocator(nbins=4).tick_values(t0, t1) if t0 + margin <= t <= t1 - margin]


def _next_a(run: Run, pts: CyclePoints) -> list[tuple[str, float, float]]:
    if pts.next_a_tick is None:
        return []
    k = pts.next_a_tick
    return [("A", float(run.trace.t_s[k]), float(run.trace.pnorm[k]))]


def plot_pnorm_time(runs: list[Run], path: Path, config: SRMavConfig, seed: int,
                    attack: str | None = None) -> Path:
    save(pnorm_time_figure(runs, config, seed, attack), path)
    return path


def pnorm_cycle_figure(run: Run, config: SRMavConfig, seed: int, attack: str | None = None,
                       window_s: float = 6.0):
    """``pnorm_cycle.png``'s figure, unsaved: the first ``window_s`` seconds (extended to show the marked
    cycle's next A) of one mission."""
    dt, sr = config.control.dt_control_s, config.sr
    e1 = bool(attack and attack != "none")
    pts = cycle_points(run.trace, dt)
    t_max = window_s
    if pts is not None and pts.next_a_tick is not None:
        t_max = max(window_s, float(run.trace.t_s[pts.next_a_tick]) + 0.5)
    t_max = min(t_max, float(run.trace.t_s[-1]))
    height = 5.6
    fig = new_figure(figsize=(_W, height), dpi=100)
    ax = fig.add_axes([_LEFT / _W, 1.05 / height, (_W - _LEFT - _RIGHT) / _W, (height - 1.05 - 0.45) / height])
    line_c, dot_c = styles([run])[0]
    curve = pnorm_with_b_points(run.trace, dt)
    scale, lo, hi = _limits(_values(curve, 0.0, t_max), sr, e1)
    _mc_shading(ax, [w for w in mc_windows(run.trace, dt) if w[0] < t_max], strip=False)
    ax.axvspan(0, 0, color=MC_COLOUR, alpha=0.35, lw=0, label="MC window")
    _curve(ax, run, curve, line_c, dot_c, 0.0, t_max, label=True)
    _levels(ax, sr, e1 and scale == "log", labels=True)
    ax.set_yscale(scale)
    ax.set_ylim(lo, hi)
    ax.set_xlim(0.0, t_max)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(PNORM)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0.01, 0.98), ncol=3, framealpha=0.9, borderaxespad=0.2)
    note = A_TO_D
    if pts is not None:
        place_callouts(ax, pts.labelled() + _next_a(run, pts), fontsize=11)
        note = (f"SR cycle {pts.cycle + 1}: A (t = {pts.a_t:.2f} s, {pts.a_v:.4f}) -> B ({pts.b_v:.4f}) -> "
                f"C (t = {pts.c_t:.2f} s, {pts.c_v:.4f}) -> D (t = {pts.d_t:.2f} s, {pts.d_v:.4f}) -> A.\n{A_TO_D}")
    fig.text(_LEFT / _W, 0.5 / height, note, fontsize=8, va="top", ha="left")
    ax.set_title(f"{run.name}, first {t_max:.1f} s: {caption(config, seed, attack)}", fontsize=11, y=1.0, pad=6)
    return fig


def plot_pnorm_cycle(run: Run, path: Path, config: SRMavConfig, seed: int, attack: str | None = None,
                     window_s: float = 6.0) -> Path:
    save(pnorm_cycle_figure(run, config, seed, attack, window_s), path)
    return path
