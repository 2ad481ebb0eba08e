"""End to end: a stranger on the GCS port of `sr-mav fly` cannot take over the SR mission.

Real processes, real UDP: `sr-mav fly --gcs udpout:...` streams to a pymavlink socket of the test, which
waits until the FC reports the first checkpoint (SR_EVENT, as a ground station sees it) and then, as system
66, sends what the link policy refuses in an SR mission (docs/security.md#policy-table). Both flights (the short
mission of tests/sitl.py: the burst comes in its first cycles) equal the in-process mission (cycles, mission
time within a tick, max_pnorm_mc).

- `--insecure`: without a key there is no override, so every one of them is refused by the policy.
- `--key K`: the test also holds K and, before the mission, is a legitimate ground station (system 255)
  that sends one signed DO_SET_MODE GUIDED (accepted before the mission, a no-op for the flight). In the
  mission the stranger sends the same burst unsigned and signed with a wrong key, and replays the captured
  signed frame byte for byte: the signing gate drops all of them unanswered (docs/protocol.md#signing), so
  none reaches the policy.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
from collections.abc import Callable

import pytest
from sitl import WORKDIR, free_port, mission_summary, run_sr_mav, short_mission, sr_mav_cmd, start_mission

from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    SR_EVENT_CODES,
    SR_PROTOCOL_TAG,
    SR_PROTOCOL_VERSION,
    mavlink,
)
from sr_mav.mavlink.signing import load_key_file, signing_timestamp

STRANGER_SYSTEM, STRANGER_COMPONENT = 66, 190
GCS_SYSTEM, GCS_COMPONENT, GCS_LINK_ID = 255, 190, 0  # the key holder
ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE
GUIDED, STABILIZE = 4, 0
SEED = "0"
TAKEOVER_FRAMES = 8  # the burst of Station.takeover
REPLAYS = 3  # the key holder's captured frame, sent again by the stranger


def _is_checkpoint(msg) -> bool:
    return (msg.get_type() == "NAMED_VALUE_INT" and msg.name == "SR_EVENT"
            and msg.value == SR_EVENT_CODES["checkpoint"])


def packer(system: int, component: int, key: bytes | None = None, link_id: int = 0) -> mavlink.MAVLink:
    """A MAVLink 2 packer of its own (sequence, signing state): unsigned, or signing with ``key``."""
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:  # what mavutil's setup_signing sets; pymavlink's sign_packet does the rest
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.link_id, mav.signing.timestamp = link_id, signing_timestamp()
    return mav


def command_long(cmd: int, *params: float):
    return mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))


def takeover_messages(cycle: int) -> list:
    """Everything the issue's stranger tries in a mission (cycle: the current one), in one burst."""
    msgs = [
        command_long(ARM, 0, 21196),  # forced disarm
        command_long(SET_MODE, 1, STABILIZE),
        mavlink.MAVLink_set_mode_message(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, STABILIZE),
        command_long(CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, cycle, SR_PROTOCOL_VERSION),
        command_long(CMD_SR_CHECKPOINT, SR_PROTOCOL_TAG, cycle + 1000, SR_PROTOCOL_VERSION, 0, 900.0, 0.0, -5.0),
        mavlink.MAVLink_param_set_message(1, 1, b"SR_PROT_MARGIN", 1e9, mavlink.MAV_PARAM_TYPE_INT32),
        mavlink.MAVLink_param_set_message(1, 1, b"SR_COMP_TMO", 0, mavlink.MAV_PARAM_TYPE_INT32),
        mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3576, 50.0,
                                                              0.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0),
    ]
    assert len(msgs) == TAKEOVER_FRAMES
    return msgs


