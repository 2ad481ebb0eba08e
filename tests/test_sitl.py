"""End to end over real UDP between real processes: parity, protected timer, failsafe, bad input."""

from __future__ import annotations

import json
import math
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from sitl import (
    WORKDIR,
    free_port,
    listener,
    mission_summary,
    process,
    read_json,
    run_sr_mav,
    short_mission,
    sr_mav_cmd,
    wait_for,
)

from sr_mav.mavlink.protocol import CMD_SR_CHECKPOINT, SR_EVENT_CODES, mavlink


def summary_of(*args):
    out = run_sr_mav(*args, "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


@pytest.mark.parametrize("governor, noise, length", [("baseline", None, "reference"), ("baseline", "0", "short"),
                                                     ("analytic", None, "short"), ("analytic", "0", "short"),
                                                     ("rl", None, "short")])
def test_lockstep_fly_reproduces_the_in_process_mission(governor, noise, length):
    """The reference mission once; the others on the short one (parity holds tick by tick, whatever the length)."""
    extra = ["--noise", noise] if noise is not None else []
    if length == "short":
        extra += ["--config", short_mission()]
    fly = summary_of("fly", "--governor", governor, "--seed", "3", *extra)
    mission = mission_summary("--governor", governor, "--seed", "3", *extra)
    assert fly["clock"] == "lockstep" and fly["reached_goal"] and mission["reached_goal"]
    assert fly["cycles"] == mission["cycles"]
    assert abs(fly["mission_time_s"] - mission["mission_time_s"]) <= 0.01 + 1e-9
    assert fly["max_pnorm_mc"] == pytest.approx(mission["max_pnorm_mc"], rel=1e-3)
    assert fly["companion"]["ack_failures"] == 0 and fly["fc"]["counters"]["bad_frames"] == 0
    timing = fly["timing"]  # start-up and the SR loop: parts of the launcher's wall time, measured apart
    assert 0 < timing["fc_first_tick_s"] < timing["startup_s"] < fly["wall_s"]
    assert 0 < timing["flight_loop_s"] < fly["wall_s"] - timing["startup_s"]
    assert timing["flight_loop_realtime_factor"] == pytest.approx(fly["mission_time_s"] / timing["flight_loop_s"])


def test_the_one_tick_handshake_of_a_third_party_companion_still_reproduces_the_mission(monkeypatch):
    """``SR_MAV_LOCKSTEP_GRANT_TICKS=0``: the companion stamps every answer with its own tick, as any third-party
    companion does; no grant, every tick one round trip, the same flight as with grants and in process."""
    monkeypatch.setenv("SR_MAV_LOCKSTEP_GRANT_TICKS", "0")
    short = ("--config", short_mission())  # every tick a round trip: the short mission (13 cycles) is enough
    one_tick = summary_of("fly", "--governor", "analytic", "--seed", "3", "--attack", "hijack", "--log", "none",
                          *short)
    monkeypatch.delenv("SR_MAV_LOCKSTEP_GRANT_TICKS")
    mission = mission_summary("--governor", "analytic", "--seed", "3", "--attack", "hijack", *short)
    assert (one_tick["mission_time_s"], one_tick["cycles"]) == (mission["mission_time_s"], mission["cycles"])
    assert one_tick["max_pnorm_mc"] == pytest.approx(mission["max_pnorm_mc"], rel=1e-3)
    monkeypatch.setenv("SR_MAV_LOCKSTEP_GRANT_TICKS", "51")
    bad = run_sr_mav("fly", "--seed", "3")
    assert bad.returncode == 2 and "SR_MAV_LOCKSTEP_GRANT_TICKS must be 0-50" in bad.stderr, bad.stderr[-500:]


@pytest.mark.parametrize("mode, governor, extra", [("plain", "baseline", ["--attack", "spoof"]),
                                                   ("level", "rl-early-exit", ["--sc-exit", "governed"])])
def test_loud_level_grants_and_plain_grants_reproduce_the_mission_too(monkeypatch, mode, governor, extra):
    """``SR_MAV_LOCKSTEP_GRANTS``: loud level grants (what a companion keeping its own log uses: it sees every
    tick and answers within the margin) and plain grants (docs/protocol.md, items 4-5) fly the same flight."""
    monkeypatch.setenv("SR_MAV_LOCKSTEP_GRANTS", mode)
    extra = [*extra, "--config", short_mission()]  # the grants' rule holds grant by grant: the short mission
    fly = summary_of("fly", "--governor", governor, "--seed", "3", "--log", "none", *extra)
    monkeypatch.delenv("SR_MAV_LOCKSTEP_GRANTS")
    mission = mission_summary("--governor", governor, "--seed", "3", *extra)
    assert (fly["mission_time_s"], fly["cycles"]) == (mission["mission_time_s"], mission["cycles"])
    assert fly["max_pnorm_mc"] == pytest.approx(mission["max_pnorm_mc"], rel=1e-3)
    assert fly["fc"]["counters"]["foreign_levels"] == 0


def test_an_unknown_grant_kind_is_one_line(monkeypatch):
    monkeypatch.setenv("SR_MAV_LOCKSTEP_GRANTS", "fast")
    bad = run_sr_mav("companion", "--clock", "lockstep", "--connect", f"udpin:127.0.0.1:{free_port()}")
    assert bad.returncode == 2 and "SR_MAV_LOCKSTEP_GRANTS must be one of quiet, level, plain" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("governor", ["rl-early-exit"])
def test_lockstep_fly_reproduces_the_in_process_mission_under_the_governed_rule(governor):
    """The governor times the SC exit: the companion and the FC's checkpoint check apply the one rule over UDP
    as the in-process loop does (``early-exit``: tests/test_sc_exit.py, with the log's audit)."""
    rule = ["--sc-exit", "governed", "--config", short_mission()]  # the rule holds cycle by cycle: short mission
    fly = summary_of("fly", "--governor", governor, "--seed", "3", *rule)
    mission = mission_summary("--governor", governor, "--seed", "3", *rule)
    assert fly["reached_goal"] and mission["reached_goal"] and fly["cycles"] == mission["cycles"]
    assert abs(fly["mission_time_s"] - mission["mission_time_s"]) <= 0.01 + 1e-9
    assert fly["max_pnorm_mc"] == pytest.approx(mission["max_pnorm_mc"], rel=1e-3)
    assert fly["companion"]["ack_failures"] == 0 and fly["fc"]["counters"]["bad_frames"] == 0


def _table(text: str) -> dict[str, str]:
    """The rows of a two-column text summary (the label, two spaces or more, the value)."""
    return dict(re.split(r"\s{2,}", line.strip(), maxsplit=1) for line in text.splitlines()
                if re.match(r"^\S.*\S\s{2,}\S", line))


def test_fly_under_attack_stays_in_the_safe_set():
    """On the short mission: 14 hijacked MC windows in 79 s (the reference path: 54 in 296 s), whose largest
    ||x - x_sp||_P^2 by phase is the whole path's (in process: MC 0.4561 both, SC 0.5764 against 0.5776). Read
    from the text a person reads: the table, then the log's path and what to run next with that path filled in."""
    short = ("--config", short_mission())
    out = run_sr_mav("fly", "--governor", "baseline", "--attack", "hijack", *short)
    assert out.returncode == 0, out.stderr[-2000:]
    mission = mission_summary("--governor", "baseline", "--attack", "hijack", *short)
    lines = out.stdout.splitlines()
    assert lines[0] == ("flying (1,1,1) -> (2,2,2) m: baseline governor, seed 0, lockstep; flight controller and "
                        "companion are two processes on MAVLink/UDP..."), lines[0]
    fly = _table(out.stdout)
    assert fly["reached goal"] == "yes" and fly["attack"] == "hijack" and fly["left E(1)"] == "no"
    assert max(float(v) for v in fly["max ||x-x_sp||_P^2 SC/MC/RB"].split(" / ")) < 1.0
    assert int(fly["SR cycles"]) == mission["cycles"]
    log = fly["log"]
    assert re.fullmatch(r"logs/\d{8}-\d{6}-baseline-0\.mcap", log) and (Path(WORKDIR) / log).is_file(), log
    steps = lines[lines.index("what next:"):]
    assert steps[1:5] == ["  # this flight's figures and its per-cycle SR audit",
                          f"  sr-mav report {log} --out {log.removesuffix('.mcap')}",
                          "  # compare the governors on 20 missions", "  sr-mav eval --seeds 0-19"], steps
    script = Path(__file__).resolve().parents[1] / "docs" / "examples" / "fly_ardupilot.sh"
    assert steps[5:] == ["  # the same SR on ArduPilot's ArduCopter SITL (needs ../shared/ardupilot)",
                         f"  {script} baseline"], steps  # absolute: the flight ran outside the checkout


def test_fly_reports_a_failing_child_in_one_line():
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as blocker:
        blocker.bind(("127.0.0.1", port))  # the FC cannot listen there (a --port in use is the launcher's own line)
        out = run_sr_mav("fly", "--gcs", f"udpin:127.0.0.1:{port}", timeout=120)
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "flight controller exited early" in lines[0] and "is in use" in lines[0], lines
    assert "Traceback" not in out.stderr
    ps = subprocess.run(["pgrep", "-f", f"127.0.0.1:{port}"], capture_output=True, text=True)
    assert ps.stdout.strip() == "", "a child process was left behind"


@pytest.mark.parametrize("attempt", range(3))
def test_killing_the_companion_mid_mc_fires_the_protected_timer(tmp_path, attempt):
    comp_port, gcs_port = free_port(), free_port()
    gcs = listener(gcs_port)
    fc_json = tmp_path / "fc.json"
    with process("sim", "--companion", f"udpout:127.0.0.1:{comp_port}", "--gcs", f"udpout:127.0.0.1:{gcs_port}",
                 "--summary-out", str(fc_json)) as fc:
        with process("companion", "--connect", f"udpin:127.0.0.1:{comp_port}") as comp:
            wait_for(gcs, "NAMED_VALUE_INT", 30,
                     lambda m: m.name == "SR_EVENT" and m.value == SR_EVENT_CODES["checkpoint"])
            comp.send_signal(signal.SIGKILL)  # mid-MC: its rollback is 200 ms away
            comp.wait()
        wait_for(gcs, "NAMED_VALUE_INT", 5,
                 lambda m: m.name == "SR_EVENT" and m.value == SR_EVENT_CODES["protected_timer"])
        wait_for(gcs, "NAMED_VALUE_INT", 5, lambda m: m.name == "SR_EVENT" and m.value == SR_EVENT_CODES["failsafe"])
        fc.terminate()
        fc.wait(timeout=10)
    summary = read_json(fc_json)
    events = summary["fc_events"]
    cp_tick = [t for t, kind, _ in events if kind == "checkpoint"][-1]
    timer = [t for t, kind, _ in events if kind == "protected_timer"]
    assert timer, events
    # the FC owns the MC window: the protected timer ends it at T_MC = 20 ticks, to the tick
    assert timer[0] - cp_tick == 20
    assert not [e for e in events if e[1] == "rollback" and e[0] > cp_tick]
    failsafe = [t for t, kind, _ in events if kind == "failsafe"]
    assert failsafe and failsafe[0] > timer[0]
    assert not summary["left_safe_set"]


def _armed_guided(conn):
    wait_for(conn, "HEARTBEAT", 20, lambda m: m.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
    assert wait_for(conn, "COMMAND_ACK", 5).result == mavlink.MAV_RESULT_ACCEPTED
    conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert wait_for(conn, "COMMAND_ACK", 5).result == mavlink.MAV_RESULT_ACCEPTED


def test_bad_input_is_counted_logged_and_harmless(tmp_path):
    comp_port = free_port()
    fc_json, fc_err = tmp_path / "fc.json", tmp_path / "fc.stderr"
    conn = listener(comp_port)
    with process("sim", "--companion", f"udpout:127.0.0.1:{comp_port}", "--gcs", "none", "--speedup", "2",
                 "--summary-out", str(fc_json), stderr_path=fc_err) as fc:
        _armed_guided(conn)
        target = (1.5, 1.0, -1.0)
        conn.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3576, *target, 0, 0, 0, 0, 0, 0, 0, 0)
        raw = conn.port
        fc_addr = next(iter(conn.clients))
        good = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3).pack(mavlink.MAVLink(None, 1, 191))
        for junk in (b"\x00" * 40, b"hello mavlink", bytes(range(256)), good[: len(good) // 2],
                     good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]])):  # garbage, truncated, bad CRC
            raw.sendto(junk, fc_addr)
        send = conn.mav.set_position_target_local_ned_send
        send(0, 1, 1, 1, 3576, math.nan, 1.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)  # NaN
        send(0, 1, 1, 1, 3576, 5000.0, 1.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)  # out of range
        send(0, 1, 1, 3, 3576, 1.0, 1.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)  # a global frame
        send(0, 1, 1, 1, 3527, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0)  # velocity control
        send(0, 42, 1, 1, 3576, 9.0, 9.0, -9.0, 0, 0, 0, 0, 0, 0, 0, 0)  # for another vehicle
        conn.mav.command_long_send(42, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
        conn.mav.command_long_send(1, 1, 4242, 0, 0, 0, 0, 0, 0, 0, 0)  # unknown command
        assert wait_for(conn, "COMMAND_ACK", 5, lambda m: m.command == 4242).result == mavlink.MAV_RESULT_UNSUPPORTED
        conn.mav.command_long_send(1, 1, CMD_SR_CHECKPOINT, 0, 777.0, 1, 1, 0, 9, 9, -9)  # wrong protocol tag
        ack = wait_for(conn, "COMMAND_ACK", 5, lambda m: m.command == CMD_SR_CHECKPOINT)
        assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
        time.sleep(3.0)  # the flight goes on: still armed, still heading for the valid target
        hb = wait_for(conn, "HEARTBEAT", 5)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        pos = wait_for(conn, "LOCAL_POSITION_NED", 5)
        assert 1.05 < pos.x < 1.6 and abs(pos.y - 1.0) < 0.05 and abs(pos.z + 1.0) < 0.05
        status = wait_for(conn, "SYS_STATUS", 5)
        assert status.errors_comm >= 4
        fc.terminate()
        fc.wait(timeout=10)
    summary = read_json(fc_json)
    counters = summary["counters"]
    assert counters["bad_frames"] >= 4 and counters["refused_setpoints"] >= 4
    assert counters["foreign_target"] >= 2 and counters["unsupported_commands"] >= 2
    log = fc_err.read_text()
    assert "setpoint refused" in log and "ignored SET_POSITION_TARGET_LOCAL_NED for system 42" in log
    assert "malformed frame(s) on the companion link" in log
    assert "Traceback" not in log


def test_companion_runs_governor_only_against_an_autopilot_without_sr(tmp_path):
    comp_port = free_port()
    comp_json = tmp_path / "c.json"
    short = ("--config", short_mission())  # the mode is chosen before the mission: its length does not matter
    with process("sim", "--no-sr", "--clock", "lockstep", "--companion", f"udpout:127.0.0.1:{comp_port}",
                 "--gcs", "none", *short):
        out = subprocess.run(sr_mav_cmd("companion", "--connect", f"udpin:127.0.0.1:{comp_port}", "--clock",
                                        "lockstep", "--summary-out", str(comp_json), *short),
                             capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = [line for line in out.stderr.splitlines() if "does not support SR" in line]
    assert len(lines) == 1 and "governor-only" in lines[0]
    summary = json.loads(comp_json.read_text())
    assert summary["reached_goal"] and summary["sr_commands"] is False and summary["ack_failures"] == 0
    text = _table(out.stdout)  # what the companion prints for a person: the mission, which SR flew, no log
    assert text["mission time"] == f"{summary['mission_time_s']:.2f} s (the autopilot's clock)", out.stdout
    assert text["SR cycles"] == f"{summary['cycles']} (governor-only: the autopilot does not take SR commands)"
    assert text["reached goal"] == "yes" and text["log"] == "none (--log PATH records one)", out.stdout


def _sigint_as_at_a_terminal() -> None:
    """In the child before exec: SIGINT's default action. A test run started in the background (``pytest &``,
    some CI runners) inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler: fly
    ignored the Ctrl-C and a lockstep flight ended normally (exit 0 instead of 130)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_stops_fly_and_both_children():
    """Real time at speed-up 1: the flight lasts minutes of wall time, so the SIGINT always lands in it (a
    lockstep flight can end first on a loaded machine); Python's own SIGINT handler is in place long before
    the children it starts exist."""
    port = free_port()
    proc = subprocess.Popen(sr_mav_cmd("fly", "--port", str(port), "--clock", "realtime", "--speedup", "1"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=WORKDIR,
                            preexec_fn=_sigint_as_at_a_terminal)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # wait until both children run
        ps = subprocess.run(["pgrep", "-f", f"127.0.0.1:{port}"], capture_output=True, text=True)
        if len(ps.stdout.split()) >= 2:
            break
        time.sleep(0.1)
    time.sleep(1.0)
    assert proc.poll() is None, "the flight ended before the SIGINT"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert err.strip().splitlines() == ["sr-mav: interrupted"]
    ps = subprocess.run(["pgrep", "-f", f"127.0.0.1:{port}"], capture_output=True, text=True)
    assert ps.stdout.strip() == "", "a child process was left behind"
