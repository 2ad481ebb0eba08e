"""The paper's figures, drawn from recorded in-process missions (matplotlib, Agg backend).

:func:`paper_figures` flies one mission per governor (``sr_mav.sr.mission.run_mission`` with ``record``)
and writes, into ``out_dir``:

* ``trajectory_3d.png``: the 3D trajectories in the paper's frame with each governor's setpoints;
* ``xyz_time.png``: x, y and altitude over time, one row per axis;
* ``pnorm_time.png``: ``||x - x_sp||_P^2`` on ground truth over the whole mission, one panel per
  governor, with rho_s, rho_m, the MC windows and one SR cycle's A, B, C, D points;
* ``pnorm_cycle.png``: the first seconds of the first governor's mission, zoomed on that cycle.

What the figures show of a trace (setpoints, B points, MC windows, the A-B-C-D picker) is read off it in
:mod:`sr_mav.logs.plot_traces`, shared with ``docs/make_figures.py``; this module only draws.
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.logs.plot_traces import (
    MARKED_CYCLE,
    CyclePoints,
    line_distance,
    mc_windows,
    pnorm_with_b_points,
    setpoints_paper,
    sr_cycle_points,
)
from sr_mav.vehicle.frames import ned_to_paper


def new_figure(**kwargs):
    """A matplotlib ``Figure`` (Agg when saved), imported at the first figure: the trace helpers
    (:mod:`sr_mav.logs.plot_traces`) and :data:`FIGURES` need none of matplotlib, and ``report --out``
    imports it in a child while it reads the log (``sr_mav.logs.report_output.FigureWorker``). No pyplot:
    its global figure manager is of no use to files, and nothing has to be closed."""
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def import_matplotlib() -> None:
    """What the figures need imported (a large part of their cost): done ahead by ``report --out``'s child."""
    import matplotlib.backends.backend_agg  # noqa: F401 - savefig's canvas
    import mpl_toolkits.mplot3d  # noqa: F401 - the 3D projection

    new_figure()


def save(fig, path: Path) -> None:
    """The figure as a PNG at :data:`DPI`."""
    fig.savefig(path, dpi=DPI)