class Station:
    """The test's socket on the GCS port: reads what the FC streams there; sends frames packed by any packer
    (the stranger's, the key holder's), all from this one address, as several stations behind one NAT."""

    def __init__(self, port: int):
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=STRANGER_SYSTEM,
                                               source_component=STRANGER_COMPONENT, dialect="common")
        # the FC streams ~3 frames a tick here, far faster than real time: room for them while we parse
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.frames = 0
        self.checkpoints = 0
        self.acks: dict[int, list[int]] = {}
        self.params: dict[str, float] = {}
        self.texts: list[str] = []
        self.heartbeat = None

    def pump(self, until: Callable[[], bool], proc: subprocess.Popen, timeout_s: float) -> bool:
        """Read the FC's frames until ``until()`` holds (True), the flight ends or the time is up (False)."""
        deadline = time.monotonic() + timeout_s
        while not until():
            if time.monotonic() > deadline or proc.poll() is not None:
                return False
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None or msg.get_srcSystem() != 1:
                continue
            self.frames += 1
            kind = msg.get_type()
            if _is_checkpoint(msg):
                self.checkpoints += 1  # the companion numbers its cycles from 1: this is the current id
            elif kind == "COMMAND_ACK":
                self.acks.setdefault(msg.command, []).append(msg.result)
            elif kind == "PARAM_VALUE":
                self.params[msg.param_id] = msg.param_value
            elif kind == "STATUSTEXT":
                self.texts.append(msg.text)
            elif kind == "HEARTBEAT":
                self.heartbeat = msg
        return True

    def send(self, mav: mavlink.MAVLink, msg) -> bytes:
        """Send ``msg`` packed by ``mav``; returns the frame's bytes (what anyone on the path can capture)."""
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self.conn.write(frame)
        return frame

    def takeover(self, mav: mavlink.MAVLink) -> None:
        for msg in takeover_messages(self.checkpoints):
            self.send(mav, msg)


def _json(out: str | subprocess.CompletedProcess) -> dict:
    text = out if isinstance(out, str) else out.stdout
    return json.loads(text)


@pytest.fixture(scope="module")
def reference() -> Callable[[], dict]:
    """The in-process mission both flights must equal: started here, it runs beside the first flight."""
    args = ("--governor", "baseline", "--seed", SEED, "--config", short_mission())
    start_mission(*args)
    return lambda: mission_summary(*args)


def fly_with_a_stranger(*fly_args: str, before_mission: Callable[[Station, subprocess.Popen], None],
                        in_mission: Callable[[Station, subprocess.Popen], None]) -> tuple[dict, Station, int]:
    """`sr-mav fly FLY_ARGS --gcs` the test's station: ``before_mission`` once the FC streams, ``in_mission``
    after the first checkpoint. Returns the summary, the station (with the last heartbeat, read after
    ``in_mission``) and the checkpoints seen by then (a cycle of the mission, not after it)."""
    port = free_port()
    station = Station(port)
    proc = subprocess.Popen(sr_mav_cmd("fly", *fly_args, "--governor", "baseline", "--seed", SEED, "--gcs",
                                       f"udpout:127.0.0.1:{port}", "--log", "none", "--json", "--config",
                                       short_mission()),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=WORKDIR)
    try:
        assert station.pump(lambda: station.frames >= 1, proc, 60), "the FC streams nothing to the GCS port"
        before_mission(station, proc)
        assert station.pump(lambda: station.checkpoints >= 1, proc, 60), "no checkpoint seen on the GCS port"
        in_mission(station, proc)
        in_mission_cycles = station.checkpoints  # more cycles were to come
        station.heartbeat = None
        station.pump(lambda: station.heartbeat is not None, proc, 10)
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        station.conn.close()
    assert proc.returncode == 0, err[-2000:]
    fly = _json(out)
    assert station.heartbeat is not None and station.heartbeat.custom_mode == GUIDED
    assert station.heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert fly["clock"] == "lockstep"
    assert 1 <= in_mission_cycles < fly["cycles"]
    return fly, station, in_mission_cycles


def assert_flies_as_the_mission(fly: dict, reference: dict) -> None:
    assert fly["reached_goal"] and fly["safety_violations"] == 0 and not fly["left_safe_set"]
    assert fly["cycles"] == reference["cycles"]
    assert abs(fly["mission_time_s"] - reference["mission_time_s"]) <= 0.01 + 1e-9
    assert fly["max_pnorm_mc"] == pytest.approx(reference["max_pnorm_mc"], rel=1e-3)
    assert fly["fc"]["counters"]["bad_frames"] == 0 and fly["companion"]["ack_failures"] == 0


