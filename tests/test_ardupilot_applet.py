"""ArduCopter's onboard SR applet (``sr_mav/autopilots/ardupilot/sr_fc.lua``), static and on the real SITL.

Static (always): the Lua compiles; its protocol constants and ``SRFC_*`` defaults are the Python side's;
``sr-mav ardupilot-applet`` writes the script and its ``.parm`` (with the configuration's timing), prints one
JSON object with ``--json``, and turns a bad directory or attack into one line and exit 2.

On ArduCopter SITL (speed-up 10, skipped where ``../shared/ardupilot`` is absent), one boot each: full SR from
boot, flown by ``docs/examples/fly_ardupilot.sh`` as the README runs it (every MC window closed once, by the
applet's clock, then restored; the script leaves no SITL behind, also when interrupted); each attack (hijack,
freeze, spoof) for exactly its window; the companion killed in an MC window (the protected timer, then the
companion failsafe); hostile SR commands (each refused with the rule's ACK, no checkpoint taken, the applet still up).
A COMMAND_INT checkpoint whose int32 x or y squares past 2^31 is refused for its range (the applet's Lua
integers are 32-bit: it squares them as floats).
"""

from __future__ import annotations

import inspect
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autopilots import SKIP_ARDUPILOT, arducopter, find_ardupilot, finish_companion, start_companion  # noqa: E402
from hostile import WIRE_FLOATS  # noqa: E402
from sitl import WORKDIR, communicate_or_kill, sr_mav_cmd  # noqa: E402

os.environ.setdefault("MAVLINK20", "1")
from mcap.reader import make_reader  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from sr_mav.autopilots.applet import (  # noqa: E402
    AppletSettings,
    applet_parameters,
    applet_ranges,
    applet_source,
    applet_version,
    version_code,
)
from sr_mav.config import SRMavConfig  # noqa: E402
from sr_mav.mavlink import protocol  # noqa: E402
from sr_mav.sr.fc_core import FlightControllerCore  # noqa: E402

needs_ardupilot = pytest.mark.skipif(find_ardupilot() is None, reason=SKIP_ARDUPILOT)
SOURCE = applet_source()


# --- static: the Lua text ----------------------------------------------------------------------------
def _lua_number(name: str) -> float:
    match = re.search(rf"^local {name} = ([-0-9.e]+)", SOURCE, re.M)
    assert match is not None, f"sr_fc.lua has no 'local {name} = NUMBER' line"
    return float(match.group(1))


def _lua_table(name: str) -> dict[str, int]:
    match = re.search(rf"^local {name} = \{{([^}}]*)\}}", SOURCE, re.M)
    assert match is not None, f"sr_fc.lua has no 'local {name} = {{...}}' table"
    return {key: int(value) for key, value in re.findall(r"(\w+)\s*=\s*(-?\d+)", match.group(1))}


def _lua_param_defaults() -> dict[str, float]:
    block = re.search(r"^local PARAMS = \{\n(.*?)^\}", SOURCE, re.M | re.S)
    assert block is not None, "sr_fc.lua has no PARAMS table"
    entries = re.findall(r'^  \{"(\w+)", ([^,}]+), [^,}]+, [^,}]+\},', block.group(1), re.M)
    assert len(entries) == len(re.findall(r'^  \{"', block.group(1), re.M))  # every entry: name, default, range
    return {f"SRFC_{name}": float(value) for name, value in entries}


def test_the_applet_compiles_as_lua_5_4():
    lupa = pytest.importorskip("lupa.lua54")
    load = lupa.LuaRuntime(unpack_returned_tuples=True).eval("load")
    chunk = load(SOURCE, "=sr_fc.lua")
    assert lupa.lua_type(chunk) == "function", chunk  # a syntax error: (nil, message)
    broken = load(SOURCE.replace("local function step()", "local function step("), "=sr_fc.lua")
    assert broken[0] is None and "sr_fc.lua:" in broken[1]  # the check can fail


def test_the_applets_protocol_constants_are_the_python_sides():
    assert _lua_number("CMD_CHECKPOINT") == protocol.CMD_SR_CHECKPOINT == 31010
    assert _lua_number("CMD_ROLLBACK") == protocol.CMD_SR_ROLLBACK == 31011
    assert _lua_number("SR_TAG") == protocol.SR_PROTOCOL_TAG
    assert _lua_number("MAX_SETPOINT_RANGE_M") == protocol.MAX_SETPOINT_RANGE_M
    assert _lua_number("MAX_CYCLE_ID") == 2**24  # the sim's cycle-id range (sr_mav/mavlink/validate.py)
    assert _lua_table("EVENT") == protocol.SR_EVENT_CODES
    assert _lua_table("SR_MODE_CODE") == protocol.SR_MODE_CODES
    assert _lua_number("VERSION_CODE") == version_code(applet_version())
    assert protocol.version_text(int(_lua_number("VERSION_CODE"))) == applet_version()


def test_the_applets_parameter_defaults_are_what_the_writer_sets():
    defaults = _lua_param_defaults()
    written = {name: value for name, value in applet_parameters(SRMavConfig()).items() if name.startswith("SRFC_")}
    assert set(written) <= set(defaults), set(written) - set(defaults)
    assert {name: defaults[name] for name in written} == pytest.approx(written)
    # the ones the writer leaves alone: the companion's ids and the sim's 1-s companion failsafe
    assert defaults["SRFC_CMP_SYS"] == protocol.COMPANION_SYSTEM_ID
    assert defaults["SRFC_CMP_COMP"] == protocol.COMPANION_COMPONENT_ID
    sim_timeout_ticks = inspect.signature(FlightControllerCore).parameters["companion_timeout_ticks"].default
    assert defaults["SRFC_CMP_TMO"] * 1000 / defaults["SRFC_TICK_MS"] == sim_timeout_ticks


