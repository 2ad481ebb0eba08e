"""Figures for the README: ``python docs/make_figures.py`` writes ``docs/figures/mission.png`` and
``docs/figures/sr_cycle.png``.

Both come from one mission flown in this process (``sr_mav.sr.mission.run_mission``, the baseline
governor, seed 0, the default configuration: (1,1,1) -> (5,5,5) m, no attack).

``mission.png``. Left: the 3D path in the paper's frame (x north, y east, altitude up = -z NED) with the
setpoint chosen at every checkpoint (CP) as a dot. Right: ``||x - x_sp||_P^2`` on ground truth over the
first 12 s, with rho_s and rho_m, the B points and the MC windows shaded.

``sr_cycle.png``. Left: the SR cycle as a timeline (not to scale). Middle: the ellipsoids E(rho_s) and
E(rho_m) around the setpoint and the state's path through SR cycle 2 of that mission, projected on two
coordinates: the position error and the velocity error along the start-goal line. The ellipses are the
ellipsoids' shadows (every state of E(r) projects inside E(r)'s shadow). Right: the same with E(1), the
safe set, to scale.

The trace helpers live in ``sr_mav.logs.plot_traces``; ``sr_mav.logs.plots`` draws the figures of
``sr-mav report --out`` and ``sr-mav eval --plots``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.logs.plot_pnorm import place_callouts
from sr_mav.logs.plot_style import PNORM, RHO_M, RHO_S, new_figure
from sr_mav.logs.plot_traces import (
    MARKED_CYCLE,
    line_distance,
    mc_windows,
    pnorm_with_b_points,
    setpoints_paper,
    sr_cycle_points,
)
from sr_mav.sr.mission import run_mission
from sr_mav.vehicle.frames import ned_to_paper

FIGURES = Path(__file__).resolve().parent / "figures"
SEED = 0
WINDOW_S = 12.0
MC_COLOUR, SC_COLOUR, RB_COLOUR = "tab:orange", "tab:blue", "tab:red"


def mission_figure(summary, trace, config: SRMavConfig):
    dt, sr = config.control.dt_control_s, config.sr
    fig = new_figure(figsize=(10.0, 4.4), dpi=100)
    ax3 = fig.add_axes([0.0, 0.06, 0.42, 0.84], projection="3d")
    pos = ned_to_paper(np.array(trace.state)[:, :3])
    sp = setpoints_paper(trace)
    ax3.plot(pos[:, 0], pos[:, 1], pos[:, 2], color="tab:blue", lw=2.0, label="path")
    ax3.scatter(sp[:, 0], sp[:, 1], sp[:, 2], color="tab:red", s=12, depthshade=False,
                label=f"setpoints: the first, then one per CP ({len(sp)})")
    ax3.set_xlabel("x north (m)")
    ax3.set_ylabel("y east (m)")
    ax3.set_zlabel("altitude (m)", labelpad=2)
    ax3.set_box_aspect(None, zoom=0.85)
    ax3.view_init(elev=20, azim=-60)
    ax3.legend(fontsize=8, loc="upper left", framealpha=0.9)
    ax3.set_title(f"baseline, seed {SEED}: {summary.mission_time_s:.1f} s, {summary.cycles} SR cycles",
                  fontsize=10)
    print(f"largest distance from the start-goal line {1000 * line_distance(pos).max():.1f} mm")

    t, v, t_b, b = pnorm_with_b_points(trace, dt)
    ax = fig.add_axes([0.52, 0.12, 0.36, 0.78])
    for i, (start, end) in enumerate(w for w in mc_windows(trace, dt) if w[0] < WINDOW_S):
        ax.axvspan(start, end, color=MC_COLOUR, alpha=0.35, lw=0, label="MC window" if i == 0 else None)
    sel = t <= WINDOW_S
    ax.plot(t[sel], v[sel], color="tab:blue", lw=1.2, label=f"{PNORM} (ground truth)")
    ax.plot(t_b[t_b <= WINDOW_S], b[t_b <= WINDOW_S], "o", color="tab:red", ms=4, label="B points (right after CP)")
    for level, ls, text in ((sr.rho_m, "--", f"{RHO_M} = {sr.rho_m:g}"), (sr.rho_s, ":", f"{RHO_S} = {sr.rho_s:g}")):
        ax.axhline(level, color="red", ls=ls, lw=1)
        ax.annotate(text, (1.0, level), xycoords=ax.get_yaxis_transform(), xytext=(4, 0),
                    textcoords="offset points", va="center", fontsize=8, color="red")
    ax.set_xlim(0, WINDOW_S)
    ax.set_ylim(0, 1.45 * sr.rho_m)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(PNORM)
    ax.set_title(f"baseline, first {WINDOW_S:g} s", fontsize=10)
    ax.legend(fontsize=7.5, loc="upper left", ncol=3, framealpha=0.9, borderaxespad=0.3)
    ax.grid(alpha=0.3)
    return fig


def _timeline(ax, sr) -> None:
    """SC -> CP -> MC -> RB -> SC as blocks (not to scale), with T_est, T_MC and T_RB."""
    blocks = [  # (start, width, phase, colour)
        (0.0, 4.2, "SC", SC_COLOUR), (4.2, 1.6, "MC", MC_COLOUR), (5.8, 0.7, "RB", RB_COLOUR),
        (6.5, 1.7, "SC", SC_COLOUR),
    ]
    for x, w, name, colour in blocks:
        ax.add_patch(_rect(x, 0.0, w, 1.0, colour))
        ax.text(x + w / 2, 0.5, name, ha="center", va="center", fontsize=11, fontweight="bold", color="white")
    ax.plot([4.2, 4.2], [-0.2, 1.25], color="black", lw=2)
    ax.text(4.2, 1.32, "CP", ha="center", va="bottom", fontsize=10, fontweight="bold")
    ax.annotate("", (8.6, 0.5), (8.2, 0.5), arrowprops=dict(arrowstyle="-|>", color=SC_COLOUR, lw=2))
    _span(ax, 0.0, 2.4, -0.35, "T_est")
    _span(ax, 2.4, 4.2, -0.35, f"to E({RHO_S})")
    _span(ax, 4.2, 5.8, -0.35, "T_MC")
    _span(ax, 5.8, 6.5, -1.0, "T_RB")
    _span(ax, 6.5, 8.2, -0.35, "T_est ...")
    ax.text(0.0, -1.75, f"T_est = {sr.t_est_s:g} s, T_MC = {sr.t_mc_s * 1000:.0f} ms, "
            f"T_RB = {sr.t_rb_s * 1000:.0f} ms\n"
            f"SC: safety control; the estimate settles (T_est), then enters E({RHO_S})\n"
            "CP: checkpoint; the governor picks the next setpoint\n"
            "MC: mission control; the software may be compromised\n"
            "RB: rollback; the software restored from the CP", fontsize=8, va="top", linespacing=1.4)
    ax.set_xlim(-0.1, 8.7)
    ax.set_ylim(-4.6, 1.8)
    ax.set_axis_off()
    ax.set_title("one SR cycle (not to scale)", fontsize=10)


def _rect(x, y, w, h, colour):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, facecolor=colour, edgecolor="white", lw=1.5)


def _span(ax, x0: float, x1: float, y: float, text: str) -> None:
    ax.annotate("", (x0, y), (x1, y), arrowprops=dict(arrowstyle="<->", color="black", lw=0.9, shrinkA=0,
                                                      shrinkB=0))
    ax.text((x0 + x1) / 2, y - 0.12, text, ha="center", va="top", fontsize=8)


def _shadow(sigma: np.ndarray, r: float, n: int = 200) -> np.ndarray:
    """The boundary of {y: y' sigma^-1 y <= r}: the shadow of E(r) in the two projected coordinates."""
    a = np.linspace(0, 2 * np.pi, n)
    return np.sqrt(r) * (np.linalg.cholesky(sigma) @ np.vstack([np.cos(a), np.sin(a)])).T


def _projection(config: SRMavConfig):
    """(M, shadow covariance M P^-1 M'): position and velocity error along the start-goal line."""
    design = build_design(config)
    along = design.goal_ned - design.start_ned
    along /= np.linalg.norm(along)
    m = np.zeros((2, 12))
    m[0, :3], m[1, 3:6] = along, along
    return m, m @ np.linalg.inv(design.p) @ m.T


def _ellipses(ax, sigma, levels) -> None:
    for r, ls, colour, text in levels:
        y = _shadow(sigma, r)
        ax.plot(y[:, 0], y[:, 1], ls=ls, color=colour, lw=1.3, label=text)


def sr_cycle_figure(trace, config: SRMavConfig):
    dt, sr = config.control.dt_control_s, config.sr
    pts = sr_cycle_points(trace, dt, MARKED_CYCLE)
    m, sigma = _projection(config)
    state, setpoint = np.array(trace.state), np.array(trace.setpoint)
    ticks = np.arange(pts.cp_tick, pts.next_a_tick + 1)
    path = (state[ticks] - setpoint[ticks]) @ m.T
    a = (state[pts.a_tick] - setpoint[pts.a_tick]) @ m.T
    b = (state[pts.a_tick] - setpoint[pts.cp_tick]) @ m.T  # the state at the CP against the new setpoint
    mode = np.array(trace.mode)[ticks]

    fig = new_figure(figsize=(10.0, 4.0), dpi=100)
    _timeline(fig.add_axes([0.01, 0.02, 0.4, 0.88]), sr)

    ax = fig.add_axes([0.5, 0.14, 0.27, 0.76])
    _ellipses(ax, sigma, [(sr.rho_m, "--", "red", f"E({RHO_M})"), (sr.rho_s, ":", "red", f"E({RHO_S})")])
    ax.plot(*np.vstack([a, b]).T, color="0.4", lw=1.0, ls="--", label="CP: the setpoint moves")
    rb = pts.c_tick - pts.cp_tick  # MC from the CP to the rollback, then RB and SC up to the next A
    assert set(mode[:rb]) == {"MC"} and mode[rb] == "RB"
    ax.plot(*path[:rb + 1].T, color=MC_COLOUR, lw=2.2, label="state in MC")
    ax.plot(*path[rb:].T, color=SC_COLOUR, lw=1.6, label="state in RB, SC")
    ax.plot([0], [0], "+", color="black", ms=9, mew=1.5, label="setpoint")
    lim_x, lim_y = 1.2 * np.sqrt(sr.rho_m * sigma[0, 0]), 1.2 * np.sqrt(sr.rho_m * sigma[1, 1])
    ax.set_xlim(-lim_x, lim_x)
    ax.set_ylim(-lim_y, lim_y)
    ax.set_xlabel("position error along the line (m)", fontsize=9)
    ax.set_ylabel("velocity error along it (m/s)", fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(f"cycle {pts.cycle + 1} of a mission", fontsize=10)
    c = path[rb]
    d = path[pts.d_tick - pts.cp_tick]
    place_callouts(ax, [("A", *a), ("B", *b), ("C", *c), ("D", *d)], fontsize=8, avoid=((0.0, 0.0),))
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7.5, loc="lower left", bbox_to_anchor=(0.8, 0.02), framealpha=0.9)

    big = fig.add_axes([0.835, 0.5, 0.15, 0.38])
    _ellipses(big, sigma, [(1.0, "-", "black", "E(1)"), (sr.rho_m, "--", "red", f"E({RHO_M})")])
    lim = 1.1 * np.sqrt(sigma.diagonal().max())
    big.set_xlim(-lim, lim)
    big.set_ylim(-lim, lim)
    big.set_aspect("equal")
    big.tick_params(labelsize=7)
    big.text(0.0, -0.45 * lim, "E(1)", ha="center", fontsize=8)
    big.set_title("with E(1), the safe set,\nto scale", fontsize=9)
    return fig


def main() -> list[Path]:
    config = SRMavConfig()
    summary, trace = run_mission("baseline", SEED, config, record=True)
    FIGURES.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fig in (("mission.png", mission_figure(summary, trace, config)),
                      ("sr_cycle.png", sr_cycle_figure(trace, config))):
        path = FIGURES / name
        fig.savefig(path, dpi=100)
        written.append(path)
        print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
    print(f"baseline: {summary.mission_time_s:.2f} s, {summary.cycles} cycles, B mean {summary.b_point_mean:.5f}, "
          f"max in MC {summary.max_pnorm_mc:.5f}")
    return written


if __name__ == "__main__":
    main()
