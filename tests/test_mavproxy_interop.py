"""A real ground station against the simulated flight controller: MAVProxy (from PyPI) flies `sr-mav sim`.

MAVProxy is driven through its stdin like a person at its prompt: it connects, downloads the parameters
(it tries MAVFTP first; our NAK must send it to PARAM_REQUEST_LIST), switches to GUIDED, arms, takes off
and moves the vehicle with its own commands. A second, passive pymavlink listener on the sim's companion
link checks independently, on ground truth (SIM_STATE) and on the estimate (LOCAL_POSITION_NED), that the
vehicle really moved; the sim's --summary-out checks the FC's own record afterwards.
"""

from __future__ import annotations

import math
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported

try:
    import MAVProxy  # noqa: F401
except ImportError:  # pragma: no cover - the dev extra installs it
    pytest.skip("MAVProxy is not installed (pip install -e '.[dev]' brings it)", allow_module_level=True)

from pymavlink import mavutil  # noqa: E402
from sitl import free_port, read_json  # noqa: E402

HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 40.4433, -79.9436, 300.0
EARTH_RADIUS_M = 6378137.0
SPEEDUP = 2.0  # the sim runs twice as fast as the wall clock: shorter waits, same flight


def mavproxy_command() -> list[str]:
    script = Path(sys.executable).with_name("mavproxy.py")
    if not script.exists():
        found = shutil.which("mavproxy.py")
        if found is None:
            pytest.fail("MAVProxy is importable but its mavproxy.py script is not installed")
        script = Path(found)
    return [sys.executable, str(script)]


def stop(proc: subprocess.Popen, grace_s: float = 0.0, timeout_s: float = 5.0) -> None:
    """Let it end by itself for ``grace_s``, then SIGTERM, then SIGKILL: never leave a child behind."""
    for action, wait_s in ((None, grace_s), (proc.terminate, timeout_s), (proc.kill, timeout_s)):
        if proc.poll() is not None:
            return
        if action is not None:
            action()
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            pass


