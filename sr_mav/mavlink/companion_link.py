"""The companion's end of the autopilot link: what it sends, and the state its message handlers keep.

Commands wait in :attr:`CompanionLink.pending` until their COMMAND_ACK (:mod:`sr_mav.mavlink.companion_handlers`)
and are sent again when it is late; the SR decisions go out as checkpoint/rollback commands queued ahead of
the tick's setpoint. No socket and no loop here: the link is anything with ``send``/``queue``/``flush`` (a
:class:`~sr_mav.mavlink.link.MavLink` in ``companion/process.py``, an in-memory list in a test).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sr_mav.errors import SRMavError
from sr_mav.mavlink.autopilot_profiles import AutopilotProfile
from sr_mav.mavlink.clock_guard import ClockGuard
from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    CP_ALPHA_NAME,
    SR_PROTOCOL_TAG,
    SR_PROTOCOL_VERSION,
    TYPE_MASK_POSITION_YAW,
    mavlink,
)
from sr_mav.sr.state_machine import SRMode
from sr_mav.sr.supervisor import SRCommand, Supervisor

COMMAND_NAMES = {CMD_SR_CHECKPOINT: "checkpoint", CMD_SR_ROLLBACK: "rollback",
                 mavlink.MAV_CMD_DO_SET_MODE: "set mode", mavlink.MAV_CMD_COMPONENT_ARM_DISARM: "arm",
                 mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: "set message interval",
                 mavlink.MAV_CMD_NAV_TAKEOFF: "take-off", mavlink.MAV_CMD_NAV_LAND: "land"}
"""How the companion's messages to the user name its commands."""

#: A command is sent again after this many autopilot ticks or seconds without its ACK ...
RETRY_AFTER_TICKS = 10
RETRY_AFTER_S = 0.5
#: SR commands sooner (a checkpoint late by a retry is taken late): after this many ticks, until acknowledged
SR_RETRY_AFTER_TICKS = 3
#: ... the others at most this many times (``confirmation`` counts the resends, as COMMAND_LONG wants), but
#: those the flight needs: their refusal ends the companion, and they go again until acknowledged (the
#: process's wait bounds it; giving up on a lost arm flew on unarmed: 30 % loss, 7 % of flights).
MAX_RESENDS = 3
REQUIRED_COMMANDS = (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_NAV_TAKEOFF,
                     mavlink.MAV_CMD_NAV_LAND)


class CompanionError(SRMavError):
    """The autopilot refused or vanished: one line for the user, exit code 2."""


class CommandRefused(CompanionError):
    """A command the flight cannot go on without was refused; the autopilot's reason may follow in a STATUSTEXT."""

    def __init__(self, name: str, result: str, said: str = ""):
        self.name, self.result = name, result
        super().__init__(f"{name} refused by the autopilot ({result}{said})")


@dataclass
class PendingCommand:
    """A COMMAND_LONG sent and not acknowledged yet."""

    command: int
    params: list
    sent_tick: int
    sent_wall: float
    confirmation: int = 0


