"""The command line as a user meets it: real subprocesses, exit codes, one-line errors."""

import json
import subprocess
import sys

import pytest

DESIGN_KEYS = {"A", "B", "C", "K", "L", "P", "Q", "R", "u_min", "u_max", "rho_s", "rho_m", "T_MC", "T_RB",
               "T_est", "dt_plant", "dt_control", "min_mission_time_s"}
SUMMARY_KEYS = {"governor", "seed", "reached_goal", "mission_time_s", "cycles", "max_pnorm_mc", "max_pnorm",
                "b_point_mean", "safety_violations", "left_safe_set", "terminated", "wall_s", "log"}


def sr_mav(*args):
    return subprocess.run([sys.executable, "-m", "sr_mav.cli", *args], capture_output=True, text=True, timeout=240)


def test_design_json_has_the_contract_keys():
    out = sr_mav("design", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert DESIGN_KEYS <= set(report)
    assert len(report["P"]) == 12 and len(report["K"]) == 4
    assert report["min_mission_time_s"] > 0


def test_mission_json_is_one_object_with_the_summary_keys():
    out = sr_mav("mission", "--governor", "baseline", "--seed", "4", "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert SUMMARY_KEYS <= set(summary)
    assert summary["governor"] == "baseline" and summary["seed"] == 4 and summary["reached_goal"]


def test_mission_table_without_json():
    out = sr_mav("mission", "--governor", "conservative", "--noise", "0")
    assert out.returncode == 0, out.stderr
    assert "mission time" in out.stdout and "reached goal" in out.stdout


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["mission", "--governor", "warp"], "unknown governor 'warp'"),
        (["mission", "--seed", "-1"], "seed must be a non-negative integer"),
        (["mission", "--seed", "abc"], "seed must be a non-negative integer"),
        (["mission", "--noise", "-0.1"], "noise must be a finite sigma >= 0"),
        (["mission", "--noise", "nan"], "noise must be a finite sigma >= 0"),
        (["mission", "--config", "/nonexistent/x.toml"], "cannot read config"),
        (["fly-to-the-moon"], "invalid choice"),
        (["sim", "--clock", "lockstep", "--companion", "none"], "--clock lockstep needs a companion link"),
        (["fly", "--governor", "warp"], "unknown governor 'warp'"),
        (["mission", "--governor", "rl", "--policy", "/nonexistent.npz"], "not found"),
        (["eval", "--seeds", "9-2"], "empty range"),
        (["mission", "--governor", "early-exit"], "needs [sr] sc_exit = \"governed\" (--sc-exit governed)"),
        (["fly", "--governor", "early-exit"], "needs [sr] sc_exit = \"governed\""),
        (["mission", "--sc-exit", "fast"], "invalid choice: 'fast'"),
        (["eval", "--governors", "early-exit@paper", "--seeds", "0"], "flies under governed only"),
        (["mission", "--governor", "baseline", "--policy", "x.npz"], "rl, rl-early-exit"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, fragment):
    out = sr_mav(*args)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[sr]\nrho_s = 0.05\n", "need 0 < rho_s < rho_m < 1"),
        ("[control]\nr_weight = 0\n", "positive definite"),
        ("[control]\ndt_control_s = 0.0015\n", "not a whole number"),
        ("[sr]\nt_mc_s = 'long'\n", "must be a finite number"),
        ("[sr\n", "not valid TOML"),
        ("[warp]\nfactor = 9\n", "unknown setting config.warp"),
        ("[sr]\nsc_exit = 'early'\n", "sr.sc_exit must be \"paper\" or \"governed\""),
        ("[sr]\nstep_margin = 1.5\n", "sr.step_margin must be in [0, 1)"),
        ("[sr]\nmin_step_fraction = 0\n", "sr.min_step_fraction must be in (0, 1]"),
    ],
)
def test_bad_config_is_one_line_exit_2(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = sr_mav("mission", "--config", str(path))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], out.stderr


def test_airframe_that_cannot_hover_is_refused(tmp_path):
    from importlib import resources

    frame = json.loads(resources.files("sr_mav.vehicle.airframes").joinpath("jmavsim.json").read_text())
    frame["mass_kg"] = 2.0  # needs 4.9 N per rotor, the rotors give 4 N
    (tmp_path / "heavy.json").write_text(json.dumps(frame))
    (tmp_path / "c.json").write_text(json.dumps({"airframe": str(tmp_path / "heavy.json")}))
    out = sr_mav("design", "--config", str(tmp_path / "c.json"))
    assert out.returncode == 2 and "cannot hover" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_a_value_that_starts_with_a_minus_reaches_its_own_check():
    """argparse would take `-3-2` for an unknown option ("expected one argument"); the value's own check speaks."""
    from sr_mav.cli import join_signed_values

    assert join_signed_values(["eval", "--seeds", "-3-2", "--json"]) == ["eval", "--seeds=-3-2", "--json"]
    assert join_signed_values(["x", "--origin", "-1,0,0"]) == ["x", "--origin=-1,0,0"]
    assert join_signed_values(["x", "--seeds", "--json"]) == ["x", "--seeds", "--json"]  # a real option stays
    out = sr_mav("eval", "--seeds", "-3-2")
    assert out.returncode == 2 and "--seeds wants A-B or N with non-negative integers, got '-3-2'" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_realtime_warns_of_a_lost_cycle_not_of_a_protected_timer_rollback():
    """A rollback the FC's protected timer took ends the window in the tick the late command would have: the
    flight is the same, the summary counts it, no warning (a busy 2-core machine makes one even at 1x). A
    checkpoint refused as late costs a cycle: a warning, whose advice at 1x is not a lower --speedup."""
    from sr_mav.cli.commands import realtime_warnings

    def result(factor: float, refused: int, protected: int) -> dict:
        return {"timing": {"flight_loop_realtime_factor": factor}, "protected_timer_rollbacks": protected,
                "fc": {"tick_lateness_ms": {"p99": 7.6}, "counters": {"late_checkpoints": refused}}}

    assert realtime_warnings(result(1.0, 0, 1), 1.0) == []
    lost = realtime_warnings(result(1.0, 2, 1), 1.0)
    assert len(lost) == 2 and "2 checkpoint(s) refused" in lost[0] and "1 rollback(s)" in lost[0]
    assert lost[1].startswith("the machine is too busy for real time; --clock lockstep") and "lower" not in lost[1]
    assert realtime_warnings(result(8.0, 0, 0), 10.0)[-1].startswith("a lower --speedup keeps real time")
