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
import marshal
import os
import select
import struct
import zlib
from collections.abc import Collection, Iterator
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.reader import FOOTER_SIZE, SeekingReader
from mcap.records import Chunk, DataEnd, Footer, Message, MessageIndex
from mcap.stream_reader import MAGIC_SIZE, StreamReader

from sr_mav.logs.hostile_log import MAX_RECORD_BYTES, chunk_data, chunk_records, load_json, open_log
from sr_mav.logs.log_reader import LogStream
from sr_mav.logs.recorder import LOG_DAMAGE_ERRORS

#: The child's share of the chunk bytes: this process also turns every record into the report.
CHILD_SHARE = 0.6
MIN_CHUNKS = 4  # fewer: not worth a process
_LEN = struct.Struct("<I")
_U64 = struct.Struct("<Q")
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

    def __iter__(self) -> Iterator[tuple[str, int, bytes | dict]]:
        plan = self._plan()
        if plan is None:
            yield from self._stream()
        else:
            self.split = True
            yield from self._split(*plan)

    # --- one pass ---------------------------------------------------------------------------------

    def _stream(self) -> Iterator[tuple[str, int, bytes | dict]]:
        """:class:`~sr_mav.logs.log_reader.LogStream`'s pass, filtered; text that is no JSON is damage too."""
        stream = LogStream(self.path)
        stream.metadata, stream.topics = self.metadata, self.topics_by_id  # filled as it reads
        try:
            for topic, record in stream.messages():
                if self.wanted is None or topic in self.wanted:
                    data = record.data
                    yield topic, record.log_time, (load_json(data, _what(topic, record.log_time))
                                                   if topic in self.json_topics else data)
        except LOG_DAMAGE_ERRORS:
            self.truncated = True
            return
        self.truncated = stream.truncated

    # --- two cores --------------------------------------------------------------------------------

    def _plan(self):
        """(the child's chunks, this process's chunks, (wanted ids, ids to JSON-decode)) of a finished log
        whose CRCs hold, or None (read it in one pass)."""
        from sr_mav.logs.plots import can_fork_helpers

        if not can_fork_helpers():
            return None
        try:
            with open_log(self.path) as fh:
                reader = SeekingReader(fh, validate_crcs=True, record_size_limit=MAX_RECORD_BYTES)
                summary = reader.get_summary()
                if summary is None or len(summary.chunk_indexes) < MIN_CHUNKS:
                    return None
                if not _crcs_hold(fh):
                    return None  # a damaged byte somewhere: one pass says how far the log is readable
                for record in reader.iter_metadata():
                    self.metadata[record.name] = dict(record.metadata)
        except (*LOG_DAMAGE_ERRORS, OSError):
            self.metadata.clear()
            return None  # no summary (a cut log), or a damaged one
        self.topics_by_id = {cid: c.topic for cid, c in summary.channels.items()}
        ids = None if self.wanted is None else {cid for cid, t in self.topics_by_id.items() if t in self.wanted}
        decoded = {cid: t for cid, t in self.topics_by_id.items() if t in self.json_topics}  # id -> topic
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        total, acc, cut = sum(c.chunk_length for c in chunks), 0, 0
        while cut < len(chunks) - 1 and acc < CHILD_SHARE * total:
            acc += chunks[cut].chunk_length
            cut += 1
        return chunks[:cut], chunks[cut:], (ids, decoded)

    def _split(self, theirs: list, mine: list, ids: tuple) -> Iterator[tuple[str, int, bytes | dict]]:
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
        buffered: list[tuple[int, int, bytes | dict]] = []
        damaged = False  # in my own chunks (the child's part comes first)
        received = 0
        with open_log(self.path) as fh, os.fdopen(r, "rb") as pipe:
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
            finally:  # the pipe first: a child blocked on a full pipe (we stopped early) gets EPIPE and exits
                pipe.close()
                os.waitpid(pid, 0)
            for cid, t, data in buffered:
                yield topic(cid, ""), t, data
            try:
                while mine and not damaged:
                    for cid, t, data in _chunk_messages(fh, mine.pop(0), ids):
                        yield topic(cid, ""), t, data
            except LOG_DAMAGE_ERRORS:
                damaged = True
        self.truncated = damaged