# --- static: the command line ------------------------------------------------------------------------
def _sr_mav(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(sr_mav_cmd(*args), capture_output=True, text=True, timeout=120, cwd=WORKDIR)


def _parm(path: Path) -> dict[str, float]:
    return {name: float(value) for name, value in
            (line.split() for line in path.read_text().splitlines() if line and not line.startswith("#"))}


def test_the_cli_writes_the_script_and_the_parm_with_the_configurations_timing(tmp_path):
    config = tmp_path / "slow.toml"
    config.write_text("[sr]\nt_mc_s = 0.35\n")
    out = _sr_mav("ardupilot-applet", str(tmp_path / "ap"), "--config", str(config), "--attack", "spoof",
                  "--spoof-m", "2.5")
    assert out.returncode == 0, out.stderr
    script, parm = tmp_path / "ap/scripts/sr_fc.lua", tmp_path / "ap/sr_fc.parm"
    assert str(script) in out.stdout and str(parm) in out.stdout
    text = script.read_text()
    assert re.search(r'^  \{"T_MC", 0\.35, 0\.01, 10\},', text, re.M)
    assert re.search(r'^  \{"ATTACK", 3, ', text, re.M) and re.search(r'^  \{"SPOOF_M", 2\.5, ', text, re.M)
    masked = lambda lua: re.sub(r'^(  \{"\w+", )[^,}]+,', r"\g<1>V,", lua, flags=re.M)  # noqa: E731
    assert masked(text) == masked(SOURCE)  # nothing but the defaults changed
    values = _parm(parm)
    assert values["SCR_ENABLE"] == 1 and values["SCR_HEAP_SIZE"] >= 100_000
    assert values["SRFC_T_MC"] == 0.35 and values["SRFC_ATTACK"] == 3 and values["SRFC_SPOOF_M"] == 2.5
    assert values["SRFC_T_RB"] == 0.01 and values["SRFC_TICK_MS"] == 10


def test_the_cli_json_is_one_object(tmp_path):
    out = _sr_mav("ardupilot-applet", str(tmp_path / "ap"), "--json", "--attack", "hijack", "--hijack-pwm", "80")
    assert out.returncode == 0, out.stderr
    assert len(out.stdout.strip().splitlines()) == 1
    report = json.loads(out.stdout)
    assert report["version"] == applet_version()
    assert Path(report["script"]).is_file() and Path(report["parameters"]).is_file()
    assert report["values"]["SRFC_ATTACK"] == 1 and report["values"]["SRFC_ATK_PWM"] == 80
    assert report["values"] == pytest.approx(_parm(Path(report["parameters"])))


@pytest.mark.parametrize("case", ["under a file", "bogus attack", "t_rb the applet refuses", "huge spoof"])
def test_bad_cli_input_is_one_line_exit_2(tmp_path, case):
    (tmp_path / "file").write_text("a regular file")
    (tmp_path / "long.toml").write_text("[sr]\nt_rb_s = 2.0\n")  # in the config's range, not in the applet's
    if case == "under a file":
        args, fragment = [str(tmp_path / "file" / "ap")], "cannot write the applet into"
    elif case == "bogus attack":
        args, fragment = [str(tmp_path / "ap"), "--attack", "bogus"], "invalid choice: 'bogus'"
    elif case == "huge spoof":
        args, fragment = [str(tmp_path / "ap"), "--spoof-m", "1e300"], "SRFC_SPOOF_M = 1e+300 is outside"
    else:
        args, fragment = [str(tmp_path / "ap"), "--config", str(tmp_path / "long.toml")], "SRFC_T_RB = 2 is outside"
    out = _sr_mav("ardupilot-applet", *args)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""
    assert not (tmp_path / "ap").exists()


# --- on ArduCopter SITL ------------------------------------------------------------------------------
SHORT_MISSION = "[mission]\nstart = [1.0, 1.0, 1.0]\ngoal = [2.0, 2.0, 2.0]\nmax_time_s = 120.0\n"
T_MC_MS = round(SRMavConfig().sr.t_mc_s * 1000)
T_RB_MS = round(SRMavConfig().sr.t_rb_s * 1000)
TICK_MS = round(SRMavConfig().control.dt_control_s * 1000)
CMP_TMO_MS = 1000  # SRFC_CMP_TMO's default (the sim's 100-tick companion failsafe; checked above)
MC_LATE_MS = 200
"""How late past T_MC the applet may close an MC window (and past T_RB end a rollback, and past SRFC_CMP_TMO
fire its failsafe), in ms of the autopilot's clock. The applet's timer runs in ArduPilot's scripting thread,
whose runs come late by however long the host leaves that thread waiting, multiplied by the speed-up: measured
at speed-up 10 on this 2-core machine, windows of 201-291 ms alone, up to 302 ms with a second SITL flight at
once and 335 ms (one window in 13) while another engineer's benches ran (150 windows of two copies of this file
run at once: at most 301 ms); at speed-up 2, 202-219 ms: the lateness scales with the speed-up. 200 ms here is
20 ms of wall time, about 1.5 times the worst lateness seen (135 ms). The bound catches a window cut short or
one closed a loop or more too late; an applet whose own timer did not fire at all leaves a killed companion's
window open for good (the failsafe does not close it), which the kill test catches."""
EV = protocol.SR_EVENT_CODES
CLOSES = (EV["rollback"], EV["protected_timer"])
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3
mavlink = protocol.mavlink


@pytest.fixture
def short_mission(tmp_path) -> Path:
    path = tmp_path / "short.toml"
    path.write_text(SHORT_MISSION)
    return path




def _records(log: Path, message: str) -> list[dict]:
    with open(log, "rb") as fh:
        return [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=[f"/mavlink/decoded/{message}"])]


