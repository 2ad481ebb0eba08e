from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from sr_mav.config import SRMavConfig
from sr_mav.logs.plot_traces import event_ticks, mc_windows, pnorm_with_b_points, sr_cycle_points
from sr_mav.logs.plots import FIGURES, paper_figures
from sr_mav.sr.mission import run_mission

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
DT = SRMavConfig().control.dt_control_s


@pytest.fixture(scope="module")
def trace():
    return run_mission("baseline", 0, record=True)[1]


def test_paper_figures_writes_valid_pngs(tmp_path):
    out = tmp_path / "figs"
    paths = paper_figures(out, ["baseline", "analytic"], 0)
    assert paths == [str(out / name) for name in FIGURES]
    for path in map(Path, paths):
        assert path.is_file()
        assert path.read_bytes()[:8] == PNG_SIGNATURE
        assert 10_000 < path.stat().st_size < 400_000
        image = mpimg.imread(path)
        assert image.ndim == 3 and 900 <= image.shape[1] <= 1100 and image.shape[0] >= 400
        assert image[..., :3].std() > 0.01  # not a blank canvas


def test_cycle_points_follow_the_paper_definitions(trace):
    pts = sr_cycle_points(trace, DT, cycle=1)
    cps, rbs = event_ticks(trace, "checkpoint"), event_ticks(trace, "rollback")
    assert pts.cycle == 1 and pts.cp_tick == cps[1]
    # A: the last sample before the CP (old setpoint, SC), in the same instant as B
    assert pts.a_tick == cps[1] - 1 and trace.mode[pts.a_tick] == "SC" and trace.mode[cps[1]] == "MC"
    assert pts.a_v == trace.pnorm[pts.a_tick]
    assert 0.0 <= pts.b_t - pts.a_t <= DT + 1e-9
    # B: the cycle's B point, above A (the setpoint jumped away from the state)
    assert pts.b_v == trace.b_points[1] and pts.b_v > pts.a_v
    assert pts.b_v < SRMavConfig().sr.rho_m
    # C: the rollback tick of this cycle, which ends its MC window
    assert pts.c_tick == min(k for k in rbs if k > cps[1]) and trace.mode[pts.c_tick] == "RB"
    assert pts.c_v == trace.pnorm[pts.c_tick]
    assert any(abs(end - pts.c_tick * DT) < 1e-9 for _, end in mc_windows(trace, DT))
    # D: the maximum of the following SC, before the next A
    assert pts.next_a_tick == cps[2] - 1
    sc = [k for k in range(pts.c_tick + 1, pts.next_a_tick) if trace.mode[k] == "SC"]
    assert sc and pts.d_tick in sc and trace.mode[pts.d_tick] == "SC"
    assert pts.d_v == max(trace.pnorm[k] for k in sc)
    assert pts.c_t < pts.d_t < trace.t_s[pts.next_a_tick]


def test_cycle_points_lie_on_the_plotted_curve(trace):
    t, v, t_b, b = pnorm_with_b_points(trace, DT)
    pts = sr_cycle_points(trace, DT, cycle=1)
    for _, tp, vp in pts.labelled():
        assert np.any(np.isclose(t, tp) & np.isclose(v, vp))


def test_cycle_points_reject_a_missing_cycle(trace):
    with pytest.raises(ValueError):
        sr_cycle_points(trace, DT, cycle=len(event_ticks(trace, "checkpoint")))
