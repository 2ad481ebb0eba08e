"""`sr-mav replay`: a recorded flight streamed to a real UDP socket, its pacing, the keyboard, and the
governor what-if, all against a log flown by the real processes."""

from __future__ import annotations

import json
import math
import os
import pty
import signal
import socket
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from sitl import WORKDIR, fly_with_log, sr_mav_cmd

from sr_mav.config import SRMavConfig
from sr_mav.logs.recorder import LOG_FORMAT_VERSION, STATE_FIELDS, FlightRecorder
from sr_mav.logs.replay import Player
from sr_mav.mavlink.fc_endpoint import DEFAULT_PERIODS
from sr_mav.mavlink.protocol import mavlink

TX = "/mavlink/companion/tx"


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "flight.mcap"
    return path, fly_with_log(path, seed=3)


def recorded(path: Path, topic: str = TX, start_s: float = 0.0, end_s: float = math.inf) -> list[bytes]:
    """The raw frames of ``topic`` in file order, read with the mcap library itself (a cut tail tolerated);
    times count from the FC's boot (``run.boot_epoch_ns``)."""
    frames, t0, topics = [], None, {}
    with open(path, "rb") as fh:
        try:
            for record in StreamReader(fh, validate_crcs=True).records:
                if isinstance(record, Metadata) and record.name == "run":
                    t0 = int(record.metadata["boot_epoch_ns"])
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif (isinstance(record, Message) and topics[record.channel_id] == topic
                      and start_s <= (record.log_time - t0) / 1e9 <= end_s):
                    frames.append(record.data)
        except (McapError, EOFError, ValueError, struct.error):
            assert path.name.startswith("cut")  # only the truncated copy ends like this
    return frames