def _sr_events(log: Path) -> list[tuple[int, int]]:
    """The applet's SR_EVENTs the companion received: (time_boot_ms, code), in arrival order."""
    return [(r["time_boot_ms"], r["value"]) for r in _records(log, "NAMED_VALUE_INT")
            if r["_dir"] == "rx" and r["name"] == "SR_EVENT"]


def _cycles(events: list[tuple[int, int]]) -> list[tuple[int, list[tuple[int, int]]]]:
    """(checkpoint time, the events after it up to the next checkpoint) for every checkpoint; nothing before
    the first checkpoint but failsafe events."""
    starts = [i for i, (_, code) in enumerate(events) if code == EV["checkpoint"]]
    assert starts, f"no checkpoint event in {events}"
    assert all(code == EV["failsafe"] for _, code in events[:starts[0]]), events[:starts[0]]
    return [(events[i][0], events[i + 1:j]) for i, j in zip(starts, starts[1:] + [len(events)])]


def _window(cp_ms: int, after: list[tuple[int, int]]) -> tuple[int, int]:
    """The MC window that ``cp_ms`` opened: closed by exactly one rollback or protected timer in [T_MC,
    T_MC + MC_LATE_MS], then restored once, T_RB (+ MC_LATE_MS) later; returns (its length, the closing code)."""
    closes = [(t, code) for t, code in after if code in CLOSES]
    restored = [t for t, code in after if code == EV["restored"]]
    assert len(closes) == 1 and len(restored) == 1, (cp_ms, after)
    (end_ms, code), codes = closes[0], [code for _, code in after]
    assert codes.index(code) < codes.index(EV["restored"]), (cp_ms, after)
    assert T_MC_MS <= end_ms - cp_ms <= T_MC_MS + MC_LATE_MS, (cp_ms, after)
    assert T_RB_MS <= restored[0] - end_ms <= T_RB_MS + MC_LATE_MS, (cp_ms, after)
    return end_ms - cp_ms, code


def _ends_cleanly(rc: int, summary: dict | None, err: str) -> dict:
    assert summary is not None and rc in (0, 1), err[-3000:]  # 1: the goal not reached in time
    assert rc == (0 if summary["reached_goal"] else 1), err[-3000:]
    assert summary["sr_commands"] is True and summary["sr_applet"] == applet_version(), summary
    assert summary["cycles"] > 0 and summary["acks"] > 0, summary
    return summary


SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "examples" / "fly_ardupilot.sh"


def _processes_naming(text: str) -> list[str]:
    """The command lines of the processes that hold ``text`` (the script's folder: SITL's parameter file)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in argv:
            found.append(f"{pid}: {argv}")
    return found


def _run_script(tmp_path: Path, *args: str, **popen) -> subprocess.Popen:
    """docs/examples/fly_ardupilot.sh as a user starts it (its folder under ``tmp_path``), with this venv's sr-mav
    where the checkout has no .venv of its own."""
    env = dict(os.environ, TMPDIR=str(tmp_path))
    if not (SCRIPT.parents[2] / ".venv" / "bin" / "sr-mav").exists():
        env["SR_MAV"] = str(Path(sys.executable).with_name("sr-mav"))
    return subprocess.Popen([str(SCRIPT), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, cwd=WORKDIR, env=env, **popen)


@needs_ardupilot
def test_full_sr_from_boot_every_mc_window_closed_on_the_applets_clock(tmp_path, short_mission):
    """docs/examples/fly_ardupilot.sh, the README's ArduPilot flight (baseline, the short mission): the mission
    completes with full SR, its time is printed, no SITL process is left, and its log and report hold every
    MC window, each closed once on the applet's clock."""
    summary_path = tmp_path / "summary.json"
    proc = _run_script(tmp_path, "baseline", str(find_ardupilot()), "--config", str(short_mission),
                       "--summary-out", str(summary_path))
    out, err = communicate_or_kill(proc, timeout=240)
    assert proc.returncode == 0 and "Traceback" not in err, f"{out[-3000:]}\n{err[-3000:]}"
    work = Path(re.search(r"everything in (\S+)", out).group(1))
    assert work.parent == tmp_path and _processes_naming(str(work)) == []  # SITL's --defaults name the folder
    summary = _ends_cleanly(proc.returncode, json.loads(summary_path.read_text()), err)
    assert summary["reached_goal"], err[-3000:]
    assert re.search(rf"^mission time +{summary['mission_time_s']:.2f} s \(the autopilot's clock\)$", out, re.M), out
    assert re.search(r"^reached goal +yes$", out, re.M), out
    assert "the autopilot runs the sr_fc applet 1.0.0" in err
    log = work / "companion.mcap"
    cycles = _cycles(_sr_events(log))
    assert len(cycles) == summary["cycles"] - summary["lost_cycles"]  # every checkpoint taken, and only those
    windows = [_window(cp_ms, after) for cp_ms, after in cycles]
    assert not [e for _, after in cycles for e in after if e[1] not in (*CLOSES, EV["restored"])]  # no attack
    assert {code for _, code in windows} <= set(CLOSES)
    acks = [a for a in _records(log, "COMMAND_ACK") if a["command"] in (31010, 31011) and a["_dir"] == "rx"]
    assert acks and all((a["target_system"], a["target_component"]) == (1, 191) for a in acks)
    taken = [a["result_param2"] for a in acks if a["command"] == 31010 and a["result"] == ACCEPTED]
    assert taken == sorted(taken) and len(set(taken)) == len(cycles)  # one id per checkpoint, increasing
    assert all(0 <= a["progress"] <= 50 for a in acks)  # the checkpoint's age: at most SRFC_CP_AGE (50 ticks)
    texts = [t["text"] for t in _records(log, "STATUSTEXT")]
    assert not [t for t in texts if t.startswith("sr_fc error")], texts
    # the script's sr-mav report of the log: its full-SR audit on the autopilot's own windows and SIM_STATE truth
    report = json.loads((work / "report" / "summary.json").read_text())
    assert all(Path(f).is_file() for f in report["files"]) and len(report["files"]) >= 3, report["files"]
    audit = report["audit"]
    assert audit["sr_events"] and audit["sr_applet"] == summary["sr_applet"] and audit["ground_truth"]
    # a checkpoint the applet refused as decided too long ago (its age limit is 5 ms of wall time at speed-up 10)
    # is a lost cycle the companion counted, not a window
    assert audit["mc_windows"] == len(cycles) and audit["all_rolled_back"]
    assert audit["not_taken"] == summary["lost_cycles"], (audit["not_taken"], summary["lost_cycles"])
    assert audit["unknown_events"] == audit["malformed_events"] == 0 and audit["mc_above_rho_m"] == 0
    assert audit["mc_ms_min"] >= audit["timing"]["n_mc"] * audit["timing"]["dt_control_s"] * 1000
    assert [row["mc_ms"] for row in audit["rows"] if row["complete"]] == [length for length, _ in windows]
    for row in audit["rows"]:
        if "not_taken" not in row["findings"]:  # a refused checkpoint has no window to close
            assert row["rollback_by"] in ("command", "protected_timer") and row["mc_samples"] >= 15, row


