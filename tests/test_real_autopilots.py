"""The companion against the real autopilots of ``../shared/``: ArduCopter SITL (speed-up 10) and PX4 SITL.

A short mission each ((1, 1, 1) -> (2, 2, 2), governor-only: both answer the SR commands UNSUPPORTED), from
boot: the readiness wait, GUIDED / OFFBOARD, arming, take-off, the start, the mission, the landing. Then the
bad cases a user meets, each one clear line and exit 2: an autopilot never ready in time, one that refuses
GUIDED, one that disarms mid-mission, one that stops talking. Every autopilot is stopped and checked for
stray processes and bound ports (``tests/autopilots.py``). Skipped where a binary is absent.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autopilots import (  # noqa: E402
    SKIP_ARDUPILOT,
    SKIP_PX4,
    arducopter,
    find_ardupilot,
    find_px4,
    finish_companion,
    free_udp_port,
    px4,
    start_companion,
    udp_port_bound,
)
from sitl import WORKDIR, run_sr_mav, sr_mav_cmd  # noqa: E402

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sr_mav.control.design_file import read_design  # noqa: E402

needs_ardupilot = pytest.mark.skipif(find_ardupilot() is None, reason=SKIP_ARDUPILOT)
needs_px4 = pytest.mark.skipif(find_px4() is None, reason=SKIP_PX4)

SHORT_MISSION = """
[mission]
start = [1.0, 1.0, 1.0]
goal = [2.0, 2.0, 2.0]
max_time_s = 120.0
"""


@pytest.fixture
def short_mission(tmp_path) -> Path:
    path = tmp_path / "short.toml"
    path.write_text(SHORT_MISSION)
    return path




def one_error_line(err: str) -> str:
    """The companion's last stderr line is its one error line; no traceback anywhere."""
    assert "Traceback" not in err, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("sr-mav: error: "), err[-3000:]
    return last


# --- ArduCopter ----------------------------------------------------------------------------------------
@needs_ardupilot
def test_the_companion_flies_a_short_mission_on_arducopter_and_lands(tmp_path, short_mission):
    with arducopter(tmp_path / "ap") as ap:
        t0 = time.monotonic()
        rc, summary, err = finish_companion(start_companion(ap.url, "ardupilot", short_mission, "--land"), timeout=180)
        wall_s = time.monotonic() - t0
    assert rc == 0, err[-3000:]
    assert summary["reached_goal"] and summary["sr_commands"] is False  # governor-only: ArduCopter has no SR
    assert summary["sr_applet"] is None  # no sr_fc applet booted (tests/test_ardupilot_applet.py flies with it)
    assert summary["cycles"] >= 5 and 0 < summary["mission_time_s"] < 120
    # ArduCopter refuses to turn off the ODOMETRY it does not send, every flight: said only with --verbose
    assert "ODOMETRY off" not in err and "refused telemetry" not in err
    assert "governor-only" in err and "landed and disarmed" in err
    assert wall_s < 90  # speed-up 10: the EKF's ~40 s, take-off, mission and landing are ~10 s of wall time


@needs_ardupilot
def test_an_arducopter_refusing_guided_is_one_line(tmp_path, short_mission):
    with arducopter(tmp_path / "ap", params={"FLTMODE_GCSBLOCK": 16}) as ap:  # bit 4: GUIDED blocked for GCSs
        rc, summary, err = finish_companion(start_companion(ap.url, "ardupilot", short_mission), timeout=120)
    line = one_error_line(err)
    assert rc == 2 and "set mode refused by the autopilot" in line


