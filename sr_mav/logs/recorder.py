"""MCAP flight logs: every MAVLink frame as it crossed the wire, decoded JSON channels, SR state.

One file per flight. Channels (``docs/logs.md`` is the reference):

* ``/mavlink/<link>/<rx|tx>``: raw frames, ``message_encoding`` ``mavlink``, no schema; link, direction,
  dialect and version in the channel metadata. ``/mavlink/<link>/rx_invalid``: bytes that did not parse.
* ``/mavlink/decoded/<MSG>``: each frame decoded as JSON (JSON Schema per message type, so Foxglove
  plots ``/mavlink/decoded/ATTITUDE.roll``), with ``_link`` and ``_dir``.
* ``/sr/events``, ``/sim/truth``, ``/fc/estimate``, ``/sr/pnorm``: SR events and per-tick state.
* metadata ``run`` (seed, attack, versions, clock), ``config`` and ``design`` (K, L, P, timing).

Chunked, zstd-compressed, chunk and data CRCs on, flushed at least once a second, so a killed run
leaves a file readable up to its last flush. An existing file is never overwritten.
"""

from __future__ import annotations

import json
import operator
import struct
import time
from collections import deque
from pathlib import Path

import numpy as np

from sr_mav.errors import UsageError
from sr_mav.logs.mcap_foxglove import FoxgloveMcapFile
from sr_mav.logs.mcap_records import JsonDecoder, RowChannel, decoded_properties, json_safe
from sr_mav.mavlink.protocol import mavlink

LOG_FORMAT_VERSION = "1"

#: Fields of the ``/sim/truth`` and ``/fc/estimate`` rows: the state in sr_mav.vehicle.dynamics order, NED,
#: Euler angles named as in MAVLink's ATTITUDE.
STATE_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "p", "q", "r")
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _damage_errors() -> tuple[type[BaseException], ...]:
    import zstandard
    from mcap.exceptions import McapError

    # OverflowError: a length field beyond Py_ssize_t (2^64 - 1) inside a chunk, as mcap reads it
    errors: list[type[BaseException]] = [McapError, EOFError, ValueError, struct.error, OverflowError,
                                         zstandard.ZstdError]
    try:
        import lz4.frame  # noqa: F401 - lz4 reports a damaged frame as RuntimeError
        errors.append(RuntimeError)
    except ImportError:
        pass
    return tuple(errors)


LOG_DAMAGE_ERRORS = _damage_errors()
"""What reading a cut-off or damaged MCAP raises (a record cut short, a bad CRC, a chunk that does not
decompress): the readers keep what came before and report the log as truncated."""


def check_log_file(path: Path) -> None:
    """A one-line error unless ``path`` exists and starts like an MCAP file."""
    if not path.exists():
        raise UsageError(f"log {path} not found")
    with open(path, "rb") as fh:
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise UsageError(f"{path} is not an MCAP file")


class RowGroup:
    """Row channels written together (:meth:`FlightRecorder.row_group`): their values travel as one flat tuple."""

    def __init__(self, channels: tuple[RowChannel, ...]):
        self.channels = tuple(channels)
        self.widths = tuple(len(c.fields) for c in self.channels)
        ends = [sum(self.widths[:i + 1]) for i in range(len(self.widths))]
        self.slices = tuple(zip([0, *ends[:-1]], ends))

    def split(self, values: tuple) -> list[tuple[RowChannel, tuple]]:
        if len(values) != sum(self.widths):
            raise ValueError(f"a row group of {sum(self.widths)} values got {len(values)}")
        return [(c, values[a:b]) for c, (a, b) in zip(self.channels, self.slices)]


