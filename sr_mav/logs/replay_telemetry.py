"""The FC's ground-station telemetry rebuilt from a flight log's per-tick rows, for ``sr-mav replay``.

A flight log without a GCS link still holds every tick's state: ``/fc/estimate``, ``/sim/truth`` and
``/sr/pnorm`` (:mod:`sr_mav.logs.fc_log`). :class:`TelemetryRebuilder` turns each tick's three rows back into
the streams the FC's GCS link sends at its default periods (:data:`.fc_endpoint.DEFAULT_PERIODS`: the
estimate as LOCAL_POSITION_NED and ATTITUDE every tick, ...), with the FC's own builders
(:data:`.fc_telemetry.TELEMETRY`), in the order :func:`.fc_telemetry.publish` sends them. What the FC sent
to every link alike (HEARTBEAT, STATUSTEXT, the SR_EVENT NAMED_VALUE_INTs) is taken from a recorded link and
packed again. Every frame gets the FC's system and component ids and one running sequence number, as on a
live link.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from types import SimpleNamespace

import numpy as np
from mcap.records import Message

from sr_mav.errors import UsageError
from sr_mav.logs.hostile_log import LogRejected, check_event, check_record, load_record
from sr_mav.logs.recorder import STATE_FIELDS, FlightRecorder
from sr_mav.mavlink.protocol import FC_COMPONENT_ID, FC_SYSTEM_ID, SR_EVENT_NAME, SR_MODE_CODES, mavlink

ROW_TOPICS = ("/fc/estimate", "/sim/truth", "/sr/pnorm")
"""The per-tick rows a rebuild needs (one each per tick, in this order in the file)."""
EVENTS_TOPIC = "/sr/events"
STANDARD_GRAVITY_M_S2 = 9.81
"""SIM_STATE's z acceleration for a log whose airframe is not a bundled one (its file is not read)."""

_FIRST = ("LOCAL_POSITION_NED", "ATTITUDE")  # the estimate first, as publish() sends it
_BROADCAST_IDS = {mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_STATUSTEXT,
                  mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT}
_PNORM_FIELDS = ("t_s", "pnorm", "sp_x", "sp_y", "sp_z")
_ROLLBACK_EVENTS = ("rollback", "protected_timer")  # each begins a rollback (FlightSoftware.rollbacks)


def rebuild_periods() -> dict[str, int]:
    """Message name -> period in ticks of the streams a rebuild sends every tick's schedule for."""
    # imported here: the FC's endpoint and builders take a second to import, which only a rebuild needs
    from sr_mav.mavlink.fc_endpoint import DEFAULT_PERIODS

    rest = {name: period for name, period in DEFAULT_PERIODS.items()
            if period > 0 and name not in (*_FIRST, "HEARTBEAT")}
    return {name: DEFAULT_PERIODS[name] for name in _FIRST} | rest


def gravity_of(config: dict) -> float:
    """The gravity of the log's airframe, if it names a bundled one (a path in a log is not followed)."""
    from sr_mav.vehicle.airframe import bundled_airframes, load_airframe

    name = config.get("airframe") if isinstance(config, dict) else None
    if isinstance(name, str) and name in bundled_airframes():
        return load_airframe(name).gravity_m_s2
    return STANDARD_GRAVITY_M_S2


def _msg_id(raw: bytes) -> int | None:
    """The message id of one whole MAVLink 2 (or 1) frame, from its header; None if it is neither."""
    if len(raw) >= 10 and raw[0] == 0xFD:
        return raw[7] | raw[8] << 8 | raw[9] << 16
    if len(raw) >= 6 and raw[0] == 0xFE:
        return raw[5]
    return None


