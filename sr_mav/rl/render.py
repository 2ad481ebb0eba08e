"""What ``SRMavEnv.render`` shows: the mission so far, as an image or as a line of text.

One record per decision (the true position, the setpoint, the SR cycle, the autopilot clock), so a
rendered episode costs nothing until ``render()`` is called. The image is drawn with matplotlib's Agg
canvas on a figure of its own (no pyplot state: many envs render side by side in one process); the two
panels are the top view (north-east, the path on ground truth and the setpoints) and the altitude over
time, in the mission's coordinates (the paper's x, y, and z up).
"""

from __future__ import annotations

import numpy as np

from sr_mav.vehicle.frames import ned_to_paper

RENDER_MODES = ("rgb_array", "ansi", "human")
"""``SRMavEnv``'s render modes (``gymnasium.Env.metadata``)."""
IMAGE_SIZE_PX = (480, 320)
"""Width and height of an ``rgb_array`` frame."""


class MissionRenderer:
    """The decisions of one episode and their drawing."""

    def __init__(self, design, attack: str):
        self.dt_s = design.ticks.dt_control_s
        self.start = ned_to_paper(design.start_ned)
        self.goal = ned_to_paper(design.goal_ned)
        self.attack = attack
        self.t_s: list[float] = []
        self.truth: list[np.ndarray] = []
        self.setpoint: list[np.ndarray] = []
        self.alpha: list[float | None] = []
        self.status = "decision"
        self.cycle = 0
        self.shown = 0
        """Records printed so far (``human``: each once)."""
        self._figure = None

    def record(self, loop, alpha: float | None, status: str) -> None:
        """The state when a decision is asked for (or the episode ends)."""
        self.t_s.append(loop.fc.tick * self.dt_s)
        self.truth.append(ned_to_paper(loop.fc.truth[:3]))
        self.setpoint.append(ned_to_paper(loop.sup.setpoint[:3]))
        self.alpha.append(alpha)
        self.status = status
        self.cycle = len(self.t_s) - 1

    def line(self) -> str:
        """The last record as one line: cycle, time, true position, setpoint, the step taken."""
        x, sp, a = self.truth[-1], self.setpoint[-1], self.alpha[-1]
        step = "" if a is None else f"  alpha {a:.4f}"
        end = "" if self.status == "decision" else f"  [{self.status}]"
        return (f"cycle {self.cycle:3d}  t {self.t_s[-1]:7.2f} s  position ({x[0]:.2f}, {x[1]:.2f}, {x[2]:.2f}) m  "
                f"setpoint ({sp[0]:.2f}, {sp[1]:.2f}, {sp[2]:.2f}) m{step}  attack {self.attack}{end}")

    def image(self) -> np.ndarray:
        """The mission so far as an RGB array of :data:`IMAGE_SIZE_PX`, dtype uint8."""
        fig = self._canvas()
        top, alt = fig.axes
        for ax in (top, alt):
            ax.clear()
        truth, sp, t = np.array(self.truth), np.array(self.setpoint), np.array(self.t_s)
        top.plot(truth[:, 0], truth[:, 1], color="tab:blue", lw=1.2, label="truth, at each decision")
        top.plot(sp[:, 0], sp[:, 1], "o", color="tab:orange", ms=2.5, label="setpoints")
        top.plot(*self.start[:2], "ks", ms=4)
        top.plot(*self.goal[:2], "k*", ms=7)
        top.set(xlabel="x (m)", ylabel="y (m)", aspect="equal")
        top.legend(loc="upper left", fontsize=6, frameon=False)
        alt.plot(t, truth[:, 2], color="tab:blue", lw=1.2)
        alt.step(t, sp[:, 2], where="post", color="tab:orange", lw=0.8)
        alt.axhline(self.goal[2], color="k", lw=0.5, ls=":")
        alt.set(xlabel="t (s)", ylabel="z (m)")
        fig.suptitle(f"cycle {self.cycle}, t {self.t_s[-1]:.1f} s, attack {self.attack}", fontsize=8)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def _canvas(self):
        if self._figure is None:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            dpi = 80
            self._figure = Figure(figsize=(IMAGE_SIZE_PX[0] / dpi, IMAGE_SIZE_PX[1] / dpi), dpi=dpi)
            FigureCanvasAgg(self._figure)
            self._figure.subplots(1, 2)
            self._figure.subplots_adjust(left=0.1, right=0.98, bottom=0.15, top=0.88, wspace=0.35)
            for ax in self._figure.axes:
                ax.tick_params(labelsize=6)
        return self._figure

    def close(self) -> None:
        self._figure = None
