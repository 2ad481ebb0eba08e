"""The MCAP file written by another process: the FC queues its records, a pipe carries them to the writer.

In lockstep neither peer has much time between its datagrams: the log's work (MCAP records, JSON text,
zstd chunks, about ten records a tick) has to fit in the tens of microseconds each waits for the other.
So the work is split where the idle time is. The FC's :class:`~sr_mav.logs.recorder.FlightRecorder` writes,
in its waits, the frames' JSON (from the message in hand) and its events, and hands everything to a
:class:`FeedBackend` instead of a file, as the MCAP writer's calls packed into a pipe; the state rows
travel as numbers, a tick's rows as one record (:meth:`FeedBackend.add_group`), and a frame that would need
decoding again goes on as bytes when the FC's queue is long. The companion, which spends most of each tick
waiting for the FC's next datagram, runs a :class:`FeedSink` between its socket polls: it replays those calls
on the MCAP writer in slices of about a millisecond (:meth:`FeedSink.work`), makes the rows' text and derives
``/viz/pose`` from each truth row. ``sr-mav fly`` connects the two.

The sink reads all the pipe holds into its memory, up to :data:`MAX_BUFFERED`; past it the pipe fills and
blocks the FC, so a slow writer slows the flight and never loses a record.
Records travel as :mod:`marshal`-led lists of tuples, one length-prefixed batch per write: both ends
run the same Python, and marshal is the cheapest way to move bytes, numbers and short strings.
"""

from __future__ import annotations

import marshal
import os
import struct
import sys
import time
from collections import deque

from sr_mav.logs.feed_pipe import PIPE_BYTES, make_pipe  # noqa: F401 (the feed's pipe, here as well)
from sr_mav.logs.mcap_foxglove import FoxgloveMcapFile
from sr_mav.logs.mcap_records import JsonDecoder, RowChannel
from sr_mav.logs.recorder import FlightRecorder

_LEN = struct.Struct("<I")
READ_BYTES = 1 << 20
MAX_BUFFERED = 64 << 20
"""Unwritten feed bytes the writer holds at most (a whole 139-s flight is about 6 MB); past it the pipe fills
and the FC waits for the writer: back-pressure, never a lost record."""
OPEN, SCHEMA, CHANNEL, MESSAGE, METADATA, FLUSH, FINISH, DECODE, ROWDEF, ROW, POSE, GROUPDEF, GROUP = range(13)
_PLAIN = (float, int, str, bool, type(None))
_PLAIN_TYPES = frozenset(_PLAIN)


def _plain(value):
    """A value marshal can carry: numpy scalars and arrays as Python numbers and lists."""
    if isinstance(value, (tuple, list)):
        return type(value)(_plain(v) for v in value)
    return value.tolist() if hasattr(value, "tolist") else value


