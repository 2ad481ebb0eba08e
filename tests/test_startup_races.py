"""A flight's processes find each other, not someone else (issue 25, parts 5 and 6), over real UDP with real
``sr-mav`` processes: a ``--gcs`` that reflects the FC's own (validly signed) frames to the companion's port is
a stranger, two flights on one port are "in use", ``--timeout`` holds when a peer never appears, and a bad
endpoint is one line and exit 2 in the parent and in each child."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from sitl import WORKDIR, free_port, run_sr_mav, sr_mav_cmd

from sr_mav.cli import main
from sr_mav.cli.launch import Flight, FlyOptions, _child_cmd, check_same_flight
from sr_mav.errors import UsageError
from sr_mav.mavlink.endpoint import bind_udp, parse_endpoint
from sr_mav.mavlink.link import MavLink

#: A short mission (7 SR cycles): the race is at the start, the flight only has to finish.
SHORT = "[mission]\ngoal = [1.5, 1.5, 1.5]\n"
#: The reflector forwards this many of the FC's GCS datagrams to the companion's port (the tester's attack).
REFLECTED = 20


@pytest.fixture(scope="module")
def short_config(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("races") / "short.toml"
    path.write_text(SHORT)
    return str(path)


class Reflector:
    """A ``--gcs`` listener that sends the FC's first :data:`REFLECTED` datagrams on to ``target`` (from its own
    socket): the FC's frames, signed with the flight's key when the flight is signed."""

    def __init__(self, target_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.target = ("127.0.0.1", target_port)
        self.forwarded = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set() and self.forwarded < REFLECTED:
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.sock.sendto(data, self.target)
            self.forwarded += 1

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.sock.close()


def _fly(*args: str) -> subprocess.Popen:
    return subprocess.Popen(sr_mav_cmd("fly", "--log", "none", "--json", *args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=WORKDIR)


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_a_gcs_reflecting_the_fcs_frames_to_the_companion_breaks_no_flight_and_a_port_is_one_flights(short_config):
    """6 lockstep flights at once, 3 signed with their per-flight key and 3 unsigned, each with a reflector on
    its --gcs: every one completes, and each companion dropped exactly its reflected datagrams, unread. A 7th
    ``fly --port`` on the first flight's port, 0.5 s after it, is "in use" at once (exit 2) and crosses nothing:
    the first flight's summary is its own."""
    flights = []
    for i in range(6):
        port = free_port()
        reflector = Reflector(port)
        signing = () if i % 2 else ("--insecure",)
        flights.append((reflector, _fly("--config", short_config, "--seed", str(i), "--port", str(port),
                                        "--gcs", f"udpout:127.0.0.1:{reflector.port}", *signing)))
        if i == 0:
            time.sleep(0.5)
            started = time.monotonic()
            second = run_sr_mav("fly", "--config", short_config, "--insecure", "--port", str(port), "--log", "none",
                                timeout=60)
            took = time.monotonic() - started
    try:
        for reflector, proc in flights:
            out, err = proc.communicate(timeout=180)
            assert proc.returncode == 0, err[-2000:]
            summary = json.loads(out)
            assert summary["reached_goal"] and reflector.forwarded == REFLECTED
            assert summary["companion"]["foreign_address"] == REFLECTED
    finally:
        for reflector, proc in flights:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
            reflector.close()
    line = _one_line(second.stderr)
    assert second.returncode == 2 and "--port: UDP port" in line and "is in use" in line, line
    assert second.stdout == "" and took < 15, took  # the parent's bind: before any child starts


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of ``pid``'s child processes, from /proc."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append((int(entry.name), cmdline))
    return out


def test_timeout_holds_when_a_peer_never_appears(short_config):
    """The companion is stopped (SIGSTOP) the moment it is spawned, before it can open its socket: the FC's
    peer never appears. ``fly --timeout 2`` ends within the timeout plus the FC's own start-up (its CPU time is
    progress: a slow start is not a stall), in one line, exit 2."""
    absent, timeout_s = "companion", 2.0
    started = time.monotonic()
    proc = _fly("--config", short_config, "--insecure", "--timeout", str(timeout_s))
    stopped = None
    try:
        while stopped is None and time.monotonic() - started < 30:
            for pid, cmdline in _children(proc.pid):
                if " ".join(_child_cmd(absent)[1:]) + " " in cmdline:
                    os.kill(pid, signal.SIGSTOP)
                    stopped, started = pid, time.monotonic()
            time.sleep(0.005)
        assert stopped is not None, "the child never started"
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    took = time.monotonic() - started
    line = _one_line(err)
    assert proc.returncode == 2 and "made no progress for 2 s of wall time (--timeout)" in line, line
    assert "the companion never started" in line and out == "" and took < timeout_s + 20, took