def fixed_layout(fig, left: float, bottom: float, top: float, right: float = 0.15, hspace: float = 0.2) -> None:
    """Margins in inches (as ``tight_layout`` finds them for these figures, plus a little), so a panel
    count or a figure height keeps the text where it fits; ``tight_layout`` would cost a third of a
    figure's time (it lays the text out once more)."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h, hspace=hspace)


#: Labels in plain Unicode, not mathtext: parsing ``$...$`` costs more than drawing the lines.
PNORM = "‖x − xₛₚ‖²ₚ"
RHO_M, RHO_S = "ρₘ", "ρₛ"


def can_fork_helpers() -> bool:
    """A forked helper process can draw beside this one: fork exists and there is a second CPU."""
    return (os.cpu_count() or 1) > 1 and "fork" in multiprocessing.get_all_start_methods()


FIGURES = ("trajectory_3d.png", "xyz_time.png", "pnorm_time.png", "pnorm_cycle.png")
DPI = 100

_STYLES = {
    # governor: (line colour, setpoint colour)
    "baseline": ("tab:blue", "tab:red"),
    "analytic": ("tab:green", "tab:orange"),
    "rl": ("tab:purple", "magenta"),
    "conservative": ("tab:gray", "black"),
    "early-exit": ("tab:cyan", "tab:olive"),
    "rl-early-exit": ("tab:red", "tab:brown"),
}
_FALLBACK = (("tab:brown", "tab:pink"), ("tab:olive", "tab:cyan"))


# --- missions --------------------------------------------------------------------------------------


@dataclass
class Run:
    """One recorded mission."""

    name: str
    summary: object
    trace: object


def record_runs(governors: list[str], seed: int, config: SRMavConfig | None = None,
                policy: str | None = None, attack: str | None = None) -> list[Run]:
    """Fly and record one mission per governor, each ``NAME`` or ``NAME@RULE`` as ``sr-mav eval`` takes them
    (``policy`` goes to the ``rl`` governor only)."""
    from sr_mav.sr.governors import make_governor
    from sr_mav.sr.mission import run_mission
    from sr_mav.sr.sc_exit import parse_entry

    config = config or SRMavConfig()
    runs = []
    for entry in governors:
        label, name, rule = parse_entry(entry, config)
        gov = make_governor(name, policy if name == "rl" else None)
        summary, trace = run_mission(gov, seed, config.replace(sr={"sc_exit": rule}), record=True, attack=attack)
        runs.append(Run(label, summary, trace))
    return runs


def _styles(runs: list[Run]) -> list[tuple[str, str]]:
    fallback = iter(_FALLBACK * (len(runs) + 1))
    return [_STYLES.get(r.name) or next(fallback) for r in runs]


def _outcome(summary) -> str:
    if summary.terminated:
        return "terminated"
    return "" if summary.reached_goal else "goal not reached"


def _legend_name(run: Run) -> str:
    s = run.summary
    extra = _outcome(s)
    return f"{run.name}: {s.mission_time_s:.1f} s, {s.cycles} cycles" + (f" ({extra})" if extra else "")


def _point(p) -> str:
    return "(" + ",".join(f"{float(v):g}" for v in p) + ")"


def _caption(config: SRMavConfig, seed: int, attack: str | None) -> str:
    m = config.mission
    text = f"{_point(m.start)} -> {_point(m.goal)}, seed {seed}, noise sigma {config.noise.sigma:g} m"
    if attack and attack != "none":
        text += f", attack {attack}"
    return text


# --- figures ---------------------------------------------------------------------------------------


def plot_trajectory_3d(runs: list[Run], path: Path, config: SRMavConfig, seed: int,
                       attack: str | None = None) -> Path:
    fig = new_figure(figsize=(10.0, 8.0), dpi=DPI)
    ax = fig.add_subplot(projection="3d")
    for i, (run, (line_c, dot_c)) in enumerate(zip(runs, _styles(runs))):
        pos = ned_to_paper(np.array(run.trace.state)[:, :3])
        off_mm = 1000 * line_distance(pos, config.mission).max()
        ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color=line_c, ls="-" if i == 0 else "--",
                lw=2.4 if i == 0 else 1.2, label=f"{_legend_name(run)}, max {off_mm:.0f} mm off the line")
        sp = setpoints_paper(run.trace)
        ax.scatter(sp[:, 0], sp[:, 1], sp[:, 2], color=dot_c, s=18 if i == 0 else 7, depthshade=False,
                   label=f"{run.name} setpoints ({len(sp)})")
    start, goal = config.mission.start, config.mission.goal
    ax.scatter(*start, marker="s", s=60, color="black", depthshade=False, label=f"start {_point(start)}")
    ax.scatter(*goal, marker="*", s=160, color="gold", edgecolor="black", depthshade=False,
               label=f"goal {_point(goal)}")
    ax.set_xlabel("x north (m)")
    ax.set_ylabel("y east (m)")
    ax.set_zlabel("altitude (m)")
    ax.view_init(elev=20, azim=-60)
    ax.set_title(f"3D trajectory (paper frame): {_caption(config, seed, attack)}", fontsize=11)
    ax.legend(fontsize=8, loc="upper left", framealpha=0.9)
    fixed_layout(fig, left=0.15, bottom=0.15, top=0.35)
    save(fig, path)
    return path


def plot_xyz_time(runs: list[Run], path: Path, config: SRMavConfig, seed: int,
                  attack: str | None = None) -> Path:
    dt = config.control.dt_control_s
    fig = new_figure(figsize=(10.0, 7.5), dpi=DPI)
    axes = fig.subplots(3, 1, sharex=True)
    labels = ("x north (m)", "y east (m)", "altitude (m)")
    goal = config.mission.goal
    for i, (run, (line_c, _)) in enumerate(zip(runs, _styles(runs))):
        pos = ned_to_paper(np.array(run.trace.state)[:, :3])
        t = np.array(run.trace.t_s)
        sp = ned_to_paper(np.array(run.trace.setpoint)[:, :3])
        for axis, ax in enumerate(axes):
            ax.plot(t, pos[:, axis], color=line_c, ls="-" if i == 0 else "--", lw=1.8 if i == 0 else 1.3,
                    label=_legend_name(run))
            ax.step(np.arange(len(t)) * dt, sp[:, axis], where="post", color=line_c, lw=0.6, alpha=0.5,
                    label=f"{run.name} setpoint")
    for axis, ax in enumerate(axes):
        ax.axhline(goal[axis], color="black", ls=":", lw=0.9, label=f"goal {goal[axis]:g} m")
        ax.set_ylabel(labels[axis])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper left", ncol=2, framealpha=0.9)
    axes[-1].set_xlabel("time (s)")
    axes[-1].set_xlim(left=0.0)
    fig.suptitle(f"Position over time: {_caption(config, seed, attack)}", fontsize=11)
    fixed_layout(fig, left=0.6, bottom=0.62, top=0.5, hspace=0.1)
    save(fig, path)
    return path


def _pnorm_axes(ax, run: Run, config: SRMavConfig, line_c: str, dot_c: str, t_max: float | None = None,
                legend: bool = True) -> None:
    """One pnorm panel: the curve with B points, MC windows, rho_s, rho_m."""
    dt, sr = config.control.dt_control_s, config.sr
    t, v, t_b, b = pnorm_with_b_points(run.trace, dt)
    if t_max is not None:
        sel = t <= t_max
        t, v = t[sel], v[sel]
        t_b, b = t_b[t_b <= t_max], b[t_b <= t_max]
    windows = [w for w in mc_windows(run.trace, dt) if t_max is None or w[0] < t_max]
    for i, (start, end) in enumerate(windows):
        ax.axvspan(start, end, color="tab:orange", alpha=0.3, lw=0, label="MC window" if i == 0 else None)
    ax.plot(t, v, color=line_c, lw=1.0, label=f"{run.name}: {PNORM} (ground truth)")
    ax.plot(t_b, b, "o", color=dot_c, ms=3 if t_max is None else 5,
            label=f"B points (mean {run.summary.b_point_mean:.4f})")
    ax.axhline(sr.rho_m, color="red", ls="--", lw=1, label=f"{RHO_M} = {sr.rho_m:g}")
    ax.axhline(sr.rho_s, color="red", ls=":", lw=1, label=f"{RHO_S} = {sr.rho_s:g}")
    top = max(v.max(initial=0.0), sr.rho_m)
    if top > 3 * sr.rho_m:  # an attack pushed the state far out: log scale keeps rho_s and rho_m visible
        ax.set_yscale("log")
        ax.set_ylim(max(v[v > 0].min(initial=1e-6), 1e-6) / 1.5, 8.0 * top)
    else:
        ax.set_ylim(0, 1.4 * top)
    ax.set_xlim(0, t_max if t_max is not None else t[-1])
    ax.set_ylabel(PNORM)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=7.5, loc="upper right", ncol=3, framealpha=0.9)


def _mark_cycle(ax, pts: CyclePoints, offsets: dict[str, tuple[float, float]], fontsize: float) -> None:
    to_axes = ax.transData + ax.transAxes.inverted()
    for label, t, v in pts.labelled():
        ax.plot([t], [v], "o", ms=7, mfc="none", mec="black", mew=1.5, zorder=5)
        dx, dy = offsets[label]
        fx, fy = to_axes.transform((t, v))
        if fy > 0.8 and dy > 0:  # keep the label inside the axes, below the point
            dy = -dy - 8
        if fx > 0.95 and dx > 0:
            dx = -dx
        ax.annotate(label, (t, v), xytext=(dx, dy), textcoords="offset points", fontsize=fontsize,
                    fontweight="bold", ha="center", va="center",
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="black", lw=0.8),
                    arrowprops=dict(arrowstyle="-", color="black", lw=0.8), zorder=6)


def _cycle_points_or_none(run: Run, dt: float) -> CyclePoints | None:
    for cycle in (MARKED_CYCLE, 0):
        try:
            return sr_cycle_points(run.trace, dt, cycle)
        except ValueError:
            continue
    return None


def plot_pnorm_time(runs: list[Run], path: Path, config: SRMavConfig, seed: int,
                    attack: str | None = None) -> Path:
    dt = config.control.dt_control_s
    fig = new_figure(figsize=(10.0, 1.0 + 3.0 * len(runs)), dpi=DPI)
    axes = fig.subplots(len(runs), 1, sharex=True, squeeze=False)
    for i, (run, ax, (line_c, dot_c)) in enumerate(zip(runs, axes[:, 0], _styles(runs))):
        _pnorm_axes(ax, run, config, line_c, dot_c)
        title = _legend_name(run)
        if i == 0 and (pts := _cycle_points_or_none(run, dt)) is not None:
            _mark_cycle(ax, pts, {"A": (14, -14), "B": (-12, 14), "C": (18, 16), "D": (34, -4)}, 9)
            title += f"; A, B, C, D: SR cycle {pts.cycle + 1} (zoomed in pnorm_cycle.png)"
        ax.set_title(title, fontsize=10)
    xmax = max(r.trace.t_s[-1] for r in runs)
    for ax in axes[:, 0]:
        ax.set_xlim(0, xmax)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(f"{PNORM} on ground truth: {_caption(config, seed, attack)}", fontsize=11)
    fixed_layout(fig, left=0.9, bottom=0.62, top=0.7)
    save(fig, path)
    return path


def plot_pnorm_cycle(run: Run, path: Path, config: SRMavConfig, seed: int, attack: str | None = None,
                     window_s: float = 6.0) -> Path:
    """The first ``window_s`` seconds (extended to show the marked cycle's next A) of one mission."""
    dt = config.control.dt_control_s
    pts = _cycle_points_or_none(run, dt)
    t_max = window_s
    if pts is not None and pts.next_a_tick is not None:
        t_max = max(window_s, run.trace.t_s[pts.next_a_tick] + 0.5)
    t_max = min(t_max, run.trace.t_s[-1])
    fig = new_figure(figsize=(10.0, 5.0), dpi=DPI)
    ax = fig.subplots()
    line_c, dot_c = _styles([run])[0]
    _pnorm_axes(ax, run, config, line_c, dot_c, t_max=t_max, legend=False)
    if pts is not None:
        _mark_cycle(ax, pts, {"A": (16, -14), "B": (-16, 12), "C": (14, 20), "D": (30, 10)}, 11)
        if pts.next_a_tick is not None:
            k = pts.next_a_tick
            ax.plot([run.trace.t_s[k]], [run.trace.pnorm[k]], "o", ms=7, mfc="none", mec="black", mew=1.5)
            ax.annotate("A", (run.trace.t_s[k], run.trace.pnorm[k]), xytext=(16, -14),
                        textcoords="offset points", fontsize=11, fontweight="bold", ha="center",
                        va="center", bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="black", lw=0.8),
                        arrowprops=dict(arrowstyle="-", color="black", lw=0.8))
        note = (f"SR cycle {pts.cycle + 1}: A (t={pts.a_t:.2f} s, {pts.a_v:.4f}) -> B ({pts.b_v:.4f}, "
                f"new setpoint) -> C (rollback, t={pts.c_t:.2f} s, {pts.c_v:.4f}) -> D (SC max, "
                f"t={pts.d_t:.2f} s, {pts.d_v:.4f}) -> A")
        ax.text(0.01, 0.97, note, transform=ax.transAxes, fontsize=8, va="top",
                bbox=dict(fc="white", ec="none", alpha=0.85))
    if ax.get_yscale() == "log":
        ax.legend(fontsize=8, loc="lower right", ncol=3, framealpha=0.9)
    else:
        ax.legend(fontsize=8, loc="upper right", bbox_to_anchor=(1.0, 0.9), ncol=3, framealpha=0.9)
    ax.set_xlabel("time (s)")
    ax.set_title(f"{run.name}, first {t_max:.1f} s: {_caption(config, seed, attack)}", fontsize=11)
    fixed_layout(fig, left=0.9, bottom=0.62, top=0.4)
    save(fig, path)
    return path