class TelemetryRebuilder:
    """Frames ``(log_time_ns, bytes)`` of the GCS link the flight would have had, from its log's messages.

    :param dt_s: the control tick (``run.dt_control_s``)
    :param gravity_m_s2: for SIM_STATE's acceleration
    :param broadcast_topic: a recorded ``/mavlink/<link>/tx`` whose HEARTBEAT, STATUSTEXT and SR_EVENT frames
        (sent to every link alike) are passed on, or None
    """

    def __init__(self, dt_s: float, gravity_m_s2: float, broadcast_topic: str | None):
        self.dt_s = dt_s
        self.broadcast_topic = broadcast_topic
        self.mav = mavlink.MAVLink(None, srcSystem=FC_SYSTEM_ID, srcComponent=FC_COMPONENT_ID)
        self.core = SimpleNamespace(time_boot_ms=0, estimate=np.zeros(12), truth=np.zeros(12), mode=0, armed=False,
                                    legit_setpoint=np.zeros(12), sr_mode="SC", monitor=SimpleNamespace(last=0.0),
                                    fsw=SimpleNamespace(rollbacks=0))
        # what the builders read of the FC's endpoint: its core, the airframe, and no links (no bad frames)
        self.ep = SimpleNamespace(core=self.core, design=SimpleNamespace(airframe=SimpleNamespace(
            gravity_m_s2=gravity_m_s2)), links=())
        from sr_mav.mavlink.fc_telemetry import TELEMETRY

        self.builders = TELEMETRY
        self.streams = tuple((name, period) for name, period in rebuild_periods().items() if name not in _FIRST)
        self.decode = FlightRecorder.decoder()
        self.ticks = 0
        self._rows: dict[str, tuple[int, dict]] = {}
        self._last_mode: str | None = None

    @property
    def topics(self) -> tuple[str, ...]:
        """Every topic :meth:`frames` reads."""
        return (*ROW_TOPICS, EVENTS_TOPIC) + ((self.broadcast_topic,) if self.broadcast_topic else ())

    def frames(self, messages: Iterable[tuple[str, Message]]) -> Iterator[tuple[int, bytes]]:
        """The rebuilt frames, in log time; a tick is sent when its ``/sr/pnorm`` row (its last) arrives."""
        for topic, msg in messages:
            if topic == "/sr/pnorm":
                yield from self._tick(msg)
            elif topic in ROW_TOPICS:
                rec = check_record(load_record(msg.data, f"the {topic} record at log time {msg.log_time} ns"),
                                   ("t_s", *STATE_FIELDS), (), topic, msg.log_time)
                self._rows[topic] = (msg.log_time, rec)
            elif topic == EVENTS_TOPIC:
                ev = check_event(load_record(msg.data, f"the {topic} record at log time {msg.log_time} ns"), topic,
                                 msg.log_time)
                if ev["kind"] in _ROLLBACK_EVENTS:  # ODOMETRY's reset_counter, a uint8 that wraps
                    self.core.fsw.rollbacks = (self.core.fsw.rollbacks + 1) % 256
            elif topic == self.broadcast_topic and _msg_id(msg.data) in _BROADCAST_IDS:
                wire = self.decode(msg.data)
                if wire is not None and (wire.get_type() != "NAMED_VALUE_INT" or _name(wire) == SR_EVENT_NAME):
                    yield msg.log_time, self._pack(wire, msg.log_time)

    def _tick(self, msg: Message) -> Iterator[tuple[int, bytes]]:
        what = f"the /sr/pnorm record at log time {msg.log_time} ns"
        row = check_record(load_record(msg.data, what), _PNORM_FIELDS, ("phase",), "/sr/pnorm", msg.log_time)
        if row["phase"] not in SR_MODE_CODES:
            raise LogRejected(f"{what} has phase = {row['phase'][:20]!r}: not a record sr-mav writes")
        estimate = self._rows.get("/fc/estimate")
        if estimate is None or estimate[0] != msg.log_time:
            return  # this tick's estimate is not in the log: nothing a link would have carried
        core = self.core
        core.time_boot_ms = round(row["t_s"] * 1000)
        core.estimate = np.array([estimate[1][f] for f in STATE_FIELDS], dtype=np.float64)
        truth = self._rows.get("/sim/truth")
        if truth is not None and truth[0] == msg.log_time:
            core.truth = np.array([truth[1][f] for f in STATE_FIELDS], dtype=np.float64)
        core.monitor.last = float(row["pnorm"])
        core.legit_setpoint = np.array([row["sp_x"], row["sp_y"], row["sp_z"], *[0.0] * 9])
        core.sr_mode = row["phase"]
        tick = round(row["t_s"] / self.dt_s)
        self.ticks += 1
        t_ns = msg.log_time
        for name in _FIRST:
            yield t_ns, self._build(name, t_ns)
        for name, period in self.streams:
            if tick % period == 0:
                yield t_ns, self._build(name, t_ns)
        if core.sr_mode != self._last_mode:  # publish_events: the SR mode whenever it has changed
            self._last_mode = core.sr_mode
            yield t_ns, self._build("NAMED_VALUE_INT", t_ns)

    def _build(self, name: str, t_ns: int) -> bytes:
        return self._pack(self.builders[name](self.ep), t_ns)

    def _pack(self, msg, t_ns: int) -> bytes:
        try:
            raw = msg.pack(self.mav)
        except (struct.error, OverflowError, TypeError, ValueError):
            raise LogRejected(f"the log's state at log time {t_ns} ns does not fit {msg.get_type()}'s fields "
                              "(beyond any flight): not a record sr-mav writes") from None
        self.mav.seq = (self.mav.seq + 1) % 256
        return raw