BAD_ENDPOINTS = [
    (["sim", "--companion", "udpout:no.such.host.invalid:14540"], "cannot resolve host 'no.such.host.invalid'"),
    (["sim", "--gcs", "udpout:127.0.0.1:99999"], "the port must be a whole number in 1-65535, got '99999'"),
    (["sim", "--gcs", "warp:127.0.0.1:14550"], "unknown scheme 'warp'"),
    (["sim", "--companion", "udpout:127.0.0.1"], "expected udpout:HOST:PORT"),
    (["companion", "--connect", "udpin:127.0.0.1:0"], "in 1-65535, got '0'"),
    (["companion", "--connect", "udpin:no.such.host.invalid:14540"], "cannot resolve host"),
    (["companion", "--autopilot-address", "127.0.0.1:70000"], "in 1-65535, got '70000'"),
    (["companion", "--autopilot-address", "nowhere"], "must be HOST:PORT"),
    (["identify", "--out", "x.json", "--connect", "tcp:127.0.0.1:-5"], "in 1-65535, got '-5'"),
    (["fly", "--gcs", "udpout:127.0.0.1:99999"], "in 1-65535, got '99999'"),
    (["fly", "--gcs", "udpout:no.such.host.invalid:14550"], "cannot resolve host"),
    (["fly", "--port", "0"], "in 1-65535, got '0'"),
    (["fly", "--port", "65536"], "in 1-65535, got '65536'"),
]


@pytest.mark.parametrize("args, fragment", BAD_ENDPOINTS)
def test_a_bad_endpoint_is_one_line_and_exit_2(args, fragment, capsys):
    """The CLI's own entry point (what each process runs): argparse's check, before any socket or child."""
    assert main(args) == 2
    captured = capsys.readouterr()
    assert fragment in _one_line(captured.err) and captured.out == ""


def test_the_testers_unresolvable_host_is_one_line_in_a_real_process():
    """The finding as reported (``sim`` died of a socket.gaierror traceback); ``fly --gcs`` with port 99999 (whose
    FC child died of OverflowError) is refused by the parent above and by the FC's link below."""
    args, fragment = BAD_ENDPOINTS[0]
    out = run_sr_mav(*args, timeout=60)
    assert out.returncode == 2 and fragment in _one_line(out.stderr) and out.stdout == ""


def test_each_link_checks_its_url_when_it_opens():
    """The children's second check: a URL that reached a link (a launcher's, a script's) is refused there."""
    for url, fragment in (("udpout:no.such.host.invalid:14540", "cannot resolve host"),
                          ("udpout:127.0.0.1:99999", "in 1-65535"), ("warp:1:2", "unknown scheme")):
        with pytest.raises(UsageError, match=fragment):
            MavLink(url, 1, 1, "companion")


def test_a_listening_port_in_use_is_one_line_in_a_child(capsys):
    """A standalone companion binds its udpin exclusively: pymavlink's SO_REUSEADDR would let it share a port held
    by another socket that set it too (as a second ``sr-mav companion`` would)."""
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as pymavlink's udpin
    holder.bind(("127.0.0.1", 0))
    port = holder.getsockname()[1]
    try:
        assert main(["companion", "--connect", f"udpin:127.0.0.1:{port}", "--connect-timeout", "1"]) == 2
        assert f"UDP port {port} on 127.0.0.1 is in use" in _one_line(capsys.readouterr().err)
        with pytest.raises(UsageError, match="is in use"):  # the FC's links are MavLinks too
            MavLink(f"udpin:127.0.0.1:{port}", 1, 1, "gcs")
    finally:
        holder.close()


def test_endpoint_checks_in_process():
    assert parse_endpoint("udpout:localhost:14550").address == "127.0.0.1"
    assert parse_endpoint("/dev/ttyACM0,57600").scheme == "serial"
    for bad in ("", "udpin:127.0.0.1:1e3", "udpin::14550", "udpin:127.0.0.1:14550\n", "x" * 400,
                "udpin:127.0.0.1:\u0661\u0664\u0665\u0665\u0660"):  # Arabic-Indic digits: int() would take them
        with pytest.raises(UsageError):
            parse_endpoint(bad)
    sock = bind_udp("127.0.0.1", 0, "test")
    try:
        with pytest.raises(UsageError, match="is in use"):
            bind_udp("127.0.0.1", sock.getsockname()[1], "test")
    finally:
        sock.close()


