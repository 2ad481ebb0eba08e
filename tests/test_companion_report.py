"""``sr-mav report`` on the companion's own log (``sr-mav companion --log``): the governor-only audit on its estimate.

The log comes from a real flight: ``sr-mav sim --no-sr`` (a stock autopilot: the SR commands are answered
UNSUPPORTED) and ``sr-mav companion --log`` over localhost UDP in lockstep, on a short mission. The report,
read from the log alone, must agree with the companion's live summary, and every step the supervisor took
must pass the SC test it was taken on. A real ArduCopter flies the same check when its binary is present.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autopilots import SKIP_ARDUPILOT, arducopter, find_ardupilot  # noqa: E402
from sitl import WORKDIR, free_port, process, run_sr_mav, sr_mav_cmd  # noqa: E402

SHORT_MISSION = """
[mission]
start = [1.0, 1.0, 1.0]
goal = [2.0, 2.0, 2.0]
max_time_s = 120.0
"""


@pytest.fixture(scope="module")
def companion_log(tmp_path_factory) -> tuple[Path, dict]:
    """A companion log of a governor-only flight against our sim as a stock autopilot, and its live summary."""
    folder = tmp_path_factory.mktemp("companion-log")
    config = folder / "short.toml"
    config.write_text(SHORT_MISSION)
    log = folder / "companion.mcap"
    port = free_port()
    with process("sim", "--no-sr", "--seed", "3", "--clock", "lockstep", "--config", str(config),
                 "--companion", f"udpout:127.0.0.1:{port}", "--gcs", "none"):
        out = subprocess.run(sr_mav_cmd("companion", "--connect", f"udpin:127.0.0.1:{port}", "--clock", "lockstep",
                                        "--config", str(config), "--log", str(log), "--json"),
                             capture_output=True, text=True, timeout=180, cwd=WORKDIR)
    assert out.returncode == 0, out.stderr[-2000:]
    return log, json.loads(out.stdout)


def _report(*args: str) -> dict:
    out = run_sr_mav("report", *args, "--json")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert len(out.stdout.strip().splitlines()) == 1  # exactly one JSON object
    return json.loads(out.stdout)


def _check_against_live(report: dict, live: dict) -> None:
    assert report["source"] == "companion" and report["ground_truth"] is False
    assert report["sr_commands"] is False and live["sr_commands"] is False
    for key in ("cycles", "reached_goal", "mission_time_s", "governor"):
        assert report[key] == live[key], key
    assert report["alpha_mean"] == pytest.approx(live["alpha_mean"], rel=1e-6)  # SR_ALPHA travels as float32
    audit = report["audit"]
    assert audit["ground_truth"] is False and audit["mission_start_from"] == "companion report"
    assert audit["cycles"] == live["cycles"] == len(audit["rows"])
    assert audit["steps_from_wire"] == 0  # every governor-only step is on /companion/sr_commands
    assert [r["kind"] for r in audit["rows"]] == ["checkpoint"] + ["step"] * (live["cycles"] - 1)
    for row in audit["rows"]:  # the supervisor steps only when T_est has passed and the SC condition holds
        assert row["t_est_ok"] and row["sc_condition_ok"], row
        assert row["sc_test_pnorm"] <= audit["timing"]["rho_s"]
        assert row["complete"] and row["mc_samples"] >= audit["timing"]["n_mc"] * 3 // 4  # ~all ticks seen
    assert audit["sc_test_failed"] == 0 and audit["no_estimate"] == 0


def test_the_report_of_a_companion_log_agrees_with_the_live_summary(companion_log):
    log, live = companion_log
    report = _report(str(log))
    _check_against_live(report, live)
    assert report["profile"] and report["autopilot_url"].startswith("udpin:")
    assert not report["truncated"] and report["companion_report"]
    assert report["final_error_m"] < 0.2 and not report["left_safe_set"]


def test_the_text_report_says_it_has_no_ground_truth(companion_log):
    log, _ = companion_log
    out = run_sr_mav("report", str(log))
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert "governor-only audit on the companion's estimate: no ground truth" in out.stdout
    assert "CLEAN on the estimate" in out.stdout


@pytest.mark.parametrize("fraction", [0.3, 0.7])
def test_a_truncated_companion_log_is_reported_as_truncated(companion_log, tmp_path, fraction):
    log, live = companion_log
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    report = _report(str(cut))
    assert report["truncated"] and not report["companion_report"] and report["mission_time_s"] is None
    assert report["audit"]["mission_start_from"] != "companion report"
    assert report["cycles"] < live["cycles"]
    assert all(r["sc_condition_ok"] is not False for r in report["audit"]["rows"])


def test_report_out_writes_the_files_once_and_never_overwrites(companion_log, tmp_path):
    log, live = companion_log
    out_dir = tmp_path / "out"
    first = run_sr_mav("report", str(log), "--out", str(out_dir))
    assert first.returncode == 0, first.stderr[-2000:]
    names = sorted(p.name for p in out_dir.iterdir())
    assert names == ["audit.csv", "pnorm_estimate.png", "summary.json", "xyz_estimate.png"]
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["cycles"] == live["cycles"] and len(summary["audit"]["rows"]) == live["cycles"]
    assert len((out_dir / "audit.csv").read_text().splitlines()) == 1 + live["cycles"]
    before = {p.name: p.stat().st_mtime_ns for p in out_dir.iterdir()}
    again = run_sr_mav("report", str(log), "--out", str(out_dir))
    assert again.returncode == 2 and "Traceback" not in again.stderr
    assert "never overwrites" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert {p.name: p.stat().st_mtime_ns for p in out_dir.iterdir()} == before
    forced = run_sr_mav("report", str(log), "--out", str(out_dir), "--force", "--json")
    assert forced.returncode == 0 and json.loads(forced.stdout)["cycles"] == live["cycles"]


@pytest.mark.skipif(find_ardupilot() is None, reason=SKIP_ARDUPILOT)
def test_the_report_of_a_companion_log_on_arducopter(tmp_path):
    config = tmp_path / "short.toml"
    config.write_text(SHORT_MISSION)
    log = tmp_path / "ap.mcap"
    with arducopter(tmp_path / "ap") as ap:
        out = subprocess.run(sr_mav_cmd("companion", "--connect", ap.url, "--profile", "ardupilot", "--config",
                                        str(config), "--governor", "baseline", "--land", "--log", str(log), "--json"),
                             capture_output=True, text=True, timeout=180, cwd=WORKDIR)
    assert out.returncode == 0, out.stderr[-3000:]
    live = json.loads(out.stdout)
    report = _report(str(log))
    _check_against_live(report, live)
    assert report["profile"] == "ardupilot" and report["companion_report"]


def test_a_companion_log_without_its_design_is_one_line(tmp_path):
    from sr_mav.logs.recorder import LOG_FORMAT_VERSION, FlightRecorder

    path = tmp_path / "no-design.mcap"
    rec = FlightRecorder(path, {"run": {"format_version": LOG_FORMAT_VERSION, "role": "companion",
                                        "dt_control_s": "0.01"}})
    rec.json("/companion/sr_commands", "sr_mav.SRCommand",
             {"fc_tick": 170, "kind": "step", "cycle": 1, "setpoint": [1.0, 1.0, -1.0], "alpha": 0.07}, t_ns=1)
    rec.close()
    out = run_sr_mav("report", str(path))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines() == [out.stderr.strip()] and "no SR audit" in out.stderr


def test_summary_from_log_reads_a_companion_log_too(companion_log):
    from sr_mav.logs.report import summary_from_log

    log, live = companion_log
    summary = summary_from_log(log)
    assert summary["source"] == "companion" and summary["cycles"] == live["cycles"]
    assert summary["reached_goal"] == live["reached_goal"] and summary["mission_time_s"] == live["mission_time_s"]