def paper_figures(out_dir, governors: list[str], seed: int, config: SRMavConfig | None = None,
                  policy: str | None = None, attack: str | None = None) -> list[str]:
    """Fly one recorded mission per governor and write the paper's figures into ``out_dir``.

    :param governors: governor names (``baseline``, ``analytic``, ``rl``, ...); the first one's
        mission gets the A, B, C, D marks and the zoomed cycle figure
    :param policy: the ``rl`` governor's policy (the shipped one when None)
    :returns: the paths of the PNGs written
    """
    if not governors:
        raise ValueError("paper_figures needs at least one governor")
    config = config or SRMavConfig()
    runs = record_runs(list(governors), seed, config, policy, attack)
    return write_figures(out_dir, runs, config, seed, attack)


def write_figures(out_dir, runs: list[Run], config: SRMavConfig, seed: int, attack: str | None = None,
                  parallel: bool = True) -> list[str]:
    """Write the figures of :data:`FIGURES` for recorded runs (from missions or from a flight log,
    ``sr-mav report --out``) into ``out_dir``; the first run gets the zoomed cycle figure.

    With ``parallel`` (and fork and a second CPU available) a forked child draws two of the four:
    matplotlib renders on one core, and the figures are most of what ``report --out`` costs.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (plot_trajectory_3d, runs, FIGURES[0]),
        (plot_xyz_time, runs, FIGURES[1]),
        (plot_pnorm_time, runs, FIGURES[2]),
        (plot_pnorm_cycle, runs[0], FIGURES[3]),
    ]

    def draw(selected) -> None:
        for plot, data, name in selected:
            plot(data, out / name, config, seed, attack)

    child = None
    if parallel and can_fork_helpers():
        child = multiprocessing.get_context("fork").Process(target=draw, args=([jobs[0], jobs[3]],))
        child.start()
        draw([jobs[1], jobs[2]])
        child.join()
        if child.exitcode != 0:
            draw([jobs[0], jobs[3]])  # the child failed (its error is on stderr): draw them here, where it raises
    else:
        draw(jobs)
    return [str(out / name) for _, _, name in jobs]