def test_the_launcher_refuses_halves_of_two_flights():
    """What each child writes (its flight id, its link's own and peer address) must pair up; a crossed pair
    (this flight's FC merged with another flight's companion) is one line and nothing is merged."""
    fc = {"flight_id": "a" * 16, "companion_link": {"local": ["127.0.0.1", 5001], "peer": ["127.0.0.1", 6001]}}
    sup = {"flight_id": "a" * 16, "link": {"local": ["127.0.0.1", 6001], "peer": ["127.0.0.1", 5001]}}
    check_same_flight("a" * 16, fc, sup)
    with pytest.raises(Exception, match="companion's summary is of another flight"):
        check_same_flight("a" * 16, fc, sup | {"flight_id": "b" * 16})
    with pytest.raises(Exception, match="flew with another flight controller"):
        check_same_flight("a" * 16, fc, sup | {"link": {"local": ["127.0.0.1", 6001], "peer": ["127.0.0.1", 5002]}})
    with pytest.raises(Exception, match="flew with another flight controller"):
        check_same_flight("a" * 16, fc, sup | {"link": {"local": None, "peer": None}})


def test_a_link_told_its_peer_hears_only_it_from_the_first_datagram():
    """``--autopilot-address``: a udpin link given its peer drops a stranger's datagram even before the peer has
    spoken (a reflected copy of the autopilot's own frame, here), and answers only the peer."""
    autopilot, stranger = bind_udp("127.0.0.1", 0, "test"), bind_udp("127.0.0.1", 0, "test")
    autopilot.setblocking(True)
    autopilot.settimeout(5)
    link = MavLink(f"udpin:127.0.0.1:{free_port()}", 1, 1, "fc", peer=autopilot.getsockname())
    own = link.local_address()
    try:
        mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        frame = mav.heartbeat_encode(2, 3, 0, 0, 4, 3).pack(mav)
        stranger.sendto(frame, own)  # first: before the autopilot ever spoke
        autopilot.sendto(frame, own)
        deadline, got = time.monotonic() + 5, []
        while time.monotonic() < deadline and not got:
            got = link.receive()
            time.sleep(0.01)
        assert [m.get_type() for m in got] == ["HEARTBEAT"] and got[0].source_address == autopilot.getsockname()
        assert link.foreign_datagrams == 1
        link.send(mavutil.mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        data, sender = autopilot.recvfrom(2048)
        assert sender == own and data
    finally:
        link.close()
        autopilot.close()
        stranger.close()


def test_the_give_up_rule_counts_a_start_up_by_cpu_time_and_a_real_time_companion_by_its_clock():
    """Lockstep: the FC booted and waits (tick 0) while the companion still starts (a real busy process, its CPU
    time advancing): no stall, however long; once the companion stands still (exited), both are stuck. Real
    time: the FC's clock runs on its own, so a companion whose heard clock stands still is the stall."""
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    flight = Flight(FlyOptions(timeout_s=1.0), 300.0)  # 1 s: a busy child gets CPU in it even at load 10
    try:
        flight.procs = {"companion": busy}
        (flight.tmp / "fc.progress").write_text("0")
        for _ in range(15):
            assert not flight._stalled()
            time.sleep(0.1)
        busy.kill()
        busy.wait()
        assert flight._stalled() == []  # (the launcher looks every 20 ms: it sees the companion stop here)
        time.sleep(1.05)
        assert flight._stalled() == ["fc", "companion"]
        assert "the companion never started" in flight._stuck_at("companion")
    finally:
        busy.kill()
        flight._close_sockets()
        shutil.rmtree(flight.tmp)
    flight = Flight(FlyOptions(timeout_s=0.3, clock="realtime"), 300.0)
    try:
        (flight.tmp / "companion.progress").write_text("-1")
        for tick in range(1, 9):
            (flight.tmp / "fc.progress").write_text(str(tick))
            assert "fc" not in flight._stalled()  # its clock runs
            time.sleep(0.1)
        assert flight._stalled() == ["companion"]
        assert flight._stuck_at("companion") == "the companion has heard no autopilot"
    finally:
        flight._close_sockets()
        shutil.rmtree(flight.tmp)