def _when_flying(proc: subprocess.Popen, timeout: float = 120) -> None:
    """Until the companion says it flies the mission (its stderr, read line by line)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        if "at the start; flying" in line:
            return
    pytest.fail("the companion never started the mission")


@needs_ardupilot
def test_an_arducopter_disarmed_mid_mission_is_one_line(tmp_path, short_mission):
    with arducopter(tmp_path / "ap", gcs_link=True) as ap:
        gcs = mavutil.mavlink_connection(ap.gcs_url, source_system=255, source_component=190)
        try:
            proc = start_companion(ap.url, "ardupilot", short_mission)
            _when_flying(proc)
            gcs.wait_heartbeat(timeout=10)
            for _ in range(3):  # force (21196): ArduCopter refuses a plain disarm in flight
                gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                          0, 0, 0, 0, 0)
                time.sleep(0.2)
            rc, _, err = finish_companion(proc, timeout=60)
        finally:
            gcs.close()
    line = one_error_line(err)
    assert rc == 2 and "disarmed during the mission" in line


@needs_ardupilot
def test_an_arducopter_that_stops_talking_is_one_line(tmp_path, short_mission):
    with arducopter(tmp_path / "ap") as ap:
        proc = start_companion(ap.url, "ardupilot", short_mission)
        _when_flying(proc)
        os.kill(ap.proc.pid, signal.SIGSTOP)  # frozen: not a datagram more
        try:
            rc, _, err = finish_companion(proc, timeout=60)
        finally:
            os.kill(ap.proc.pid, signal.SIGCONT)
    line = one_error_line(err)
    assert rc == 2 and "lost the autopilot: no telemetry for 5 s" in line


# --- PX4 -----------------------------------------------------------------------------------------------
PX4_DESIGN = Path(__file__).resolve().parent.parent / "docs/examples/px4_sih_design.json"
PX4_BOX = Path(__file__).resolve().parent.parent / "docs/examples/px4_sih.toml"
PX4_FLY_PARAMS = "COM_RCL_EXCEPT=4 NAV_DLL_ACT=0 NAV_RCL_ACT=0"
"""run-px4's default PX4_PARAMS (no RC, no GCS), which a test that sets parameters must repeat."""


@needs_px4
def test_the_companion_flies_a_short_mission_on_px4_with_its_identified_design_and_lands(tmp_path):
    """PX4 SIH's hover jitter needs the wider box of docs/examples/px4_sih.toml and the design identified in it
    (docs/autopilots.md: with the reference design the SC condition almost never holds there)."""
    config = tmp_path / "px4.toml"
    config.write_text(SHORT_MISSION + PX4_BOX.read_text())
    for attempt in range(2):
        with px4(tmp_path / f"px4-{attempt}") as ap:
            t0 = time.monotonic()
            proc = start_companion(ap.url, "px4", config, "--land", "--design", str(PX4_DESIGN), "--allow-unvalidated")
            rc, summary, err = finish_companion(proc, 300)
            wall_s = time.monotonic() - t0
        # PX4's own quirk, about 1 boot in 25 (docs/autopilots.md): it takes off but hovers 1.5-2.4 m from the
        # start ("High Accelerometer Bias"); the companion's settle timeout says so. A fresh boot, once.
        if not (rc == 2 and "flying to the mission start: not done" in err):
            break
    assert rc == 0, err[-3000:]
    assert f"autopilot system {ap.instance + 1} component 1 on" in err  # PX4 instance I is system I + 1
    assert "OFFBOARD, armed and at the start; flying baseline" in err
    assert "landed and disarmed" in err  # (PX4 answers SIM_STATE's interval FAILED on some boots, not on all)
    assert summary["reached_goal"] and summary["sr_commands"] is False and summary["cycles"] >= 1
    assert wall_s < 240


