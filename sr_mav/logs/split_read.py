"""Some topics of a finished log, in file order, parsed on two cores.

mcap's reader is pure Python, about 6 µs a record, and a 139-s mission logs about 147,000 records, of
which ``sr-mav report`` needs a third (the state rows, the SR events, the companion's report). So a
forked child parses the first :data:`CHILD_SHARE` of the chunks and sends their wanted messages back,
while this process parses the rest into a buffer whenever the child has nothing ready, and yields
everything in file order.

Every chunk is found through the summary's chunk index and parsed by mcap
(:func:`mcap.stream_reader.breakup_chunk`, its CRC checked), as mcap's own
:class:`~mcap.reader.SeekingReader` reads; the data section's CRC is checked over the file's bytes, as
:class:`~mcap.stream_reader.StreamReader` checks it. A log without a summary (a killed run), one CPU, no
fork, or a child that dies: the same records from one :class:`~mcap.stream_reader.StreamReader` pass
(or from this process), with a damaged or cut-off tail ending the messages and setting ``truncated``.
"""

from __future__ import annotations

import fcntl
import io
import json
import marshal
import os
import select
import struct
import zlib
from collections.abc import Collection, Iterator
from pathlib import Path

from mcap.reader import FOOTER_SIZE, SeekingReader
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk

from sr_mav.logs.recorder import LOG_DAMAGE_ERRORS

#: The child's share of the chunk bytes: this process also turns every record into the report.
CHILD_SHARE = 0.6
MIN_CHUNKS = 4  # fewer: not worth a process
_LEN = struct.Struct("<I")
_DATA_END_BYTES = 13  # opcode, length, data_section_crc: the record just before the summary section


class TopicMessages:
    """``(topic, log_time_ns, data)`` of the messages on ``topics`` (None: all), in file order; the data
    of a topic in ``json_topics`` comes decoded (where it is parsed: JSON text costs as much as mcap's
    parsing, and the child's share of it is done there).

    ``metadata`` (name -> dict) is complete before the first message; ``topics_by_id`` maps channel ids.
    """

    def __init__(self, path: str | Path, topics: Collection[str] | None, json_topics: Collection[str] = ()):
        self.path = Path(path)
        self.wanted = None if topics is None else frozenset(topics)
        self.json_topics = frozenset(json_topics)
        self.metadata: dict[str, dict[str, str]] = {}
        self.topics_by_id: dict[int, str] = {}
        self.truncated = False
        self.split = False  # read on two cores (for tests and benchmarks)

    def __iter__(self) -> Iterator[tuple[str, int, bytes]]:
        plan = self._plan()
        if plan is None:
            yield from self._stream()
        else:
            self.split = True
            yield from self._split(*plan)

    # --- one pass ---------------------------------------------------------------------------------

    def _stream(self) -> Iterator[tuple[str, int, bytes]]:
        with open(self.path, "rb") as fh:
            try:
                for record in StreamReader(fh, validate_crcs=True).records:
                    if isinstance(record, Message):
                        topic = self.topics_by_id.get(record.channel_id, "")
                        if self.wanted is None or topic in self.wanted:
                            data = record.data
                            yield topic, record.log_time, json.loads(data) if topic in self.json_topics else data
                    elif isinstance(record, Channel):
                        self.topics_by_id[record.id] = record.topic
                    elif isinstance(record, Metadata):
                        self.metadata[record.name] = dict(record.metadata)
            except LOG_DAMAGE_ERRORS:
                self.truncated = True

    # --- two cores --------------------------------------------------------------------------------

    def _plan(self):
        """(child's chunks, own chunks, wanted channel ids, data-section CRC ok) of a finished log, or None."""
        from sr_mav.logs.plots import can_fork_helpers

        if not can_fork_helpers():
            return None
        try:
            with open(self.path, "rb") as fh:
                reader = SeekingReader(fh, validate_crcs=True)
                summary = reader.get_summary()
                if summary is None or len(summary.chunk_indexes) < MIN_CHUNKS:
                    return None
                data_end = _data_end(fh)
                if data_end is None:
                    return None
                for record in reader.iter_metadata():
                    self.metadata[record.name] = dict(record.metadata)
                crc_ok = data_end[1] in (0, _crc_of(fh, data_end[0]))
        except (*LOG_DAMAGE_ERRORS, OSError):
            self.metadata.clear()
            return None  # no summary, or a damaged one: one pass says how far the log is readable
        self.topics_by_id = {cid: c.topic for cid, c in summary.channels.items()}
        ids = None if self.wanted is None else {cid for cid, t in self.topics_by_id.items() if t in self.wanted}
        decoded = {cid for cid, t in self.topics_by_id.items() if t in self.json_topics}
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        total, acc, cut = sum(c.chunk_length for c in chunks), 0, 0
        while cut < len(chunks) - 1 and acc < CHILD_SHARE * total:
            acc += chunks[cut].chunk_length
            cut += 1
        return chunks[:cut], chunks[cut:], (ids, decoded), crc_ok

    def _split(self, theirs: list, mine: list, ids: tuple, crc_ok: bool) -> Iterator[tuple[str, int, bytes]]:
        r, w = os.pipe()
        try:
            fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        except OSError:
            pass  # a smaller pipe only makes the child wait more often
        pid = os.fork()
        if pid == 0:  # pragma: no cover - the child's own coverage is not collected
            os.close(r)
            _child(self.path, theirs, ids, w)
        os.close(w)
        topic = self.topics_by_id.get
        buffered: list[tuple[int, int, bytes]] = []
        damaged = False  # in my own chunks (the child's part comes first)
        received = 0
        with open(self.path, "rb") as fh, os.fdopen(r, "rb") as pipe:
            try:
                while received < len(theirs):
                    if mine and not damaged and not select.select([pipe], [], [], 0)[0]:
                        try:  # nothing from the child yet: parse one of mine
                            buffered.extend(_chunk_messages(fh, mine.pop(0), ids))
                        except LOG_DAMAGE_ERRORS:
                            damaged = True
                        continue
                    batch = _receive(pipe)
                    if batch is None:  # the child died: read the rest of its part here
                        break
                    if batch is False:  # a damaged chunk in the child's part ends the log there
                        self.truncated = True
                        return
                    received += 1
                    for cid, t, data in batch:
                        yield topic(cid, ""), t, data
                for chunk in theirs[received:]:
                    for cid, t, data in _chunk_messages(fh, chunk, ids):
                        yield topic(cid, ""), t, data
            except LOG_DAMAGE_ERRORS:
                self.truncated = True
                return
            finally:
                os.waitpid(pid, 0)
            for cid, t, data in buffered:
                yield topic(cid, ""), t, data
            try:
                while mine and not damaged:
                    for cid, t, data in _chunk_messages(fh, mine.pop(0), ids):
                        yield topic(cid, ""), t, data
            except LOG_DAMAGE_ERRORS:
                damaged = True
        self.truncated = damaged or not crc_ok