class FeedBackend:
    """The FC's end: :class:`~sr_mav.logs.recorder.McapFile`'s interface, each call packed for the pipe.

    Schema and channel ids are assigned here; the sink maps them to the file's own.

    :param fd: the pipe's write end (blocking: a full pipe makes the FC wait for the writer)
    :param path: the file the sink creates
    :param batch_records: records that go into the pipe in one write
    """

    def __init__(self, fd: int, path: str, batch_records: int = 64):
        self.fd = fd
        self.batch_records = batch_records
        self.broken = False
        self._parts: list[bytes] = []
        self._size = 0
        self._schemas = 0
        self._channels = 0
        self._rows: set[int] = set()
        self._groups: dict[int, int] = {}
        """id of a :class:`~sr_mav.logs.recorder.RowGroup` -> its number on the feed."""
        self._put((OPEN, str(path)))
        self._send()

    def _put(self, record: tuple) -> None:
        self._parts.append(record)
        self._size += 1
        if self._size >= self.batch_records:
            self._send()

    def _send(self) -> None:
        """One batch: a length, then the marshalled list of records (one marshal call per batch, not per record)."""
        if self._parts and not self.broken:
            data = marshal.dumps(self._parts)  # plain values only: add_row converts numpy's
            view = memoryview(_LEN.pack(len(data)) + data)
            try:
                while view:
                    view = view[os.write(self.fd, view):]
            except BrokenPipeError:
                self.broken = True
                print(f"[fc] the log writer has gone: the log ends at its last flush ({self._size} bytes lost)",
                      file=sys.stderr, flush=True)
        self._parts.clear()
        self._size = 0

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        self._schemas += 1
        self._put((SCHEMA, self._schemas, name, encoding, bytes(data)))
        return self._schemas

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata=None) -> int:
        self._channels += 1
        self._put((CHANNEL, self._channels, topic, message_encoding, schema_id, dict(metadata or {})))
        return self._channels

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        self._put((MESSAGE, channel_id, log_time, data, publish_time, sequence))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._put((METADATA, name, dict(data)))

    def decode(self, channel_id: int, t_ns: int, sequence: int, link: str, direction: str, raw: bytes) -> None:
        """A frame to decode on the writer's side, as message ``sequence`` of ``channel_id``: the FC
        hands these over when it is short of idle time (its queue of records is long)."""
        self._put((DECODE, channel_id, t_ns, sequence, link, direction, raw))

    def _define_row(self, row: RowChannel) -> None:
        if row.channel not in self._rows:
            self._rows.add(row.channel)
            self._put((ROWDEF, row.channel, row.fields, row.strings))

    def add_row(self, row: RowChannel, t_ns: int, sequence: int, values: tuple) -> None:
        """A state row as numbers: the writer makes its JSON text (``row``'s template, sent once)."""
        self._define_row(row)
        if not _PLAIN_TYPES.issuperset(map(type, values)):
            # marshal would write a numpy float64 (a float subclass with a buffer) as its raw bytes
            values = tuple(_plain(v) for v in values)
        self._put((ROW, row.channel, t_ns, sequence, values))

    def add_group(self, group, t_ns: int, values: tuple) -> None:
        """One row of each channel of a :class:`~sr_mav.logs.recorder.RowGroup`, as one record of flat values:
        the writer splits them and numbers each channel's rows from 0, as the recorder does."""
        number = self._groups.get(id(group))
        if number is None:
            number = self._groups[id(group)] = len(self._groups) + 1
            for row in group.channels:
                self._define_row(row)
            self._put((GROUPDEF, number, tuple(c.channel for c in group.channels), group.slices))
        if not _PLAIN_TYPES.issuperset(map(type, values)):
            values = tuple(_plain(v) for v in values)
        self._put((GROUP, number, t_ns, values))

    def derive_pose(self, row: RowChannel, pose_channel: int) -> None:
        """From now on the writer also writes, after each row of ``row`` (``sr_mav.State``), its
        ``/viz/pose`` on ``pose_channel`` (:func:`sr_mav.logs.foxglove.pose_from_state_row`)."""
        self._define_row(row)
        self._put((POSE, row.channel, pose_channel))

    def flush(self) -> None:
        self._put((FLUSH,))
        self._send()

    def finish(self) -> None:
        self._put((FINISH,))
        self._send()
        try:
            os.close(self.fd)
        except OSError:
            pass