@needs_px4
def test_px4_on_the_mocap_feed_alone_flies_the_short_mission(tmp_path):
    """``--mocap``: SIH's truth goes back as VISION_POSITION_ESTIMATE, and PX4 boots with EKF2 on vision alone
    (``ekf2_params``: no GPS), so the EKF has no position but the feed's: a mission flown to the goal is the
    feed fused. The log has SIH's truth; the EKF's horizontal estimate stays within a few centimetres of it
    (measured p95 5 cm; with its GPS it is 0.1-0.3 m off, docs/autopilots.md; take-off and landing make the
    vertical gap larger)."""
    from sr_mav.mavlink.mocap import MocapConfig, ekf2_params

    config = tmp_path / "px4.toml"
    config.write_text(SHORT_MISSION + PX4_BOX.read_text())
    params = PX4_FLY_PARAMS + " " + " ".join(f"{k}={v:g}" for k, v in ekf2_params(MocapConfig(0.005, 20)).items())
    log = tmp_path / "mocap.mcap"
    with px4(tmp_path / "px4", params=params) as ap:
        proc = start_companion(ap.url, "px4", config, "--land", "--design", str(PX4_DESIGN), "--allow-unvalidated",
                               "--mocap", "0.005,20", "--log", str(log))
        rc, summary, err = finish_companion(proc, 300)
    assert rc == 0, err[-3000:]
    assert "mocap feed: VISION_POSITION_ESTIMATE from the simulator's truth" in err
    assert summary["reached_goal"] and "landed and disarmed" in err
    report = json.loads(run_sr_mav("report", str(log), "--json").stdout)
    summary = report.get("summary", report)
    assert summary["ground_truth"] is True and summary["left_safe_set"] is False, summary
    from sr_mav.logs.companion_report import companion_report

    state = companion_report(str(log))[2].autopilot
    truth_t, est_t = np.frombuffer(state.truth_t, dtype=np.int64), np.frombuffer(state.est_t, dtype=np.int64)
    truth = np.frombuffer(state.truth_x, dtype=np.float32).reshape(-1, 12).astype(float)
    est = np.frombuffer(state.est_x, dtype=np.float32).reshape(-1, 12).astype(float)
    at = (est_t >= truth_t[0]) & (est_t <= truth_t[-1])  # truth at each estimate's time (both on PX4's clock)
    gap = [est[at, i] - np.interp(est_t[at], truth_t, truth[:, i]) for i in (0, 1)]
    horizontal, seconds = np.hypot(*gap), (est_t[at] - est_t[at][0]) / 1e3
    # from the EKF's first fused vision sample on: before it the estimate is where the boot put it (0.7 m off in
    # one CI run, for 5 % of the flight's samples), which says nothing about tracking the feed
    fused = int(np.argmax(horizontal < 0.1))
    assert horizontal[fused] < 0.1 and seconds[fused] < 20, (seconds[fused], horizontal[:5])
    assert at.sum() > 1000 and float(np.quantile(horizontal[fused:], 0.95)) < 0.1, \
        (seconds[fused], np.quantile(horizontal[fused:], [0.5, 0.95]))


# --- ArduCopter, one boot for two tests (last in the file: a module fixture stops with the module) ---------
AP_SYSID = 7
"""The shared boot's MAV_SYSID (SYSID_THISMAV before ArduCopter 4.7): a system id other than 1, which the
companion takes from the HEARTBEAT."""


@pytest.fixture(scope="module")
def shared_boot(tmp_path_factory):
    """One ArduCopter boot for three tests in a row: first a companion with a 5-s ready timeout, listening before
    the boot (started after it, on a loaded machine it came up when the EKF was ready, 40 s of autopilot time
    in, and flew), which gives up touching nothing; then identify validating the reference design, which lands;
    then identify, which lands, and the flight with its design.
    Yields the autopilot and the first companion's (exit code, summary, stderr)."""
    if find_ardupilot() is None:
        pytest.skip(SKIP_ARDUPILOT)
    folder = tmp_path_factory.mktemp("shared-boot")
    mission = folder / "short.toml"
    mission.write_text(SHORT_MISSION)
    port = free_udp_port()
    proc = start_companion(f"udpin:127.0.0.1:{port}", "ardupilot", mission, "--ready-timeout", "5")
    try:
        assert udp_port_bound(port, 60), "the companion never listened"
        with arducopter(folder / "ap", port=port, params={"MAV_SYSID": AP_SYSID}) as ap:
            never_ready = finish_companion(proc, timeout=90)
            yield ap, never_ready
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@needs_ardupilot
def test_an_arducopter_never_ready_in_time_is_one_line_with_its_reason(shared_boot):
    rc, summary, err = shared_boot[1]
    line = one_error_line(err)
    assert rc == 2 and "not done after 5 s of autopilot time" in line
    assert "no position estimate yet" in line  # what was missing (the EKF had no origin yet)