def _chunk_messages(fh, index, ids: tuple) -> list[tuple[int, int, bytes | dict]]:
    """The wanted messages of the chunk at ``index`` (a ChunkIndex), parsed by mcap with its CRC checked;
    ``ids``: (wanted channel ids or None for all, ids whose data is JSON to decode)."""
    wanted, decoded = ids
    fh.seek(index.chunk_start_offset)
    chunk = next(iter(StreamReader(fh, skip_magic=True, emit_chunks=True).records))
    if not isinstance(chunk, Chunk):
        raise ValueError(f"no chunk at offset {index.chunk_start_offset}")
    return [(m.channel_id, m.log_time, json.loads(m.data) if m.channel_id in decoded else m.data)
            for m in breakup_chunk(chunk, validate_crc=True)
            if isinstance(m, Message) and (wanted is None or m.channel_id in wanted)]


def _child(path: Path, chunks: list, ids: tuple, w: int) -> None:
    """Parse ``chunks``, one marshal batch each; ``False`` for a damaged one (and stop). Never returns."""
    code = 1
    try:
        with open(path, "rb") as fh, os.fdopen(w, "wb") as out:
            for chunk in chunks:
                try:
                    batch = _chunk_messages(fh, chunk, ids)
                except LOG_DAMAGE_ERRORS:
                    batch = False
                data = marshal.dumps(batch)
                out.write(_LEN.pack(len(data)) + data)
                if batch is False:
                    break
        code = 0
    except BaseException:  # noqa: BLE001 - the parent reads what is missing itself
        pass
    finally:
        os._exit(code)


def _receive(pipe) -> list | bool | None:
    """The child's next batch, or None at a closed pipe (the child is gone)."""
    head = pipe.read(_LEN.size)
    if len(head) < _LEN.size:
        return None
    data = pipe.read(_LEN.unpack(head)[0])
    return marshal.loads(data) if data else None


def _data_end(fh) -> tuple[int, int] | None:
    """(offset, data_section_crc) of the DataEnd record that ends the data section, or None."""
    fh.seek(-(FOOTER_SIZE + MAGIC_SIZE), io.SEEK_END)
    footer = next(iter(StreamReader(fh, skip_magic=True).records))
    start = footer.summary_start if isinstance(footer, Footer) else 0
    if start < _DATA_END_BYTES:
        return None
    fh.seek(start - _DATA_END_BYTES)
    record = next(iter(StreamReader(fh, skip_magic=True).records))
    return (start - _DATA_END_BYTES, record.data_section_crc) if isinstance(record, DataEnd) else None


def _crc_of(fh, end: int) -> int:
    """CRC-32 of the file's first ``end`` bytes (the data section, magic included, as mcap computes it)."""
    fh.seek(0)
    crc, left = 0, end
    while left > 0:
        block = fh.read(min(left, 1 << 20))
        if not block:
            raise EOFError("the log ends inside its data section")
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return crc
