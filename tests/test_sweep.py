"""Training sweeps: a spec's runs, each trained in its own folder and sent back packed, the best picked by the
documented rule on missions it never trained on; a bad spec is one line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sr_mav.backends import Backend
from sr_mav.config import SRMavConfig
from sr_mav.errors import UsageError
from sr_mav.rl.policy import RLGovernor
from sr_mav.rl.sweep import SweepSpec, format_sweep, pick_best, qualifies, run_sweep
from sr_mav.rl.train import TrainOptions

SHORT = {"mission": {"start": [1.0, 1.0, 1.0], "goal": [1.3, 1.3, 1.3], "max_time_s": 30.0}}
TINY = {"decisions": 30, "learning_starts": 10, "batch_size": 16, "eval_every": 30, "eval_episodes": 1,
        "checkpoint_every": 30}


def spec(**doc) -> SweepSpec:
    base = {"sweep": {"seeds": [0, 1], "select_seeds": "0-1"}, "options": TINY, "config": SHORT}
    return SweepSpec.from_dict(base | doc, TrainOptions(), SRMavConfig())


def selection(reached=2, missions=2, violations=0, left=0, time=10.0) -> dict:
    return {"reached": reached, "missions": missions, "safety_violations": violations, "left_safe_set": left,
            "mission_time_mean_s": time}


def test_the_runs_are_the_grid_times_the_seeds():
    s = spec(grid={"learning_rate": [3e-4, 1e-3], "gamma": [0.9]})
    assert [r.id for r in s.runs] == ["run-00", "run-01", "run-02", "run-03"]
    assert [(dict(r.overrides)["learning_rate"], r.seed) for r in s.runs] == [(3e-4, 0), (3e-4, 1), (1e-3, 0),
                                                                            (1e-3, 1)]
    options = s.options_of(s.runs[3], "x")
    assert (options.learning_rate, options.gamma, options.seed, options.decisions) == (1e-3, 0.9, 1, 30)
    assert s.config.mission.max_time_s == 30.0


def test_the_best_run_is_the_fastest_that_qualifies_and_ties_go_to_the_earlier():
    runs = [{"id": "a", "selection": selection(time=9.0, violations=1)},   # fastest, but a window above rho_m
            {"id": "b", "selection": selection(time=11.0)},
            {"id": "c", "selection": selection(time=10.0, reached=1)},      # did not reach every time
            {"id": "d", "selection": selection(time=10.5)},
            {"id": "e", "selection": selection(time=10.5)},
            {"id": "f", "selection": selection(time=8.0, left=1)}]          # left E(1)
    assert [qualifies(r["selection"]) for r in runs] == [False, True, False, True, True, False]
    assert pick_best(runs)["id"] == "d"
    assert pick_best(runs[:1]) is None


@pytest.mark.parametrize("doc, text", [
    ({"grid": {"learning_rate": []}}, "non-empty list"),
    ({"grid": {"out_dir": ["x"]}}, "cannot set ['out_dir']"),
    ({"options": {"seed": 3}}, "cannot set ['seed']"),
    ({"options": {"decisions": 0}}, "decisions must be a whole number >= 1"),
    ({"grid": {"learning_rate": [1e-3, -1.0]}}, "run-02: learning_rate must be a finite number > 0"),
    ({"grid": {"gamma": [float("nan")]}}, "gamma must be a finite number"),
    ({"options": {"batch_size": "big"}}, "batch_size must be a whole number"),
    ({"options": {"attack": "gremlin"}}, "unknown attack 'gremlin'"),
    ({"sweep": {"seeds": "4-1"}}, "empty range"),
    ({"sweep": {"seeds": [0], "colour": 1}}, "unknown [sweep] key"),
    ({"tune": {}}, "unknown table"),
    ({"config": {"sr": {"nope": 1}}}, "[config]"),
])
def test_a_bad_sweep_spec_is_one_line(doc, text):
    with pytest.raises(UsageError, match=text.replace("[", r"\[").replace("]", r"\]")):
        spec(**doc)


def test_a_sweep_trains_each_run_in_its_own_folder_and_picks_the_best(tmp_path):
    s = spec()
    report = run_sweep(s, tmp_path / "sw", Backend(workers=2), progress=False)
    assert [r["id"] for r in report["runs"]] == ["run-00", "run-01"]
    for run in report["runs"]:
        folder = tmp_path / "sw" / run["id"]
        for name in ("model.zip", "policy.npz", "progress.csv", "report.json", "monitor/0.monitor.csv"):
            assert (folder / name).exists(), (run["id"], name)
        assert json.loads((folder / "report.json").read_text())["options"]["seed"] == run["seed"]
        assert run["selection"]["missions"] == 2 and run["train"]["options"]["decisions"] == 30
    assert json.loads((tmp_path / "sw" / "sweep.json").read_text()) == report
    best = pick_best(report["runs"])
    assert report["best"] == (best and best["id"])
    if best:
        RLGovernor(tmp_path / "sw" / "best_policy.npz")  # the copy loads as a governor
    table = format_sweep(report).splitlines()
    assert "run-01" in table[2] and "MC windows above rho_m" in table[0] and "missions left E(1)" in table[0]
    with pytest.raises(UsageError, match="exists"):
        run_sweep(s, tmp_path / "sw", Backend(workers=1), progress=False)


def test_the_sweep_command_refuses_in_one_line(tmp_path):
    def sr_mav(*args):
        return subprocess.run([sys.executable, "-m", "sr_mav.cli", "train", *args], capture_output=True, text=True,
                              timeout=120)

    path = tmp_path / "s.toml"
    path.write_text('[grid]\nlearning_rate = ["fast"]\n')
    for args, text in [((f"--sweep={path}",), "learning_rate must be a finite number"),
                       (("--sweep", str(tmp_path / "none.toml")), "does not exist"),
                       (("--workers", "2"), "go with --sweep"),
                       ((f"--sweep={path}", "--resume", "x.zip"), "--resume continues one training")]:
        done = sr_mav(*args, "--out", str(tmp_path / "o"))
        assert done.returncode == 2 and text in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not (tmp_path / "o").exists()


def test_the_example_sweep_is_valid():
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "docs" / "examples" / "sweep.toml"
    s = SweepSpec.load(example, TrainOptions(), SRMavConfig())
    assert len(s.runs) == 4 and s.options.decisions == 1000 and len(s.select_seeds) == 10