class Receiver:
    """The test's own UDP socket, bound where a ground station would listen; keeps every datagram."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)  # --speed max bursts
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.url = f"udpout:127.0.0.1:{self.sock.getsockname()[1]}"
        self.datagrams: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.datagrams.append(self.sock.recv(65535))
            except TimeoutError:
                pass

    def wait_for(self, n: int, timeout_s: float = 5.0) -> int:
        deadline = time.monotonic() + timeout_s
        while len(self.datagrams) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        return len(self.datagrams)

    def settle(self, quiet_s: float = 0.3) -> list[bytes]:
        """Wait until nothing has come for ``quiet_s``; the datagrams so far."""
        n = -1
        while n != len(self.datagrams):
            n = len(self.datagrams)
            time.sleep(quiet_s)
        return list(self.datagrams)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


@pytest.fixture
def receiver():
    rx = Receiver()
    yield rx
    rx.close()


def replay(*args: str) -> subprocess.CompletedProcess:
    """``sr-mav replay`` with no terminal on stdin (so no keyboard handling, whoever runs pytest)."""
    return subprocess.run(sr_mav_cmd("replay", *args), stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          check=False, timeout=120, cwd=WORKDIR)


def test_replay_sends_every_recorded_tx_frame_byte_for_byte(flight, receiver):
    path, _ = flight
    out = replay(str(path), "--to", receiver.url, "--speed", "0", "--link", "companion", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    got, want = receiver.settle(), recorded(path)
    # (the companion link of a lockstep flight carries the estimate at the ticks the FC waited at: quiet grants)
    assert len(want) > 3_000 and result["frames_sent"] == len(want)
    assert got == want  # one datagram per frame, in file order, the flight's own bytes (seq, sysid, CRC)
    assert result["link"] == "companion" and result["mode"] == "recorded" and not result["truncated"]
    assert result["first_s"] == 0.0 and "replaying" in out.stderr and "quiet grants" in out.stderr
    assert "mode recorded: the FC's frames on the companion link, byte for byte" in out.stderr


def test_replay_window_sends_exactly_the_frames_inside_it(flight, receiver):
    path, _ = flight
    out = replay(str(path), "--to", receiver.url, "--speed", "max", "--start", "20", "--end", "25.5", "--json",
                 "--quiet", "--link", "companion")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    want = recorded(path, start_s=20, end_s=25.5)
    assert receiver.settle() == want and result["frames_sent"] == len(want) > 100
    assert 20 <= result["first_s"] < 20.1 and 25.4 < result["last_s"] <= 25.5 and out.stderr == ""


@pytest.mark.parametrize("speed, start, end", [("4", 10, 14), ("0.5", 30, 30.5)])
def test_speed_n_takes_window_over_n_wall_seconds(flight, receiver, speed, start, end):
    path, _ = flight
    out = replay(str(path), "--to", receiver.url, "--speed", speed, "--start", str(start), "--end", str(end),
                 "--json", "--quiet", "--link", "companion")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    expected_s = (end - start) / float(speed)  # 1 s both times: the speed divides, it does not multiply
    # never faster than the speed allows; slower only by load (a CI run under load took 2.006 s for 1 s). The
    # upper bound still tells a divide from a multiply: speed 4 multiplying would take 16 s
    assert 0.9 * expected_s <= result["wall_s"] <= expected_s + 3.0
    assert len(receiver.settle()) == result["frames_sent"] == len(recorded(path, start_s=start, end_s=end))


def test_rebuilt_replay_of_a_lockstep_log_gives_every_ticks_telemetry_at_the_live_gcs_rate(flight, receiver):
    """In lockstep the recorded companion stream is sparse (quiet grants); without a GCS stream in the log,
    replay rebuilds the GCS link's telemetry from every tick's rows: LOCAL_POSITION_NED at its live rate, each
    equal to that tick's /fc/estimate row as the wire's float32 carries it, in one sequence from the FC's ids."""
    path, _ = flight
    start, end = 20.0, 24.0
    out = replay(str(path), "--to", receiver.url, "--speed", "20", "--start", str(start), "--end", str(end),
                 "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["mode"] == "rebuilt" and "mode rebuilt: the log has no GCS stream" in out.stderr
    got = [FlightRecorder.decoder()(d) for d in receiver.settle()]
    assert None not in got and len(got) == result["frames_sent"]
    with open(path, "rb") as fh:
        run = next(m for m in StreamReader(fh).records if isinstance(m, Metadata) and m.name == "run").metadata
    live_hz = 1 / (DEFAULT_PERIODS["LOCAL_POSITION_NED"] * float(run["dt_control_s"]))  # the GCS link's period
    rows = {round(r["t_s"] * 1000): r for r in map(json.loads, recorded(path, "/fc/estimate", start, end))}
    lpn = [m for m in got if m.get_type() == "LOCAL_POSITION_NED"]
    assert live_hz == 100 and len(lpn) >= 0.9 * live_hz * (end - start) and len(lpn) == len(rows)
    for m in lpn:
        row = rows[m.time_boot_ms]
        assert [m.x, m.y, m.z, m.vx, m.vy, m.vz] == [float(np.float32(row[f])) for f in STATE_FIELDS[:6]]
    att = {m.time_boot_ms: m for m in got if m.get_type() == "ATTITUDE"}
    assert all(att[t].yaw == float(np.float32(r["yaw"])) for t, r in rows.items())
    assert {m.get_type() for m in got} >= {"HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT", "NAMED_VALUE_INT"}
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in got} == {(1, mavlink.MAV_COMP_ID_AUTOPILOT1)}
    seqs = [m.get_seq() for m in got]
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:]))
    # what the recorded companion link would have given: the sparse stream this mode exists for
    sparse = [f for f in recorded(path, start_s=start, end_s=end) if FlightRecorder.decoder()(f).get_type()
              == "LOCAL_POSITION_NED"]
    assert len(sparse) < len(lpn) / 5


def test_player_paces_without_sockets():
    """The timing logic alone: 21 frames over 1 s of flight at speed 5 take about 0.2 s, in order."""
    frames = [(i * 50_000_000, bytes([i])) for i in range(21)]
    sent: list[bytes] = []
    player = Player(sent.append, speed=5.0)
    player.play(frames)
    assert sent == [data for _, data in frames] and player.frames == 21
    assert 0.18 <= player.wall_s <= 0.6
    fast = Player(sent.append, speed=0.0)
    fast.play(frames)
    assert fast.wall_s < 0.1