def _name(msg) -> bytes:
    name = msg.name
    return (name.encode("ascii", "replace") if isinstance(name, str) else bytes(name)).rstrip(b"\x00")


# --- what a replay sends ------------------------------------------------------------------------------
class Source:
    """What one replay sends: ``mode`` ``recorded`` (a link's frames as the FC sent them), ``received`` (a
    companion's log: the autopilot's frames as they arrived) or ``rebuilt`` (:class:`TelemetryRebuilder`);
    ``line``: the one line that says so."""

    def __init__(self, mode: str, link: str, topic: str | None, line: str, rebuilder: TelemetryRebuilder | None = None):
        self.mode, self.link, self.topic, self.line, self.rebuilder = mode, link, topic, line, rebuilder
        self.topics = rebuilder.topics if rebuilder is not None else (topic,)

    def frames(self, messages: Iterable[tuple[str, Message]]) -> Iterator[tuple[int, bytes]]:
        if self.rebuilder is not None:
            yield from self.rebuilder.frames(messages)
            return
        for topic, msg in messages:
            if topic == self.topic:
                yield msg.log_time, msg.data


def _links(topics: Iterable[str], direction: str) -> list[str]:
    return sorted(t.split("/")[2] for t in topics
                  if t.count("/") == 3 and t.startswith("/mavlink/") and t.endswith(f"/{direction}"))


def rates_text(dt_s: float) -> str:
    """The rebuilt streams by rate, e.g. ``LOCAL_POSITION_NED, ATTITUDE, ODOMETRY 100 Hz; ...``."""
    by_rate: dict[float, list[str]] = {}
    for name, period in rebuild_periods().items():
        by_rate.setdefault(1 / (period * dt_s), []).append(name)
    return "; ".join(f"{', '.join(names)} {rate:g} Hz" for rate, names in sorted(by_rate.items(), reverse=True))


def choose_source(metadata: dict, topics: set[str], link: str | None, config: dict | None = None) -> Source:
    """The recorded GCS stream if the log has one; in a companion's log the autopilot's frames it received;
    else the GCS telemetry rebuilt from the per-tick rows; else the frames of the link there is. ``link``
    (``--link``): that link's frames as recorded."""
    run = metadata.get("run", {})
    companion = run.get("role") == "companion"
    direction = "rx" if companion else "tx"
    links = _links(topics, direction)
    whose = "the autopilot's frames as the companion received them" if companion else "the FC's frames"
    if link is not None:
        if link not in links:
            raise UsageError(f"the log has no frames {'received' if companion else 'sent'} on link {link!r} "
                             f"(links: {', '.join(links) or 'none'})")
        return Source("received" if companion else "recorded", link, f"/mavlink/{link}/{direction}",
                      f"mode {'received' if companion else 'recorded'}: {whose} on the {link} link, byte for byte")
    if not companion and "gcs" in links:
        return Source("recorded", "gcs", "/mavlink/gcs/tx",
                      "mode recorded: the FC's GCS stream as it went out, byte for byte")
    if companion and links:
        return Source("received", links[0], f"/mavlink/{links[0]}/rx",
                      f"mode received: {whose} on the {links[0]} link, byte for byte (at the rates it asked for)")
    if not companion and ROW_TOPICS[0] in topics:
        dt = float(run.get("dt_control_s", 0.01))
        broadcast = next((f"/mavlink/{name}/tx" for name in ("companion", *links) if name in links), None)
        rebuilder = TelemetryRebuilder(dt, gravity_of(config or {}), broadcast)
        return Source("rebuilt", "gcs", None, "mode rebuilt: the log has no GCS stream, so the GCS link's telemetry "
                      f"is rebuilt from every tick's rows at its default rates ({rates_text(dt)})", rebuilder)
    if links:
        name = next(n for n in ("companion", *links) if n in links)
        return Source("recorded", name, f"/mavlink/{name}/tx", f"mode recorded: the log has no GCS stream and no "
                      f"per-tick rows; the FC's frames on the {name} link, byte for byte")
    raise UsageError("nothing to replay: the log has no MAVLink frames (/mavlink/<link>/tx) and no per-tick "
                     "rows (/fc/estimate)")