def _sigint_as_at_a_terminal() -> None:
    """SIGINT's default action in the child: a test run in the background inherits it ignored, and a shell
    cannot trap a signal ignored at its start."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@needs_ardupilot
@pytest.mark.parametrize("how", ["ctrl-c", "kill"])
def test_the_script_stops_sitl_when_interrupted(tmp_path, how):
    """A Ctrl-C (SIGINT to the terminal's process group: the script and its companion) or a kill of the script
    alone, once SITL runs: SITL, in a process group of its own, is stopped and gone, the exit code 130 or 143."""
    proc = _run_script(tmp_path, "baseline", str(find_ardupilot()), start_new_session=True,
                       preexec_fn=_sigint_as_at_a_terminal)
    try:
        deadline = time.monotonic() + 60
        sitl: list[str] = []
        while not sitl and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
            sitl = [p for p in _processes_naming(str(tmp_path)) if "/arducopter " in p]
        assert sitl and proc.poll() is None, proc.communicate()
        time.sleep(1.0)  # the companion is starting or waiting for the EKF
        if how == "ctrl-c":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == (130 if how == "ctrl-c" else 143), f"{out}\n{err}"
    assert "fly_ardupilot.sh: interrupted; ArduCopter SITL stopped" in err and "Traceback" not in err, err
    assert _processes_naming(str(tmp_path)) == [], sitl  # SITL and the companion are gone


@needs_ardupilot
@pytest.mark.parametrize("attack", ["hijack", "freeze", "spoof"])
def test_each_attack_lasts_exactly_the_mc_window(tmp_path, short_mission, attack):
    log = tmp_path / "companion.mcap"
    with arducopter(tmp_path / "ap", applet=AppletSettings(attack=attack)) as ap:
        proc = start_companion(ap.url, "ardupilot", short_mission, "--log", str(log))
        rc, summary, err = finish_companion(proc, timeout=150)
    summary = _ends_cleanly(rc, summary, err)
    if attack != "hijack":  # the hijack may cost the goal in a short limit; every window still closes
        assert summary["reached_goal"], err[-3000:]
    cycles = _cycles(_sr_events(log))
    assert len(cycles) == summary["cycles"] - summary["lost_cycles"]
    for cp_ms, after in cycles:
        length, _ = _window(cp_ms, after)
        starts = [t for t, code in after if code == EV["attack_start"]]
        ends = [t for t, code in after if code == EV["attack_end"]]
        codes = [code for _, code in after]
        assert starts == [cp_ms] and len(ends) == 1, (cp_ms, after)  # one attack, from the window's start
        assert codes.index(EV["attack_start"]) < codes.index(EV["attack_end"]), (cp_ms, after)
        assert starts[0] <= ends[0] <= cp_ms + length, (cp_ms, after)  # over by the window's end
        if attack == "spoof":  # the spoofed target lasts until the rollback puts the trusted one back
            assert ends[0] == cp_ms + length, (cp_ms, after)
        else:  # a motor override expires by itself, T_MC after it began
            assert ends[0] - starts[0] == T_MC_MS, (cp_ms, after)


# --- a ground station on ArduCopter's second link (serial1) --------------------------------------------
class Gcs:
    """The test's MAVLink on ArduCopter's serial1: a HEARTBEAT as 255/190 every 0.5 s (the applet sends its
    events only on channels it has heard from), SYSTEM_TIME and LOCAL_POSITION_NED streamed at 20 Hz, and
    everything that comes back kept: SR_EVENTs, COMMAND_ACKs, STATUSTEXTs, SR_APPLET times."""

    def __init__(self, url: str):
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="common")
        self.events: list[tuple[int, int]] = []
        self.acks: list = []
        self.texts: list[str] = []
        self.applet_ms: list[int] = []
        self.time_ms: int | None = None
        self.position: tuple[float, float, float] | None = None
        self.armed_guided = False
        self._heartbeat_at = 0.0
        self._streams: set[int] = set()

    def close(self) -> None:
        self.conn.close()

    def send_as(self, msg, sysid: int = 1, compid: int = 191) -> None:
        self.conn.write(msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)))

    def pump(self, until=lambda: False, timeout: float = 1.0) -> bool:
        """Read (and keep up the heartbeat and the streams) until ``until()`` or ``timeout`` s; ``until()``."""
        deadline = time.monotonic() + timeout
        while True:
            if until():
                return True
            now = time.monotonic()
            if now >= deadline:
                return False
            if now - self._heartbeat_at >= 0.5:
                self._heartbeat_at = now
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                for msg_id in {2, 32} - self._streams:  # SYSTEM_TIME, LOCAL_POSITION_NED every 50 ms, until they come
                    self.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 50_000,
                                                    0, 0, 0, 0, 0)
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None:
                self._keep(msg)

    def _keep(self, msg) -> None:
        kind = msg.get_type()
        if kind == "NAMED_VALUE_INT" and msg.name == "SR_EVENT":
            self.events.append((msg.time_boot_ms, msg.value))
        elif kind == "NAMED_VALUE_INT" and msg.name == "SR_APPLET":
            self.applet_ms.append(msg.time_boot_ms)
        elif kind == "COMMAND_ACK":
            self.acks.append(msg)
        elif kind == "STATUSTEXT":
            self.texts.append(msg.text)
        elif kind == "SYSTEM_TIME":
            self.time_ms = msg.time_boot_ms
            self._streams.add(2)
        elif kind == "LOCAL_POSITION_NED":  # (only once the EKF has its origin)
            self.position = (msg.x, msg.y, msg.z)
            self._streams.add(32)
        elif kind == "HEARTBEAT" and (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1):
            self.armed_guided = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) and msg.custom_mode == 4

    def wait_event(self, code: int, timeout: float, since: int = 0) -> tuple[int, int]:
        """The first SR_EVENT ``code`` at index ``since`` or later of :attr:`events`."""
        found = lambda: next((e for e in self.events[since:] if e[1] == code), None)  # noqa: E731
        assert self.pump(lambda: found() is not None, timeout), f"no SR_EVENT {code} in {timeout} s: {self.events}"
        return found()

    def command(self, msg, sysid: int = 1, compid: int = 191, timeout: float = 2.0, settle: float = 0.05) -> list:
        """Send ``msg`` as ``sysid``/``compid``; every COMMAND_ACK of its command that came back within
        ``timeout`` (after the first, ``settle`` s more: a second ACK would come within it)."""
        before = len(self.acks)
        self.send_as(msg, sysid, compid)
        ours = lambda: [a for a in self.acks[before:] if a.command == msg.command]  # noqa: E731
        if self.pump(lambda: bool(ours()), timeout):
            self.pump(timeout=settle)
        return ours()

    def checkpoint(self, cycle: float, tick: float | None = None, yaw: float = 0.0, ned=None, tag=21330.0,
                   target: int = 1):
        """A COMMAND_LONG checkpoint: by default of the current tick at the current position."""
        n, e, d = self.position if ned is None else ned
        tick = self.time_ms // TICK_MS if tick is None else tick
        return mavlink.MAVLink_command_long_message(target, 1, protocol.CMD_SR_CHECKPOINT, 0, tag, cycle, tick, yaw,
                                                    n, e, d)

    def checkpoint_int(self, cycle: float, tick: float | None = None, x: int | None = None, y: int | None = None,
                       z: float | None = None, tag=21330.0, target: int = 1):
        """A COMMAND_INT checkpoint (x, y: int32 metres, unscaled; z float)."""
        n, e, d = self.position
        tick = self.time_ms // TICK_MS if tick is None else tick
        return mavlink.MAVLink_command_int_message(target, 1, mavlink.MAV_FRAME_LOCAL_NED, protocol.CMD_SR_CHECKPOINT,
                                                   0, 0, tag, cycle, tick, 0.0, round(n) if x is None else x,
                                                   round(e) if y is None else y, d if z is None else z)

    @staticmethod
    def rollback(cycle: float, tag=21330.0, target: int = 1, as_int: bool = False):
        if as_int:
            return mavlink.MAVLink_command_int_message(target, 1, mavlink.MAV_FRAME_LOCAL_NED, protocol.CMD_SR_ROLLBACK,
                                                       0, 0, tag, cycle, protocol.SR_PROTOCOL_VERSION, 0, 0, 0, 0)
        return mavlink.MAVLink_command_long_message(target, 1, protocol.CMD_SR_ROLLBACK, 0, tag, cycle,
                                                    protocol.SR_PROTOCOL_VERSION, 0, 0, 0, 0)

    def last_cp(self) -> int:
        """The applet's last checkpointed cycle: ``result_param2`` of the ACK to a stale rollback (cycle 0 is
        stale once a checkpoint was taken, and a rollback of cycle 0 retires nothing then)."""
        acks = self.command(self.rollback(0))
        assert len(acks) == 1, acks
        return acks[0].result_param2


def _airborne(gcs: Gcs, altitude_m: float = 1.5) -> None:
    """GUIDED, armed and hovering ``altitude_m`` up, by the test's ground station (no companion)."""
    assert gcs.pump(lambda: gcs.position is not None and gcs.time_ms is not None, 60), "no LOCAL_POSITION_NED"
    deadline = time.monotonic() + 60
    while True:  # the EKF's pre-arm checks pass ~35 s of autopilot time after boot
        gcs.command(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0),
                    255, 190, timeout=1.0)
        acks = gcs.command(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0,
                                                                0, 0, 0, 0, 0), 255, 190, timeout=1.0)
        if acks and acks[0].result == ACCEPTED:
            break
        assert time.monotonic() < deadline, f"ArduCopter never armed: {gcs.texts[-5:]}"
        gcs.pump(timeout=0.5)
    acks = gcs.command(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0,
                                                            altitude_m), 255, 190)
    assert acks and acks[0].result == ACCEPTED, (acks, gcs.texts[-5:])
    assert gcs.pump(lambda: gcs.position[2] < -(altitude_m - 0.3) and gcs.armed_guided, 30), gcs.position


