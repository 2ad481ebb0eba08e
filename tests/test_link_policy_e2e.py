"""End to end: a stranger on the GCS port of an unsigned `sr-mav fly` cannot take over the SR mission.

Real processes, real UDP: `sr-mav fly --insecure --gcs udpout:...` streams to a pymavlink connection of
system 66, which waits until the FC reports the first checkpoint (SR_EVENT, as a ground station sees it)
and then sends what the link policy refuses in an SR mission (docs/security.md#policy-table). Without a key
there is no override, so every one of them is refused and the flight equals the in-process mission
(cycles, mission time within a tick, max_pnorm_mc).
"""

from __future__ import annotations

import json
import socket
import subprocess
import time

import pytest
from sitl import WORKDIR, free_port, run_sr_mav, sr_mav_cmd

from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    SR_EVENT_CODES,
    SR_PROTOCOL_TAG,
    SR_PROTOCOL_VERSION,
    mavlink,
)

STRANGER_SYSTEM, STRANGER_COMPONENT = 66, 190
ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE
GUIDED, STABILIZE = 4, 0
SEED = "0"


def _is_checkpoint(msg) -> bool:
    return (msg.get_type() == "NAMED_VALUE_INT" and msg.name == "SR_EVENT"
            and msg.value == SR_EVENT_CODES["checkpoint"])


class Stranger:
    """System 66 on the GCS port: reads what the FC streams there and answers it with a takeover attempt."""

    def __init__(self, port: int):
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=STRANGER_SYSTEM,
                                               source_component=STRANGER_COMPONENT, dialect="common")
        # the FC streams ~3 frames a tick here, far faster than real time: room for them while we parse
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.checkpoints = 0
        self.acks: dict[int, list[int]] = {}
        self.params: dict[str, float] = {}
        self.texts: list[str] = []
        self.heartbeat = None

    def pump(self, until, proc: subprocess.Popen, timeout_s: float) -> bool:
        """Read the FC's frames until ``until()`` holds (True), the flight ends or the time is up (False)."""
        deadline = time.monotonic() + timeout_s
        while not until():
            if time.monotonic() > deadline or proc.poll() is not None:
                return False
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None or msg.get_srcSystem() != 1:
                continue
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

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)

    def takeover(self) -> None:
        """Everything the issue's stranger tries in a mission, in one burst."""
        mav, cycle = self.conn.mav, self.checkpoints
        self.command(ARM, 0, 21196)  # forced disarm
        self.command(SET_MODE, 1, STABILIZE)
        mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, STABILIZE)
        self.command(CMD_SR_ROLLBACK, SR_PROTOCOL_TAG, cycle, SR_PROTOCOL_VERSION)
        self.command(CMD_SR_CHECKPOINT, SR_PROTOCOL_TAG, cycle + 1000, SR_PROTOCOL_VERSION, 0, 900.0, 0.0, -5.0)
        mav.param_set_send(1, 1, b"SR_PROT_MARGIN", 1e9, mavlink.MAV_PARAM_TYPE_INT32)
        mav.param_set_send(1, 1, b"SR_COMP_TMO", 0, mavlink.MAV_PARAM_TYPE_INT32)
        mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3576, 50.0, 0.0, -5.0,
                                               0, 0, 0, 0, 0, 0, 0, 0)


def _json(out: str | subprocess.CompletedProcess) -> dict:
    text = out if isinstance(out, str) else out.stdout
    return json.loads(text)


def test_a_stranger_on_the_gcs_port_cannot_take_over_an_insecure_sr_mission():
    mission = run_sr_mav("mission", "--governor", "baseline", "--seed", SEED, "--json")
    assert mission.returncode == 0, mission.stderr[-2000:]
    reference = _json(mission)
    port = free_port()
    stranger = Stranger(port)
    proc = subprocess.Popen(sr_mav_cmd("fly", "--insecure", "--governor", "baseline", "--seed", SEED, "--gcs",
                                       f"udpout:127.0.0.1:{port}", "--log", "none", "--json"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=WORKDIR)
    try:
        assert stranger.pump(lambda: stranger.checkpoints >= 1, proc, 60), "no checkpoint seen on the GCS port"
        stranger.takeover()
        answered = stranger.pump(lambda: len(stranger.acks) == 4 and len(stranger.params) == 2, proc, 30)
        in_mission = stranger.checkpoints  # the answers came while the mission ran: more cycles were to come
        stranger.heartbeat = None
        stranger.pump(lambda: stranger.heartbeat is not None, proc, 10)
        heartbeat = stranger.heartbeat
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        stranger.conn.close()
    assert proc.returncode == 0, err[-2000:]
    assert answered, (stranger.acks, stranger.params)
    denied = mavlink.MAV_RESULT_DENIED
    assert stranger.acks == {ARM: [denied], SET_MODE: [denied], CMD_SR_ROLLBACK: [denied],
                             CMD_SR_CHECKPOINT: [denied]}
    assert stranger.params == {"SR_PROT_MARGIN": 0.0, "SR_COMP_TMO": 100.0}  # echoed unchanged
    assert heartbeat is not None and heartbeat.custom_mode == GUIDED
    assert heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert any(t.startswith("policy: ") for t in stranger.texts), stranger.texts

    fly = _json(out)
    assert fly["signing"] == "insecure" and fly["clock"] == "lockstep"
    assert 1 <= in_mission < fly["cycles"]
    assert fly["reached_goal"] and fly["safety_violations"] == 0 and not fly["left_safe_set"]
    assert fly["cycles"] == reference["cycles"]
    assert abs(fly["mission_time_s"] - reference["mission_time_s"]) <= 0.01 + 1e-9
    assert fly["max_pnorm_mc"] == pytest.approx(reference["max_pnorm_mc"], rel=1e-3)
    counters = fly["fc"]["counters"]
    # disarm, DO_SET_MODE, SET_MODE, rollback, checkpoint, SR_COMP_TMO while armed, setpoint: 7 refusals
    # (SR_PROT_MARGIN is read-only, refused as such); the setpoint is also a refused setpoint
    assert counters["policy_refused"] == 7, counters
    assert counters["refused_setpoints"] == 1 and counters["stale_cycle_ids"] == 0, counters
    assert counters["bad_frames"] == 0 and fly["companion"]["ack_failures"] == 0
