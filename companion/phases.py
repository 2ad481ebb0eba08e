"""The companion's take-over of an autopilot before and after the SR mission: every wait on the autopilot's clock.

Readiness (a position estimate, the pre-arm checks of SYS_STATUS), arming with retries, ArduCopter's take-off,
the flight to the mission start, and at the goal the landing (``--land``) or PX4's hold mode. Each wait has a
timeout in autopilot seconds (a sped-up SITL waits as long in its time as a real vehicle), a progress line,
and fails with what was missing and the autopilot's own last complaint. A mixin of
:class:`companion.process.CompanionProcess`, which owns the socket (``_receive``) and the link state.
"""

from __future__ import annotations

import time

import numpy as np

from companion.options import (
    ARM_RETRY_S,
    MANEUVER_TIMEOUT_S,
    PROGRESS_EVERY_S,
    SETTLE_HOLD_S,
    SETTLE_RADIUS_M,
    SETTLE_SPEED_M_S,
)
from sr_mav.mavlink.autopilot_profiles import streams
from sr_mav.mavlink.companion_handlers import awaiting_echoes
from sr_mav.mavlink.companion_link import CommandRefused, CompanionError
from sr_mav.mavlink.protocol import mavlink

KNOWN_QUIRKS = {
    "High Accelerometer Bias": "a PX4 SIH boot whose accelerometer bias never settles, about 1 boot in 25 "
                               "(docs/autopilots.md): restart PX4",
}
"""An autopilot's complaint that names a known quirk of its own, and what to do: added to a timeout's line."""