def test_a_stranger_on_the_gcs_port_cannot_take_over_an_insecure_sr_mission(reference):
    stranger = packer(STRANGER_SYSTEM, STRANGER_COMPONENT)
    answered = []

    def in_mission(station: Station, proc) -> None:
        station.takeover(stranger)
        answered.append(station.pump(lambda: len(station.acks) == 4 and len(station.params) == 2, proc, 30))

    fly, station, _ = fly_with_a_stranger("--insecure", before_mission=lambda station, proc: None,
                                          in_mission=in_mission)
    assert answered == [True], (station.acks, station.params)
    denied = mavlink.MAV_RESULT_DENIED
    assert station.acks == {ARM: [denied], SET_MODE: [denied], CMD_SR_ROLLBACK: [denied],
                            CMD_SR_CHECKPOINT: [denied]}
    assert station.params == {"SR_PROT_MARGIN": 0.0, "SR_COMP_TMO": 100.0}  # echoed unchanged
    assert any(t.startswith("policy: ") for t in station.texts), station.texts

    assert fly["signing"] == "insecure"
    assert_flies_as_the_mission(fly, reference())
    counters = fly["fc"]["counters"]
    # disarm, DO_SET_MODE, SET_MODE, rollback, checkpoint, SR_COMP_TMO while armed, setpoint: 7 refusals
    # (SR_PROT_MARGIN is read-only, refused as such); the setpoint is also a refused setpoint
    assert counters["policy_refused"] == 7, counters
    assert counters["refused_setpoints"] == 1 and counters["stale_cycle_ids"] == 0, counters


def test_unsigned_wrongly_keyed_and_replayed_frames_cannot_take_over_a_signed_sr_mission(reference, tmp_path):
    key_path = tmp_path / "flight.key"
    assert run_sr_mav("keygen", str(key_path), timeout=60).returncode == 0
    ground_station = packer(GCS_SYSTEM, GCS_COMPONENT, load_key_file(key_path), GCS_LINK_ID)
    stranger = packer(STRANGER_SYSTEM, STRANGER_COMPONENT)
    forger = packer(STRANGER_SYSTEM, STRANGER_COMPONENT, os.urandom(32), GCS_LINK_ID)
    captured: list[bytes] = []
    seen = {}

    def before_mission(station: Station, proc) -> None:
        # the key holder's one command: GUIDED, accepted before the mission (the policy binds nobody yet)
        # and a no-op for the flight (disarmed the vehicle is frozen; the companion switches to GUIDED anyway)
        captured.append(station.send(ground_station, command_long(SET_MODE, 1, GUIDED)))
        assert station.pump(lambda: SET_MODE in station.acks, proc, 30), "the key holder got no answer"
        assert station.checkpoints == 0, "the mission began before the key holder's command was answered"
        seen["key holder"] = station.acks.pop(SET_MODE)

    def in_mission(station: Station, proc) -> None:
        seen["texts before"] = len(station.texts)
        station.takeover(stranger)
        station.takeover(forger)
        for _ in range(REPLAYS):
            station.conn.write(captured[0])
        # the FC handles every waiting frame before it steps; two checkpoints later it has handled the burst
        sent_at = station.checkpoints
        seen["in mission"] = station.pump(lambda: station.checkpoints >= sent_at + 2, proc, 30)
        # the gate's notice can come a second of wall time after the burst (lockstep runs far ahead of that)
        station.pump(lambda: any(t.startswith("refused ") for t in station.texts), proc, 10)

    fly, station, _ = fly_with_a_stranger("--key", str(key_path), before_mission=before_mission,
                                          in_mission=in_mission)
    assert seen["key holder"] == [mavlink.MAV_RESULT_ACCEPTED]
    assert seen["in mission"], "the mission did not go on after the burst"
    # dropped unanswered: no COMMAND_ACK, no PARAM_VALUE echo (the policy's DENIED would be an answer)
    assert station.acks == {} and station.params == {}, (station.acks, station.params)
    assert not any(t.startswith("policy: ") for t in station.texts[seen["texts before"]:]), station.texts
    # the gate tells the operator, at most once per 10 s of wall time: the notice may be an earlier refusal's
    assert any(t.startswith("refused ") for t in station.texts), station.texts

    assert fly["signing"] == "key file"
    assert_flies_as_the_mission(fly, reference())
    counters = fly["fc"]["counters"]
    # a replay is a stale timestamp: counted with the wrong key's frames (SigningGate)
    assert counters["unsigned_refused"] == TAKEOVER_FRAMES, counters
    assert counters["bad_signature"] == TAKEOVER_FRAMES + REPLAYS, counters
    assert counters["policy_refused"] == 0 and counters["refused_setpoints"] == 0, counters
    assert counters["stale_cycle_ids"] == 0, counters
