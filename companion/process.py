"""``sr-mav companion``: the SR supervisor and governor on a companion computer, over MAVLink.

A thin shell around :class:`sr_mav.sr.supervisor.Supervisor`: connect, wait for the autopilot's heartbeat,
switch to GUIDED (ArduCopter) or OFFBOARD (PX4), arm, hold the start, then run the SR cycle on the
autopilot's clock (``time_boot_ms`` of its telemetry). Every command's ACK is checked; an autopilot that
answers UNSUPPORTED to checkpoint/rollback gets governor-only operation.
"""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import time
from dataclasses import dataclass

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.errors import SRMavError
from sr_mav.mavlink.link import MavLink, freeze_startup_objects
from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    COMPANION_COMPONENT_ID,
    COMPANION_SYSTEM_ID,
    CP_ALPHA_NAME,
    PX4_OFFBOARD_CUSTOM_MODE,
    SR_PROTOCOL_TAG,
    SR_PROTOCOL_VERSION,
    TYPE_MASK_POSITION_YAW,
    estimate_from_messages,
    mavlink,
)
from sr_mav.sr.governors import Governor
from sr_mav.sr.supervisor import SRCommand, Supervisor
from sr_mav.sr.wire import GUIDED

PROFILES = ("ardupilot", "px4")
#: Message intervals the companion asks for on its link (0 = one per autopilot tick, -1 = off): the
#: estimate every tick, and no ground-station streams it does not read.
STREAMS = ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0), (mavlink.MAVLINK_MSG_ID_ATTITUDE, 0),
           (mavlink.MAVLINK_MSG_ID_ODOMETRY, -1), (mavlink.MAVLINK_MSG_ID_SIM_STATE, -1),
           (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1))
_NAMES = {CMD_SR_CHECKPOINT: "checkpoint", CMD_SR_ROLLBACK: "rollback",
          mavlink.MAV_CMD_DO_SET_MODE: "set mode", mavlink.MAV_CMD_COMPONENT_ARM_DISARM: "arm",
          mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: "set message interval"}


class CompanionError(SRMavError):
    """The autopilot refused or vanished: one line for the user, exit code 1."""


@dataclass
class _Pending:
    command: int
    params: list
    sent_tick: int
    sent_wall: float
    confirmation: int = 0