def _near(a, b, tolerance_m: float) -> bool:
    return math.dist(a, b) <= tolerance_m


@needs_ardupilot
def test_a_killed_companion_gets_the_protected_timer_then_the_failsafe(tmp_path, short_mission):
    """Three silences in one boot. First the companion itself, SIGKILLed right after its second checkpoint
    (seen on the ground-station link). A companion restarted on the same boot cannot fly again (measured: its
    take-off is refused FAILED in the air), so twice more the test plays the companion (1/191 on serial1):
    one checkpoint where the vehicle hovers, then silence. Each time the applet closes the window itself
    (protected timer) and fails safe ~SRFC_CMP_TMO after the companion's last message, still in GUIDED."""
    with arducopter(tmp_path / "ap", applet=AppletSettings(), gcs_link=True) as ap:
        gcs = Gcs(ap.gcs_url)
        proc = start_companion(ap.url, "ardupilot", short_mission, stderr=subprocess.DEVNULL)
        try:
            first, _ = gcs.wait_event(EV["checkpoint"], 90)
            since = gcs.events.index((first, EV["checkpoint"])) + 1
            cp_ms, _ = gcs.wait_event(EV["checkpoint"], 10, since)
            proc.kill()
            before_kill_ms = gcs.time_ms
            since = gcs.events.index((cp_ms, EV["checkpoint"])) + 1
            assert gcs.pump(lambda: gcs.time_ms != before_kill_ms, 2)
            killed_by_ms = gcs.time_ms  # the autopilot's clock soon after the kill (SYSTEM_TIME every 50 ms)
            # its last message: sent after the first checkpoint; read by the applet after the kill when it was
            # still on its way (measured on a loaded machine: a COMMAND_LONG read 73 ms after `killed_by_ms`)
            rounds = [(cp_ms, first, killed_by_ms + MC_LATE_MS, since)]
            gcs.wait_event(EV["failsafe"], 5, since)
            assert proc.wait(timeout=10) == -signal.SIGKILL
            for _ in range(2):
                last = gcs.last_cp()  # from 1/191: the companion is back (the failsafe clears)
                hold = gcs.position
                since = len(gcs.events)
                sent_by_ms = gcs.time_ms  # the autopilot's clock before we send (at most 50 ms old)
                acks = gcs.command(gcs.checkpoint(last + 1))
                assert [(a.result, a.result_param2) for a in acks] == [(ACCEPTED, last + 1)], acks
                cp_ms, _ = gcs.wait_event(EV["checkpoint"], 2, since)
                rounds.append((cp_ms, sent_by_ms, cp_ms, since))  # our last message as the companion: it
                gcs.wait_event(EV["failsafe"], 5, since)
            assert gcs.pump(timeout=0.3) is False  # 3 s of autopilot time holding
            assert gcs.armed_guided and _near(gcs.position, hold, 0.5), (gcs.position, hold)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            gcs.close()
    silences = [re.fullmatch(r"failsafe: companion silent (\d+) ms", t) for t in gcs.texts if "silent" in t]
    assert len(silences) == 3 and all(silences), gcs.texts
    silences = [int(m[1]) for m in silences]
    for (cp_ms, sent_ms, last_heard_ms, since), silent_ms in zip(rounds, silences):
        after = [e for e in gcs.events[since:] if e[0] >= cp_ms]
        fs_ms = next(t for t, code in after if code == EV["failsafe"])
        window = [e for e in after if e[0] <= fs_ms and e[1] != EV["failsafe"]]
        assert _window(cp_ms, window)[1] == EV["protected_timer"], window  # no rollback came: the applet's own
        # the failsafe: SRFC_CMP_TMO after the companion's last message as the applet heard it (its text), which
        # was sent after `sent_ms` and heard by `last_heard_ms` (a checkpoint's own message is heard before the
        # applet takes its target and stamps the checkpoint: measured on a loaded machine, 34 ms before)
        heard_ms = fs_ms - silent_ms
        assert CMP_TMO_MS < silent_ms <= CMP_TMO_MS + MC_LATE_MS and sent_ms <= heard_ms <= last_heard_ms, \
            (cp_ms, sent_ms, last_heard_ms, fs_ms, silent_ms)
    assert sum(t.startswith("protected timer: cycle") for t in gcs.texts) >= 3, gcs.texts
    assert not [t for t in gcs.texts if t.startswith("sr_fc error")], gcs.texts