def _chunk_messages(fh, index, ids: tuple) -> list[tuple[int, int, bytes | dict]]:
    """The wanted messages of the chunk at ``index`` (a ChunkIndex), in file order, its CRC checked;
    ``ids``: (wanted channel ids or None for all, ids whose data is JSON to decode).

    The wanted channels' message indexes say where their messages are in the decompressed chunk, and
    mcap reads just those (a third of a flight's records: mcap's parse of a record costs ~6 µs)."""
    wanted, decoded = ids
    fh.seek(index.chunk_start_offset)
    chunk = next(iter(StreamReader(fh, skip_magic=True, emit_chunks=True, record_size_limit=MAX_RECORD_BYTES).records))
    if not isinstance(chunk, Chunk):
        raise ValueError(f"no chunk at offset {index.chunk_start_offset}")
    if wanted is None or not index.message_index_offsets:  # every record, or no message indexes
        messages = [m for m in chunk_records(chunk)
                    if isinstance(m, Message) and (wanted is None or m.channel_id in wanted)]
    else:
        data = chunk_data(chunk)
        offsets = []
        for cid in wanted & index.message_index_offsets.keys():
            fh.seek(index.message_index_offsets[cid])
            message_index = next(iter(StreamReader(fh, skip_magic=True, record_size_limit=MAX_RECORD_BYTES).records))
            if not isinstance(message_index, MessageIndex):
                raise ValueError(f"no message index at offset {index.message_index_offsets[cid]}")
            offsets.extend(offset for _, offset in message_index.records)
        offsets = sorted({at for at in offsets if at < len(data)})  # each record once: a crafted index repeats none
        messages = []
        for at in offsets:  # a record: opcode (1 byte), length (8), the message
            length = _U64.unpack_from(data, at + 1)[0]
            messages.append(Message.read(ReadDataStream(io.BytesIO(data[at + 9:at + 9 + length])), length))
    return [(m.channel_id, m.log_time,
             load_json(m.data, _what(decoded[m.channel_id], m.log_time)) if m.channel_id in decoded else m.data)
            for m in messages]


def _what(topic: str, log_time: int) -> str:
    """How a refused record is named: its topic and log time."""
    return f"the {topic} record at log time {log_time} ns"


def _child(path: Path, chunks: list, ids: tuple, w: int) -> None:
    """Parse ``chunks``, one marshal batch each; ``False`` for a damaged one (and stop). Never returns."""
    code = 1
    try:
        with open_log(path) as fh, os.fdopen(w, "wb") as out:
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


def _crcs_hold(fh) -> bool:
    """The data section's CRC (in DataEnd) and the summary's (in the footer) match the file's bytes, or
    are 0 (not written): chunk and message indexes can then be trusted to say where records are."""
    fh.seek(-(FOOTER_SIZE + MAGIC_SIZE), io.SEEK_END)
    footer_at = fh.tell()
    footer = next(iter(StreamReader(fh, skip_magic=True).records))
    if not isinstance(footer, Footer) or footer.summary_start < _DATA_END_BYTES:
        return False
    fh.seek(footer.summary_start - _DATA_END_BYTES)
    data_end = next(iter(StreamReader(fh, skip_magic=True).records))
    if not isinstance(data_end, DataEnd):
        return False
    data_ok = data_end.data_section_crc in (0, _crc_of(fh, 0, footer.summary_start - _DATA_END_BYTES))
    # the summary CRC covers the summary section and the footer up to (not including) the CRC itself
    summary_ok = footer.summary_crc in (0, _crc_of(fh, footer.summary_start, footer_at + FOOTER_SIZE - 4))
    return data_ok and summary_ok


def _crc_of(fh, start: int, end: int) -> int:
    """CRC-32 of the file's bytes ``[start, end)``."""
    fh.seek(start)
    crc, left = 0, end - start
    while left > 0:
        block = fh.read(min(left, 1 << 20))
        if not block:
            raise EOFError("the log ends early")
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return crc