class FeedSink:
    """The writing end: reads the feed without blocking and replays one call on the file per :meth:`work_one`.

    :param fd: the pipe's read end
    """

    def __init__(self, fd: int):
        self.fd = fd
        os.set_blocking(fd, False)
        self.file: FoxgloveMcapFile | None = None
        self.eof = False
        self.finished = False
        self.error: str | None = None
        self._buf = bytearray()
        self._pos = 0
        """Where the next batch starts in ``_buf`` (consumed bytes are dropped at the next read)."""
        self._batch: list[tuple] = []
        self._next_index = 0
        self._schemas = {0: 0}
        self._channels: dict[int, int] = {}
        self._decoders: dict[tuple[str, str, str], JsonDecoder] = {}
        self._rows: dict[int, RowChannel] = {}
        self._poses: dict[int, list[int]] = {}
        """Row channel -> [its /viz/pose channel, next sequence] (:meth:`FeedBackend.derive_pose`)."""
        self._pose_due: tuple | None = None
        """The pose of the row just written, written by the next :meth:`work_one`."""
        self._groups: dict[int, list] = {}
        """Row group -> [(its channel, (start, end) of its values), ...] and its next row sequence."""
        self._rows_due: deque[tuple] = deque()
        """A group's rows not yet written: one per :meth:`work_one`, after the pose due."""

    def _fill(self) -> bool:
        """Read all the pipe holds into the buffer (after dropping the batches already taken from it), up to
        :data:`MAX_BUFFERED` unread bytes: the FC then never waits on a full pipe while this process still has
        records to write, and the writing keeps to this process's idle time."""
        if self._pos:
            del self._buf[:self._pos]
            self._pos = 0
        got = False
        while len(self._buf) < MAX_BUFFERED:
            try:
                data = os.read(self.fd, READ_BYTES)
            except BlockingIOError:
                break
            if not data:
                self.eof = True
                break
            self._buf += data
            got = True
        return got

    def work(self, budget_s: float) -> bool:
        """Replay records for about ``budget_s`` (at least one, if one has arrived); False when there was none.
        A budget of about a millisecond keeps a datagram that arrives meanwhile waiting no longer than that,
        with far fewer socket polls between records than one record per call."""
        if not self.work_one():
            return False
        deadline = time.perf_counter() + budget_s
        while time.perf_counter() < deadline and self.work_one():
            pass
        return True

    def _next(self) -> tuple | None:
        if self._next_index < len(self._batch):
            self._next_index += 1
            return self._batch[self._next_index - 1]
        while True:
            buf, pos = self._buf, self._pos
            if len(buf) - pos >= 4:
                (n,) = _LEN.unpack_from(buf, pos)
                if len(buf) - pos - 4 >= n:
                    with memoryview(buf) as view:
                        self._batch = marshal.loads(view[pos + 4:pos + 4 + n])
                    self._pos = pos + 4 + n
                    self._next_index = 1
                    return self._batch[0]
            if self.eof or not self._fill():
                return None

    def work_one(self) -> bool:
        """Replay one record if one has arrived; False when there was nothing to do. A row's pose is a
        piece of its own (the next call's), so a datagram that comes meanwhile waits for half as long."""
        if self._pose_due is not None:
            pose, t_ns, values = self._pose_due
            self._pose_due = None
            self.file.add_message(pose[0], t_ns, self._pose_json(t_ns, values), t_ns, pose[1])
            pose[1] += 1
            return True
        if self._rows_due:
            self._write_row(*self._rows_due.popleft())
            return True
        record = self._next()
        if record is None:
            return False
        kind, f = record[0], self.file
        if kind == MESSAGE:
            _, channel, log_time, data, publish_time, sequence = record
            f.add_message(self._channels[channel], log_time, data, publish_time, sequence)
        elif kind == GROUP:
            _, number, t_ns, values = record
            parts, sequence = self._groups[number]
            self._groups[number][1] = sequence + 1
            self._rows_due.extend((channel, t_ns, sequence, values[a:b]) for channel, (a, b) in parts)
        elif kind == ROW:
            _, channel, t_ns, sequence, values = record
            self._write_row(channel, t_ns, sequence, values)
        elif kind == GROUPDEF:
            _, number, channels, slices = record
            self._groups[number] = [tuple(zip(channels, slices)), 0]
        elif kind == DECODE:
            _, channel, t_ns, sequence, link, direction, raw = record
            msg = self._decode(raw)
            if msg is not None:
                key = (msg.get_type(), link, direction)
                decoder = self._decoders.get(key)
                if decoder is None:
                    decoder = self._decoders[key] = JsonDecoder(self._channels[channel], msg, link, direction)
                f.add_message(decoder.channel, t_ns, decoder.encode(msg), t_ns, sequence)
        elif kind == CHANNEL:
            _, remote, topic, encoding, schema, metadata = record
            self._channels[remote] = f.register_channel(topic, encoding, self._schemas[schema], metadata)
        elif kind == POSE:
            from sr_mav.logs.foxglove import pose_from_state_row

            self._pose_json = pose_from_state_row
            self._poses[record[1]] = [self._channels[record[2]], 0]  # its channel, its next sequence
        elif kind == ROWDEF:
            _, remote, fields, strings = record
            self._rows[remote] = RowChannel(self._channels[remote], tuple(fields), tuple(strings))
        elif kind == SCHEMA:
            _, remote, name, encoding, data = record
            self._schemas[remote] = f.register_schema(name, encoding, data)
        elif kind == METADATA:
            f.add_metadata(record[1], record[2])
        elif kind == FLUSH:
            f.flush()
        elif kind == FINISH:
            f.finish()
            self.finished = True
        elif kind == OPEN:
            try:
                self.file = FoxgloveMcapFile(record[1])
            except Exception as exc:  # noqa: BLE001 - reported, and the feed is read to its end regardless
                self.error = str(exc)
                print(f"[log] {exc}", file=sys.stderr, flush=True)
                self.file = _Discard()
            self._decode = FlightRecorder.decoder()
        return True

    def _write_row(self, channel: int, t_ns: int, sequence: int, values: tuple) -> None:
        """One row's text; its pose, if it has one, is the next piece (:meth:`work_one`)."""
        row = self._rows[channel]
        self.file.add_message(row.channel, t_ns, row.encode(values), t_ns, sequence)
        pose = self._poses.get(channel)
        if pose is not None:
            self._pose_due = (pose, t_ns, values)

    def drain(self, timeout_s: float = 30.0) -> None:
        """Write everything until the FC closes the feed (or nothing comes for ``timeout_s``)."""
        last = time.monotonic()
        while True:
            if self.work_one():  # what is buffered is written before the end of the feed counts
                last = time.monotonic()
            elif self.eof:
                break
            elif time.monotonic() - last > timeout_s:
                print(f"[log] nothing from the FC for {timeout_s:g} s: closing the log", file=sys.stderr, flush=True)
                break
            else:
                time.sleep(0.001)
        self.close()

    def close(self) -> None:
        """Finish the file if the FC did not (it was killed): the records that arrived are all kept."""
        if self.file is not None and not self.finished:
            while self._pose_due is not None or self._rows_due:
                self.work_one()  # the rows of the last record, and the last row's pose
            self.file.finish()
            self.finished = True
        try:
            os.close(self.fd)
        except OSError:
            pass


class _Discard:
    """Stands in for a file that could not be created, so the FC is never blocked by a full pipe."""

    def __getattr__(self, name):
        return lambda *args, **kwargs: 0
