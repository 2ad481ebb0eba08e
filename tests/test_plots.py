import itertools
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.text import Text

from sr_mav.config import SRMavConfig
from sr_mav.logs.plot_eval import eval_times_figure
from sr_mav.logs.plot_pnorm import (
    CALLOUT_GID,
    place_callouts,
    pnorm_cycle_figure,
    pnorm_time_figure,
    zoomed_cycles,
)
from sr_mav.logs.plot_style import Run, new_figure
from sr_mav.logs.plot_traces import event_ticks, mc_windows, pnorm_with_b_points, sr_cycle_points
from sr_mav.logs.plots import FIGURES, paper_figures
from sr_mav.rl.evaluate import aggregate
from sr_mav.sr.mission import run_mission

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
CONFIG = SRMavConfig()
DT = CONFIG.control.dt_control_s
SHORT = CONFIG.replace(mission={"goal": (2.0, 2.0, 2.0)})
"""A 14-cycle mission: the attacked figures without a 300-s mission."""


@pytest.fixture(scope="module")
def run():
    return Run("baseline", *run_mission("baseline", 0, record=True))


@pytest.fixture(scope="module")
def trace(run):
    return run.trace


@pytest.fixture(scope="module")
def hijacked():
    return Run("baseline", *run_mission("baseline", 0, SHORT, record=True, attack="hijack"))


def drawn(fig):
    """The figure rendered (Agg), and its renderer: text extents are final only then."""
    renderer = FigureCanvasAgg(fig).get_renderer()
    fig.draw(renderer)
    return renderer


def shown_texts(fig, renderer) -> list:
    """Every text drawn: non-empty, visible; tick labels only of ticks inside their axis' view."""
    hidden = set()
    for ax in fig.axes:
        for axis, (lo, hi), at in ((ax.xaxis, sorted(ax.get_xlim()), 0), (ax.yaxis, sorted(ax.get_ylim()), 1)):
            hidden |= {id(t) for t in axis.get_ticklabels(which="both") if not lo <= t.get_position()[at] <= hi}
    return [(t, t.get_window_extent(renderer)) for t in fig.findobj(Text)
            if t.get_visible() and t.get_text().strip() and id(t) not in hidden]


def assert_no_text_overlaps(fig) -> list:
    renderer = drawn(fig)
    texts = shown_texts(fig, renderer)
    clashes = [(a.get_text(), b.get_text()) for (a, ba), (b, bb) in itertools.combinations(texts, 2)
               if ba.overlaps(bb)]
    assert clashes == []
    return texts


def callouts(fig) -> list:
    return [t for ax in fig.axes for t in ax.texts if t.get_gid() == CALLOUT_GID]


def assert_callouts_readable(fig) -> None:
    """Callout boxes apart from each other and inside their axes, each nearer its own point than any other."""
    renderer = drawn(fig)
    found = callouts(fig)
    assert [t.get_text() for t in found] == ["A", "B", "C", "D", "A"]
    boxes = [t.get_bbox_patch().get_window_extent(renderer) for t in found]
    for a, b in itertools.combinations(boxes, 2):
        assert not a.overlaps(b)
    points = [t.axes.transData.transform(t.xy) for t in found]
    for text, box, own in zip(found, boxes, points):
        frame = text.axes.get_window_extent(renderer)
        assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1
        centre = np.array([(box.x0 + box.x1) / 2, (box.y0 + box.y1) / 2])
        others = [p for p in points if not np.allclose(p, own)]
        assert all(np.linalg.norm(centre - own) < np.linalg.norm(centre - p) for p in others)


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


def test_pnorm_time_shows_the_whole_mission_and_three_cycles_zoomed(run):
    fig = pnorm_time_figure([run], CONFIG, 0)
    overview, *zoom = fig.axes
    assert len(zoom) == 3
    assert overview.get_xlim() == (0.0, pytest.approx(run.trace.t_s[-1]))
    # every MC window is a tick on the overview's strip, and each zoomed panel shades its own
    windows = mc_windows(run.trace, DT)
    strip = [c for c in overview.collections if c.get_label() == "MC windows"]
    assert len(strip) == 1 and len(strip[0].get_paths()) == len(windows) == run.summary.cycles
    titles = [ax.get_title(loc="left") for ax in zoom]
    assert titles[0] == "[1] cycle 2: A-D marked" and titles[2] == f"[3] cycle {run.summary.cycles}: last"
    for ax, (_, cycle, t0, t1) in zip(zoom, zoomed_cycles(run, DT)):
        cp = event_ticks(run.trace, "checkpoint")[cycle] * DT
        assert ax.get_xlim() == (t0, t1) and t0 < cp < t1
        shown = sum(end > t0 and start < t1 for start, end in windows)
        assert shown >= 1 and len(ax.patches) == shown  # the MC windows, shaded
    # rho_s and rho_m named at the right of the overview and of the last zoomed panel, nowhere else
    for ax, named in zip(fig.axes, (True, False, False, True)):
        labels = {t.get_text() for t in ax.texts}
        assert ({"ρₘ = 0.01", "ρₛ = 0.0012"} <= labels) is named
    assert_no_text_overlaps(fig)
    assert_callouts_readable(fig)
    assert callouts(fig)[0].axes is zoom[0]


