"""The flight log as a stream: the FC queues its records into a pipe, another process writes the MCAP.

In lockstep the FC is the bottleneck and its own waits are short (its peer answers in tens of
microseconds), so the MCAP writing (decoding, JSON, chunking, zstd) cannot hide there. The companion,
though, waits for the FC most of each tick, spinning on its socket. :class:`FeedWriter` gives the FC
the recorder's interface at the cost of packing a few bytes per record; :class:`FeedSink` turns the
stream into the same MCAP file through :class:`sr_mav.recorder.FlightRecorder`, one record at a time,
so its host can call it between socket polls. ``sr-mav fly`` connects the two with a pipe; the pipe
blocks the FC when full, so a slow writer slows the flight and never loses a record.

Records are length-prefixed :mod:`marshal` tuples: both ends are the same Python, and marshal is the
cheapest way to move bytes, floats and short strings between them.
"""

from __future__ import annotations

import fcntl
import json
import marshal
import os
import struct
import sys
import time

from sr_mav.recorder import FlightRecorder

_LEN = struct.Struct("<I")
META, FRAME, JSON, ROWS, ROW, VIZ = range(6)
PIPE_BYTES = 1 << 20  # a megabyte of pipe: several hundred ticks of records


def make_pipe() -> tuple[int, int]:
    """A pipe for the feed, enlarged where Linux allows (F_SETPIPE_SZ), so short stalls of the writer
    process never block the FC."""
    r, w = os.pipe()
    try:
        fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
    except OSError:
        pass  # a smaller pipe still works, with more back-pressure
    return r, w


class _RowHandle:
    def __init__(self, index: int):
        self.index = index


class FeedWriter:
    """The FC's end: the :class:`~sr_mav.recorder.FlightRecorder` interface, packing records for the pipe.

    :param fd: the pipe's write end (blocking: a full pipe makes the FC wait for the writer)
    :param path: the log file the sink will create
    :param metadata: as for :class:`~sr_mav.recorder.FlightRecorder`
    :param clock: log time in ns for records stamped "now"
    """

    def __init__(self, fd: int, path: str, metadata: dict[str, dict[str, str]], clock=time.time_ns,
                 batch_bytes: int = 16384):
        self.fd = fd
        self.path = path
        self.clock = clock
        self.batch_bytes = batch_bytes
        self.frames = 0
        self.broken = False
        self._parts: list[bytes] = []
        self._size = 0
        self._rows = 0
        self._put((META, str(path), {k: {a: str(b) for a, b in v.items()} for k, v in metadata.items()}))
        self.work()  # the sink creates the file now, so a bad path shows at once

    def _put(self, record: tuple) -> None:
        data = marshal.dumps(record)
        self._parts.append(_LEN.pack(len(data)))
        self._parts.append(data)
        self._size += len(data) + 4
        if self._size >= self.batch_bytes:
            self.work()

    def frame(self, link: str, direction: str, raw: bytes, msg, t_ns: int | None = None) -> None:
        self.frames += msg is not None
        self._put((FRAME, self.clock() if t_ns is None else t_ns, link, direction, bytes(raw), msg is not None))

    def json(self, topic: str, schema_name: str, record: dict, t_ns: int | None = None,
             properties: dict | None = None) -> None:
        self._put((JSON, self.clock() if t_ns is None else t_ns, topic, schema_name, json.dumps(record),
                   json.dumps(properties) if properties else ""))

    def rows(self, topic: str, schema_name: str, properties: dict, strings: tuple[str, ...] = ()) -> _RowHandle:
        handle = _RowHandle(self._rows)
        self._rows += 1
        self._put((ROWS, handle.index, topic, schema_name, json.dumps(properties), tuple(strings)))
        return handle

    def row(self, channel: _RowHandle, t_ns: int, values: tuple) -> None:
        self._put((ROW, t_ns, channel.index, values))

    def viz(self, t_ns: int, ellipsoid: dict, goal_ned: list, pose_rows: _RowHandle, setpoint_rows: _RowHandle) -> None:
        self._put((VIZ, t_ns, json.dumps(ellipsoid), [float(v) for v in goal_ned], pose_rows.index,
                   setpoint_rows.index))

    @property
    def pending(self) -> int:
        return len(self._parts)

    def work(self, max_records: int | None = None) -> int:
        """Hand the packed records to the pipe (one write; blocks while the pipe is full)."""
        if self._parts and not self.broken:
            data = b"".join(self._parts)
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(self.fd, view):]
            except BrokenPipeError:
                self.broken = True
                print(f"[fc] the log writer for {self.path} has gone; the log ends here", file=sys.stderr,
                      flush=True)
        self._parts.clear()
        self._size = 0
        return 0

    def work_one(self) -> None:
        if self._parts:
            self.work()

    def close(self) -> None:
        self.work()
        try:
            os.close(self.fd)
        except OSError:
            pass


class FeedSink:
    """The writing end: reads the feed (never blocking) and writes the MCAP one record per call.

    :param fd: the pipe's read end
    """

    def __init__(self, fd: int):
        self.fd = fd
        os.set_blocking(fd, False)
        self.recorder: FlightRecorder | None = None
        self.eof = False
        self._buf = b""
        self._pos = 0
        self._rows: dict[int, object] = {}

    def _fill(self) -> bool:
        try:
            data = os.read(self.fd, 1 << 16)
        except BlockingIOError:
            return False
        if not data:
            self.eof = True
            return False
        self._buf = self._buf[self._pos:] + data
        self._pos = 0
        return True

    def _next(self) -> tuple | None:
        while True:
            buf, pos = self._buf, self._pos
            if len(buf) - pos >= 4:
                (n,) = _LEN.unpack_from(buf, pos)
                if len(buf) - pos - 4 >= n:
                    self._pos = pos + 4 + n
                    return marshal.loads(buf[pos + 4:pos + 4 + n])
            if self.eof or not self._fill():
                return None

    def work_one(self) -> bool:
        """Write one record if one has arrived; False when there was nothing to do."""
        record = self._next()
        if record is None:
            return False
        kind = record[0]
        rec = self.recorder
        if kind == FRAME:
            _, t_ns, link, direction, raw, valid = record
            if not valid:
                rec.frame(link, direction, raw, None, t_ns)
            else:
                rec.frame(link, direction, raw, rec.decode(raw), t_ns, valid=True)
        elif kind == ROW:
            rec.row(self._rows[record[2]], record[1], record[3])
        elif kind == JSON:
            _, t_ns, topic, schema_name, text, props = record
            rec.json(topic, schema_name, json.loads(text), t_ns, json.loads(props) if props else None)
        elif kind == ROWS:
            _, index, topic, schema_name, props, strings = record
            self._rows[index] = rec.rows(topic, schema_name, json.loads(props), strings)
        elif kind == VIZ:
            _, t_ns, ellipsoid, goal, pose_index, setpoint_index = record
            rec.viz(t_ns, json.loads(ellipsoid), goal, self._rows[pose_index], self._rows[setpoint_index])
        elif kind == META:
            self.recorder = FlightRecorder(record[1], record[2])
        rec = self.recorder
        if rec is not None:
            rec.work()  # the recorder's own queue holds at most this record
        return True

    def drain(self, timeout_s: float = 30.0) -> None:
        """Write everything until the FC closes the feed (or nothing comes for ``timeout_s``)."""
        last = time.monotonic()
        while not self.eof:
            if self.work_one():
                last = time.monotonic()
            elif time.monotonic() - last > timeout_s:
                break
            else:
                time.sleep(0.001)
        self.close()

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        try:
            os.close(self.fd)
        except OSError:
            pass