class MAVProxyShell:
    """MAVProxy at its prompt: lines in on stdin, everything it prints collected by a reader thread."""

    def __init__(self, port: int, workdir: Path):
        state = workdir / "mavproxy-state"
        state.mkdir()
        # HOME: no ~/.mavinit.scr is run and nothing is written to the real home; unbuffered: see it all at once
        env = dict(os.environ, HOME=str(workdir), PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [*mavproxy_command(), f"--master=udpin:127.0.0.1:{port}", f"--state-basedir={state}",
             "--load-module=message"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            cwd=workdir, env=env)
        self.text = ""
        self._chunks: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._chunks.put(line)

    def _collect(self) -> None:
        while True:
            try:
                self.text += self._chunks.get_nowait()
            except queue.Empty:
                return

    def send(self, line: str) -> int:
        """Type one command; returns where in the output its answer starts."""
        self._collect()
        start = len(self.text)
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return start

    def close(self) -> None:
        """`exit` and end of input: MAVProxy's prompt blocks in input(), so SIGTERM alone does not end it."""
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write("exit\n")
                self.proc.stdin.close()
            except (BrokenPipeError, OSError):
                pass
        stop(self.proc, grace_s=5.0)

    def expect(self, pattern: str, timeout_s: float, start: int = 0) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while True:
            self._collect()
            match = re.compile(pattern).search(self.text, start)
            if match:
                return match
            if time.monotonic() > deadline or self.proc.poll() is not None:
                pytest.fail(f"MAVProxy did not print {pattern!r} within {timeout_s} s; it printed:\n{self.text}")
            time.sleep(0.05)


class Listener:
    """A passive pymavlink endpoint on the sim's companion link, keeping the latest of each message."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191,
                                               dialect="common")
        self.latest: dict[str, object] = {}
        self.params: dict[str, object] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            self.latest[msg.get_type()] = msg
            if msg.get_type() == "PARAM_VALUE":
                self.params[msg.param_id] = msg

    def wait_for(self, kind: str, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while kind not in self.latest:
            if time.monotonic() > deadline:
                pytest.fail(f"no {kind} from the sim on the companion link within {timeout_s} s "
                            f"(got {sorted(self.latest)})")
            time.sleep(0.02)
        return self.latest[kind]

    def truth_ned(self) -> tuple[float, float, float]:
        """Ground-truth position from SIM_STATE (lat_int/lon_int: the float lat/lon are too coarse)."""
        m = self.latest["SIM_STATE"]
        north = math.radians(m.lat_int * 1e-7 - HOME_LAT_DEG) * EARTH_RADIUS_M
        east = math.radians(m.lon_int * 1e-7 - HOME_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))
        return north, east, HOME_ALT_M - m.alt

    def estimate_ned(self) -> tuple[float, float, float]:
        m = self.latest["LOCAL_POSITION_NED"]
        return m.x, m.y, m.z

    def wait_until(self, what: str, predicate, timeout_s: float) -> tuple[float, float, float]:
        deadline = time.monotonic() + timeout_s
        while True:
            truth = self.truth_ned()
            if predicate(truth):
                return truth
            if time.monotonic() > deadline:
                pytest.fail(f"the vehicle did not {what} within {timeout_s} s: truth at {truth}")
            time.sleep(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


@pytest.fixture
def flight(tmp_path):
    """`sr-mav sim` with MAVProxy on its GCS link and a listener on its companion link; all stopped after."""
    yield from _flight(tmp_path)


@pytest.fixture
def keyed_flight(tmp_path):
    """The same with `sr-mav sim --key`; also yields the key file's line, which MAVProxy takes as passphrase."""
    key = tmp_path / "sim.key"
    made = subprocess.run([sys.executable, "-m", "sr_mav.cli", "keygen", str(key)], capture_output=True, text=True)
    assert made.returncode == 0, made.stderr
    for parts in _flight(tmp_path, "--key", str(key)):
        yield (*parts, key.read_text().strip())


def _flight(tmp_path, *sim_args: str):
    gcs_port = free_port()
    companion_port = free_port()
    while companion_port == gcs_port:
        companion_port = free_port()
    listener = Listener(companion_port)
    summary = tmp_path / "fc.json"
    sim_log = open(tmp_path / "sim.log", "w")
    sim = subprocess.Popen(
        [sys.executable, "-m", "sr_mav.cli", "sim", "--gcs", f"udpout:127.0.0.1:{gcs_port}",
         "--companion", f"udpout:127.0.0.1:{companion_port}", "--speedup", str(SPEEDUP),
         "--summary-out", str(summary), *sim_args],
        stdout=sim_log, stderr=subprocess.STDOUT, cwd=tmp_path)
    mavproxy = None
    try:
        mavproxy = MAVProxyShell(gcs_port, tmp_path)
        yield mavproxy, listener, sim, summary
    finally:
        if mavproxy is not None:
            mavproxy.close()
        stop(sim)
        sim_log.close()
        listener.close()



def guided_and_armed(mavproxy) -> None:
    """``mode GUIDED`` and ``arm throttle`` at MAVProxy's prompt, each ACCEPTED and reported by MAVProxy."""
    at = mavproxy.send("mode GUIDED")
    mavproxy.expect(r"DO_SET_MODE: ACCEPTED", 10, at)
    mavproxy.expect(r"Mode GUIDED", 10, at)
    at = mavproxy.send("arm throttle")
    mavproxy.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", 10, at)
    mavproxy.expect(r"\bARMED\b", 10, at)

def test_mavproxy_loads_params_sets_guided_arms_and_flies(flight, tmp_path):
    mavproxy, listener, sim, summary_path = flight

    # connection: MAVProxy sees an ArduCopter in STABILIZE
    mavproxy.expect(r"Detected vehicle 1:1", 60)
    detected = time.monotonic()
    mavproxy.expect(r"Mode STABILIZE", 10)
    listener.wait_for("SIM_STATE", 10)
    start = listener.truth_ned()
    assert abs(start[0] - 1) < 0.1 and abs(start[1] - 1) < 0.1 and abs(start[2] + 1) < 0.1, start

    # parameters: MAVProxy asks by MAVFTP first; the NAK must send it to PARAM_REQUEST_LIST promptly
    received = mavproxy.expect(r"Received (\d+) parameters( \(ftp\))?", 20)
    assert received.group(2) is None, "MAVFTP is NAKed: the list must come by PARAM_REQUEST_LIST"
    assert time.monotonic() - detected < 10, "the parameter download waited for MAVFTP to time out"
    n = int(received.group(1))
    listener.conn.mav.param_request_read_send(1, 1, b"", 0)
    first = listener.wait_for("PARAM_VALUE", 5)
    assert n == first.param_count >= 12
    at = mavproxy.send("param show SR_T_MC")
    assert abs(float(mavproxy.expect(r"SR_T_MC\s+([0-9.]+)", 5, at).group(1)) - 0.2) < 1e-6
    at = mavproxy.send("param show SR_COMP_TMO")
    assert float(mavproxy.expect(r"SR_COMP_TMO\s+([0-9.]+)", 5, at).group(1)) == 100

    # mode and arming, as MAVProxy reports them
    guided_and_armed(mavproxy)

    # takeoff: MAV_CMD_NAV_TAKEOFF with param7 = 2 m -> up by 1 m from the spawn hover at 1 m
    at = mavproxy.send("takeoff 2")
    mavproxy.expect(r"NAV_TAKEOFF: ACCEPTED", 10, at)
    up = listener.wait_until("climb to 2 m", lambda p: p[2] < -1.8, 30)
    assert abs(up[0] - 1) < 0.2 and abs(up[1] - 1) < 0.2

    # a LOCAL_NED position target, position-only mask 3576, sent with MAVProxy's own `message` command
    at = mavproxy.send("message SET_POSITION_TARGET_LOCAL_NED 0 1 1 1 3576 2.5 1.0 -2.0 0 0 0 0 0 0 0 0")
    moved = listener.wait_until("fly north to x = 2.5", lambda p: p[0] > 2.3, 30)
    assert abs(moved[1] - 1) < 0.2 and abs(moved[2] + 2) < 0.2
    est = listener.estimate_ned()
    assert all(abs(a - b) < 0.2 for a, b in zip(est, listener.truth_ned())), (est, listener.truth_ned())

    # a velocity target is refused, and MAVProxy shows the FC's STATUSTEXT
    at = mavproxy.send("message SET_POSITION_TARGET_LOCAL_NED 0 1 1 1 3527 0 0 0 1 0 0 0 0 0 0 0")
    mavproxy.expect(r"setpoint refused: type_mask 0x0dc7", 10, at)

    # still GUIDED and armed: the prompt names the mode, and disarming in the air is refused
    at = mavproxy.send("disarm")
    mavproxy.expect(r"COMPONENT_ARM_DISARM: DENIED", 10, at)
    mavproxy.expect(r"GUIDED>", 5, at)
    assert "DISARMED" not in mavproxy.text[at:]

    # the FC's own record, written when it stops
    stop(sim)
    assert sim.returncode == 0, (tmp_path / "sim.log").read_text()
    summary = read_json(summary_path)
    kinds = [kind for _, kind, _ in summary["fc_events"]]
    assert "armed" in kinds and ["mode", "GUIDED"] in [[k, d] for _, k, d in summary["fc_events"]]
    assert "disarmed" not in kinds
    assert summary["counters"]["bad_frames"] == 0
    assert summary["counters"]["refused_setpoints"] == 1
    assert not summary["terminated"]


def test_mavproxy_with_the_key_commands_a_keyed_sim_and_without_it_only_watches(keyed_flight, tmp_path):
    mavproxy, listener, sim, summary_path, passphrase = keyed_flight

    # without the key: the signed telemetry and the (read-only) parameter download work ...
    mavproxy.expect(r"Detected vehicle 1:1", 60)
    mavproxy.expect(r"Mode STABILIZE", 10)
    mavproxy.expect(r"Received (\d+) parameters", 20)
    # ... but a command is dropped unanswered, and the FC says so (a STATUSTEXT every 10 s at most)
    at_mode = mavproxy.send("mode GUIDED")
    mavproxy.expect(r"refused \d+ unsigned, last \w+", 10)
    at = mavproxy.send("arm throttle")
    time.sleep(3)  # the same 3 s (at least) without an answer for each command: waited once for both
    mavproxy._collect()
    assert "DO_SET_MODE: ACCEPTED" not in mavproxy.text[at_mode:] and "Mode GUIDED" not in mavproxy.text[at_mode:]
    assert "COMPONENT_ARM_DISARM: ACCEPTED" not in mavproxy.text[at:] and "ARMED" not in mavproxy.text[at:]

    # with the key file's line as its passphrase (MAVProxy's signing module, loaded by default) it commands
    at = mavproxy.send(f"signing key {passphrase}")
    mavproxy.expect(r"Setup signing key", 10, at)
    guided_and_armed(mavproxy)
    assert passphrase not in (tmp_path / "sim.log").read_text()

    stop(sim)
    assert sim.returncode == 0, (tmp_path / "sim.log").read_text()
    summary = read_json(summary_path)
    events = [[kind, detail] for _, kind, detail in summary["fc_events"]]
    assert events.count(["mode", "GUIDED"]) == 1 and [k for k, _ in events].count("armed") == 1
    assert summary["counters"]["unsigned_refused"] >= 2 and summary["counters"]["bad_signature"] == 0
    assert summary["counters"]["bad_frames"] == 0