@needs_ardupilot
def test_identify_validates_the_reference_design_on_arducopter_and_widens_it(tmp_path, shared_boot, short_mission):
    """``sr-mav design --out``, then ``identify --design``: no step flight, the validation flights with our own
    loop's P and levels (rho_m 0.01, the paper's), which ArduCopter's loop and EKF do not keep (its estimation
    error alone is several times rho_m in P units): widened, and within the widened levels on truth, or refused
    with the reason. Lands, so that the identify below takes off again on the same boot."""
    ap, _ = shared_boot
    reference, out = tmp_path / "reference.json", tmp_path / "reference-validated.json"
    assert run_sr_mav("design", "--out", str(reference), "--config", str(short_mission)).returncode == 0
    done = subprocess.run(sr_mav_cmd("identify", "--connect", ap.url, "--design", str(reference), "--out", str(out),
                                     "--validation-cycles", "5", "--json", "--config", str(short_mission), "--land"),
                          capture_output=True, text=True, cwd=WORKDIR, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "hold 1/" not in done.stderr and "landed and disarmed" in done.stderr  # no step flight
    result = json.loads(done.stdout)
    validation, sr = result["validation"], result["sr"]
    assert validation["initial"]["rho_m"] == 0.01 and validation["on"] == "truth"
    first = {m["governor"]: m for m in validation["rounds"][0]}
    assert first["baseline"]["rho_m"] == first["analytic"]["rho_m"] == 0.01
    assert validation["notes"], validation  # the paper's levels did not hold as they were
    for g in validation["governors"].values():
        if g["passed"]:
            assert sr["rho_m"] > 0.01 and g["mc_max"] <= sr["rho_m"] and g["cycle_max"] < 1 and g["cycles"] >= 5, g
        else:
            assert g["reason"], g
    doc = read_design(out)
    assert doc["source"]["validated_from"] == str(reference) and doc["source"]["validated_on"] == ap.url
    assert np.array_equal(doc["p"], read_design(reference)["p"])  # the same P: only the levels moved


@needs_ardupilot
def test_identify_on_arducopter_writes_a_design_the_companion_flies(tmp_path, shared_boot, short_mission):
    """Short holds (3 s, 51 s of autopilot time in all), the fit, the validation flights (the short mission, at
    least 5 cycles per governor family, judged on SIM_STATE's truth), the file, and, once identify has landed, the
    short mission with it on the same boot (a landed, disarmed ArduCopter takes off again); the boot the
    never-ready companion had (defined right above; both last in the file, so the boot stops right after)."""
    design = tmp_path / "ap-design.json"
    ap, _ = shared_boot
    out = subprocess.run(sr_mav_cmd("identify", "--connect", ap.url, "--out", str(design), "--hold", "3",
                                    "--validation-cycles", "5", "--json", "--config", str(short_mission),
                                    "--at", "1.5,1.5,2.5", "--land"),
                         capture_output=True, text=True, cwd=WORKDIR, timeout=400)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "landed and disarmed" in out.stderr, out.stderr[-3000:]
    assert f"autopilot system {AP_SYSID} component 1 on" in out.stderr  # its system id, from its HEARTBEAT
    result = json.loads(out.stdout)
    validation, sr = result["validation"], result["sr"]
    passed = [family for family, g in validation["governors"].items() if g["passed"]]
    assert validation["passed"] and passed and validation["on"] == "truth", validation
    for family in passed:  # what passed was flown at the written levels, within them, on truth
        g = validation["governors"][family]
        assert g["cycles"] >= 5 and g["on"] == "truth" and g["mc_max"] <= sr["rho_m"] and g["cycle_max"] < 1, g
    flown = [m for round_ in validation["rounds"] for m in round_]
    logs = sorted((tmp_path / "ap-design-validation").glob("round*.mcap"))
    assert len(logs) == sum(len(m["logs"]) for m in flown) >= len(passed)
    assert sr["step_margin"] >= 0.15 and validation["initial"]["step_margin"] >= 0.15  # from the fit, >= the floor
    governor = "analytic" if "analytic" in passed else "baseline"
    proc = start_companion(ap.url, "ardupilot", short_mission, "--design", str(design), "--governor", governor)
    rc, summary, err = finish_companion(proc, 180)
    assert result["samples"] > 3000 and result["fit"]["n_segments"] == 17
    assert min(result["fit"]["sim_fit_pct"][axis] for axis in ("north", "east")) > 80  # ArduCopter tracks cleanly
    assert all(re < 0 for re, _ in result["fit"]["poles_c"])
    assert rc == 0 and summary["reached_goal"] and summary["cycles"] >= 1, err[-3000:]  # (a widened rho_m: long steps)