class AutopilotPhases:
    """The phases around the mission; needs ``autopilot``, ``profile``, ``design``, ``options``, ``supervisor``,
    ``link_timeout_s``, ``_receive``, ``log`` and ``_stop`` from the process."""

    _last_timesync = 0.0
    _last_stream_ms = -1
    hold_target = None
    next_job = "flying the mission"
    """What the start line says comes next."""
    """The 12-state setpoint streamed before the mission (None: the mission start)."""

    # --- waits on the autopilot's clock --------------------------------------------------------
    def _wait_for(self, done, timeout_s: float, what: str, status=None, progress: bool = True) -> None:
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
            if progress and elapsed_s >= next_progress_s:
                next_progress_s += PROGRESS_EVERY_S
                self.log(f"{what}: {elapsed_s:.0f} s{self._reasons(status)}")

    def _pass_time(self, seconds: float, what: str) -> None:
        """Let ``seconds`` of autopilot time pass (receiving, streaming)."""
        until_ms = self.autopilot.autopilot_ms + seconds * 1000
        self._wait_for(lambda: self.autopilot.autopilot_ms >= until_ms, 10 * seconds + 5, what, progress=False)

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
        said = self.autopilot.last_refusal_text
        if said:
            parts.append(f"autopilot: {said!r}")
            parts += [hint for text, hint in KNOWN_QUIRKS.items() if text in said]
        return f" ({'; '.join(parts)})" if parts else ""

    def _keepalive(self, now: float) -> None:
        if now - self._last_timesync > 1.0:
            self._last_timesync = now
            self.autopilot.keepalive()

    def _stream_setpoint(self, always: bool = False) -> None:
        """The position held before the mission (:attr:`hold_target`, default the start) every 50 ms of
        autopilot time: PX4 in every phase (its offboard-loss rule), others when ``always``."""
        a = self.autopilot
        if ((always or self.profile.stream_setpoints) and a.autopilot_ms >= 0
                and a.autopilot_ms - self._last_stream_ms >= 50):
            self._last_stream_ms = a.autopilot_ms
            target = self.design.start_state if self.hold_target is None else self.hold_target
            a.send_position(a.autopilot_ms, target[:3], target[8])

    def _await_acks(self, what: str, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        a = self.autopilot  # (a resent command's late ACKs drain before the next command of its kind)
        while (a.pending or awaiting_echoes(a)) and time.monotonic() < deadline and not self._stop:
            try:
                self._receive(0.05)
            except CommandRefused as refused:
                raise self._with_reason(refused) from None
            self.autopilot.check_timeouts()
            self._stream_setpoint()
        if self.autopilot.pending:
            raise CompanionError(f"the autopilot did not acknowledge {what}")

    # --- phases ---------------------------------------------------------------------------
    def prepare(self) -> None:
        """Telemetry rates, readiness, flight mode, arming, take-off, the flight to the start."""
        a, profile = self.autopilot, self.profile
        a.heartbeat()
        for msg_id, interval_us in streams(self.options.clock != "lockstep", profile.truth_message):
            a.request_stream(msg_id, interval_us)
            self._await_acks("the telemetry rate")
        self._report_refused_streams(a.refused_streams)
        if self.recorder is not None:
            a.request_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)  # the log's truth frame (PX4 sends it once)
        if getattr(self, "mocap", None) is not None:
            self.wait_for_origin()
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
        self.log(f"{profile.mode}, armed and at the start; {self.next_job}")

    def _report_refused_streams(self, refused: list[str]) -> None:
        """A refused "on" in one line (the truth message: a real vehicle has no simulator truth); a refused "off"
        only with ``--verbose``: ArduCopter has no ODOMETRY to turn off, every flight, and nothing is lost."""
        name = mavlink.mavlink_map[self.profile.truth_message].msgname
        truth = [r for r in refused if r.startswith(f"{name} on ")]
        wanted = [r for r in refused if " on " in r and r not in truth]
        if truth:
            self.log(f"no simulator ground truth in the log: the autopilot refused {truth[0]}")
        if wanted:
            self.log(f"the autopilot refused telemetry the companion asked for: {', '.join(wanted)}")
        off = [r for r in refused if " off " in r]
        if off and self.options.verbose:
            self.log(f"the autopilot refused to turn off what it does not send: {', '.join(off)}")

    def wait_for_origin(self) -> None:
        """``--mocap``: the EKF's origin (GPS_GLOBAL_ORIGIN, asked for every 2 autopilot s), the frame of the poses
        the feed sends, before the EKF is asked to be ready."""
        a, mocap = self.autopilot, self.mocap
        asked = {"at": None}

        def origin_known() -> bool:
            if mocap.origin is None and (asked["at"] is None or a.autopilot_ms - asked["at"] >= 2000):
                asked["at"] = a.autopilot_ms
                a.request_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
            return mocap.origin is not None

        self._wait_for(origin_known, self.options.ready_timeout_s,
                       "waiting for the EKF origin (GPS_GLOBAL_ORIGIN), the mocap feed's frame")
        lat, lon, alt = mocap.origin
        self.log(f"mocap feed: VISION_POSITION_ESTIMATE from the simulator's truth, noise {mocap.cfg.noise_m:g} m, "
                 f"latency {mocap.cfg.latency_ms} ms, in the frame of the EKF origin {lat * 1e-7:.7f}, "
                 f"{lon * 1e-7:.7f}, {alt:.2f} m")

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

    def go_to_start(self, target=None, what: str = "flying to the mission start") -> None:
        """To the mission start (or the 12-state ``target``), settled; a vehicle already there (the simulated FC
        boots at the start) is not held back, one that flew there holds for :data:`SETTLE_HOLD_S` of autopilot
        time."""
        a = self.autopilot
        self.hold_target = target
        goal = (self.design.start_state if target is None else target)[:3]
        hold = {"since": None}

        def offset_m() -> float:
            return float(np.linalg.norm(a.mission_position - goal)) if a.position_ned is not None else np.inf

        def settled_now() -> bool:
            return offset_m() <= SETTLE_RADIUS_M and float(np.linalg.norm(a.velocity_ned)) <= SETTLE_SPEED_M_S

        if settled_now():
            return

        def settled() -> bool:
            self._stream_setpoint(always=True)
            if not settled_now():
                hold["since"] = None
                return False
            hold["since"] = a.autopilot_ms if hold["since"] is None else hold["since"]
            return a.autopilot_ms - hold["since"] >= SETTLE_HOLD_S * 1000

        self._wait_for(settled, MANEUVER_TIMEOUT_S, what,
                       lambda: f"{offset_m():.2f} m away" if np.isfinite(offset_m()) else "no position")

    def finish(self) -> None:
        """At the goal: land and wait for the disarm (``--land``), or leave the vehicle holding there."""
        if self.supervisor.done:
            self.land_or_hold()

    def land_or_hold(self) -> None:
        """``--land``: land and wait for the disarm; else PX4 switches to its hold mode, GUIDED holds by itself."""
        a = self.autopilot
        a.flight_mode = None  # landing changes the mode and disarms
        if self.hold_target is None:  # the waits below stream (PX4): the goal now, not the start
            self.hold_target = self.supervisor.setpoint.copy()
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
