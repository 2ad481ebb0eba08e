"""The FC's MAVLink side as one object: its links, per-link telemetry periods, counters, parameters, the core.

The message and command handlers (:mod:`.fc_messages`, :mod:`.fc_commands`) and the publisher
(:mod:`.fc_telemetry`) keep no state of their own; they get this object, so each can be called with a
stand-in link and no socket. The process shell (``sim/fc_process.py``) owns the clock and the loop.
"""

from __future__ import annotations

import sys
import time

from sr_mav.control.design import Design
from sr_mav.mavlink.fc_params import Param
from sr_mav.mavlink.link import MavLink
from sr_mav.mavlink.protocol import FC_COMPONENT_ID, FC_SYSTEM_ID, mavlink
from sr_mav.mavlink.rate_cap import ANSWER_BURST, ANSWER_REFILL_TICKS, RateCap
from sr_mav.mavlink.signing import LinkSigning, SigningGate
from sr_mav.mavlink.validate import Refused
from sr_mav.sr.fc_core import FlightControllerCore

#: Default telemetry periods in control ticks (10 ms); SET_MESSAGE_INTERVAL changes them, 0 = off.
DEFAULT_PERIODS = {
    "HEARTBEAT": 100, "SYS_STATUS": 100, "SYSTEM_TIME": 100, "ATTITUDE": 1, "LOCAL_POSITION_NED": 1,
    "ODOMETRY": 1, "GLOBAL_POSITION_INT": 10, "SIM_STATE": 4, "HIL_STATE_QUATERNION": 0,
    "HOME_POSITION": 0, "POSITION_TARGET_LOCAL_NED": 0, "NAMED_VALUE_INT": 10, "NAMED_VALUE_FLOAT": 10,
}
MESSAGE_IDS = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in DEFAULT_PERIODS}
MESSAGE_NAMES = {msg_id: name for name, msg_id in MESSAGE_IDS.items()}


def open_fc_link(url: str | None, name: str, signing: LinkSigning | None = None,
                 fd: int | None = None) -> MavLink | None:
    """The FC's end of one link (``gcs`` or ``companion``), or None for no URL / ``none``; with ``signing``
    (``accept_unsigned=True``: the :class:`SigningGate` judges) every frame out is signed. ``fd``: the bound
    socket ``sr-mav fly`` chose for it (so the companion knows which source address is its FC)."""
    if url in (None, "", "none"):
        return None
    return MavLink(url, FC_SYSTEM_ID, FC_COMPONENT_ID, name, signing, fd=fd)