@needs_ardupilot
def test_hostile_sr_commands_are_refused_by_the_rules_and_the_applet_keeps_running(tmp_path):
    """SR commands with the wire's worst floats (tests/hostile.py), bad tags, cycle ids and ticks, from other
    senders and for other systems, disarmed and then hovering in GUIDED (where a valid checkpoint is taken:
    the control): each gets the ACK the rules give (UNSUPPORTED without the SR tag, DENIED for a bad value
    or a sender other than 1/191, none for another system), once; no checkpoint is taken, nothing moves, and
    the applet still reports and still takes a valid checkpoint afterwards."""
    nan, inf = math.nan, math.inf
    wrong: list[str] = []
    with arducopter(tmp_path / "ap", applet=AppletSettings(), gcs_link=True) as ap:
        gcs = Gcs(ap.gcs_url)
        state = {"last": -1}

        def expect(label: str, msg, result: int | None, sysid: int = 1, compid: int = 191) -> None:
            acks = gcs.command(msg, sysid, compid, timeout=2.0 if result is not None else 0.3)
            got = [(a.result, a.result_param2, a.target_system, a.target_component) for a in acks]
            want = [] if result is None else [(result, state["last"], sysid, compid)]
            if got != want:
                wrong.append(f"{label}: {got} (want {want})")

        try:
            assert gcs.pump(lambda: bool(gcs.applet_ms) and gcs.time_ms is not None, 60), gcs.texts
            hover = (0.0, 0.0, -1.5)
            # disarmed: refused before and after the value checks
            expect("checkpoint disarmed", gcs.checkpoint(1, ned=hover), DENIED)
            expect("checkpoint disarmed, cycle NaN", gcs.checkpoint(nan, ned=hover), DENIED)
            expect("checkpoint disarmed, tag NaN", gcs.checkpoint(1, ned=hover, tag=nan), UNSUPPORTED)
            expect("rollback with no checkpoint yet", gcs.rollback(1), DENIED)
            expect("checkpoint disarmed, for system 2", gcs.checkpoint(1, ned=hover, target=2), None)
            _airborne(gcs)
            hold = gcs.position
            since = len(gcs.events)
            acks = gcs.command(gcs.checkpoint(1))  # the control: a valid one is taken
            assert [(a.result, a.result_param2) for a in acks] == [(ACCEPTED, 1)], (acks, gcs.texts[-5:])
            gcs.wait_event(EV["checkpoint"], 2, since)
            gcs.wait_event(EV["restored"], 3, since)
            state["last"], nxt = 1, 2
            hostile_from = len(gcs.events)

            for tag in (nan, inf, -inf, 0.0, 21331.0, -21330.0, 1e38):
                expect(f"checkpoint tag {tag}", gcs.checkpoint(nxt, tag=tag), UNSUPPORTED)
                expect(f"rollback tag {tag}", gcs.rollback(state["last"], tag=tag), UNSUPPORTED)
            for cycle in (*WIRE_FLOATS, -1.0, 2.0**24 + 2, 1e9):
                expect(f"checkpoint cycle {cycle}", gcs.checkpoint(cycle), DENIED)
                expect(f"rollback cycle {cycle}", gcs.rollback(cycle), DENIED)
            for tick in (*WIRE_FLOATS, -1.0, -1000.0, 2.0**30 + 64):
                expect(f"checkpoint tick {tick}", gcs.checkpoint(nxt, tick=tick), DENIED)
            expect("checkpoint tick 1 s ahead", gcs.checkpoint(nxt, tick=gcs.time_ms // TICK_MS + 100), DENIED)
            expect("checkpoint tick 1 s old", gcs.checkpoint(nxt, tick=gcs.time_ms // TICK_MS - 100), DENIED)
            for yaw in (1e38, -1e38, 3.4028234e38, 7.0, -7.0):
                expect(f"checkpoint yaw {yaw}", gcs.checkpoint(nxt, yaw=yaw), DENIED)
            for axis in range(3):
                for value in WIRE_FLOATS:
                    ned = list(hold)
                    ned[axis] = value
                    expect(f"checkpoint position[{axis}] {value}", gcs.checkpoint(nxt, ned=ned), DENIED)
            for ned in ((1000.5, 0.0, -1.5), (0.0, 0.0, -1000.5), (800.0, 800.0, -1.5)):
                expect(f"checkpoint {ned}: beyond 1000 m", gcs.checkpoint(nxt, ned=ned), DENIED)
            # COMMAND_INT: x, y int32 metres
            expect("checkpoint_int tag NaN", gcs.checkpoint_int(nxt, tag=nan), UNSUPPORTED)
            for cycle in (nan, inf, 1e38, -1.0):
                expect(f"checkpoint_int cycle {cycle}", gcs.checkpoint_int(cycle), DENIED)
            for tick in (nan, -inf, -1.0):
                expect(f"checkpoint_int tick {tick}", gcs.checkpoint_int(nxt, tick=tick), DENIED)
            for z in (nan, inf, -inf, 1e38):
                expect(f"checkpoint_int z {z}", gcs.checkpoint_int(nxt, z=z), DENIED)
            for x, y in ((1001, 0), (-5, -1001)):  # (x, y whose squares overflow int32: the test below)
                expect(f"checkpoint_int x {x} y {y}", gcs.checkpoint_int(nxt, x=x, y=y), DENIED)
            expect("rollback_int tag NaN", gcs.rollback(state["last"], tag=nan, as_int=True), UNSUPPORTED)
            for cycle in (nan, inf):
                expect(f"rollback_int cycle {cycle}", gcs.rollback(cycle, as_int=True), DENIED)
            # stale and replayed cycle ids
            expect("checkpoint stale cycle 0", gcs.checkpoint(0), DENIED)
            expect("rollback stale cycle 0", gcs.rollback(0), DENIED)
            expect("rollback of a cycle never checkpointed", gcs.rollback(2.0**24), DENIED)
            expect("checkpoint replayed, elsewhere", gcs.checkpoint(state["last"], ned=(5.0, 5.0, -5.0)), ACCEPTED)
            expect("checkpoint_int replayed", gcs.checkpoint_int(state["last"], x=5, y=5), ACCEPTED)
            expect("checkpoint replayed, cycle 1.5", gcs.checkpoint(state["last"] + 0.5), ACCEPTED)
            expect("rollback replayed", gcs.rollback(state["last"]), ACCEPTED)
            # other senders, other systems
            for sysid, compid in ((255, 190), (1, 190), (2, 191), (0, 0)):
                expect(f"checkpoint from {sysid}/{compid}", gcs.checkpoint(nxt), DENIED, sysid, compid)
            # ArduPilot's routing drops a frame with its own ids (a loop) before any script sees it
            expect("checkpoint from 1/1, the autopilot's own ids", gcs.checkpoint(nxt), None, 1, 1)
            expect("rollback from 255/190", gcs.rollback(state["last"]), DENIED, 255, 190)
            expect("checkpoint from 255/190, tag NaN", gcs.checkpoint(nxt, tag=nan), UNSUPPORTED, 255, 190)
            expect("checkpoint for every system, cycle NaN", gcs.checkpoint(nan, target=0), DENIED)
            for target in (2, 255):
                expect(f"checkpoint for system {target}", gcs.checkpoint(nxt, target=target), None)
            expect("checkpoint_int for system 2", gcs.checkpoint_int(nxt, target=2), None)
            expect("rollback for system 2", gcs.rollback(state["last"], target=2), None)
            # a rollback of the next cycle retires it: its checkpoint, if it comes after all, is refused
            expect("rollback of the next cycle", gcs.rollback(nxt), DENIED)
            expect("checkpoint of a retired cycle", gcs.checkpoint(nxt), DENIED)
            hostile_events = gcs.events[hostile_from:]
            assert gcs.pump(timeout=0.3) is False
            still = gcs.position
            # still running: SR_APPLET once a second, and a valid checkpoint taken
            reports = len(gcs.applet_ms)
            assert gcs.pump(lambda: len(gcs.applet_ms) > reports, 3), "SR_APPLET stopped"
            since = len(gcs.events)
            acks = gcs.command(gcs.checkpoint(nxt + 1))
            assert [(a.result, a.result_param2) for a in acks] == [(ACCEPTED, nxt + 1)], (acks, gcs.texts[-5:])
            gcs.wait_event(EV["checkpoint"], 2, since)
            gcs.wait_event(EV["restored"], 3, since)
        finally:
            gcs.close()
    assert not wrong, "\n".join(wrong)
    assert EV["checkpoint"] not in [code for _, code in hostile_events], hostile_events
    assert _near(still, hold, 0.5), (still, hold)  # no hostile or replayed checkpoint moved the vehicle
    assert not [t for t in gcs.texts if t.startswith("sr_fc error")], gcs.texts


SRFC_NAMES = [name.removeprefix("SRFC_") for name in applet_ranges()]
"""The names of the applet's parameters table (``SRFC_`` + each)."""


@needs_ardupilot
def test_disarmed_int32_ranges_and_the_srfc_parameters_from_a_gcs(tmp_path):
    """One boot, disarmed, so nothing flies. (1) A COMMAND_INT checkpoint beyond 1000 m is refused for its range
    before the armed check, also where its int32 x or y squared wraps a 32-bit integer (the applet's Lua has
    them): one the range check let through would be refused only as "not armed in GUIDED". (2) The applet's
    parameters live in ArduCopter's parameter table: a ground station reads and sets each of them with the plain
    parameter protocol, and the applet follows a change at once (SRFC_ENABLE 0: UNSUPPORTED, as stock
    firmware; 1 again: the SR rules, here DENIED while disarmed)."""
    with arducopter(tmp_path / "ap", applet=AppletSettings(), gcs_link=True) as ap:
        gcs = Gcs(ap.gcs_url)
        try:
            assert gcs.pump(lambda: bool(gcs.applet_ms) and gcs.time_ms is not None, 60), gcs.texts
            gcs.position = (0.0, 0.0, -1.5)
            reasons = {}
            for x, y in ((1001, 0), (65536, 0), (2**31 - 1, 0), (0, -(2**31))):  # the first: the control
                texts = len(gcs.texts)
                acks = gcs.command(gcs.checkpoint_int(1, x=x, y=y))
                assert [a.result for a in acks] == [DENIED], acks
                refusals = lambda: [t for t in gcs.texts[texts:] if "refused" in t]  # noqa: B023, E731
                gcs.pump(lambda: bool(refusals()), 1.0)  # noqa: B023
                reasons[(x, y)] = refusals()

            def param(name: str, value: float | None = None):
                if value is None:
                    gcs.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
                else:
                    gcs.conn.mav.param_set_send(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
                deadline = time.monotonic() + 3
                while time.monotonic() < deadline:
                    msg = gcs.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                    if msg is not None and msg.param_id == name:
                        return msg.param_value
                return None

            assert param("SRFC_T_MC") == pytest.approx(0.2) and param("SRFC_CMP_COMP") == 191
            assert param("SRFC_ENABLE", 0) == 0
            assert [a.result for a in gcs.command(gcs.checkpoint(1))] == [UNSUPPORTED]
            assert param("SRFC_ENABLE", 1) == 1
            assert [a.result for a in gcs.command(gcs.checkpoint(1))] == [DENIED]  # disarmed: the SR rules again
            values = {name: param(f"SRFC_{name}") for name in SRFC_NAMES}
        finally:
            gcs.close()
    assert reasons[(1001, 0)] == ["checkpoint refused: more than 1000 m from home"], reasons
    assert all(r == ["checkpoint refused: more than 1000 m from home"] for r in reasons.values()), reasons
    written = applet_parameters(SRMavConfig())
    assert all(values[name] == pytest.approx(written.get(f"SRFC_{name}", values[name])) for name in SRFC_NAMES)
    assert None not in values.values(), values  # every one of the table answers PARAM_REQUEST_READ
