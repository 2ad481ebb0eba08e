"""``sr-mav companion``: the SR supervisor and governor on a companion computer, over MAVLink.

A thin shell around :class:`sr_mav.sr.supervisor.Supervisor` and its link to the autopilot
(:mod:`sr_mav.mavlink.companion_link`, whose messages :mod:`sr_mav.mavlink.companion_handlers` handles):
connect, wait for the autopilot's heartbeat, then (:mod:`companion.phases`) wait until it is ready, switch to
GUIDED (ArduCopter) or OFFBOARD (PX4), arm, take off and fly to the start, then run the SR cycle on the
autopilot's clock (``time_boot_ms`` of its telemetry). Every command's ACK is checked; an autopilot that answers
UNSUPPORTED to checkpoint/rollback gets governor-only operation. Here: the socket waits (which also write the
flight log), the mission loop, signals, the summary file.
"""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import time
from collections.abc import Callable

from companion.options import CompanionOptions
from companion.phases import AutopilotPhases
from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.control.design_file import UnvalidatedDesign, load_design
from sr_mav.errors import SRMavError
from sr_mav.mavlink.autopilot_profiles import PROFILES
from sr_mav.mavlink.companion_handlers import (
    CONNECT_HANDLERS,
    FLIGHT_HANDLERS,
    MESSAGE_HANDLERS,
    STATE_HANDLERS,
    dispatch,
)
from sr_mav.mavlink.companion_link import CompanionError, CompanionLink
from sr_mav.mavlink.faults import make_faults
from sr_mav.mavlink.link import MavLink, freeze_startup_objects
from sr_mav.mavlink.protocol import (
    COMPANION_COMPONENT_ID,
    COMPANION_SYSTEM_ID,
    LOCKSTEP_GRANT_MAX_TICKS,
    LOCKSTEP_SPIN_S,
    PAIR_TOLERANCE_MS,
)
from sr_mav.mavlink.signing import LinkSigning, refused_frames
from sr_mav.progress_file import Progress
from sr_mav.sr.governors import Governor
from sr_mav.sr.supervisor import Supervisor
from sr_mav.vehicle.frames import paper_to_ned

#: Log writing per idle call between socket polls (seconds): a datagram that comes meanwhile waits at most
#: this long (plus one record). Measured on the baseline flight (5 interleaved runs each): with 50 us slices
#: the writer still had about 24,000 records to write when the mission ended (0.2 s after it); with 1 ms,
#: 400-7,000 (0.02-0.06 s), for an SR loop about 0.03 s longer: the whole command 0.1 s shorter.
IDLE_SLICE_S = 1e-3