class FlightControllerEndpoint:
    """What the FC's handlers read and change: the core, the links and their bookkeeping.

    :param core: the simulated autopilot
    :param design: the configuration's matrices and timing
    :param params: the parameter table (:func:`sr_mav.mavlink.fc_params.make_params`)
    :param gcs: the ground-station link, or None
    :param companion: the companion link, or None (a message on it also counts as the companion's sign of life)
    :param verbose: log every event, refused setpoint and unsupported command, not just the first few
    :param sr_commands: False: answer UNSUPPORTED to checkpoint/rollback, like a stock autopilot
    :param signed: the links are signed: state-changing messages need a good signature (:class:`SigningGate`)
    """

    def __init__(self, core: FlightControllerCore, design: Design, params: dict[str, Param],
                 gcs: MavLink | None, companion: MavLink | None, verbose: bool = False, sr_commands: bool = True,
                 signed: bool = False):
        self.core = core
        self.design = design
        self.params = params
        self.gcs = gcs
        self.companion = companion
        self.links: list[MavLink] = [link for link in (gcs, companion) if link is not None]
        self.verbose = verbose
        self.sr_commands = sr_commands
        self.periods = {link.name: dict(DEFAULT_PERIODS) for link in self.links}
        """Telemetry periods per link: SET_MESSAGE_INTERVAL changes the requesting link's, as ArduPilot does."""
        self.counters = {"bad_frames": 0, "foreign_target": 0, "refused_setpoints": 0, "unsupported_commands": 0,
                         "lockstep_fallbacks": 0, "policy_refused": 0, "stale_cycle_ids": 0,
                         "late_checkpoints": 0, "foreign_levels": 0, "answers_rate_limited": 0}
        self.refusals: dict[str, int] = {}
        """Fields refused by :mod:`.validate`, by reason class (so at most ``len(validate.REASONS)`` keys)."""
        self.text_cap = RateCap()
        """Caps the STATUSTEXTs of each kind (:mod:`.rate_cap`)."""
        self.answer_cap = RateCap(ANSWER_BURST, ANSWER_REFILL_TICKS)
        """Caps the frames sent in answer to read-only requests, per link (:meth:`may_answer`)."""
        self.signing: SigningGate | None = SigningGate(self.counters, self._refusal_notice) if signed else None
        """With a key: what :func:`sr_mav.mavlink.fc_messages.handle` asks before any handler runs."""
        self.msg_signed = False
        """The message being handled carries a good signature (set by ``fc_messages.handle``): an override."""
        self.ack_tick = -1
        """The last tick the companion answered with its setpoint (stamped with that tick's time): lockstep waits
        on it."""
        self.pending_level: tuple[int, float | None, bool] | None = None
        """(tick decided on, level, quiet) of the companion's last lockstep level, for the setpoint that follows
        (level None: one for another design); :mod:`.lockstep_grant`."""
        self.grant_level: float | None = None
        """The running grant ends at the first tick within this ``||x_hat - x_sp||_P^2`` (None: at its stamp)."""
        self.quiet_grant = False
        """The running grant sends the companion no estimate at the ticks it runs through."""
        self.flight_log = None
        """Set by :meth:`record_to`: gets ``record_tick()`` after each tick's estimate and ``event(ev)``."""
        self.events_seen = 0
        self.last_sr_mode: str | None = None
        self.last_heartbeat_tick = -10**9
        self.last_heartbeat_wall = 0.0
        self.boot_wall = time.monotonic()
        """TIMESYNC answers in nanoseconds since this moment."""

    def record_to(self, flight_log) -> None:
        """Log to ``flight_log`` (:class:`sr_mav.logs.fc_log.FlightControllerLog`, built by the process): every
        frame of every link through its recorder, and each tick's state and event through it."""
        self.flight_log = flight_log
        for link in self.links:
            link.recorder = flight_log.recorder

    # --- sending ------------------------------------------------------------------------------
    def broadcast(self, msg) -> None:
        for link in self.links:
            link.queue(msg)

    def flush(self) -> None:
        for link in self.links:
            link.flush()

    def may_answer(self, link: MavLink, frames: int) -> bool:
        """True if ``link`` may get ``frames`` answer frames to a read-only request now; else the request is
        counted (``answers_rate_limited``) and goes unanswered, as over a radio a ground station retries."""
        if self.answer_cap.allow(link.name, self.core.tick, frames):
            return True
        self.counters["answers_rate_limited"] += 1
        return False

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO, kind: str | None = None) -> None:
        """Broadcast ``text`` (cut at 50 characters) unless its kind is over the rate cap (then only counted).

        ``kind`` defaults to the text before its first colon; a text that starts with peer data (a
        parameter name) passes a fixed kind, so the number of kinds stays bounded."""
        kind = kind if kind is not None else text.split(":", 1)[0]
        if not self.text_cap.allow(kind, self.core.tick):
            return
        self.broadcast(mavlink.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace")))
        self.flush()
        dropped = self.text_cap.take_dropped(kind)
        self.log(text if not dropped else f"{text} ({dropped} more '{kind}' text(s) dropped by the rate cap)")

    def refuse(self, refusal: Refused, context: str) -> None:
        """Count a refused field by its reason class and tell the peers (``refused: CONTEXT FIELD VALUE: REASON``,
        rate-capped with the other ``refused`` texts)."""
        self.refusals[refusal.reason] = self.refusals.get(refusal.reason, 0) + 1
        self.statustext(f"refused: {context} {refusal.text}", mavlink.MAV_SEVERITY_WARNING, kind="refused")

    def _refusal_notice(self, text: str) -> None:
        self.statustext(text, mavlink.MAV_SEVERITY_WARNING, kind="signing")  # a fixed kind: the text holds a count

    def log(self, text: str) -> None:
        print(f"[fc {self.core.tick * self.design.ticks.dt_control_s:8.2f} s] {text}", file=sys.stderr, flush=True)
