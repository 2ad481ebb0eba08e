"""``sr-mav companion``: the SR supervisor and governor on a companion computer, over MAVLink.

A thin shell around :class:`sr_mav.sr.supervisor.Supervisor` and its link to the autopilot
(:mod:`sr_mav.mavlink.companion_link`, whose messages :mod:`sr_mav.mavlink.companion_handlers` handles):
connect, wait for the autopilot's heartbeat, switch to GUIDED (ArduCopter) or OFFBOARD (PX4), arm, hold
the start, then run the SR cycle on the autopilot's clock (``time_boot_ms`` of its telemetry). Every
command's ACK is checked; an autopilot that answers UNSUPPORTED to checkpoint/rollback gets governor-only
operation. Here: the phases, the socket waits (which also write the flight log), signals, the summary file.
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
from sr_mav.mavlink.companion_handlers import (
    CONNECT_HANDLERS,
    FLIGHT_HANDLERS,
    MESSAGE_HANDLERS,
    STATE_HANDLERS,
    dispatch,
)
from sr_mav.mavlink.companion_link import PROFILES, STREAMS, CommandRefused, CompanionError, CompanionLink
from sr_mav.mavlink.faults import make_faults
from sr_mav.mavlink.link import MavLink, freeze_startup_objects
from sr_mav.mavlink.protocol import COMPANION_COMPONENT_ID, COMPANION_SYSTEM_ID, mavlink
from sr_mav.mavlink.signing import LinkSigning, refused_frames
from sr_mav.sr.governors import Governor
from sr_mav.sr.supervisor import Supervisor
from sr_mav.vehicle.frames import paper_to_ned


@dataclass(frozen=True)
class CompanionOptions:
    """How ``sr-mav companion`` connects and flies (its command-line options, docs/autopilots.md)."""

    url: str = "udpin:127.0.0.1:14540"
    """pymavlink URL of the autopilot (``udpin:127.0.0.1:14540`` listens like an offboard API)."""
    profile: str = "ardupilot"
    """``ardupilot`` (GUIDED, take-off command) or ``px4`` (OFFBOARD, setpoints streamed in every phase)."""
    connect_timeout_s: float = 30.0
    """Wall seconds to wait for the first heartbeat (there is no autopilot clock before it)."""
    ready_timeout_s: float = 120.0
    """Autopilot seconds to wait for it to become ready to arm (ArduCopter's EKF needs about 40)."""
    link_timeout_s: float = 5.0
    """Wall seconds without a message from the autopilot: it is gone."""
    clock: str = "realtime"
    verbose: bool = False
    land: bool = False
    """At the goal, land and wait for the autopilot to disarm; else hold there."""
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where the mission's (0, 0, 0) is in the autopilot's local frame, in mission coordinates (x, y, altitude)."""
    log_feed_fd: int | None = None
    log_path: str | None = None
    key: bytes | None = None
    """The MAVLink 2 signing secret: everything sent is signed, and only frames signed with it are taken from the
    autopilot (the estimate steers the governor: a forged one must not); None: unsigned."""
    link_loss: float = 0.0
    link_delay: tuple[float, float] | None = None
    link_seed: int = 0


#: Settled at the start: within this distance (m) and under this speed (m/s) ...
SETTLE_RADIUS_M = 0.3
SETTLE_SPEED_M_S = 0.2
#: ... for this long (autopilot s) when it had to fly there (a vehicle found settled is not held back).
SETTLE_HOLD_S = 2.0
#: A take-off, the flight to the start and a landing each get this long (autopilot s).
MANEUVER_TIMEOUT_S = 90.0
#: While waiting, a progress line this often (autopilot s) ...
PROGRESS_EVERY_S = 5.0
#: ... and arming is tried again this often while the autopilot refuses it (autopilot s).
ARM_RETRY_S = 2.0
#: A real autopilot stamps ATTITUDE and LOCAL_POSITION_NED apart (ArduCopter SITL 10 ms, PX4 SITL up to 12 ms):
#: outside lockstep an ATTITUDE completes the estimate with a position at most this much older (ms).
PAIR_TOLERANCE_MS = 25


class CompanionProcess:
    """Connects to an autopilot, takes off, and flies the SR mission.

    :param config: the configuration (its design gives P, the timing and the mission)
    :param governor: the setpoint governor
    :param options: how to connect and fly
    """

    def __init__(self, config: SRMavConfig, governor: Governor, options: CompanionOptions):
        o = self.options = options
        if o.profile not in PROFILES:
            raise SRMavError(f"unknown profile {o.profile!r} (choose from: {', '.join(PROFILES)})")
        self.design = build_design(config)
        self.supervisor = Supervisor(self.design, governor)
        self.link = MavLink(o.url, COMPANION_SYSTEM_ID, COMPANION_COMPONENT_ID, "fc",
                            LinkSigning(o.key) if o.key is not None else None)
        self.link.faults = make_faults(o.link_loss, o.link_delay, o.link_seed, "fc")  # --link-loss / --link-delay
        self.profile = PROFILES[o.profile]
        self.connect_timeout_s = o.connect_timeout_s
        self.link_timeout_s = o.link_timeout_s
        # in lockstep the autopilot waits for us every tick: poll the socket briefly instead of sleeping
        self.spin_s = 0.002 if o.clock == "lockstep" else 0.0
        self._stop = False
        self._last_timesync = 0.0
        self._last_stream_ms = -1
        self.sink = None
        """``sr-mav fly``: the FC's flight log, written here while we wait for the FC (:mod:`sr_mav.logs.feed`)."""
        if o.log_feed_fd is not None:
            from sr_mav.logs.feed import FeedSink

            self.sink = FeedSink(o.log_feed_fd)
        self.recorder = None
        """``--log``: the companion's own view (its link's frames, the SR commands it sends)."""
        if o.log_path:
            from sr_mav.logs.companion_log import open_companion_log

            self.recorder = open_companion_log(o.log_path, config, self.design, governor.name, self.link.url,
                                               o.profile, paper_to_ned(o.origin))
        self.link.recorder = self.recorder
        self._idle = self._idle_work if self.sink is not None or self.recorder is not None else None
        dt_s = self.design.ticks.dt_control_s
        self.autopilot = CompanionLink(self.link, self.supervisor, int(round(dt_s * 1000)),
                                       int(round(config.mission.max_time_s / dt_s)), self.log, o.verbose,
                                       self.recorder, hold_unacked=o.clock != "lockstep",
                                       origin_ned=paper_to_ned(o.origin),
                                       pair_tolerance_ms=0 if o.clock == "lockstep" else PAIR_TOLERANCE_MS)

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

    def _receive(self, timeout_s: float, spin_s: float = 0.0) -> list:
        """What arrives within ``timeout_s`` (log work fills the wait), its ACKs and link messages handled."""
        sink = self.sink
        msgs = self.link.receive_spin(spin_s, self._idle) if spin_s > 0 else []
        if not msgs:
            if self._idle is not None:  # the log first: what arrives meanwhile waits in the socket buffer
                deadline = time.perf_counter() + min(timeout_s, 0.002)
                while time.perf_counter() < deadline and self._idle():
                    pass
            fds = [self.link.fileno()] + ([sink.fd] if sink is not None and not sink.eof else [])
            ready, _, _ = select.select(fds, [], [], self.link.wait_s(timeout_s))  # new log records wake us too
            msgs = self.link.receive() if self.link.fileno() in ready else []
        dispatch(self.autopilot, msgs, MESSAGE_HANDLERS)
        return msgs

    # --- waits on the autopilot's clock --------------------------------------------------------
    def _wait_for(self, done, timeout_s: float, what: str, status=None) -> None:
        """Receive (and keep the link alive) until ``done()``; ``timeout_s`` counts the autopilot's own clock,
        so a sped-up SITL waits as long in its time as a real vehicle. ``status()`` says what is missing, in the
        progress line and in the error. A silent autopilot fails after ``link_timeout_s`` of wall time."""
        a = self.autopilot
        start_ms = a.autopilot_ms
        wall_cap = time.monotonic() + 3 * timeout_s + 30  # an autopilot clock that stands still (a stopped SITL)
        last_rx = time.monotonic()
        next_progress_s = PROGRESS_EVERY_S
        while not done():
            if self._stop:
                raise CompanionError(f"stopped while {what}")
            if self._receive(0.05):
                last_rx = time.monotonic()
            now = time.monotonic()
            if now - last_rx > self.link_timeout_s:
                raise CompanionError(f"lost the autopilot while {what}: no telemetry for {self.link_timeout_s:g} s")
            a.check_timeouts()
            self._keepalive(now)
            self._stream_setpoint()
            if start_ms < 0:
                start_ms = a.autopilot_ms
            elapsed_s = (a.autopilot_ms - start_ms) / 1000 if start_ms >= 0 else 0.0
            if elapsed_s > timeout_s or now > wall_cap:
                raise CompanionError(f"{what}: not done after {timeout_s:g} s of autopilot time"
                                     f"{self._reasons(status)}")
            if elapsed_s >= next_progress_s:
                next_progress_s += PROGRESS_EVERY_S
                self.log(f"{what}: {elapsed_s:.0f} s{self._reasons(status)}")

    def _pass_time(self, seconds: float, what: str) -> None:
        """Let ``seconds`` of autopilot time pass (receiving, streaming)."""
        until_ms = self.autopilot.autopilot_ms + seconds * 1000
        self._wait_for(lambda: self.autopilot.autopilot_ms >= until_ms, 10 * seconds + 5, what)

    def _with_reason(self, refused: CommandRefused) -> CompanionError:
        """ArduCopter says why after its ACK ("Mode change to GUIDED failed: ..."): listen briefly for it."""
        a = self.autopilot
        if a.last_refusal_text:
            return refused
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline and not a.last_refusal_text:
            try:
                self._receive(0.05)
            except CompanionError:
                pass
        return CommandRefused(refused.name, refused.result,
                              f"; autopilot: {a.last_refusal_text!r}" if a.last_refusal_text else "")

    def _reasons(self, status) -> str:
        parts = [status()] if status is not None and status() else []
        if self.autopilot.last_refusal_text:
            parts.append(f"autopilot: {self.autopilot.last_refusal_text!r}")
        return f" ({'; '.join(parts)})" if parts else ""

    def _keepalive(self, now: float) -> None:
        if now - self._last_timesync > 1.0:
            self._last_timesync = now
            self.autopilot.keepalive()

    def _stream_setpoint(self) -> None:
        """PX4: the start setpoint in every phase before the mission, every 50 ms of autopilot time."""
        a = self.autopilot
        if self.profile.stream_setpoints and a.autopilot_ms >= 0 and a.autopilot_ms - self._last_stream_ms >= 50:
            self._last_stream_ms = a.autopilot_ms
            a.send_position(a.autopilot_ms, self.design.start_ned)

    def _await_acks(self, what: str, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.autopilot.pending and time.monotonic() < deadline and not self._stop:
            try:
                self._receive(0.05)
            except CommandRefused as refused:
                raise self._with_reason(refused) from None
            self.autopilot.check_timeouts()
            self._stream_setpoint()
        if self.autopilot.pending:
            raise CompanionError(f"the autopilot did not acknowledge {what}")

    # --- phases -------------------------------------------------------------------------------
    def wait_for_autopilot(self) -> None:
        deadline = time.monotonic() + self.connect_timeout_s
        while time.monotonic() < deadline and not self._stop:
            msgs = self._receive(0.2)
            dispatch(self.autopilot, msgs, CONNECT_HANDLERS)
            if self.autopilot.autopilot_found:
                dispatch(self.autopilot, msgs, STATE_HANDLERS)  # what came with its first heartbeat
                return
        refused = refused_frames(self.link.conn) if self.link.signed else 0
        hint = (f" ({refused} frames refused for a missing or wrong signature: is the autopilot using the same key?)"
                if refused else "")
        raise CompanionError(f"no autopilot heartbeat on {self.link.url} within {self.connect_timeout_s:g} s{hint}")

    def prepare(self) -> None:
        """Telemetry rates, readiness, flight mode, arming, take-off, the flight to the start."""
        a, profile = self.autopilot, self.profile
        a.heartbeat()
        for msg_id, interval_us in STREAMS:
            a.request_stream(msg_id, interval_us)
            self._await_acks("the telemetry rate")
        if a.refused_streams:
            self.log(f"the autopilot refused message intervals: {', '.join(a.refused_streams)} "
                     "(the estimate comes from LOCAL_POSITION_NED + ATTITUDE)")
        self.wait_until_ready()
        if profile.setpoints_before_mode_s > 0:  # PX4: the stream must run before OFFBOARD
            self._pass_time(profile.setpoints_before_mode_s, "streaming setpoints before the mode change")
        a.set_mode(profile)
        self._await_acks("the mode change")
        self.arm()
        a.flight_mode = profile  # from here a disarm or a mode change is the autopilot taking over
        if profile.takeoff_command:
            self.take_off()
        self.go_to_start()
        self.log(f"{profile.mode}, armed and at the start; flying {self.supervisor.governor.name}")

    def wait_until_ready(self) -> None:
        """A position estimate, and the pre-arm checks passing where SYS_STATUS reports them."""
        a = self.autopilot

        def missing() -> str:
            return ", ".join(([] if a.position_ned is not None else ["no position estimate yet"])
                             + ([] if a.prearm_ok is not False else ["pre-arm checks failing"]))

        if not missing():
            return
        self.log("waiting for the autopilot to be ready to arm")
        self._wait_for(lambda: not missing(), self.options.ready_timeout_s, "waiting for the autopilot", missing)

    def arm(self) -> None:
        """Arm, again every :data:`ARM_RETRY_S` while the autopilot refuses (its EKF may still settle)."""
        a, arm_cmd = self.autopilot, mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        a.retry_refused.add(arm_cmd)
        start_ms = a.autopilot_ms
        try:
            while True:
                a.refused_commands.pop(arm_cmd, None)
                a.arm()
                self._await_acks("arming")
                result = a.refused_commands.get(arm_cmd)
                if result is None:
                    return
                waited_s = (a.autopilot_ms - start_ms) / 1000
                if waited_s + ARM_RETRY_S > self.options.ready_timeout_s:
                    raise CompanionError(f"arming refused for {waited_s:.0f} s of autopilot time"
                                         f"{self._reasons(lambda r=result: r)}")
                self._pass_time(ARM_RETRY_S, "waiting to arm again")
        finally:
            a.retry_refused.discard(arm_cmd)

    def take_off(self) -> None:
        """ArduCopter: MAV_CMD_NAV_TAKEOFF to the start's altitude, right after arming (an armed ArduCopter on
        the ground disarms itself within seconds)."""
        a = self.autopilot
        altitude_m = -(self.design.start_ned[2] + a.origin_ned[2])
        if altitude_m < 0.5:
            raise CompanionError(f"the mission start is {altitude_m:.2f} m above the autopilot's home: too low to "
                                 "take off to (mission.start or --origin)")
        a.takeoff(altitude_m)
        self._await_acks("the take-off")
        self._wait_for(lambda: a.position_ned is not None and abs(-a.position_ned[2] - altitude_m) < 0.25,
                       MANEUVER_TIMEOUT_S, f"taking off to {altitude_m:g} m",
                       lambda: "" if a.position_ned is None else f"at {-a.position_ned[2]:.2f} m")

    def go_to_start(self) -> None:
        """To the mission start, settled; a vehicle already there (the simulated FC boots at the start) is
        not held back, one that flew there holds for :data:`SETTLE_HOLD_S` of autopilot time."""
        a, start = self.autopilot, self.design.start_ned
        hold = {"since": None}

        def offset_m() -> float:
            return float(np.linalg.norm(a.mission_position - start)) if a.position_ned is not None else np.inf

        def settled_now() -> bool:
            return offset_m() <= SETTLE_RADIUS_M and float(np.linalg.norm(a.velocity_ned)) <= SETTLE_SPEED_M_S

        if settled_now():
            return

        def settled() -> bool:
            if self.profile.stream_setpoints is False and a.autopilot_ms - self._last_stream_ms >= 50:
                self._last_stream_ms = a.autopilot_ms
                a.send_position(a.autopilot_ms, start)
            if not settled_now():
                hold["since"] = None
                return False
            hold["since"] = a.autopilot_ms if hold["since"] is None else hold["since"]
            return a.autopilot_ms - hold["since"] >= SETTLE_HOLD_S * 1000

        self._wait_for(settled, MANEUVER_TIMEOUT_S, "flying to the mission start",
                       lambda: f"{offset_m():.2f} m away" if np.isfinite(offset_m()) else "no position")

    def finish(self) -> None:
        """At the goal: land and wait for the disarm (``--land``), or leave the vehicle holding there."""
        a = self.autopilot
        if not self.supervisor.done:
            return
        a.flight_mode = None  # landing changes the mode and disarms
        if self.options.land:
            a.land()
            self._await_acks("the landing")
            self._wait_for(lambda: a.armed is False, MANEUVER_TIMEOUT_S, "landing",
                           lambda: "" if a.position_ned is None else f"at {-a.position_ned[2]:.2f} m")
            self.log("landed and disarmed")
        elif self.profile.hold_mode_params is not None:
            a.command(mavlink.MAV_CMD_DO_SET_MODE, list(self.profile.hold_mode_params))
            self._await_acks("the hold mode")
            self.log("holding at the goal (hold mode: the setpoint stream may stop)")

    def fly(self) -> None:
        """The SR loop: one supervisor update per autopilot tick, commands then the setpoint stream."""
        autopilot = self.autopilot
        last_rx = time.monotonic()
        while not self._stop and not autopilot.time_limit_reached and not self.supervisor.done:
            msgs = self._receive(0.05, spin_s=self.spin_s)
            now = time.monotonic()
            if msgs:
                last_rx = now
            elif now - last_rx > self.link_timeout_s:
                raise CompanionError(f"lost the autopilot: no telemetry for {self.link_timeout_s:g} s")
            autopilot.received_at = now
            dispatch(autopilot, msgs, FLIGHT_HANDLERS)
            autopilot.check_timeouts()
            self._keepalive(now)

    def run(self) -> dict:
        signal.signal(signal.SIGTERM, lambda *_: self.stop())
        try:
            freeze_startup_objects()
            self.wait_for_autopilot()
            self.prepare()
            self.fly()
            self.autopilot.report_mission()
            if self.supervisor.done:
                self.log(f"goal reached after {self.supervisor.machine.cycle} cycles")
            self.finish()
        finally:
            self.link.close()
            if self.recorder is not None:
                self.recorder.close()
        summary = self.autopilot.summary()
        faults = self.link.faults
        summary["link_faults"] = faults.counters() if faults is not None else {"sent": 0, "dropped": 0, "delayed": 0}
        if self.link.signed:
            summary["signature_refused"] = refused_frames(self.link.conn)
        return summary

    def stop(self) -> None:
        self._stop = True


def _write_summary(summary: dict, path: str | None) -> None:
    """Atomically (a reader polling for the file never sees half of it)."""
    if path:
        tmp = f"{path}.tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(summary, fh)
        os.replace(tmp, path)


def run_companion(config: SRMavConfig, governor: Governor, options: CompanionOptions, summary_out: str | None = None,
                  as_json: bool = False) -> int:
    """Entry point of ``sr-mav companion``. With a log feed, the FC's log is finished after the summary
    is out: the launcher then stops the FC, whose last records close the feed."""
    process = CompanionProcess(config, governor, options)
    try:
        summary = process.run()
    except CompanionError as exc:
        summary = process.autopilot.summary()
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
