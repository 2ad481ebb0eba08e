"""A campaign's figures: real PNGs, the T_MC figure only for a T_MC grid, and what they draw is the rows."""

from __future__ import annotations

import copy
import subprocess
import sys

import numpy as np
import pytest

from sr_mav.backends import Backend
from sr_mav.campaign.plots import (
    MAX_PNORM,
    MISSION_TIMES,
    VIOLATION_RATE,
    max_pnorm_figure,
    mission_time_figure,
    plot_campaign,
    violation_rate_figure,
)
from sr_mav.campaign.report import cell_rows
from sr_mav.campaign.run import run_campaign
from sr_mav.campaign.spec import CampaignSpec
from sr_mav.logs.plots import RHO_M

SHORT = {"mission": {"start": [1.0, 1.0, 1.0], "goal": [1.3, 1.3, 1.3], "max_time_s": 30.0}}
PNG = b"\x89PNG\r\n\x1a\n"


def make_spec(grid: dict | None = None) -> CampaignSpec:
    doc = {"campaign": {"governors": ["baseline"], "attacks": ["none", "hijack"], "seeds": "0-1"}, "config": SHORT}
    return CampaignSpec.from_dict(doc | ({"grid": grid} if grid else {}))


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """(spec, results, rows) of 2 attacks x 2 T_MC x 2 seeds."""
    spec = make_spec({"sr": {"t_mc_s": [0.2, 0.3]}})
    results = run_campaign(spec, tmp_path_factory.mktemp("runs"), Backend(workers=2), progress=False)
    return spec, results, cell_rows(spec, results)


def check_png(path: str) -> None:
    from matplotlib.image import imread

    with open(path, "rb") as fh:
        assert fh.read(8) == PNG
    image = imread(path)
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    assert image.shape[0] >= 200 and image.shape[1] >= 1000  # 10 in wide at 100 dpi
    assert image[..., :3].std() > 0.01  # something is drawn on the white


def test_the_figures_are_real_pngs(campaign, tmp_path):
    spec, results, rows = campaign
    paths = plot_campaign(spec, results, rows, tmp_path / "figs")
    assert [p.rsplit("/", 1)[-1] for p in paths] == [MISSION_TIMES, VIOLATION_RATE, MAX_PNORM]
    for path in paths:
        check_png(path)


def test_without_a_t_mc_grid_there_is_no_t_mc_figure(tmp_path):
    spec = make_spec()
    results = run_campaign(spec, tmp_path / "runs", Backend(workers=2), progress=False)
    paths = plot_campaign(spec, results, cell_rows(spec, results), tmp_path / "figs")
    assert [p.rsplit("/", 1)[-1] for p in paths] == [MISSION_TIMES, MAX_PNORM]
    assert not (tmp_path / "figs" / VIOLATION_RATE).exists()
    for path in paths:
        check_png(path)


def test_the_violation_rate_is_one_line_per_group_with_its_interval(campaign):
    _, _, rows = campaign
    ax = violation_rate_figure(rows).axes[0]
    bars = ax.containers
    assert len(bars) == 2  # none, hijack: one line each over T_MC
    assert [c.get_label() for c in bars] == [f"none (had a window above {RHO_M})", "hijack (left E(1))"]
    assert ax.get_ylabel() == "share of violating missions"  # the criterion is on each line's label
    for container, attack in zip(bars, ["none", "hijack"]):
        mine = [r for r in rows if r["cell"]["attack"] == attack]
        line, _, (segments,) = container.lines
        assert list(line.get_ydata()) == [r["violation_rate"] for r in mine]
        ends = [s[:, 1] for s in segments.get_segments()]  # each bar from the lower bound to the upper
        assert np.allclose(ends, [r["violation_rate_ci"] for r in mine])
        assert np.allclose(line.get_xdata(), [0.2, 0.3], atol=0.01)  # side by side, near their T_MC
    hijack = [r for r in rows if r["cell"]["attack"] == "hijack"]
    assert [r["violation_rate"] for r in hijack] == [0.0, 0.0]  # under attack the criterion is E(1): never left
    assert [r["missions_above_rho_m"] for r in hijack] == [2, 2]  # the attack's expected effect, not drawn
    assert ax.get_ylim()[0] <= 0.0 and ax.get_ylim()[1] >= 1.0


def test_missions_short_of_the_goal_are_left_out_and_counted(campaign):
    spec, results, rows = campaign
    ax = mission_time_figure(rows, results).axes[0]
    assert len(ax.patches) == len(rows) == 4  # one box per cell
    cut = copy.deepcopy(results)
    first = spec.cells()[0].key
    for r in cut:
        if r["cell"] == first:
            r["reached_goal"] = False
    ax = mission_time_figure(cell_rows(spec, cut), cut).axes[0]
    assert len(ax.patches) == 3  # the first cell has no box
    labels = [t.get_text() for t in ax.get_yticklabels()]
    assert len(labels) == 4 and labels[0].endswith("(2 of 2 not at goal)")
    assert "2 of 8 missions not at goal" in ax.get_title()


def test_max_pnorm_has_a_box_per_cell_and_the_two_levels(campaign):
    spec, results, rows = campaign
    rho_m = [spec.cell_config(c).sr.rho_m for c in spec.cells()]
    ax = max_pnorm_figure(rows, results, rho_m).axes[0]
    assert len(ax.patches) == 4 and ax.get_xscale() == "log"
    levels = {line.get_xdata()[0] for line in ax.lines if len(set(line.get_xdata())) == 1
              and tuple(line.get_ydata()) == (0, 1)}  # axvline: a vertical across the axes
    assert levels == {rho_m[0], 1.0}
    ax = max_pnorm_figure(rows, results, [0.01, 0.02, 0.01, 0.02]).axes[0]  # rho_m per cell: one mark per row
    assert len(ax.collections[0].get_segments()) == 4


def test_importing_the_figures_imports_no_matplotlib():
    code = ("import sys, sr_mav.campaign.plots, sr_mav.campaign.report; "
            "print(any(m.startswith('matplotlib') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