def test_ctrl_c_inside_a_send_still_counts_the_frame_sent():
    """A Ctrl-C that lands between a send and its count made frames_sent one short of what the ground station
    got (a CI run: 61 vs 62): the player takes the signal as a request and stops between frames."""
    frames = [(i * 1_000_000, bytes([i])) for i in range(10)]
    sent: list[bytes] = []

    def send(data: bytes) -> None:
        sent.append(data)
        if len(sent) == 4:
            os.kill(os.getpid(), signal.SIGINT)  # delivered before send returns

    player = Player(send, speed=0.0)
    before = signal.getsignal(signal.SIGINT)  # (SIG_IGN when pytest was started in the background)
    with pytest.raises(KeyboardInterrupt):
        player.play(frames)
    assert player.frames == len(sent) == 4 and not player.quit
    assert signal.getsignal(signal.SIGINT) is before  # restored


def test_what_if_with_the_flights_own_governor_reproduces_every_decision(flight):
    path, live = flight
    out = replay(str(path), "--governor", "baseline", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["recorded_governor"] == "baseline" and result["open_loop"] and result["design_matches_log"]
    assert result["decisions"] == live["cycles"] > 10 and result["missing_estimates"] == 0
    assert result["differ"] == 0 and result["max_diff_m"] == 0.0
    assert all(r["what_if"] == r["recorded"] and r["b_point"] is not None for r in result["rows"])


def test_what_if_with_another_governor_reports_the_differences(flight):
    path, live = flight
    out = replay(str(path), "--governor", "conservative", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    rows = result["rows"]
    assert result["decisions"] == live["cycles"] and result["recorded_governor"] == "baseline"
    assert result["differ"] == sum(r["diff_m"] > 1e-6 for r in rows) >= live["cycles"] // 2
    assert result["max_diff_m"] == max(r["diff_m"] for r in rows) > 1e-3
    # it really is the conservative rule: alpha = sqrt(rho_m) - sqrt(rho_s) except the last step, clamped at the goal
    step = math.sqrt(0.01) - math.sqrt(0.0012)
    assert all(r["what_if_alpha"] == pytest.approx(step, rel=1e-5) for r in rows[:-1])
    text = replay(str(path), "--governor", "conservative", "--tol", "1e-3")
    coarse = sum(r["diff_m"] > 1e-3 for r in rows)
    assert text.returncode == 0 and "open loop" in text.stdout and "not re-simulated" in text.stdout
    assert 0 < coarse < result["differ"]  # the tolerance counts
    assert sum(line.endswith(" *") for line in text.stdout.splitlines()) == coarse
    assert f"{result['decisions']} decisions compared, {coarse} differ by more than 0.001 m" in text.stdout


def test_what_if_window(flight):
    path, live = flight
    result = json.loads(replay(str(path), "--governor", "analytic", "--start", "20", "--end", "60", "--json").stdout)
    assert 0 < result["decisions"] < live["cycles"] and all(20 <= r["t_s"] <= 60 for r in result["rows"])


def test_a_truncated_log_replays_up_to_its_cut_and_says_so(flight, receiver, tmp_path):
    path, live = flight
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    out = replay(str(cut), "--to", receiver.url, "--speed", "0", "--json", "--quiet", "--link", "companion")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    got, full = receiver.settle(), recorded(path)
    assert result["truncated"] and 1000 < result["frames_sent"] < len(full)
    assert got == full[: len(got)] and len(got) == result["frames_sent"]
    text = replay(str(cut), "--to", receiver.url, "--speed", "0", "--quiet", "--link", "companion")
    assert text.returncode == 0 and "truncated" in text.stdout
    rebuilt = json.loads(replay(str(cut), "--to", receiver.url, "--speed", "0", "--quiet", "--json", "--start",
                                "40").stdout)
    assert rebuilt["mode"] == "rebuilt" and rebuilt["truncated"] and rebuilt["first_s"] == 40 < rebuilt["last_s"]
    what_if = json.loads(replay(str(cut), "--governor", "baseline", "--json").stdout)
    assert what_if["truncated"] and 0 < what_if["decisions"] < live["cycles"] and what_if["differ"] == 0


def _synthetic_log(path: Path, version: str = LOG_FORMAT_VERSION,
                   links: tuple[str, ...] = ("gcs", "companion"), directions: tuple[str, ...] = ("tx",),
                   role: str | None = None) -> dict:
    """A small log written by the real recorder: heartbeats on ``links`` in each of ``directions``, 10 ms
    apart; ``role`` ``companion``: a companion's log. Returns the frames by ``(link, direction)``."""
    config = {k: json.dumps(v) for k, v in SRMavConfig().to_dict().items()}
    run = {"format_version": version, "boot_epoch_ns": 0} | ({"role": role} if role else {})
    recorder = FlightRecorder(path, {"run": run, "config": config}, clock=lambda: 0)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    sent: dict = {}
    for i in range(20):
        for link in links:
            for direction in directions:
                msg = mavlink.MAVLink_heartbeat_message(2, 3, 129, 4 + len(direction), 4, 3)
                raw = msg.pack(mav)
                mav.seq = (mav.seq + 1) % 256
                recorder.frame(link, direction, raw, msg, t_ns=i * 10_000_000)
                sent.setdefault((link, direction), []).append(raw)
    recorder.json("/sr/events", "sr_mav.Event", {"tick": 0, "kind": "armed"}, t_ns=0)
    recorder.close()
    return sent


def test_default_link_is_the_gcs_one_and_link_chooses(tmp_path, receiver):
    path = tmp_path / "two-links.mcap"
    sent = _synthetic_log(path)
    out = replay(str(path), "--to", receiver.url, "--speed", "0", "--json")
    assert out.returncode == 0 and json.loads(out.stdout)["link"] == "gcs"
    assert json.loads(out.stdout)["mode"] == "recorded" and "mode recorded: the FC's GCS stream" in out.stderr
    assert receiver.settle(0.2) == sent["gcs", "tx"]
    receiver.datagrams.clear()
    out = replay(str(path), "--to", receiver.url, "--speed", "0", "--link", "companion", "--json", "--quiet")
    assert out.returncode == 0 and receiver.settle(0.2) == sent["companion", "tx"]


def test_a_companion_log_replays_the_autopilots_frames_it_received(tmp_path, receiver):
    """A companion's log (against ArduCopter, or sr-mav sim) has no FC rows: what reaches a ground station is
    the autopilot's telemetry as the companion received it, not the companion's own commands."""
    path = tmp_path / "companion.mcap"
    sent = _synthetic_log(path, links=("fc",), directions=("rx", "tx"), role="companion")
    out = replay(str(path), "--to", receiver.url, "--speed", "0", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["mode"] == "received" and receiver.settle(0.2) == sent["fc", "rx"]
    assert "mode received: the autopilot's frames as the companion received them on the fc link" in out.stderr


def test_a_log_with_no_gcs_stream_and_no_rows_replays_the_link_it_has(tmp_path, receiver):
    path = tmp_path / "companion-link-only.mcap"
    sent = _synthetic_log(path, links=("companion",))
    out = replay(str(path), "--to", receiver.url, "--speed", "0", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["mode"] == "recorded" and receiver.settle(0.2) == sent["companion", "tx"]
    assert "no GCS stream and no per-tick rows; the FC's frames on the companion link" in out.stderr


def _rows_log(path: Path, estimate: dict | None = None, phase: str = "SC") -> None:
    """A small FC log of 30 ticks of rows (no links); tick 20's estimate row updated with ``estimate``, every
    /sr/pnorm row's phase ``phase``."""
    config = {k: json.dumps(v) for k, v in SRMavConfig().to_dict().items()}
    recorder = FlightRecorder(path, {"run": {"format_version": LOG_FORMAT_VERSION, "boot_epoch_ns": 0,
                                             "dt_control_s": "0.01"}, "config": config}, clock=lambda: 0)
    for tick in range(30):
        t_ns, row = tick * 10_000_000, {"t_s": tick / 100, **dict.fromkeys(STATE_FIELDS, 0.5)}
        recorder.json("/sim/truth", "sr_mav.State", row, t_ns)
        recorder.json("/fc/estimate", "sr_mav.State", row | (estimate or {} if tick == 20 else {}), t_ns)
        recorder.json("/sr/pnorm", "sr_mav.PNorm", {"t_s": tick / 100, "pnorm": 0.1, "phase": phase, "sp_x": 0.0,
                                                     "sp_y": 0.0, "sp_z": 0.0}, t_ns)
    recorder.close()


@pytest.mark.parametrize("estimate, phase, fragment", [
    (None, "SC", None),
    ({"x": 1e300}, "SC", "at log time 200000000 ns does not fit LOCAL_POSITION_NED's fields"),
    ({"z": "up"}, "SC", "has z = 'up', not a finite number"),
    (None, "ZZ", "has phase = 'ZZ'"),
])
def test_rows_no_flight_has_are_one_line(tmp_path, receiver, estimate, phase, fragment):
    """The rebuild reads rows anyone could have written: one that no flight writes is one line, exit 2."""
    path = tmp_path / "rows.mcap"
    _rows_log(path, estimate, phase)
    out = replay(str(path), "--to", receiver.url, "--speed", "0", "--json", "--quiet")
    if fragment is None:  # the same log, unharmed: 30 ticks, each LOCAL_POSITION_NED then ATTITUDE first
        assert out.returncode == 0 and json.loads(out.stdout)["mode"] == "rebuilt", out.stderr
        kinds = [FlightRecorder.decoder()(d).get_type() for d in receiver.settle(0.2)]
        assert kinds.count("LOCAL_POSITION_NED") == 30 and kinds[:2] == ["LOCAL_POSITION_NED", "ATTITUDE"]
        return
    assert out.returncode == 2 and fragment in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


@pytest.fixture(scope="module")
def bad_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "text.mcap").write_text("hello")
    (d / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    _synthetic_log(d / "old.mcap", version="0")
    _synthetic_log(d / "silent.mcap", links=())
    return d


@pytest.mark.parametrize("args, fragment", [
    (["{bad}/none.mcap"], "not found"),
    (["{bad}/text.mcap"], "is not an MCAP file"),
    (["{bad}/junk.mcap"], "no sr-mav run metadata"),
    (["{bad}/old.mcap"], "is log format '0'"),
    (["{bad}/silent.mcap"], "nothing to replay: the log has no MAVLink frames"),
    (["{log}", "--to", "udpin:0.0.0.0:14550"], "not a URL replay can send to"),
    (["{log}", "--to", "14550"], "not a URL replay can send to"),
    (["{log}", "--to", "udpout:127.0.0.1:0"], "not a URL replay can send to"),
    (["{log}", "--start", "30", "--end", "10"], "--start 30 s is after --end 10 s"),
    (["{log}", "--start", "9999"], "past the end of the flight"),
    (["{log}", "--speed", "-2"], "--speed must be a number >= 0 or 'max'"),
    (["{log}", "--speed", "fast"], "--speed must be a number >= 0 or 'max'"),
    (["{log}", "--link", "gcs"], "no frames sent on link 'gcs' (links: companion)"),
    (["{log}", "--governor", "warp"], "unknown governor 'warp'"),
    (["{log}", "--governor", "baseline", "--to", "udpout:127.0.0.1:14550"], "sends nothing"),
    (["{bad}/silent.mcap", "--governor", "baseline"], "no recorded decisions"),
])
def test_bad_input_is_one_line_exit_2(flight, bad_logs, args, fragment):
    path, _ = flight
    out = replay(*(a.format(bad=bad_logs, log=path) for a in args))
    assert out.returncode == 2, out.stderr
    assert fragment in out.stderr and len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


def test_keyboard_pauses_steps_and_quits_and_restores_the_terminal(flight, receiver):
    path, _ = flight
    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)
    # as from a shell: the pty is the child's controlling terminal and its job is in the foreground
    as_in_a_shell = ("import fcntl, os, sys, termios; os.setsid(); fcntl.ioctl(0, termios.TIOCSCTTY, 0); "
                     "os.execv(sys.executable, [sys.executable] + sys.argv[1:])")
    cmd = sr_mav_cmd("replay", str(path), "--to", receiver.url, "--start", "1", "--json")
    proc = subprocess.Popen([sys.executable, "-c", as_in_a_shell, *cmd[1:]], stdin=slave, stdout=subprocess.PIPE,
                            stderr=slave, text=True, cwd=WORKDIR)
    try:
        assert receiver.wait_for(20, timeout_s=20) >= 20  # playing
        os.write(master, b" ")
        time.sleep(0.5)
        paused = len(receiver.datagrams)
        time.sleep(0.6)
        assert len(receiver.datagrams) == paused  # nothing while paused
        for _ in range(3):
            os.write(master, b"s")
        assert receiver.wait_for(paused + 3) == paused + 3
        time.sleep(0.3)
        assert len(receiver.datagrams) == paused + 3  # exactly one frame per step
        os.write(master, b" ")
        assert receiver.wait_for(paused + 30) >= paused + 30  # playing again
        os.write(master, b"q")
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    result = json.loads(out)
    assert proc.returncode == 0 and result["quit"] and result["frames_sent"] == len(receiver.settle())
    assert termios.tcgetattr(slave) == before  # cbreak undone
    os.set_blocking(master, False)
    screen = os.read(master, 1 << 16).decode(errors="replace")
    assert "PAUSED" in screen and "frames" in screen and "space pause/resume" in screen
    os.close(master)
    os.close(slave)


def test_ctrl_c_stops_with_a_summary(flight, receiver):
    path, _ = flight
    proc = subprocess.Popen(sr_mav_cmd("replay", str(path), "--to", receiver.url, "--json", "--quiet"),
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=WORKDIR)
    try:
        assert receiver.wait_for(50, timeout_s=20) >= 50
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    result = json.loads(out)
    assert proc.returncode == 130 and result["interrupted"] and "Traceback" not in err
    assert result["frames_sent"] == len(receiver.settle()) >= 50


def test_mavproxy_sees_the_replayed_vehicle(flight, tmp_path):
    """MAVProxy listening like a GCS on its usual udpin master detects the vehicle, its mode and arming."""
    pytest.importorskip("MAVProxy")
    path, _ = flight
    script = Path(sys.executable).with_name("mavproxy.py")
    if not script.exists():
        pytest.skip("mavproxy.py is not installed next to the interpreter")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, HOME=str(tmp_path), PYTHONUNBUFFERED="1")
    mp = subprocess.Popen([sys.executable, str(script), f"--master=udpin:127.0.0.1:{port}",
                           f"--state-basedir={tmp_path}", "--daemon", "--non-interactive"],
                          stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          env=env, cwd=tmp_path)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(mp.stdout), daemon=True).start()
    try:
        deadline = time.monotonic() + 30
        while not any("Waiting for heartbeat" in line for line in lines) and time.monotonic() < deadline:
            time.sleep(0.05)
        # at flight speed, as a live GCS link: every tick's telemetry, a heartbeat each second (GUIDED, armed from 1 s)
        out = replay(str(path), "--to", f"udpout:127.0.0.1:{port}", "--end", "3.5", "--quiet")
        assert out.returncode == 0, out.stderr
        deadline = time.monotonic() + 10
        while not any("ARMED" in line for line in lines) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        mp.terminate()
        try:
            mp.wait(5)
        except subprocess.TimeoutExpired:
            mp.kill()
            mp.wait()
    text = "".join(lines)
    assert "Detected vehicle 1:1" in text and "GUIDED" in text and "ARMED" in text, text[-2000:]


def test_start_reads_only_the_chunks_from_there(flight, receiver, tmp_path):
    """With --start, a finished log is read through its chunk index: a damaged chunk before the start is
    never read (the replay is complete, not truncated); from the beginning, the same log stops at it."""
    from mcap.reader import make_reader

    path, _ = flight
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        t0 = int(next(m for m in reader.iter_metadata() if m.name == "run").metadata["boot_epoch_ns"])
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    chunk = chunks[len(chunks) // 3]
    data = bytearray(path.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    bad = tmp_path / "damaged-early.mcap"
    bad.write_bytes(bytes(data))
    start_s = math.ceil((chunk.message_end_time - t0) / 1e9) + 1.0
    out = replay(str(bad), "--to", receiver.url, "--speed", "max", "--start", str(start_s), "--json", "--quiet",
                 "--link", "companion")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert not result["truncated"] and receiver.settle() == recorded(path, start_s=start_s) != []
    receiver.datagrams.clear()
    out = replay(str(bad), "--to", receiver.url, "--speed", "max", "--json", "--quiet", "--link", "companion")
    assert out.returncode == 0 and json.loads(out.stdout)["truncated"]