class CompanionLink:
    """The supervisor's side of the MAVLink conversation with one autopilot.

    :param link: where messages go (``send`` now, ``queue`` for the next ``flush``)
    :param supervisor: the SR supervisor and governor the estimates feed
    :param dt_ms: the autopilot's tick (ms): ``time_boot_ms // dt_ms`` is the FC tick
    :param max_ticks: the mission's time limit in FC ticks after its start
    :param log: prints one line for the user
    :param verbose: also print the autopilot's STATUSTEXT
    :param recorder: the companion's flight log (each SR command goes to ``/companion/sr_commands``), or None
    :param origin_ned: where the mission's (0, 0, 0) is in the autopilot's local NED frame (``--origin``): the
        supervisor works in mission coordinates, the wire in the autopilot's
    :param pair_tolerance_ms: an ATTITUDE completes the estimate with a LOCAL_POSITION_NED up to this much older
        (a real autopilot stamps the two apart: ArduCopter SITL 10 ms); 0: the same ``time_boot_ms`` only (the
        simulated FC's lockstep, where both belong to one tick)
    """

    def __init__(self, link, supervisor: Supervisor, dt_ms: int, max_ticks: int, log: Callable[[str], None],
                 verbose: bool = False, recorder=None, hold_unacked: bool = False,
                 origin_ned: np.ndarray | None = None, pair_tolerance_ms: int = 0, grant_ticks: int = 0,
                 grant_mode: str = "quiet"):
        self.link = link
        self.supervisor = supervisor
        self.dt_ms = dt_ms
        self.max_ticks = max_ticks
        self.log = log
        self.verbose = verbose
        self.recorder = recorder
        self.target = (1, 1)
        """The autopilot's (system, component), from its first HEARTBEAT."""
        self.autopilot_found = False
        self.pending: dict[int, PendingCommand] = {}
        self.echoes: dict[int, tuple[int, float]] = {}  # resent and acknowledged: (copies' ACKs due, until)
        self.acks = 0
        self.ack_failures = 0
        self.ack_retries = 0
        self.latency_ms: list[float] = []
        self.rtt_ms: list[float] = []
        self.lpos = None  # the last LOCAL_POSITION_NED, waiting for the ATTITUDE of its ``time_boot_ms``
        self.last_t_ms = -1  # ``time_boot_ms`` of the last estimate the supervisor got
        self.estimate_clock = ClockGuard("estimates", log)  # guards last_t_ms, autopilot_clock autopilot_ms
        self.autopilot_clock = ClockGuard("all messages", log)
        self.fc_tick = 0
        self.received_at = 0.0
        """When the messages being handled arrived (``time.monotonic``): where the reaction latency starts."""
        self.time_limit_reached = False
        self.refusals: dict[str, int] = {}
        """Messages refused by :mod:`.validate`, by reason class."""
        self.foreign_source = 0  # ACKs, estimates and answers from another sender than the autopilot, ignored
        self.timesync_sent: int | None = None  # ``ts1`` of our last TIMESYNC request until its answer
        self.grant_ticks = grant_ticks  # lockstep grants of up to this many ticks (0: answer each; protocol.md)
        self.granted_through = self.answer_ms = -1  # what our last answer acked, and its stamp (for a repeat)
        self.answer_level: float | None = None  # the SC exit hint our last grant ends near (lockstep_grant)
        self.grant_levels = grant_mode in ("level", "quiet")  # SC after T_est granted until near the exit
        self.quiet_grants = grant_mode == "quiet" and grant_ticks > 0  # we get only the ticks the FC waits at
        self.hold_unacked = hold_unacked
        """Real time: the setpoint stream never moves past a checkpoint the autopilot has not acknowledged (in
        lockstep the FC steps only after the datagram that carried the checkpoint, so it always has it)."""
        self.held_setpoint = supervisor.setpoint
        """The setpoint last streamed without a checkpoint waiting for its ACK."""
        self.checkpoint_queued = False
        self.lost_cycles = 0
        """Cycles whose checkpoint the autopilot never took (lost on the way, or refused as too late)."""
        self.checkpoint_acks_lost = 0
        """Cycles whose checkpoint the autopilot took though no ACK of it came back (the rollback's ACK said so)."""
        self.in_doubt: int | None = None
        """The cycle whose rollback went out while its checkpoint was still unacknowledged: did the autopilot
        take it? The rollback's ACK answers (``result_param2``, the last checkpointed cycle)."""
        self.refused_cycle: int | None = None
        """The cycle whose checkpoint the autopilot refused: it has nothing to roll back."""
        self.answer_repeats = 0
        """Ticks answered again because the autopilot re-sent them (our answer, or its ACK, was lost)."""
        self.origin_ned = np.zeros(3) if origin_ned is None else np.asarray(origin_ned, dtype=np.float64)
        self.pair_tolerance_ms = pair_tolerance_ms
        # --- what the autopilot said about itself (checked before use: docs/autopilots.md) ---
        self.autopilot_ms = -1
        """The autopilot's clock: the latest ``time_boot_ms`` of its ATTITUDE or LOCAL_POSITION_NED."""
        self.armed: bool | None = None
        self.custom_mode: int | None = None
        """From its HEARTBEAT (None until the first one)."""
        self.prearm_ok: bool | None = None
        """SYS_STATUS' pre-arm check health bit (None: no SYS_STATUS yet)."""
        self.position_ned: np.ndarray | None = None
        self.velocity_ned: np.ndarray | None = None
        """The latest LOCAL_POSITION_NED in the autopilot's frame, in every phase."""
        self.last_statustext = ""
        self.last_refusal_text = ""
        """The autopilot's last pre-arm / arming / mode complaint: the reason a timeout names."""
        self.flight_mode: AutopilotProfile | None = None
        """Set once the vehicle flies in the profile's mode: leaving it, or disarming, ends the companion."""
        self.refused_streams: list[str] = []  # SET_MESSAGE_INTERVAL requests refused, as "NAME off (DENIED)"
        self.retry_refused: set[int] = set()
        """Commands whose refusal is kept in :attr:`refused_commands` for the process to try again (not the end)."""
        self.refused_commands: dict[int, str] = {}
        self.mocap = None
        """A :class:`~sr_mav.mavlink.mocap.MocapFeed` (``--mocap``): the truth it is fed goes back as a vision
        position; None: no feed."""
        self.applet_version: str | None = None
        """The version (``major.minor.patch``) an autopilot running sr-mav's onboard SR applet sends as ``SR_APPLET``
        (None: none heard)."""

    def new_mission(self, supervisor: Supervisor) -> None:
        """Another mission on the same link (``sr-mav identify``'s validation flights): a fresh supervisor and the
        mission's own state; what the autopilot said about itself, and the link's counters, stay. A stock autopilot
        found governor-only stays so (its first checkpoint is not asked again)."""
        supervisor.sr_commands = supervisor.sr_commands and self.supervisor.sr_commands
        self.supervisor = supervisor
        self.held_setpoint = supervisor.setpoint
        self.time_limit_reached = self.checkpoint_queued = False
        self.in_doubt = self.refused_cycle = self.answer_level = None
        self.granted_through = self.answer_ms = -1

    # --- commands -----------------------------------------------------------------------------
    def command(self, command: int, params: list[float], queue: bool = False) -> None:
        """Send a COMMAND_LONG (or queue it for the next datagram) and remember it until its ACK."""
        params = [float(v) for v in params] + [0.0] * (7 - len(params))
        if command not in (CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK):
            self.last_refusal_text = ""  # the autopilot's complaint about this command comes after it
        self.pending[command] = p = PendingCommand(command, params, self.fc_tick, time.monotonic())
        msg = mavlink.MAVLink_command_long_message(*self.target, p.command, p.confirmation, *p.params)
        if queue:
            self.link.queue(msg)
        else:
            self.link.send(msg)

    def _resend(self, p: PendingCommand) -> None:
        self.link.send(mavlink.MAVLink_command_long_message(*self.target, p.command, p.confirmation, *p.params))

    def check_timeouts(self) -> None:
        """Send again what waited too long for its ACK; give up (one ACK failure) after the last resend. SR
        commands and :data:`REQUIRED_COMMANDS` are never given up: they are retried until acknowledged (SR:
        or superseded)."""
        now = time.monotonic()
        for cmd, p in list(self.pending.items()):
            sr = cmd in (CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK)
            after = SR_RETRY_AFTER_TICKS if sr else RETRY_AFTER_TICKS
            if self.fc_tick - p.sent_tick < after and now - p.sent_wall < RETRY_AFTER_S:
                continue
            if sr:
                p.confirmation = min(p.confirmation + 1, 255)
                p.sent_tick, p.sent_wall = self.fc_tick, now
                self.ack_retries += 1
                self._resend(p)
                continue
            if p.confirmation >= MAX_RESENDS and cmd not in REQUIRED_COMMANDS:
                self.pending.pop(cmd)
                self.ack_failures += 1
                self.log(f"no ACK for {COMMAND_NAMES.get(cmd, cmd)} after {MAX_RESENDS + 1} tries")
                continue
            p.confirmation = min(p.confirmation + 1, 255)
            p.sent_tick, p.sent_wall = self.fc_tick, now
            self.ack_retries += 1
            self._resend(p)

    def request_stream(self, msg_id: int, interval_us: int) -> None:
        """One of :data:`STREAMS`: 0 asks for the message every autopilot tick."""
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                     [msg_id, self.dt_ms * 1000 if interval_us == 0 else interval_us])

    def request_message(self, msg_id: int) -> None:
        """MAV_CMD_REQUEST_MESSAGE, not waited for (GPS_GLOBAL_ORIGIN, which PX4 sends once at boot, for the log's
        truth frame); an autopilot that has none answers, and nothing else happens."""
        self.link.send(mavlink.MAVLink_command_long_message(*self.target, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                            msg_id, 0, 0, 0, 0, 0, 0))

    def set_mode(self, profile: AutopilotProfile) -> None:
        self.command(mavlink.MAV_CMD_DO_SET_MODE, list(profile.set_mode_params))

    def arm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1])

    def takeoff(self, altitude_m: float) -> None:
        """ArduCopter's MAV_CMD_NAV_TAKEOFF: param7 is the altitude above home (m)."""
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, 0, 0, 0, altitude_m])

    def land(self) -> None:
        self.command(mavlink.MAV_CMD_NAV_LAND, [0, 0, 0, 0, 0, 0, 0])

    @property
    def mission_position(self) -> np.ndarray | None:
        """The latest position in mission coordinates (the origin taken off)."""
        return None if self.position_ned is None else self.position_ned - self.origin_ned

    # --- streams ------------------------------------------------------------------------------
    def send_setpoint(self, t_ms: int) -> None:
        """The setpoint stream; in lockstep its ``time_boot_ms`` tells the FC which tick we consumed.
        Queued SR commands go out in the same datagram, before it."""
        sp = self.supervisor.setpoint
        if self.applet_version is not None and self.supervisor.mode is SRMode.MC and not self.checkpoint_queued:
            self.link.flush()  # the applet holds the checkpointed target through MC (and an attack its own): a
            return             # stream would overwrite an injected spoof, which a compromised FC would not obey
        if self.checkpoint_queued:
            self.checkpoint_queued = False
            if self.hold_unacked:  # the checkpoint carries the setpoint: the stream waits for its ACK, so a
                self.link.flush()  # refused checkpoint moves nothing (before the first one, the FC would
                return             # follow a plain setpoint)
        elif CMD_SR_CHECKPOINT not in self.pending and self.in_doubt is None:
            self.held_setpoint = sp
        elif self.hold_unacked:
            self.link.flush()  # the FC may or may not have the new setpoint: neither undo it nor pass it
            return
        self.send_position(t_ms, sp[:3], sp[8])

    def send_position(self, t_ms: int, position: np.ndarray, yaw: float = 0.0) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED for a position in mission coordinates (NED, the origin added)."""
        o = self.origin_ned
        self.link.send(mavlink.MAVLink_set_position_target_local_ned_message(
            t_ms, *self.target, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_YAW, position[0] + o[0],
            position[1] + o[1], position[2] + o[2], 0, 0, 0, 0, 0, 0, yaw, 0))

    def heartbeat(self) -> None:
        self.link.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                         mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                         mavlink.MAV_STATE_ACTIVE, 3))

    def keepalive(self) -> None:
        """TIMESYNC (its answer measures the round trip) and HEARTBEAT: the loop sends them once a second."""
        self.timesync_sent = time.monotonic_ns()
        self.link.send(mavlink.MAVLink_timesync_message(0, self.timesync_sent))
        self.heartbeat()

    # --- SR -----------------------------------------------------------------------------------
    def _record(self, kind: str, cycle: int, setpoint, alpha: float | None) -> None:
        if self.recorder is not None:
            self.recorder.json("/companion/sr_commands", "sr_mav.SRCommand",
                               {"fc_tick": self.fc_tick, "kind": kind, "cycle": cycle,
                                "setpoint": [float(v) for v in setpoint[:3]] if setpoint is not None else None,
                                "alpha": alpha})

    def record_step(self) -> None:
        """Governor-only: the step just taken, as ``kind: step`` (no command carries it)."""
        sup = self.supervisor
        self._record("step", sup.machine.cycle, sup.setpoint, float(sup.alphas[-1]))

    def send_sr(self, cmd: SRCommand) -> None:
        """Checkpoint (with the cycle's setpoint) or rollback, queued ahead of this tick's setpoint."""
        self._record(cmd.kind, cmd.cycle, cmd.setpoint, cmd.alpha)
        if cmd.kind == "checkpoint":
            sp = cmd.setpoint
            self.command(CMD_SR_CHECKPOINT,
                         [SR_PROTOCOL_TAG, cmd.cycle, cmd.tick, sp[8], sp[0], sp[1], sp[2]], queue=True)
            # the cycle's alpha, on the wire so the autopilot's log holds every decision
            self.link.queue(mavlink.MAVLink_named_value_float_message(self.last_t_ms, CP_ALPHA_NAME, cmd.alpha))
            self.checkpoint_queued = True
        else:
            if self.refused_cycle == cmd.cycle:
                return  # the autopilot refused this cycle's checkpoint: no MC window to end
            unacked = self.pending.get(CMD_SR_CHECKPOINT)
            if unacked is not None and unacked.params[1] == float(cmd.cycle):  # the cycle is over: stop its CP
                self.pending.pop(CMD_SR_CHECKPOINT)
                self.in_doubt = cmd.cycle
            self.command(CMD_SR_ROLLBACK, [SR_PROTOCOL_TAG, cmd.cycle, SR_PROTOCOL_VERSION], queue=True)

    def checkpoint_outcome(self, cycle: int, taken: bool) -> None:
        """The autopilot told whether it took ``cycle``'s checkpoint; if it did not, the setpoint goes back to the
        one it holds, so the next cycle steps from there (no setpoint ever moves without a checkpoint)."""
        if cycle == self.in_doubt:
            self.in_doubt = None
            if taken:
                self.checkpoint_acks_lost += 1
                return
        if not taken:
            self.lost_cycles += 1
            self.supervisor.setpoint = self.held_setpoint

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
        t_ms = self.last_t_ms
        self.link.queue(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO,
                                                           f"governor: {sup.governor.name}".encode()))
        end = sup.finish_tick if sup.finish_tick is not None else sup.last_tick
        for name, value in (("SR_START", sup.start_tick), ("SR_END", end), ("SR_DONE", int(sup.done)),
                            ("SR_CYCLES", s["cycles"]), ("SR_SHIELD", s["shield_interventions"])):
            self.link.queue(mavlink.MAVLink_named_value_int_message(t_ms, name.encode(), int(value)))
        self.link.queue(mavlink.MAVLink_named_value_float_message(t_ms, b"SR_ALPHA", s["alpha_mean"]))
        self.link.flush()

    def summary(self) -> dict:
        """The companion's mission summary: the supervisor's, the link's counters, the reaction latency."""
        lat = np.array(self.latency_ms) if self.latency_ms else np.zeros(1)
        rtt = np.array(self.rtt_ms) if self.rtt_ms else np.zeros(1)
        return {
            **self.supervisor.summary(),
            "acks": self.acks, "ack_failures": self.ack_failures, "ack_retries": self.ack_retries,
            "answer_repeats": self.answer_repeats, "lost_cycles": self.lost_cycles,
            "clock_resyncs": self.estimate_clock.resyncs,
            "checkpoint_acks_lost": self.checkpoint_acks_lost,
            "bad_frames": self.link.bad_frames,
            "reaction_latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                    "max": float(lat.max()), "n": len(self.latency_ms)},
            "timesync_rtt_ms": {"p50": float(np.percentile(rtt, 50)), "n": len(self.rtt_ms)},
            # only once non-zero: a clean flight's summary is unchanged
            "refused": dict(sorted(self.refusals.items())),
            "foreign_source": self.foreign_source,
            "foreign_address": getattr(self.link, "foreign_datagrams", 0),
            "sr_applet": self.applet_version,
        }