class FlightRecorder:
    """Writes one flight's MCAP log; call :meth:`close` at the end (a crash leaves the last flush).

    Records are queued, cheaply, where they happen and written by :meth:`work`, which the owner calls
    when it would otherwise wait (the FC between ticks, or while its lockstep peer computes): encoding
    and compression then stay off the critical path. The queue is bounded (``max_pending``): past it,
    records are written at once, so nothing is ever dropped.

    :param path: the new file (refused if it exists)
    :param metadata: name -> flat dict of strings, stored as MCAP metadata records
    :param flush_interval_s: close the chunk and flush at least this often (wall clock)
    :param clock: log time in ns for records stamped "now" (the FC passes its simulated clock, boot epoch +
        ``time_boot_ms``); ``publish_time`` is the writer's (foxglove-sdk: the log time)
    :param max_pending: queued records beyond which the queue is worked down at once
    :param backend: where the encoded records go: a :class:`~sr_mav.logs.mcap_foxglove.FoxgloveMcapFile` on
        ``path`` (the default; :class:`~sr_mav.logs.mcap_records.McapFile` is mcap's writer), or a
        :class:`sr_mav.logs.feed.FeedBackend` that has another process write that file
    """

    def __init__(self, path: str | Path, metadata: dict[str, dict[str, str]], flush_interval_s: float = 1.0,
                 clock=time.time_ns, max_pending: int = 4096, backend=None):
        self.path = Path(path)
        self._w = backend if backend is not None else FoxgloveMcapFile(self.path)
        self._remote_decode = getattr(self._w, "decode", None)
        """The backend's decoder (it decodes in its process, when this one is short of time), else None."""
        self._remote_row = getattr(self._w, "add_row", None)
        """The backend's row encoder (it makes the rows' text in its process), else None."""
        self._remote_group = getattr(self._w, "add_group", None)
        """Its encoder of a :class:`RowGroup`'s rows, else None."""
        self._decoded_ids: dict[tuple[str, str, str], int] = {}
        for name, data in metadata.items():
            self._w.add_metadata(name, {k: str(v) for k, v in data.items()})
        self._channels: dict[str, int] = {}
        self._decoders: dict[tuple[str, str, str], JsonDecoder] = {}
        self._derived: dict[int, object] = {}
        self._raw: dict[tuple[str, str], int] = {}
        self._seq: dict[int, int] = {}
        self._pending: deque = deque()
        self.decode = self.decoder()
        self.max_pending = max_pending
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.frames = 0
        self.forced = 0
        """Records written at once because the queue was full (the owner did not call :meth:`work` enough)."""
        self.closed = False
        self.clock = clock

    # --- channels ---------------------------------------------------------------------------
    def _raw_channel(self, link: str, direction: str) -> int:
        channel = self._raw.get((link, direction))
        if channel is None:
            topic = f"/mavlink/{link}/{direction}"
            channel = self._raw[link, direction] = self._channels[topic] = self._w.register_channel(
                topic, "mavlink", 0, {"link": link, "direction": direction, "dialect": "common", "mavlink": "2"})
        return channel

    def _json_channel(self, topic: str, schema_name: str, properties: dict) -> int:
        if topic not in self._channels:
            schema = {"type": "object", "title": schema_name, "properties": properties}
            schema_id = self._w.register_schema(schema_name, "jsonschema", json.dumps(schema).encode())
            self._channels[topic] = self._w.register_channel(topic, "json", schema_id)
        return self._channels[topic]

    def rows(self, topic: str, schema_name: str, properties: dict, strings: tuple[str, ...] = ()) -> RowChannel:
        """A channel for fixed-field records (``properties``: field -> JSON Schema), for :meth:`row`."""
        return RowChannel(self._json_channel(topic, schema_name, properties), tuple(properties), strings)

    def _foxglove_channel(self, topic: str, schema_name: str) -> int:
        """A channel with one of Foxglove's well-known schemas (verbatim text, the name its panels look for)."""
        if topic not in self._channels:
            from sr_mav.logs import foxglove

            schema_id = self._w.register_schema(schema_name, "jsonschema", foxglove.schema_data(schema_name))
            self._channels[topic] = self._w.register_channel(topic, "json", schema_id)
        return self._channels[topic]

    def _next_seq(self, channel: int) -> int:
        seq = self._seq.get(channel, 0)
        self._seq[channel] = seq + 1
        return seq

    def _put(self, channel: int, t_ns: int, data: bytes) -> None:
        self._w.add_message(channel, t_ns, data, time.time_ns(), self._next_seq(channel))

    # --- records (queued) -------------------------------------------------------------------
    def _queue(self, item: tuple) -> None:
        self._pending.append(item)
        if len(self._pending) > self.max_pending:
            n = len(self._pending) - self.max_pending // 2
            self.forced += n
            self.work(n)

    def frame(self, link: str, direction: str, raw: bytes, msg, t_ns: int | None = None) -> None:
        """One MAVLink frame in its wire bytes: ``msg`` is the message parsed from them (rx) or packed
        into them (tx), None for bytes that did not parse (``rx_invalid``).

        The JSON holds what went on the wire: a received message is the parser's; a sent one's float
        fields are rounded to float32 (:meth:`JsonDecoder.encode_sent`), or the frame is decoded again
        when its type has strings or arrays. With a backend in another process
        (:class:`sr_mav.logs.feed.FeedBackend`), that process decodes those when this one has no time.
        """
        t_ns = self.clock() if t_ns is None else t_ns
        # queued like every record, so the file keeps the order in which things happened
        self._queue((self._write_frame, t_ns, link, direction, bytes(raw), msg))

    @staticmethod
    def decoder():
        """A function ``raw -> message or None`` for one whole frame, as the link cut it (its own parser)."""
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True

        def decode(raw: bytes):
            try:
                msg = parser.decode(bytearray(raw))
            except Exception:  # noqa: BLE001 - undecodable bytes are logged raw, never raised
                return None
            kind = msg.get_type()
            return None if kind == "BAD_DATA" or kind.startswith("UNKNOWN") else msg

        return decode

    def json(self, topic: str, schema_name: str, record: dict, t_ns: int | None = None,
             properties: dict | None = None) -> None:
        """A JSON record on a topic of its own; the schema is ``properties``, or inferred from the first record."""
        self._queue((self._write_json, self.clock() if t_ns is None else t_ns, topic, schema_name, dict(record),
                     properties))

    def row(self, channel: RowChannel, t_ns: int, values: tuple) -> None:
        """One fixed-field record: ``values`` in the channel's field order (copied numbers, not live arrays)."""
        self._queue((self._write_row, t_ns, channel, values))

    def row_group(self, channels: tuple[RowChannel, ...]) -> RowGroup:
        """Row channels always written together, at one instant and in this order (a tick's state rows):
        for :meth:`group_row`. Their rows go nowhere else."""
        return RowGroup(channels)

    def group_row(self, group: RowGroup, t_ns: int, values: tuple) -> None:
        """One row of each channel of ``group``, their values one after the other in ``values``: what :meth:`row`
        does for each, in order, queued as one record and handed to a backend in another process as one."""
        self._queue((self._write_group, t_ns, group, values))

    def viz(self, t_ns: int, ellipsoid: dict, goal_ned: list, pose_rows: RowChannel, setpoint_rows: RowChannel) -> None:
        """The Foxglove 3D view, derived here from the state rows (no extra work for the caller per tick):
        ``/viz/pose`` from each ``pose_rows`` record (``t_s`` then x y z ... roll pitch yaw), ``/viz/scene``
        whenever the setpoint in ``setpoint_rows`` (fields ``sp_x sp_y sp_z``) changes, ``/tf`` once.
        ``ellipsoid``: ``rho``, ``semi_axes_m``, ``orientation`` of :func:`sr_mav.logs.foxglove.ellipsoid_axes`."""
        self._queue((self._write_viz, t_ns, ellipsoid, goal_ned, pose_rows, setpoint_rows))

    def _write_viz(self, t_ns: int, ellipsoid: dict, goal_ned: list, pose_rows: RowChannel,
                   setpoint_rows: RowChannel) -> None:
        from sr_mav.logs import foxglove

        shadow = foxglove.EllipsoidAxes(rho=float(ellipsoid["rho"]), shape=np.zeros((3, 3)),
                                        semi_axes_m=np.asarray(ellipsoid["semi_axes_m"], dtype=float),
                                        axes=np.eye(3), orientation=tuple(ellipsoid["orientation"]))
        self._put(self._foxglove_channel("/tf", foxglove.FRAME_TRANSFORM), t_ns,
                  json.dumps(foxglove.world_to_ned(t_ns)).encode())
        pose_ch = self._foxglove_channel("/viz/pose", foxglove.POSE_IN_FRAME)
        scene_ch = self._foxglove_channel("/viz/scene", foxglove.SCENE_UPDATE)
        sp_idx = [setpoint_rows.fields.index(f) for f in ("sp_x", "sp_y", "sp_z")]
        path: list[tuple[float, float, float]] = []

        pose_json = foxglove.pose_from_state_row

        def pose(t: int, values: tuple) -> None:
            self._put(pose_ch, t, pose_json(t, values))

        setpoint_of = operator.itemgetter(*sp_idx)

        def scene(t: int, values: tuple) -> None:
            sp = setpoint_of(values)
            if not path or sp != path[-1]:
                path.append(sp)
                self._put(scene_ch, t, json.dumps(foxglove.setpoint_scene(t, sp, goal_ned, shadow, path)).encode())

        remote_pose = getattr(self._w, "derive_pose", None)
        if remote_pose is not None and self._remote_row is not None:
            remote_pose(pose_rows, pose_ch)  # the rows are written there: so is the pose of each
        else:
            self._derived[id(pose_rows)] = pose
        self._derived[id(setpoint_rows)] = scene

    @property
    def pending(self) -> int:
        """Records queued and not yet written."""
        return len(self._pending)

    def work(self, max_records: int | None = None) -> int:
        """Write up to ``max_records`` queued records (all when None); returns how many are left."""
        pending = self._pending
        n = len(pending) if max_records is None else min(max_records, len(pending))
        for _ in range(n):
            item = pending.popleft()
            item[0](*item[1:])
        self.maybe_flush()
        return len(pending)

    def work_one(self) -> None:
        """One queued record, for a caller that polls a socket between records."""
        if self._pending:
            item = self._pending.popleft()
            item[0](*item[1:])
            self.maybe_flush()

    # --- writers ----------------------------------------------------------------------------
    #: With a backend in another process, a frame whose turn comes while more than this many records
    #: wait is decoded there (this process is short of idle time); otherwise here.
    decode_remote_above = 16

    def _write_frame(self, t_ns: int, link: str, direction: str, raw: bytes, msg) -> None:
        """One frame: the raw record, then its JSON (see :meth:`frame`); a frame that must be decoded
        again goes to a backend in another process when more than :attr:`decode_remote_above` records wait."""
        if msg is None:
            self._put(self._raw_channel(link, "rx_invalid"), t_ns, raw)
            return
        self._put(self._raw_channel(link, direction), t_ns, raw)
        self.frames += 1
        if msg.get_type().startswith("UNKNOWN"):
            return  # a message id outside the dialect: kept raw, nothing to decode it with
        key = (msg.msgname, link, direction)
        decoder = self._decoders.get(key)
        if decoder is None:
            decoder = self._decoders[key] = JsonDecoder(self._decoded_channel_id(msg, link, direction), msg, link,
                                                        direction)
        if direction != "tx":
            self._put(decoder.channel, t_ns, decoder.encode(msg))
            return
        if decoder.sent_ok:
            try:
                self._put(decoder.channel, t_ns, decoder.encode_sent(msg))
                return
            except (struct.error, OverflowError, TypeError):
                pass  # decoded from the frame below, which is what went out
        remote = self._remote_decode
        if remote is not None and len(self._pending) > self.decode_remote_above:
            remote(decoder.channel, t_ns, self._next_seq(decoder.channel), link, direction, raw)
            return
        wire = self.decode(raw)
        if wire is not None:  # it was packed by pymavlink, so it decodes; the raw record is kept regardless
            self._put(decoder.channel, t_ns, decoder.encode(wire))

    def _decoded_channel_id(self, msg, link: str, direction: str) -> int:
        key = (msg.msgname, link, direction)
        channel = self._decoded_ids.get(key)
        if channel is None:
            channel = self._decoded_ids[key] = self._decoded_channel(msg)
        return channel

    def _decoded_channel(self, msg) -> int:
        """The channel of one message type (a message or its pymavlink class: only the field lists count)."""
        kind = msg.msgname
        return self._json_channel(f"/mavlink/decoded/{kind}", f"mavlink.{kind}", decoded_properties(msg))

    def _write_json(self, t_ns: int, topic: str, schema_name: str, record: dict, properties: dict | None) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            props = properties or {k: {"type": "number" if isinstance(v, float) else "integer" if isinstance(v, int)
                                       else "array" if isinstance(v, list) else "string"} for k, v in record.items()}
            channel = self._json_channel(topic, schema_name, props)
        self._put(channel, t_ns, json.dumps({k: json_safe(v) for k, v in record.items()}).encode())

    def _write_row(self, t_ns: int, channel: RowChannel, values: tuple) -> None:
        """One state row, encoded here, or by a backend in another process that has more idle time
        (:meth:`sr_mav.logs.feed.FeedBackend.add_row`: the numbers travel, the text is made there)."""
        if self._remote_row is not None:
            self._remote_row(channel, t_ns, self._next_seq(channel.channel), values)
        else:
            self._put(channel.channel, t_ns, channel.encode(values))
        derived = self._derived.get(id(channel))
        if derived is not None:
            derived(t_ns, values)

    def _write_group(self, t_ns: int, group: RowGroup, values: tuple) -> None:
        """A group's rows: to a backend in another process as one record (it writes them, and the poses it
        derives, in the order :meth:`_write_row` gives), else one by one."""
        if self._remote_group is None:
            for channel, part in group.split(values):
                self._write_row(t_ns, channel, part)
            return
        self._remote_group(group, t_ns, values)  # (it numbers the group's rows itself)
        for channel, (start, end) in zip(group.channels, group.slices):
            derived = self._derived.get(id(channel))
            if derived is not None:
                derived(t_ns, values[start:end])

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval_s:
            self._w.flush()
            self._last_flush = now

    def close(self) -> None:
        if not self.closed:
            self.work()
            self.closed = True
            self._w.finish()
