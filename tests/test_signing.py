"""MAVLink 2 signing: the key file, `sr-mav fly` signed by default, and a real `sr-mav sim --key` under attack.

The attack tests are the issue's probes from a plain pymavlink script as system 66 on the GCS port: an
unsigned, a wrongly keyed and a replayed (a captured signed frame sent again) disarm, mode change, setpoint
and PARAM_SET each leave the vehicle as it was; the same message signed with the right key is followed.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import time

import pytest
from key_holder import KeyHolder
from mcap.reader import make_reader
from sitl import (
    WORKDIR,
    free_port,
    mission_summary,
    process,
    read_json,
    run_sr_mav,
    short_mission,
    sr_mav_cmd,
    start_mission,
)

from sr_mav.mavlink.protocol import mavlink
from sr_mav.mavlink.signing import (
    SIGNING_EPOCH_UNIX_S,
    load_key_file,
    passphrase_to_key,
    signing_timestamp,
)

ATTACKER_SYSTEM, ATTACKER_COMPONENT = 66, 190


def keygen(path) -> subprocess.CompletedProcess:
    out = run_sr_mav("keygen", str(path), timeout=60)
    assert out.returncode == 0, out.stderr
    return out


# --- the key file ----------------------------------------------------------------------------------
def test_keygen_writes_mode_0600_and_never_prints_the_key(tmp_path):
    path = tmp_path / "flight.key"
    out = keygen(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    passphrase = path.read_text().strip()
    assert len(passphrase) == 64 and int(passphrase, 16) >= 0  # 256 bits as hex
    assert passphrase not in out.stdout + out.stderr
    assert load_key_file(path) == passphrase_to_key(passphrase)
    again = run_sr_mav("keygen", str(path), timeout=60)  # never overwritten
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1 and "exists" in again.stderr
    assert path.read_text().strip() == passphrase


def test_the_key_is_what_mavproxy_derives_from_the_same_line():
    signing = pytest.importorskip("MAVProxy.modules.mavproxy_signing")
    assert passphrase_to_key("0123abcd" * 8) == signing.SigningModule.passphrase_to_key(None, "0123abcd" * 8)


def test_the_timestamp_counts_10_us_since_2015():
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S) == 0
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S + 1.5) == 150_000
    assert abs(signing_timestamp() - (time.time() - SIGNING_EPOCH_UNIX_S) * 1e5) < 1e5


@pytest.mark.parametrize("case", ["missing", "readable by others", "empty", "not text", "two words"])
def test_a_bad_key_file_is_one_line_and_exit_2(tmp_path, case):
    path = tmp_path / "bad.key"
    contents = {"readable by others": b"a" * 64, "empty": b"\n", "not text": os.urandom(32) + b"\xff",
                "two words": b"two words\n"}
    if case != "missing":
        path.write_bytes(contents[case])
        path.chmod(0o644 if case == "readable by others" else 0o600)
    for command in ("sim", "companion", "fly") if case == "missing" else ("sim",):
        out = run_sr_mav(command, "--key", str(path), timeout=60)
        assert out.returncode == 2, (command, out.stderr)
        assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr
        assert "key" in out.stderr


def test_fly_takes_a_key_file_or_insecure_not_both(tmp_path):
    out = run_sr_mav("fly", "--insecure", "--key", str(tmp_path / "k"), timeout=60)
    assert out.returncode == 2 and "not allowed with" in out.stderr and len(out.stderr.strip().splitlines()) == 1


# --- sr-mav fly ---------------------------------------------------------------------------------
def _raw_frames(path):
    """(link, direction, signed) of every raw frame of an MCAP log."""
    out = []
    with open(path, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if channel.message_encoding == "mavlink":
                frame = message.data
                signed = frame[0] == mavlink.PROTOCOL_MARKER_V2 and bool(frame[2] & mavlink.MAVLINK_IFLAG_SIGNED)
                out.append((channel.metadata["link"], channel.metadata["direction"], signed))
    return out


def _fly(*args) -> dict:
    out = run_sr_mav("fly", "--governor", "baseline", "--seed", "3", *args, "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def test_fly_signs_both_links_by_default_and_keeps_lockstep_parity(tmp_path):
    log = tmp_path / "signed.mcap"
    start_mission("--governor", "baseline", "--seed", "3")  # beside the flight
    fly = _fly("--log", str(log))
    mission = mission_summary("--governor", "baseline", "--seed", "3")  # (once a session: tests/test_sitl.py's too)
    assert fly["signing"] == "per-flight key" and fly["reached_goal"]
    assert fly["cycles"] == mission["cycles"]
    assert abs(fly["mission_time_s"] - mission["mission_time_s"]) <= 0.01 + 1e-9
    assert fly["max_pnorm_mc"] == pytest.approx(mission["max_pnorm_mc"], rel=1e-3)
    counters = fly["fc"]["counters"]
    assert counters["unsigned_refused"] == counters["bad_signature"] == counters["bad_frames"] == 0
    assert fly["companion"]["bad_frames"] == 0 and fly["companion"]["ack_failures"] == 0
    frames = _raw_frames(log)
    assert len(frames) > 3_000  # (the companion link carries the estimate at the ticks the FC waits at)
    assert all(signed for _, _, signed in frames), "an unsigned frame in a signed flight"
    assert {direction for _, direction, _ in frames} == {"tx", "rx"}


def test_fly_insecure_flies_unsigned(tmp_path):
    log = tmp_path / "insecure.mcap"
    fly = _fly("--insecure", "--log", str(log), "--config", short_mission())  # every frame of a flight: any length
    assert fly["signing"] == "insecure" and fly["reached_goal"]
    assert "unsigned_refused" not in fly["fc"]["counters"]
    assert not any(signed for _, _, signed in _raw_frames(log))


def test_the_per_flight_key_is_not_on_any_command_line():
    """While `fly` runs, no process's argv carries a key: only `--key-fd N`."""
    proc = subprocess.Popen(sr_mav_cmd("fly", "--clock", "realtime", "--speedup", "1", "--log", "none"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=WORKDIR)
    try:
        deadline = time.monotonic() + 60
        children: list[list[str]] = []
        while time.monotonic() < deadline and len(children) < 2:
            time.sleep(0.2)
            children = []
            for pid in os.listdir("/proc"):
                try:  # this fly's children only: other flights may run on the machine
                    argv = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
                    ppid = int(open(f"/proc/{pid}/stat", "rb").read().rsplit(b")", 1)[1].split()[1])
                except (OSError, ValueError, IndexError):
                    continue
                if ppid == proc.pid and b"--key-fd" in argv:
                    children.append([a.decode() for a in argv if a])
        assert len(children) == 2, children
        for argv in children:
            i = argv.index("--key-fd")
            assert argv[i + 1].isdigit() and "--key" not in argv
            assert not any(len(a) >= 64 and all(c in "0123456789abcdef" for c in a) for a in argv), argv
    finally:
        proc.terminate()
        proc.wait(timeout=30)


# --- a real `sr-mav sim --key` under attack -----------------------------------------------------------
class Station:
    """System 66 on the sim's GCS port: packs frames unsigned, with a wrong key or the right one, and reads
    what the FC sends. pymavlink signs (its own ``sign_packet``); only the packer's state is set here."""

    def __init__(self, port: int, key: bytes):
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=ATTACKER_SYSTEM,
                                               source_component=ATTACKER_COMPONENT, dialect="common")
        self.packers = {"unsigned": self._packer(None, 0), "wrong key": self._packer(os.urandom(32), 7),
                        "signed": self._packer(key, 5)}
        self.heartbeat = None
        self.pnorm = None
        self.params: dict[str, float] = {}
        self.texts: list[str] = []
        self.acks: list = []

    @staticmethod
    def _packer(key: bytes | None, link_id: int):
        packer = mavlink.MAVLink(None, srcSystem=ATTACKER_SYSTEM, srcComponent=ATTACKER_COMPONENT)
        if key is not None:  # what mavutil's setup_signing sets
            packer.signing.secret_key, packer.signing.sign_outgoing = key, True
            packer.signing.link_id, packer.signing.timestamp = link_id, signing_timestamp()
        return packer

    def send(self, how: str, msg) -> bytes:
        """Send ``msg`` packed ``how``; returns the frame (an attacker's capture, for a replay)."""
        packer = self.packers[how]
        frame = msg.pack(packer)
        packer.seq = (packer.seq + 1) % 256
        self.conn.write(frame)
        return frame

    def pump(self, seconds: float, until=lambda: False) -> None:
        """Read what the FC sends for ``seconds``, or until ``until()`` holds."""
        end = time.monotonic() + seconds
        while time.monotonic() < end and not until():
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None or msg.get_srcSystem() != 1:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                self.heartbeat = msg
            elif kind == "NAMED_VALUE_FLOAT" and msg.name == "SIM_PNORM":
                self.pnorm = msg.value
            elif kind == "PARAM_VALUE":
                self.params[msg.param_id] = msg.param_value
            elif kind == "STATUSTEXT":
                self.texts.append(msg.text)
            elif kind == "COMMAND_ACK":
                self.acks.append(msg)

    def state(self) -> tuple[int, bool]:
        """(custom mode, armed) of the freshest heartbeat: wait for one sent after now."""
        self.heartbeat = None
        deadline = time.monotonic() + 5
        while self.heartbeat is None and time.monotonic() < deadline:
            self.pump(0.1)
        assert self.heartbeat is not None, "no heartbeat"
        return self.heartbeat.custom_mode, bool(self.heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def param(self, name: str) -> float:
        self.params.pop(name, None)
        self.send("unsigned", mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), -1))  # read-only
        self.pump(0.5)
        return self.params[name]

    def command(self, how: str, cmd: int, *params: float) -> tuple[bytes, int | None]:
        """A COMMAND_LONG; its frame and the FC's ACK result (None: no answer within 1 s)."""
        self.acks.clear()
        p = list(params) + [0.0] * (7 - len(params))
        frame = self.send(how, mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        self.pump(1.0, until=lambda: any(a.command == cmd for a in self.acks))  # a refusal: no ACK in 1 s
        results = [a.result for a in self.acks if a.command == cmd]
        return frame, results[-1] if results else None

    def setpoint(self, how: str, x: float, y: float, z: float) -> bytes:
        return self.send(how, mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3576, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0))

    def param_set(self, how: str, name: str, value: float) -> bytes:
        return self.send(how, mavlink.MAVLink_param_set_message(1, 1, name.encode(), value,
                                                                mavlink.MAV_PARAM_TYPE_INT32))

    def replay(self, frame: bytes) -> None:
        self.conn.write(frame)