class CompanionProcess(AutopilotPhases):
    """Connects to an autopilot, takes off, and flies the SR mission.

    :param config: the configuration (its design gives P, the timing and the mission)
    :param governor: the setpoint governor
    :param options: how to connect and fly
    """

    def __init__(self, config: SRMavConfig, governor: Governor, options: CompanionOptions):
        o = self.options = options
        if o.profile not in PROFILES:
            raise SRMavError(f"unknown profile {o.profile!r} (choose from: {', '.join(PROFILES)})")
        self.design = self._design(config, governor)
        self.supervisor = Supervisor(self.design, governor)
        self.link = MavLink(o.url, COMPANION_SYSTEM_ID, COMPANION_COMPONENT_ID, "fc",
                            LinkSigning(o.key) if o.key is not None else None, fd=o.connect_fd,
                            peer=o.autopilot_address)
        self.progress = Progress(o.progress_out)
        self.link.faults = make_faults(o.link_loss, o.link_delay, o.link_seed, "fc")  # --link-loss / --link-delay
        self.profile = PROFILES[o.profile]
        self.next_job = f"flying {governor.name}"
        self.connect_timeout_s = o.connect_timeout_s
        self.link_timeout_s = o.link_timeout_s
        # in lockstep the autopilot waits for our answers: poll the socket instead of sleeping, for as long as
        # a quiet grant of 50 ticks lasts at 25 x real time (a wake-up from select costs milliseconds on
        # small virtual machines)
        self.spin_s = LOCKSTEP_SPIN_S if o.clock == "lockstep" else 0.0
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
        self.mocap = None
        if o.mocap is not None:
            from sr_mav.mavlink.mocap import MocapConfig, MocapFeed

            if o.profile != "px4":
                raise SRMavError("--mocap feeds PX4 SIH its own truth (HIL_STATE_QUATERNION): it needs --profile px4")

            self.mocap = MocapFeed(MocapConfig(noise_m=o.mocap[0], latency_ms=o.mocap[1], seed=o.link_seed))
        dt_s = self.design.ticks.dt_control_s
        self.autopilot = CompanionLink(self.link, self.supervisor, int(round(dt_s * 1000)),
                                       int(round(config.mission.max_time_s / dt_s)), self.log, o.verbose,
                                       self.recorder, hold_unacked=o.clock != "lockstep",
                                       origin_ned=paper_to_ned(o.origin),
                                       pair_tolerance_ms=0 if o.clock == "lockstep" else PAIR_TOLERANCE_MS,
                                       grant_ticks=_grant_ticks() if o.clock == "lockstep" else 0,
                                       grant_mode=_grant_mode(own_log=self.recorder is not None))
        self.autopilot.mocap = self.mocap

    def _design(self, config: SRMavConfig, governor: Governor):
        """The reference design, or ``--design``'s, refused in one line unless validated for the governor."""
        o = self.options
        if not o.design_path:
            return build_design(config)
        try:
            return load_design(o.design_path, config, None if o.allow_unvalidated else governor.name)
        except UnvalidatedDesign as exc:
            raise UnvalidatedDesign(f"{exc}; --allow-unvalidated flies it anyway") from None

    def _idle_work(self) -> bool:
        """A slice of log writing while nothing has arrived (:data:`IDLE_SLICE_S`); False when there is none."""
        if self.sink is not None and self.sink.work(IDLE_SLICE_S):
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
        if self.mocap is not None:  # the poses whose latency has passed on the autopilot's clock
            for pose in self.mocap.due(self.autopilot.autopilot_ms):
                self.link.send(pose)
        self.progress.tick(self.autopilot.autopilot_ms)
        return msgs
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
    def fly(self) -> None:
        """The SR loop: one supervisor update per autopilot tick, commands then the setpoint stream."""
        autopilot = self.autopilot
        last_rx = time.monotonic()
        self.fly_perf_s = [time.perf_counter(), None]  # the SR loop's wall span (perf_counter: one clock for all)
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
        self.fly_perf_s[1] = time.perf_counter()

    def run(self) -> dict:
        signal.signal(signal.SIGTERM, lambda *_: self.stop())
        try:
            freeze_startup_objects()
            self.wait_for_autopilot()
            self.prepare()
            self.fly()
            self.autopilot.report_mission()
            if self.supervisor.done:
                self.log(f"goal reached after {self.supervisor.machine.cycle} cycles ({self._sr_mode()})")
            self.finish()
        finally:
            self.addresses = {"local": self.link.local_address(), "peer": self.link.peer}
            self.link.close()
            if self.recorder is not None:
                self.recorder.close()
        summary = self.autopilot.summary()
        summary["fly_perf_s"] = getattr(self, "fly_perf_s", None)
        summary |= self.identity()
        faults = self.link.faults
        summary["link_faults"] = faults.counters() if faults is not None else {"sent": 0, "dropped": 0, "delayed": 0}
        if self.link.signed:
            summary["signature_refused"] = refused_frames(self.link.conn)
        return summary

    def stop(self) -> None:
        self._stop = True

    def identity(self) -> dict:
        """Which flight and which autopilot this was: ``sr-mav fly``'s nonce and the link's own and peer address
        (the launcher refuses a summary of another flight's, or of another FC's)."""
        addresses = getattr(self, "addresses", None) or {"local": self.link.local_address(), "peer": self.link.peer}
        return {"flight_id": self.options.flight_id, "link": addresses}

    def _sr_mode(self) -> str:
        """Which SR flew: full (the autopilot took checkpoints and rollbacks; which applet, if one said so) or
        governor-only (the autopilot answered them UNSUPPORTED)."""
        if not self.supervisor.sr_commands:
            return "governor-only SR"
        version = self.autopilot.applet_version
        return "full SR" if version is None else f"full SR, onboard by the sr_fc applet {version}"


def _grant_ticks() -> int:
    """Lockstep grants of up to 50 ticks; ``SR_MAV_LOCKSTEP_GRANT_TICKS=0`` answers every tick, the handshake
    of a third-party companion (bench/bench_lockstep_grants.py measures both in one run)."""
    text = os.environ.get("SR_MAV_LOCKSTEP_GRANT_TICKS", "")
    if not text:
        return LOCKSTEP_GRANT_MAX_TICKS
    if not text.isdigit() or int(text) > LOCKSTEP_GRANT_MAX_TICKS:
        raise CompanionError(f"SR_MAV_LOCKSTEP_GRANT_TICKS must be 0-{LOCKSTEP_GRANT_MAX_TICKS}, got {text!r}")
    return int(text)


GRANT_MODES = ("quiet", "level", "plain")
"""``SR_MAV_LOCKSTEP_GRANTS``: quiet level grants (the default), loud level grants, or plain grants that end
only at their stamp (docs/protocol.md, Clocks, items 4-5; bench/bench_lockstep_grants.py flies each)."""


def _grant_mode(own_log: bool) -> str:
    """Our own flight log keeps every tick's estimate, which its report reads: its grants are never quiet."""
    mode = os.environ.get("SR_MAV_LOCKSTEP_GRANTS", "") or GRANT_MODES[0]
    if mode not in GRANT_MODES:
        raise CompanionError(f"SR_MAV_LOCKSTEP_GRANTS must be one of {', '.join(GRANT_MODES)}, got {mode!r}")
    return "level" if own_log and mode == "quiet" else mode


def _write_summary(summary: dict, path: str | None) -> None:
    """Atomically (a reader polling for the file never sees half of it)."""
    if path:
        tmp = f"{path}.tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(summary, fh)
        os.replace(tmp, path)


def run_companion(config: SRMavConfig, governor: Governor, options: CompanionOptions, summary_out: str | None = None,
                  as_json: bool = False, show: Callable[[dict], None] | None = None) -> int:
    """Entry point of ``sr-mav companion``. With a log feed, the FC's log is finished after the summary
    is out: the launcher then stops the FC, whose last records close the feed. The summary is printed as JSON
    (``as_json``) or handed to ``show`` (the command line's text)."""
    process = CompanionProcess(config, governor, options)
    try:
        summary = process.run()
    except CompanionError as exc:
        summary = process.autopilot.summary() | process.identity()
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
    elif show is not None:
        show(summary)
    return 0 if summary["reached_goal"] else 1
