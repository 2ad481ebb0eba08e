#!/usr/bin/env python3
"""Fly `sr-mav sim` with nothing but pymavlink, as a companion computer would.

Start the simulated flight controller in one terminal and this script in another:

    sr-mav sim                                  # real time; sends to the companion at udpout:127.0.0.1:14540
    python docs/examples/fly_with_pymavlink.py  # listens there (udpin:127.0.0.1:14540)

The script waits for the autopilot's heartbeat, reads SR_T_MC, switches to GUIDED, arms, flies a few
position targets (SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, position-only mask 3576) while
printing LOCAL_POSITION_NED, then runs one software-rejuvenation cycle by hand: an SR checkpoint
(COMMAND_LONG MAV_CMD_USER_1, which also moves the setpoint) and, inside the mission-control window, the
SR rollback (MAV_CMD_USER_2). It prints every COMMAND_ACK and the NAMED_VALUE_INT "SR_MODE" / "SR_EVENT"
values the autopilot reports. Exit code 0 if every command was ACCEPTED and the vehicle moved.
The wire protocol is docs/protocol.md. No sr_mav import: this is what any third-party client needs.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")  # sr-mav speaks MAVLink 2; must be set before pymavlink is imported

from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink

GUIDED = 4  # ArduCopter custom_mode
POSITION_ONLY = 3576  # type_mask: ignore velocity, acceleration, yaw and yaw rate
SR_TAG = 21330  # param1 of both SR commands ("SR")
SR_VERSION = 2  # param3 of the rollback (not checked); the checkpoint's param3 is its decision tick
TICK_MS = 10  # the FC's control tick: time_boot_ms // TICK_MS is the tick of a telemetry sample
SR_CHECKPOINT = mavlink.MAV_CMD_USER_1  # 31010
SR_ROLLBACK = mavlink.MAV_CMD_USER_2  # 31011
SR_MODES = {0: "SC", 2: "MC", 3: "RB"}
SR_EVENTS = {1: "checkpoint", 2: "rollback", 3: "restored", 4: "protected_timer", 5: "failsafe",
             6: "attack_start", 7: "attack_end"}
COMMAND_NAMES = {SR_CHECKPOINT: "SR checkpoint (MAV_CMD_USER_1)", SR_ROLLBACK: "SR rollback (MAV_CMD_USER_2)"}


class Failure(Exception):
    pass


class Companion:
    """One pymavlink connection plus the bookkeeping of a small companion: the latest estimate, the
    setpoint it keeps streaming, heartbeats, ACKs and SR reports."""

    def __init__(self, url: str):
        # system 1 (the vehicle's), component 191 = MAV_COMP_ID_ONBOARD_COMPUTER
        self.conn = mavutil.mavlink_connection(url, source_system=1, source_component=191, dialect="common")
        self.target = (1, 1)
        self.position = None  # the latest LOCAL_POSITION_NED
        self.setpoint = None  # (x, y, z) NED, streamed at 20 Hz once set
        self.acks: dict[int, object] = {}
        self.sr_mode = None
        self.sr_events: list[tuple[int, int]] = []  # (time_boot_ms, code)
        self.params: dict[str, float] = {}
        self._last_setpoint = self._last_heartbeat = self._last_print = 0.0

    # --- the receive loop ---------------------------------------------------------------------
    def pump(self, seconds: float, until=None) -> bool:
        """Handle traffic for up to ``seconds``; stop early once ``until()`` is true. Returns ``until()``."""
        deadline = time.monotonic() + seconds
        while True:
            if until is not None and until():
                return True
            now = time.monotonic()
            if now >= deadline:
                return until() if until is not None else True
            self._periodic(now)
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            if msg is not None:
                self._handle(msg)

    def _periodic(self, now: float) -> None:
        # anything the autopilot hears from us keeps its companion failsafe (SR_COMP_TMO ticks) quiet
        if now - self._last_heartbeat >= 1.0:
            self._last_heartbeat = now
            self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                         0, 0, mavlink.MAV_STATE_ACTIVE)
        if self.setpoint is not None and now - self._last_setpoint >= 0.05:
            self._last_setpoint = now
            self.send_setpoint()
        if self.position is not None and now - self._last_print >= 0.5:
            self._last_print = now
            p = self.position
            print(f"position t={p.time_boot_ms:6d} ms  x={p.x:6.3f} y={p.y:6.3f} z={p.z:6.3f} (NED m)")

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            self.position = msg
        elif kind == "COMMAND_ACK":
            self.acks[msg.command] = msg
        elif kind == "PARAM_VALUE":
            self.params[msg.param_id] = msg.param_value
        elif kind == "NAMED_VALUE_INT" and msg.name == "SR_MODE":
            if msg.value != self.sr_mode:
                self.sr_mode = msg.value
                print(f"SR_MODE = {msg.value} ({SR_MODES.get(msg.value, '?')}) at t={msg.time_boot_ms} ms")
        elif kind == "NAMED_VALUE_INT" and msg.name == "SR_EVENT":
            self.sr_events.append((msg.time_boot_ms, msg.value))
            print(f"SR_EVENT = {msg.value} ({SR_EVENTS.get(msg.value, '?')}) at t={msg.time_boot_ms} ms")
        elif kind == "STATUSTEXT":
            print(f"autopilot says: {msg.text}")

    # --- sending ------------------------------------------------------------------------------
    def send_setpoint(self) -> None:
        x, y, z = self.setpoint
        self.conn.mav.set_position_target_local_ned_send(
            self.position.time_boot_ms if self.position else 0, *self.target, mavlink.MAV_FRAME_LOCAL_NED,
            POSITION_ONLY, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0)

    def command(self, command: int, *params: float, wait_s: float = 3.0) -> None:
        """COMMAND_LONG, retried with a rising confirmation number until its COMMAND_ACK comes; the ACK
        must say ACCEPTED."""
        params = [float(v) for v in params] + [0.0] * (7 - len(params))
        name = COMMAND_NAMES.get(command) or mavlink.enums["MAV_CMD"][command].name.replace("MAV_CMD_", "")
        self.acks.pop(command, None)
        for confirmation in range(3):
            self.conn.mav.command_long_send(*self.target, command, confirmation, *params)
            if self.pump(wait_s, until=lambda: command in self.acks):
                break
        else:
            raise Failure(f"no COMMAND_ACK for {name}")
        result = self.acks[command].result
        print(f"ACK {name}: {mavlink.enums['MAV_RESULT'][result].name.replace('MAV_RESULT_', '')}")
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise Failure(f"{name} was not accepted")

    def fly_to(self, x: float, y: float, z: float, seconds: float) -> None:
        print(f"target x={x} y={y} z={z} (LOCAL_NED)")
        self.setpoint = (x, y, z)
        self.send_setpoint()
        self.pump(seconds)


def run(url: str, connect_timeout_s: float, leg_s: float) -> int:
    fc = Companion(url)
    print(f"waiting for the autopilot's heartbeat on {url} ...")
    deadline = time.monotonic() + connect_timeout_s
    while True:
        hb = fc.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if hb is not None and hb.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            break
        if time.monotonic() > deadline:
            raise Failure(f"no heartbeat within {connect_timeout_s:g} s")
    fc.target = (hb.get_srcSystem(), hb.get_srcComponent())
    print(f"heartbeat: system {fc.target[0]} component {fc.target[1]}, "
          f"{mavlink.enums['MAV_TYPE'][hb.type].name}, {mavlink.enums['MAV_AUTOPILOT'][hb.autopilot].name}, "
          f"custom_mode {hb.custom_mode}, armed {bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)}")

    fc.conn.mav.param_request_read_send(*fc.target, b"SR_T_MC", -1)
    if not fc.pump(3.0, until=lambda: "SR_T_MC" in fc.params):
        raise Failure("no PARAM_VALUE for SR_T_MC")
    t_mc_ms = fc.params["SR_T_MC"] * 1000
    print(f"param SR_T_MC = {fc.params['SR_T_MC']:.3f} s")

    fc.pump(5.0, until=lambda: fc.position is not None)
    if fc.position is None:
        raise Failure("no LOCAL_POSITION_NED")
    start = (fc.position.x, fc.position.y, fc.position.z)

    fc.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    fc.setpoint = start  # position targets are taken in GUIDED only: from now on, hold where we are
    fc.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    fc.fly_to(start[0], start[1], start[2] - 0.5, leg_s)  # up 0.5 m
    fc.fly_to(start[0] + 0.5, start[1], start[2] - 0.5, leg_s)  # north 0.5 m

    # one SR cycle by hand: checkpoint with the next setpoint, rollback inside the MC window
    x, y, z = start[0] + 0.5, start[1] + 0.5, start[2] - 0.5
    print(f"SR checkpoint, cycle 1, new setpoint x={x} y={y} z={z}")
    fc.setpoint = (x, y, z)
    decided = fc.position.time_boot_ms // TICK_MS  # decided on the latest estimate: the FC refuses one > 100 ms old
    fc.command(SR_CHECKPOINT, SR_TAG, 1, decided, 0.0, x, y, z)
    if not fc.pump(2.0, until=lambda: any(code == 1 for _, code in fc.sr_events)):
        raise Failure("no SR_EVENT checkpoint")
    t_cp = next(t for t, code in fc.sr_events if code == 1)
    # the supervisor rolls back when T_MC is over; here halfway through: the FC accepts it and carries it out
    # at exactly T_MC (it owns the window)
    fc.pump(2.0, until=lambda: fc.position is not None and fc.position.time_boot_ms >= t_cp + t_mc_ms / 2)
    print(f"SR rollback, cycle 1, {fc.position.time_boot_ms - t_cp} ms after the checkpoint")
    fc.command(SR_ROLLBACK, SR_TAG, 1, SR_VERSION)
    if not fc.pump(2.0, until=lambda: any(code == 3 for _, code in fc.sr_events) and fc.sr_mode == 0):
        raise Failure("the autopilot did not report the restored image and SR_MODE 0 (SC)")
    fc.pump(leg_s)

    end = (fc.position.x, fc.position.y, fc.position.z)
    moved = math.dist(start, end)
    print(f"moved {moved:.2f} m: ({start[0]:.2f}, {start[1]:.2f}, {start[2]:.2f}) -> "
          f"({end[0]:.2f}, {end[1]:.2f}, {end[2]:.2f})")
    if moved < 0.3:
        raise Failure("the vehicle did not move")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--connect", default="udpin:127.0.0.1:14540", metavar="URL",
                        help="pymavlink URL of the autopilot "
                        "(default udpin:127.0.0.1:14540, where `sr-mav sim` sends its companion link)")
    parser.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                        help="give up without a heartbeat after S seconds (default 30)")
    parser.add_argument("--leg", type=float, default=3.0, metavar="S",
                        help="wall seconds to hold each position target (default 3)")
    args = parser.parse_args()
    try:
        return run(args.connect, args.connect_timeout, args.leg)
    except Failure as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