GUIDED, LOITER, STABILIZE = 4, 5, 0
ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE
FORCE = 21196


@pytest.fixture
def keyed_sim(tmp_path):
    key_path = tmp_path / "sim.key"
    keygen(key_path)
    port, summary = free_port(), tmp_path / "fc.json"
    with process("sim", "--key", str(key_path), "--gcs", f"udpout:127.0.0.1:{port}", "--companion", "none",
                 "--speedup", "2", "--summary-out", str(summary), stderr_path=tmp_path / "sim.log") as sim:
        station = Station(port, load_key_file(key_path))
        deadline = time.monotonic() + 30  # the sim builds its design first
        while station.heartbeat is None and time.monotonic() < deadline and sim.poll() is None:
            station.pump(0.2)
        assert station.heartbeat is not None, (tmp_path / "sim.log").read_text()
        yield station, sim, summary
        station.conn.close()


def test_a_keyed_sim_refuses_unsigned_wrong_key_and_replayed_commands(keyed_sim):
    station, sim, summary_path = keyed_sim
    refused = {"unsigned": 0, "bad": 0}

    def refuse(how):
        refused["unsigned" if how == "unsigned" else "bad"] += 1

    # mode change: unsigned and wrongly keyed are dropped without an answer, signed is followed
    assert station.state() == (STABILIZE, False)
    for how in ("unsigned", "wrong key"):
        assert station.command(how, SET_MODE, 1, GUIDED)[1] is None
        refuse(how)
        station.send(how, mavlink.MAVLink_set_mode_message(1, 1, GUIDED))
        refuse(how)
        assert station.state() == (STABILIZE, False)
    to_loiter, result = station.command("signed", SET_MODE, 1, LOITER)
    assert result == mavlink.MAV_RESULT_ACCEPTED and station.state() == (LOITER, False)
    assert station.command("signed", SET_MODE, 1, GUIDED)[1] == mavlink.MAV_RESULT_ACCEPTED
    station.replay(to_loiter)  # the captured LOITER again
    refuse("replay")
    station.pump(1.0)
    assert station.state() == (GUIDED, False)

    # arming needs a signature too; then the probe, a forced disarm mid-flight
    assert station.command("unsigned", ARM, 1)[1] is None
    refuse("unsigned")
    assert station.state() == (GUIDED, False)
    assert station.command("signed", ARM, 1)[1] == mavlink.MAV_RESULT_ACCEPTED and station.state()[1]
    for how in ("unsigned", "wrong key"):
        assert station.command(how, ARM, 0, FORCE)[1] is None
        refuse(how)
        assert station.state() == (GUIDED, True)
    disarm, result = station.command("signed", ARM, 0, FORCE)
    assert result == mavlink.MAV_RESULT_ACCEPTED and station.state() == (GUIDED, False)
    assert station.command("signed", ARM, 1)[1] == mavlink.MAV_RESULT_ACCEPTED
    station.replay(disarm)
    refuse("replay")
    station.pump(1.0)
    assert station.state() == (GUIDED, True)

    # a setpoint 3 m away: ||x - x_sp||_P^2 (SIM_PNORM) jumps at once when it is followed
    station.pump(1.0)
    assert station.pnorm < 0.1
    for how in ("unsigned", "wrong key"):
        station.setpoint(how, 4.0, 1.0, -1.0)
        refuse(how)
        station.pump(1.0)
        assert station.pnorm < 0.1, how
    away = station.setpoint("signed", 4.0, 1.0, -1.0)
    station.pump(5.0, until=lambda: station.pnorm > 1.0)  # the next SIM_PNORM (late on a loaded machine)
    assert station.pnorm > 1.0
    station.setpoint("signed", 1.0, 1.0, -1.0)  # back home, then the captured "go away" again
    station.pump(4.0)
    home_pnorm = station.pnorm
    station.replay(away)
    refuse("replay")
    station.pump(1.0)
    assert station.pnorm <= max(home_pnorm, 0.1) * 1.5, (home_pnorm, station.pnorm)

    # PARAM_SET: the read-only PARAM_REQUEST_READ is answered unsigned; the write needs the key (and, by
    # the link policy, a disarmed vehicle: SR-safety parameters are read-only while armed)
    assert station.command("signed", ARM, 0, FORCE)[1] == mavlink.MAV_RESULT_ACCEPTED
    assert station.param("SR_COMP_TMO") == 0  # --companion none
    for how in ("unsigned", "wrong key"):
        station.param_set(how, "SR_COMP_TMO", 50)
        refuse(how)
        station.pump(0.3)
        assert station.param("SR_COMP_TMO") == 0, how
    to_fifty = station.param_set("signed", "SR_COMP_TMO", 50)
    station.pump(0.5)
    assert station.param("SR_COMP_TMO") == 50
    station.param_set("signed", "SR_COMP_TMO", 60)
    station.pump(0.5)
    station.replay(to_fifty)
    refuse("replay")
    station.pump(0.5)
    assert station.param("SR_COMP_TMO") == 60

    # the refusals are told now and then, not each time
    notices = [t for t in station.texts if t.startswith("refused ")]
    assert 1 <= len(notices) <= 5 < sum(refused.values()) and "unsigned, last COMMAND_LONG" in notices[0], station.texts
    sim.terminate()
    sim.wait(timeout=15)
    counters = read_json(summary_path)["counters"]
    assert counters["unsigned_refused"] == refused["unsigned"], counters
    assert counters["bad_signature"] == refused["bad"], counters