class CompanionProcess:
    """Connects to an autopilot and flies the SR mission.

    :param config: the configuration (its design gives P, the timing and the mission)
    :param governor: the setpoint governor
    :param url: pymavlink URL of the autopilot (``udpin:127.0.0.1:14540`` listens like an offboard API)
    :param profile: ``ardupilot`` (GUIDED) or ``px4`` (OFFBOARD, setpoints streamed before the switch)
    """

    def __init__(self, config: SRMavConfig, governor: Governor, url: str, profile: str = "ardupilot",
                 connect_timeout_s: float = 30.0, link_timeout_s: float = 5.0, verbose: bool = False,
                 clock: str = "realtime", log_feed_fd: int | None = None, log_path: str | None = None):
        if profile not in PROFILES:
            raise SRMavError(f"unknown profile {profile!r} (choose from: {', '.join(PROFILES)})")
        self.design = build_design(config)
        self.supervisor = Supervisor(self.design, governor)
        self.link = MavLink(url, COMPANION_SYSTEM_ID, COMPANION_COMPONENT_ID, "fc")
        self.profile = profile
        self.connect_timeout_s = connect_timeout_s
        self.link_timeout_s = link_timeout_s
        self.verbose = verbose
        # in lockstep the autopilot waits for us every tick: poll the socket briefly instead of sleeping
        self.spin_s = 0.002 if clock == "lockstep" else 0.0
        self.target = (1, 1)
        self.dt_ms = int(round(self.design.ticks.dt_control_s * 1000))
        self.max_ticks = int(round(config.mission.max_time_s / self.design.ticks.dt_control_s))
        self.pending: dict[int, _Pending] = {}
        self.ack_failures = 0
        self.ack_retries = 0
        self.acks = 0
        self.latency_ms: list[float] = []
        self.rtt_ms: list[float] = []
        self._lpos = None
        self._last_t_ms = -1
        self._stop = False
        self._last_timesync = 0.0
        self._fc_tick = 0
        self.sink = None
        """``sr-mav fly``: the FC's flight log, written here while we wait for the FC (:mod:`sr_mav.logs.feed`)."""
        if log_feed_fd is not None:
            from sr_mav.logs.feed import FeedSink

            self.sink = FeedSink(log_feed_fd)
        self.recorder = self._open_log(log_path, config) if log_path else None
        """``--log``: the companion's own view (its link's frames, the SR commands it sends)."""
        self.link.recorder = self.recorder
        self._idle = self._idle_work if self.sink is not None or self.recorder is not None else None

    def _open_log(self, path: str, config: SRMavConfig):
        import pymavlink

        from sr_mav import __version__
        from sr_mav.control.design_report import design_report, to_jsonable
        from sr_mav.logs.recorder import LOG_FORMAT_VERSION, FlightRecorder

        run = {"format_version": LOG_FORMAT_VERSION, "role": "companion", "sr_mav": __version__,
               "pymavlink": pymavlink.__version__, "governor": self.supervisor.governor.name,
               "autopilot_url": self.link.url, "profile": self.profile,
               "dt_control_s": self.design.ticks.dt_control_s}
        design = to_jsonable(design_report(self.design, reference_check=False))
        return FlightRecorder(path, {"run": run, "config": {k: json.dumps(v) for k, v in config.to_dict().items()},
                                     "design": {k: json.dumps(v) for k, v in design.items()}})

    def _idle_work(self) -> bool:
        """One piece of log writing while nothing has arrived; False when there is none."""
        if self.sink is not None and self.sink.work_one():
            return True
        if self.recorder is not None and self.recorder.pending:
            self.recorder.work_one()
            return True
        return False

    def log(self, text: str) -> None:
        print(f"[companion] {text}", file=sys.stderr, flush=True)

    # --- sending ------------------------------------------------------------------------------
    def command(self, command: int, params: list[float], queue: bool = False) -> None:
        """Send a COMMAND_LONG (or queue it for the next datagram) and remember it until its ACK."""
        params = [float(v) for v in params] + [0.0] * (7 - len(params))
        self.pending[command] = p = _Pending(command, params, self._fc_tick, time.monotonic())
        msg = mavlink.MAVLink_command_long_message(*self.target, p.command, p.confirmation, *p.params)
        if queue:
            self.link.queue(msg)
        else:
            self.link.send(msg)

    def _resend(self, p: _Pending) -> None:
        self.link.send(mavlink.MAVLink_command_long_message(*self.target, p.command, p.confirmation, *p.params))

    def send_setpoint(self, t_ms: int) -> None:
        """The setpoint stream; in lockstep its ``time_boot_ms`` tells the FC which tick we consumed.
        Queued SR commands go out in the same datagram, before it."""
        sp = self.supervisor.setpoint
        self.link.send(mavlink.MAVLink_set_position_target_local_ned_message(
            t_ms, *self.target, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_YAW, sp[0], sp[1], sp[2],
            0, 0, 0, 0, 0, 0, sp[8], 0))

    def heartbeat(self) -> None:
        self.link.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                         mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                         mavlink.MAV_STATE_ACTIVE, 3))

    # --- receiving ----------------------------------------------------------------------------
    def _on_ack(self, msg) -> None:
        pending = self.pending.pop(msg.command, None)
        if pending is None:
            return
        self.acks += 1
        name = _NAMES.get(msg.command, str(msg.command))
        if msg.result == mavlink.MAV_RESULT_ACCEPTED:
            return
        if msg.command in (CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK) and msg.result == mavlink.MAV_RESULT_UNSUPPORTED:
            if self.supervisor.sr_commands:
                self.log("the autopilot does not support SR checkpoint/rollback (MAV_CMD_USER_1/2 answered "
                         "UNSUPPORTED): running governor-only, no rejuvenation")
                self.supervisor.sr_commands = False
            return
        self.ack_failures += 1
        result = (mavlink.enums["MAV_RESULT"][msg.result].name if msg.result in mavlink.enums["MAV_RESULT"]
                  else msg.result)
        self.log(f"{name} refused by the autopilot: {result}")
        if msg.command in (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_COMPONENT_ARM_DISARM):
            raise CompanionError(f"{name} refused by the autopilot ({result})")

    def _check_timeouts(self) -> None:
        now = time.monotonic()
        for cmd, p in list(self.pending.items()):
            if self._fc_tick - p.sent_tick < 10 and now - p.sent_wall < 0.5:
                continue
            if p.confirmation >= 3:
                self.pending.pop(cmd)
                self.ack_failures += 1
                self.log(f"no ACK for {_NAMES.get(cmd, cmd)} after 4 tries")
                continue
            p.confirmation += 1
            p.sent_tick, p.sent_wall = self._fc_tick, now
            self.ack_retries += 1
            self._resend(p)

    def _receive(self, timeout_s: float, spin_s: float = 0.0) -> list:
        sink = self.sink
        msgs = self.link.receive_spin(spin_s, self._idle) if spin_s > 0 else []
        if not msgs:
            if self._idle is not None:  # the log first: what arrives meanwhile waits in the socket buffer
                deadline = time.perf_counter() + min(timeout_s, 0.002)
                while time.perf_counter() < deadline and self._idle():
                    pass
            fds = [self.link.fileno()] + ([sink.fd] if sink is not None and not sink.eof else [])
            ready, _, _ = select.select(fds, [], [], timeout_s)  # new log records wake us too
            msgs = self.link.receive() if self.link.fileno() in ready else []
        for msg in msgs:
            kind = msg.get_type()
            if kind == "COMMAND_ACK":
                self._on_ack(msg)
            elif kind == "TIMESYNC" and msg.tc1 != 0 and msg.ts1 > 0:
                self.rtt_ms.append((time.monotonic_ns() - msg.ts1) / 1e6)
            elif kind == "STATUSTEXT" and self.verbose:
                self.log(f"autopilot: {msg.text}")
        return msgs

    # --- phases -------------------------------------------------------------------------------
    def wait_for_autopilot(self) -> None:
        deadline = time.monotonic() + self.connect_timeout_s
        while time.monotonic() < deadline and not self._stop:
            for msg in self._receive(0.2):
                if msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                    self.target = (msg.get_srcSystem(), msg.get_srcComponent())
                    self.log(f"autopilot system {self.target[0]} component {self.target[1]} on {self.link.url}")
                    return
        raise CompanionError(f"no autopilot heartbeat on {self.link.url} within {self.connect_timeout_s:g} s")

    def _await_acks(self, what: str, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.pending and time.monotonic() < deadline and not self._stop:
            self._receive(0.05)
            self._check_timeouts()
        if self.pending:
            raise CompanionError(f"the autopilot did not acknowledge {what}")

    def prepare(self) -> None:
        """Telemetry rates, flight mode, arming; the start setpoint is held meanwhile."""
        self.heartbeat()
        for msg_id, interval_us in STREAMS:
            self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                         [msg_id, self.dt_ms * 1000 if interval_us == 0 else interval_us])
            self._await_acks("the telemetry rate")
        if self.profile == "px4":  # PX4 wants a setpoint stream > 2 Hz for >= 1 s before OFFBOARD
            end = time.monotonic() + 1.2
            while time.monotonic() < end:
                self.send_setpoint(0)
                self._receive(0.1)
            self.command(mavlink.MAV_CMD_DO_SET_MODE, [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                       PX4_OFFBOARD_CUSTOM_MODE >> 16, 0])
        else:
            self.command(mavlink.MAV_CMD_DO_SET_MODE, [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED])
        self._await_acks("the mode change")
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1])
        self._await_acks("arming")
        self.log(f"{'OFFBOARD' if self.profile == 'px4' else 'GUIDED'} and armed; flying "
                 f"{self.supervisor.governor.name}")

    def fly(self) -> None:
        """The SR loop: one supervisor update per autopilot tick, commands then the setpoint stream."""
        last_rx = time.monotonic()
        while not self._stop and not self.supervisor.done:
            msgs = self._receive(0.05, spin_s=self.spin_s)
            now = time.monotonic()
            if msgs:
                last_rx = now
            elif now - last_rx > self.link_timeout_s:
                raise CompanionError(f"lost the autopilot: no telemetry for {self.link_timeout_s:g} s")
            for msg in msgs:
                kind = msg.get_type()
                if kind == "LOCAL_POSITION_NED":
                    self._lpos = msg
                elif kind == "ATTITUDE" and self._lpos is not None and self._lpos.time_boot_ms == msg.time_boot_ms:
                    self._on_estimate(self._lpos, msg, now)
            self._check_timeouts()
            if now - self._last_timesync > 1.0:
                self._last_timesync = now
                self.link.send(mavlink.MAVLink_timesync_message(0, time.monotonic_ns()))
                self.heartbeat()

    def _on_estimate(self, lpos, att, t_rx: float) -> None:
        t_ms = att.time_boot_ms
        if t_ms == self._last_t_ms:
            self.send_setpoint(t_ms)  # a repeat: our answer may have been lost, answer again
            return
        if t_ms < self._last_t_ms:
            return  # stale telemetry
        self._last_t_ms = t_ms
        self._fc_tick = t_ms // self.dt_ms
        sup = self.supervisor
        for cmd in sup.update(self._fc_tick, estimate_from_messages(lpos, att)):
            self._send_sr(cmd)
        self.send_setpoint(t_ms)
        self.latency_ms.append((time.monotonic() - t_rx) * 1000)
        if sup.start_tick is not None and self._fc_tick - sup.start_tick >= self.max_ticks:
            self.log("mission time limit reached")
            self._stop = True

    def _send_sr(self, cmd: SRCommand) -> None:
        """Checkpoint (with the cycle's setpoint) or rollback, queued ahead of this tick's setpoint."""
        if self.recorder is not None:
            sp = cmd.setpoint
            self.recorder.json("/companion/sr_commands", "sr_mav.SRCommand",
                               {"fc_tick": self._fc_tick, "kind": cmd.kind, "cycle": cmd.cycle,
                                "setpoint": [float(v) for v in sp[:3]] if sp is not None else None,
                                "alpha": cmd.alpha})
        if cmd.kind == "checkpoint":
            sp = cmd.setpoint
            self.command(CMD_SR_CHECKPOINT,
                         [SR_PROTOCOL_TAG, cmd.cycle, SR_PROTOCOL_VERSION, sp[8], sp[0], sp[1], sp[2]], queue=True)
            # the cycle's alpha, on the wire so the autopilot's log holds every decision
            self.link.queue(mavlink.MAVLink_named_value_float_message(self._last_t_ms, CP_ALPHA_NAME, cmd.alpha))
        else:
            self.command(CMD_SR_ROLLBACK, [SR_PROTOCOL_TAG, cmd.cycle, SR_PROTOCOL_VERSION], queue=True)

    def report_mission(self) -> None:
        """Tell the autopilot (and so its log) how the mission went: the companion's half of the summary.

        STATUSTEXT ``governor: NAME``, then NAMED_VALUE_INT ``SR_START`` / ``SR_END`` (first and last
        FC tick of the mission), ``SR_DONE`` (1 if the goal was reached), ``SR_CYCLES``, ``SR_SHIELD``
        (shield interventions) and NAMED_VALUE_FLOAT ``SR_ALPHA`` (mean alpha), all at the last tick.
        """
        sup = self.supervisor
        if sup.start_tick is None:
            return
        s = sup.summary()
        t_ms = self._last_t_ms
        self.link.queue(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO,
                                                           f"governor: {sup.governor.name}".encode()))
        end = sup.finish_tick if sup.finish_tick is not None else sup.last_tick
        for name, value in (("SR_START", sup.start_tick), ("SR_END", end), ("SR_DONE", int(sup.done)),
                            ("SR_CYCLES", s["cycles"]), ("SR_SHIELD", s["shield_interventions"])):
            self.link.queue(mavlink.MAVLink_named_value_int_message(t_ms, name.encode(), int(value)))
        self.link.queue(mavlink.MAVLink_named_value_float_message(t_ms, b"SR_ALPHA", s["alpha_mean"]))
        self.link.flush()

    def run(self) -> dict:
        signal.signal(signal.SIGTERM, lambda *_: self.stop())
        try:
            freeze_startup_objects()
            self.wait_for_autopilot()
            self.prepare()
            self.fly()
            self.report_mission()
            if self.supervisor.done:
                self.log(f"goal reached after {self.supervisor.machine.cycle} cycles")
        finally:
            self.link.close()
            if self.recorder is not None:
                self.recorder.close()
        return self.summary()

    def stop(self) -> None:
        self._stop = True

    def summary(self) -> dict:
        lat = np.array(self.latency_ms) if self.latency_ms else np.zeros(1)
        rtt = np.array(self.rtt_ms) if self.rtt_ms else np.zeros(1)
        return {
            **self.supervisor.summary(),
            "acks": self.acks, "ack_failures": self.ack_failures, "ack_retries": self.ack_retries,
            "bad_frames": self.link.bad_frames,
            "reaction_latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                    "max": float(lat.max()), "n": len(self.latency_ms)},
            "timesync_rtt_ms": {"p50": float(np.percentile(rtt, 50)), "n": len(self.rtt_ms)},
        }


def _write_summary(summary: dict, path: str | None) -> None:
    """Atomically (a reader polling for the file never sees half of it)."""
    if path:
        tmp = f"{path}.tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(summary, fh)
        os.replace(tmp, path)


def run_companion(config: SRMavConfig, governor: Governor, url: str, profile: str, summary_out: str | None,
                  as_json: bool, connect_timeout_s: float = 30.0, verbose: bool = False,
                  clock: str = "realtime", log_feed_fd: int | None = None, log_path: str | None = None) -> int:
    """Entry point of ``sr-mav companion``. With a log feed, the FC's log is finished after the summary
    is out: the launcher then stops the FC, whose last records close the feed."""
    process = CompanionProcess(config, governor, url, profile, connect_timeout_s, verbose=verbose, clock=clock,
                               log_feed_fd=log_feed_fd, log_path=log_path)
    try:
        summary = process.run()
    except CompanionError as exc:
        summary = process.summary()
        summary["error"] = str(exc)
        _write_summary(summary, summary_out)
        if process.sink is not None:
            process.sink.drain()
        raise
    _write_summary(summary, summary_out)
    if process.sink is not None:
        process.sink.drain()
    if as_json:
        print(json.dumps(summary))
    return 0 if summary["reached_goal"] else 1
