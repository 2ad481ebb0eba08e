"""What every figure of :mod:`sr_mav.logs` shares: the figure itself (matplotlib imported at the first one),
the PNG settings, fixed margins, the labels of the safety levels, each governor's colours and the captions.

:mod:`sr_mav.logs.plots` (trajectory, position, the files of ``report --out``) and
:mod:`sr_mav.logs.plot_pnorm` (the ``||x - x_sp||_P^2`` figures) draw with these; the campaign's and the
companion report's figures use them through :mod:`sr_mav.logs.plots`.
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path

from sr_mav.config import SRMavConfig

DPI = 100

#: Labels in plain Unicode, not mathtext: parsing ``$...$`` costs more than drawing the lines.
PNORM = "‖x − xₛₚ‖²ₚ"
RHO_M, RHO_S = "ρₘ", "ρₛ"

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


def new_figure(**kwargs):
    """A matplotlib ``Figure`` (Agg when saved), imported at the first figure: the trace helpers
    (:mod:`sr_mav.logs.plot_traces`) and the file names need none of matplotlib, and ``report --out``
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


def fixed_layout(fig, left: float, bottom: float, top: float, right: float = 0.15, hspace: float = 0.2,
                 wspace: float | None = None) -> None:
    """Margins in inches (as ``tight_layout`` finds them for these figures, plus a little), so a panel
    count or a figure height keeps the text where it fits; ``tight_layout`` would cost a third of a
    figure's time (it lays the text out once more)."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h, hspace=hspace,
                        wspace=wspace)


def can_fork_helpers() -> bool:
    """A forked helper process can draw beside this one: fork exists and there is a second CPU."""
    return (os.cpu_count() or 1) > 1 and "fork" in multiprocessing.get_all_start_methods()


@dataclass
class Run:
    """One recorded mission."""

    name: str
    summary: object
    trace: object


def styles(runs: list[Run]) -> list[tuple[str, str]]:
    """(line colour, setpoint colour) of each run, by governor name."""
    fallback = iter(_FALLBACK * (len(runs) + 1))
    return [_STYLES.get(r.name) or next(fallback) for r in runs]


def _outcome(summary) -> str:
    if summary.terminated:
        return "terminated"
    return "" if summary.reached_goal else "goal not reached"


def legend_name(run: Run) -> str:
    """``NAME: T s, N cycles`` and the outcome when the mission did not reach the goal."""
    s = run.summary
    extra = _outcome(s)
    return f"{run.name}: {s.mission_time_s:.1f} s, {s.cycles} cycles" + (f" ({extra})" if extra else "")


def point(p) -> str:
    return "(" + ",".join(f"{float(v):g}" for v in p) + ")"


def caption(config: SRMavConfig, seed: int, attack: str | None) -> str:
    """The mission, seed, noise and attack, for a figure's title."""
    m = config.mission
    text = f"{point(m.start)} -> {point(m.goal)}, seed {seed}, noise sigma {config.noise.sigma:g} m"
    if attack and attack != "none":
        text += f", attack {attack}"
    return text