def test_a_forged_frame_with_a_future_timestamp_does_not_lock_out_the_key_holder(keyed_sim):
    """pymavlink records a stream's timestamp before it checks the signature; the FC undoes it on failure."""
    station, _, _ = keyed_sim
    forger = station.packers["wrong key"]
    forger.signing.link_id = station.packers["signed"].signing.link_id  # the key holder's stream
    forger.signing.timestamp = 2**48 - 10
    assert station.command("wrong key", SET_MODE, 1, LOITER)[1] is None  # a stream the FC has not seen yet
    assert station.command("signed", SET_MODE, 1, GUIDED)[1] == mavlink.MAV_RESULT_ACCEPTED
    assert station.command("wrong key", SET_MODE, 1, LOITER)[1] is None  # and one it has
    assert station.command("signed", SET_MODE, 1, LOITER)[1] == mavlink.MAV_RESULT_ACCEPTED
    assert station.state()[0] == LOITER


def test_a_key_holder_on_the_gcs_link_cannot_silence_the_companion(tmp_path):
    """The issue's probe (tests/key_holder.py): a claim on the companion's stream and a frame a day ahead from
    the GCS link; the flight equals the baseline and a new, correctly signed GCS stream is still heard."""
    key_path = tmp_path / "flight.key"
    keygen(key_path)
    start_mission("--governor", "baseline", "--seed", "3", "--config", short_mission())  # beside the flight
    station = KeyHolder(load_key_file(key_path))
    station.start()
    try:
        fly = _fly("--key", str(key_path), "--gcs", f"udpout:127.0.0.1:{station.port}", "--log", "none",
                   "--timeout", "60", "--config", short_mission())  # the claim comes at boot: any length will do
    finally:
        station.stop()
    assert station.fired_at is not None
    mission = mission_summary("--governor", "baseline", "--seed", "3", "--config", short_mission())
    assert fly["reached_goal"] and fly["cycles"] == mission["cycles"]
    assert abs(fly["mission_time_s"] - mission["mission_time_s"]) <= 0.01 + 1e-9
    counters = fly["fc"]["counters"]
    assert counters["foreign_stream"] == 1, counters  # the claim (a HEARTBEAT: read-only, so not bad_signature)
    assert counters["lockstep_fallbacks"] == 0 and fly["companion"]["ack_failures"] == 0
    assert station.acks == [mavlink.MAV_RESULT_ACCEPTED], (station.acks, station.texts)


def test_a_fifo_as_key_file_is_one_line_not_a_hang(tmp_path):
    fifo = tmp_path / "key.fifo"
    os.mkfifo(fifo, 0o600)
    for command in (("sim", "--companion", "none", "--duration", "1"), ("fly",)):
        started = time.monotonic()
        out = run_sr_mav(*command, "--key", str(fifo), timeout=30)
        assert out.returncode == 2 and "is not a regular file" in out.stderr, out.stderr
        assert "Traceback" not in out.stderr and time.monotonic() - started < 20