def test_pnorm_time_under_attack_shows_the_edge_of_the_safe_set(hijacked):
    fig = pnorm_time_figure([hijacked], SHORT, 0, "hijack")
    overview, *zoom = fig.axes
    assert overview.get_yscale() == "log" and overview.get_ylim()[1] > 1.0
    assert "edge of E(1)" in {t.get_text() for t in overview.texts}
    # the zoomed cycle with the highest value in MC is the one the trace says
    mc_max = list(hijacked.trace.mc_max)
    worst = int(np.argmax(mc_max))
    if worst not in (1, hijacked.summary.cycles - 1):
        assert zoom[1].get_title(loc="left") == f"[2] cycle {worst + 1}: highest in MC, {mc_max[worst]:.4f}"
    assert_no_text_overlaps(fig)
    assert_callouts_readable(fig)


@pytest.mark.parametrize("attacked", [False, True])
def test_pnorm_cycle_callouts_do_not_overlap(run, hijacked, attacked):
    fig = pnorm_cycle_figure(hijacked, SHORT, 0, "hijack") if attacked else pnorm_cycle_figure(run, CONFIG, 0)
    assert len(fig.axes) == 1
    assert_no_text_overlaps(fig)
    assert_callouts_readable(fig)


def test_callouts_of_points_on_one_spot_stay_apart():
    fig = new_figure(figsize=(4.0, 3.0), dpi=100)
    ax = fig.add_axes([0.15, 0.15, 0.8, 0.8])
    ax.plot([0, 1], [0, 1])
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    points = [(label, 0.5 + 0.001 * i, 0.5) for i, label in enumerate("ABCDE")]
    place_callouts(ax, points, fontsize=11)
    renderer = drawn(fig)
    boxes = [t.get_bbox_patch().get_window_extent(renderer) for t in callouts(fig)]
    assert len(boxes) == 5
    assert not any(a.overlaps(b) for a, b in itertools.combinations(boxes, 2))


@pytest.mark.parametrize("attacked", [False, True])
def test_eval_figure_names_the_criterion_and_its_unit(run, hijacked, attacked):
    mission = hijacked if attacked else run
    runs = [mission.summary.to_dict() | {"label": label} for label in ("baseline", "analytic@governed")]
    result = {"governors": {label: aggregate([r for r in runs if r["label"] == label]) | {"sc_exit": rule}
                            for label, rule in (("baseline", "paper"), ("analytic@governed", "governed"))},
              "attack": "hijack" if attacked else "none", "criterion": "E(1)" if attacked else "rho_m",
              "noise_sigma": 0.005, "seeds": [0, 0], "runs": runs}
    fig = eval_times_figure(result)
    ticks = [t.get_text() for t in fig.axes[0].get_xticklabels()]
    s = mission.summary
    unit = f"{int(s.left_safe_set)} of 1 missions\nleft E(1)" if attacked else \
        f"{s.safety_violations} MC windows\nabove ρₘ"
    assert ticks == [f"baseline\n{unit}", f"analytic@governed\n{unit}"]
    texts = assert_no_text_overlaps(fig)
    frame = fig.bbox
    for _, box in texts:  # nothing cut off at the figure's edges
        assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1


def _make_figures():
    import importlib.util

    path = Path(__file__).parents[1] / "docs" / "make_figures.py"
    spec = importlib.util.spec_from_file_location("make_figures", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_sr_cycle_figure_projects_the_cycle_inside_its_shadows(trace):
    make_figures = _make_figures()
    m, sigma = make_figures._projection(CONFIG)
    pts = sr_cycle_points(trace, DT, 1)
    ticks = np.arange(pts.cp_tick, pts.next_a_tick + 1)
    e = np.array(trace.state)[ticks] - np.array(trace.setpoint)[ticks]
    y = e @ m.T
    # a state's projection is inside the shadow of every E(r) that holds the state
    shadow = np.einsum("ij,jk,ik->i", y, np.linalg.inv(sigma), y)
    assert np.all(shadow <= np.array(trace.pnorm)[ticks] * (1 + 1e-9))
    boundary = make_figures._shadow(sigma, CONFIG.sr.rho_m)
    assert np.allclose(np.einsum("ij,jk,ik->i", boundary, np.linalg.inv(sigma), boundary), CONFIG.sr.rho_m)
    fig = make_figures.sr_cycle_figure(trace, CONFIG)
    assert_no_text_overlaps(fig)
    boxes = [t.get_bbox_patch().get_window_extent(drawn(fig)) for t in callouts(fig)]
    assert len(boxes) == 4 and not any(a.overlaps(b) for a, b in itertools.combinations(boxes, 2))
