"""Figures for the README: ``python docs/make_figures.py`` writes ``docs/figures/mission.png``.

Flies the paper's mission in one process (``sr_mav.sr.mission.run_mission``, seed 0, default configuration)
with the baseline and the analytic governor. Left: 3D trajectories in the paper's frame (x north, y east,
altitude up = -z NED), setpoints as dots. Right: ``||x - x_sp||_P^2`` on ground truth over the first 12 s
of the baseline mission, with rho_s and rho_m and the MC windows shaded. The helpers live in
``sr_mav.logs.plot_traces``; ``sr_mav.logs.plots`` draws the paper's figures (``paper_figures``).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sr_mav.config import SRMavConfig  # noqa: E402
from sr_mav.logs.plot_traces import line_distance, mc_windows, pnorm_with_b_points, setpoints_paper  # noqa: E402
from sr_mav.sr.mission import run_mission  # noqa: E402
from sr_mav.vehicle.frames import ned_to_paper  # noqa: E402

OUT = Path(__file__).resolve().parent / "figures" / "mission.png"
SEED = 0
WINDOW_S = 12.0


def main() -> Path:
    config = SRMavConfig()
    dt, sr = config.control.dt_control_s, config.sr
    runs = {name: run_mission(name, SEED, config, record=True) for name in ("baseline", "analytic")}

    fig = plt.figure(figsize=(10.0, 4.6), dpi=100)
    grid = fig.add_gridspec(1, 2, width_ratios=[1.0, 1.2])
    ax3 = fig.add_subplot(grid[0, 0], projection="3d")
    styles = {"baseline": ("tab:blue", "-", 2.2, "tab:red", 14), "analytic": ("tab:green", "--", 1.0, "tab:orange", 4)}
    for name, (summary, trace) in runs.items():
        line_c, ls, lw, dot_c, dot_s = styles[name]
        pos = ned_to_paper(np.array(trace.state)[:, :3])
        ax3.plot(pos[:, 0], pos[:, 1], pos[:, 2], color=line_c, ls=ls, lw=lw,
                 label=f"{name}: {summary.mission_time_s:.1f} s, {summary.cycles} cycles")
        sp = setpoints_paper(trace)
        ax3.scatter(sp[:, 0], sp[:, 1], sp[:, 2], color=dot_c, s=dot_s, depthshade=False,
                    label=f"{name} setpoints ({len(sp)})")
        print(f"{name}: largest distance from the start-goal line {1000 * line_distance(pos).max():.1f} mm")
    ax3.set_xlabel("x north (m)")
    ax3.set_ylabel("y east (m)")
    ax3.set_zlabel("altitude (m)", labelpad=2)
    ax3.set_box_aspect(None, zoom=0.9)
    ax3.set_title(f"(1,1,1) -> (5,5,5), seed {SEED}, noise {config.noise.sigma:g} m", fontsize=10)
    ax3.legend(fontsize=7, loc="upper left", framealpha=0.9)
    ax3.view_init(elev=20, azim=-60)

    summary, trace = runs["baseline"]
    t, v, t_b, b = pnorm_with_b_points(trace, dt)
    ax = fig.add_subplot(grid[0, 1])
    for i, (start, end) in enumerate(w for w in mc_windows(trace, dt) if w[0] < WINDOW_S):
        ax.axvspan(start, end, color="tab:orange", alpha=0.35, lw=0, label="MC window" if i == 0 else None)
    sel = t <= WINDOW_S
    ax.plot(t[sel], v[sel], color="tab:blue", lw=1.2, label=r"$\|x - x_{sp}\|_P^2$ (ground truth)")
    ax.plot(t_b[t_b <= WINDOW_S], b[t_b <= WINDOW_S], "o", color="tab:red", ms=4, label="B points (right after CP)")
    ax.axhline(sr.rho_m, color="red", ls="--", lw=1, label=rf"$\rho_m$ = {sr.rho_m:g}")
    ax.axhline(sr.rho_s, color="red", ls=":", lw=1, label=rf"$\rho_s$ = {sr.rho_s:g}")
    ax.set_xlim(0, WINDOW_S)
    ax.set_ylim(0, 1.4 * sr.rho_m)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(r"$\|x - x_{sp}\|_P^2$")
    ax.set_title(f"baseline, first {WINDOW_S:g} s", fontsize=10)
    ax.legend(fontsize=7, loc="upper center", ncol=3, framealpha=0.9)
    ax.grid(alpha=0.3)

    fig.tight_layout(w_pad=4.0)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=100)
    plt.close(fig)
    for name, (s, _) in runs.items():
        print(f"{name}: {s.mission_time_s:.2f} s, {s.cycles} cycles, B mean {s.b_point_mean:.5f}, "
              f"max in MC {s.max_pnorm_mc:.5f}")
    print(f"wrote {OUT} ({OUT.stat().st_size // 1024} KB)")
    return OUT


if __name__ == "__main__":
    main()
