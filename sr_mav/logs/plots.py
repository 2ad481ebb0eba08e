"""The paper's figures, drawn from recorded in-process missions (matplotlib, Agg backend).

:func:`paper_figures` flies one mission per governor (``sr_mav.sr.mission.run_mission`` with ``record``)
and writes, into ``out_dir``:

* ``trajectory_3d.png``: the 3D trajectories in the paper's frame with each governor's setpoints;
* ``xyz_time.png``: x, y and altitude over time, one row per axis;
* ``pnorm_time.png``: ``||x - x_sp||_P^2`` on ground truth, per governor the whole mission and three SR
  cycles zoomed, one of them with its A, B, C, D points (:mod:`sr_mav.logs.plot_pnorm`);
* ``pnorm_cycle.png``: the first seconds of the first governor's mission, zoomed on that cycle.

What the figures show of a trace (setpoints, B points, MC windows, the A-B-C-D picker) is read off it in
:mod:`sr_mav.logs.plot_traces`, shared with ``docs/make_figures.py``; what every figure shares (the figure,
margins, labels, colours, captions) is in :mod:`sr_mav.logs.plot_style`; this module draws the trajectory
and position figures and writes the four files.
"""

from __future__ import annotations

import multiprocessing
from pathlib import Path

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.logs.plot_pnorm import plot_pnorm_cycle, plot_pnorm_time
from sr_mav.logs.plot_style import (  # noqa: F401 - re-exported: the campaign's and companion's figures, report_output
    DPI,
    PNORM,
    RHO_M,
    RHO_S,
    Run,
    can_fork_helpers,
    caption,
    fixed_layout,
    import_matplotlib,
    legend_name,
    new_figure,
    point,
    save,
    styles,
)
from sr_mav.logs.plot_traces import line_distance, setpoints_paper
from sr_mav.vehicle.frames import ned_to_paper

FIGURES = ("trajectory_3d.png", "xyz_time.png", "pnorm_time.png", "pnorm_cycle.png")


# --- missions --------------------------------------------------------------------------------------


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


# --- figures ---------------------------------------------------------------------------------------


def plot_trajectory_3d(runs: list[Run], path: Path, config: SRMavConfig, seed: int,
                       attack: str | None = None) -> Path:
    fig = new_figure(figsize=(10.0, 8.0), dpi=DPI)
    ax = fig.add_subplot(projection="3d")
    for i, (run, (line_c, dot_c)) in enumerate(zip(runs, styles(runs))):
        pos = ned_to_paper(np.array(run.trace.state)[:, :3])
        off_mm = 1000 * line_distance(pos, config.mission).max()
        ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color=line_c, ls="-" if i == 0 else "--",
                lw=2.4 if i == 0 else 1.2, label=f"{legend_name(run)}, max {off_mm:.0f} mm off the line")
        sp = setpoints_paper(run.trace)
        ax.scatter(sp[:, 0], sp[:, 1], sp[:, 2], color=dot_c, s=18 if i == 0 else 7, depthshade=False,
                   label=f"{run.name} setpoints ({len(sp)})")
    start, goal = config.mission.start, config.mission.goal
    ax.scatter(*start, marker="s", s=60, color="black", depthshade=False, label=f"start {point(start)}")
    ax.scatter(*goal, marker="*", s=160, color="gold", edgecolor="black", depthshade=False,
               label=f"goal {point(goal)}")
    ax.set_xlabel("x north (m)")
    ax.set_ylabel("y east (m)")
    ax.set_zlabel("altitude (m)")
    ax.view_init(elev=20, azim=-60)
    ax.set_title(f"3D trajectory (paper frame): {caption(config, seed, attack)}", fontsize=11)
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
    for i, (run, (line_c, _)) in enumerate(zip(runs, styles(runs))):
        pos = ned_to_paper(np.array(run.trace.state)[:, :3])
        t = np.array(run.trace.t_s)
        sp = ned_to_paper(np.array(run.trace.setpoint)[:, :3])
        for axis, ax in enumerate(axes):
            ax.plot(t, pos[:, axis], color=line_c, ls="-" if i == 0 else "--", lw=1.8 if i == 0 else 1.3,
                    label=legend_name(run))
            ax.step(np.arange(len(t)) * dt, sp[:, axis], where="post", color=line_c, lw=0.6, alpha=0.5,
                    label=f"{run.name} setpoint")
    for axis, ax in enumerate(axes):
        ax.axhline(goal[axis], color="black", ls=":", lw=0.9, label=f"goal {goal[axis]:g} m")
        ax.set_ylabel(labels[axis])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper left", ncol=2, framealpha=0.9)
    axes[-1].set_xlabel("time (s)")
    axes[-1].set_xlim(left=0.0)
    fig.suptitle(f"Position over time: {caption(config, seed, attack)}", fontsize=11)
    fixed_layout(fig, left=0.6, bottom=0.62, top=0.5, hspace=0.1)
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
