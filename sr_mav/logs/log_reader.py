"""Reading an sr-mav flight log: its messages streamed from disk, and what its head and summary say.

Shared by ``sr-mav replay`` (:mod:`sr_mav.logs.replay`) and the governor what-if (:mod:`sr_mav.logs.what_if`).
:class:`LogStream` reads in file order with :class:`mcap.stream_reader.StreamReader` (memory stays flat
however long the log) and takes a cut-off tail as the end; :func:`scan_log` reads only the head and the
MCAP summary, so the one-line errors (missing, not MCAP, not sr-mav, other format) come before anything
is sent. The ``--start``/``--end`` window of flight seconds is checked here for both.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Message, Metadata

from sr_mav.errors import UsageError
from sr_mav.logs.hostile_log import MAX_RECORD_BYTES, chunk_records, open_log, records
from sr_mav.logs.log_metadata import check_run, config_sections
from sr_mav.logs.recorder import LOG_DAMAGE_ERRORS, LOG_FORMAT_VERSION, check_log_file

_CUT = LOG_DAMAGE_ERRORS  # what a cut-off or damaged tail raises
_HEAD_MESSAGES = 5000  # enough to see every channel a flight opens at boot (both links send at tick 0)


class LogStream:
    """The messages of one log in file order, streamed from disk.

    Metadata and channels are collected on the way; a cut-off or damaged tail ends the stream and sets
    ``truncated`` (everything before it counts). The run metadata is checked before the first message.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        check_log_file(self.path)
        self.metadata: dict[str, dict[str, str]] = {}
        self.topics: dict[int, str] = {}
        self.truncated = False

    def messages(self) -> Iterator[tuple[str, Message]]:
        checked = False
        with open_log(self.path) as fh:
            try:
                for record in records(fh):
                    if isinstance(record, Message):
                        if not checked:
                            check_run_metadata(self.path, self.metadata)
                            checked = True
                        yield self.topics.get(record.channel_id, ""), record
                    elif isinstance(record, Channel):
                        self.topics[record.id] = record.topic
                    elif isinstance(record, Metadata):
                        self.metadata[record.name] = dict(record.metadata)
            except _CUT:
                self.truncated = True
        if not checked:
            check_run_metadata(self.path, self.metadata)

    def messages_from(self, topic: str | Collection[str], start_ns: int) -> Iterator[tuple[str, Message]]:
        """The messages of ``topic`` (one topic, or a collection) from ``start_ns`` on, in file order, read
        through the chunk index of a finished log: the chunks that end before ``start_ns`` are never read
        (``--start`` late in a long flight starts at once). A damaged chunk ends the stream and sets
        ``truncated``, as in :meth:`messages`."""
        from mcap.reader import SeekingReader
        from mcap.records import Chunk
        from mcap.stream_reader import StreamReader

        with open_log(self.path) as fh:
            try:
                summary = SeekingReader(fh, record_size_limit=MAX_RECORD_BYTES).get_summary()
                if summary is None:
                    return
                topics = {topic} if isinstance(topic, str) else set(topic)
                ids = {cid: c.topic for cid, c in summary.channels.items() if c.topic in topics}
                for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                    if index.message_end_time < start_ns:
                        continue
                    fh.seek(index.chunk_start_offset)
                    chunk = next(iter(StreamReader(fh, skip_magic=True, emit_chunks=True,
                                                   record_size_limit=MAX_RECORD_BYTES).records))
                    if not isinstance(chunk, Chunk):
                        raise ValueError(f"no chunk at offset {index.chunk_start_offset}")
                    for record in chunk_records(chunk):
                        if isinstance(record, Message) and record.channel_id in ids and record.log_time >= start_ns:
                            yield ids[record.channel_id], record
            except _CUT:
                self.truncated = True


def check_run_metadata(path: Path, metadata: dict) -> None:
    """A one-line error unless the log is an sr-mav flight log of the format this version reads."""
    if "run" not in metadata:
        raise UsageError(f"{path} has no sr-mav run metadata (not an sr-mav flight log, or cut before it)")
    version = metadata["run"].get("format_version")
    if version != LOG_FORMAT_VERSION:
        raise UsageError(f"{path} is log format {version!r}; this sr-mav reads format {LOG_FORMAT_VERSION!r} "
                         f"(its raw MAVLink frames do not depend on it: `sr-mav export-tlog` still exports them)")
    check_run(path, metadata["run"])


def logged_config(metadata: dict) -> dict:
    """The flight's configuration from a log's ``config`` metadata (one JSON text per section) as a dict of
    sections (``SRMavConfig().replace(**it)`` rebuilds it); :class:`~sr_mav.logs.hostile_log.LogRejected` if
    absent or damaged."""
    if "config" not in metadata:
        raise UsageError("the log has no config metadata (cut before it was written?)")
    return config_sections(metadata["config"])


@dataclass
class LogInfo:
    """What replay needs to know before it sends anything: metadata, topics, time base and, for a
    finished log, its length (from the MCAP summary; a cut log has none)."""

    metadata: dict[str, dict[str, str]]
    topics: set[str]
    t0_ns: int
    end_ns: int | None = None
    counts: dict[str, int] = field(default_factory=dict)


def scan_log(path: str | Path) -> LogInfo:
    """Read the head of the log (metadata, the channels opened at boot) and, if it is finished, its
    summary. Raises the one-line errors (missing, not MCAP, not sr-mav, other format) before any replay."""
    stream = LogStream(path)
    first_ns = None
    for n, (_, msg) in enumerate(stream.messages()):
        first_ns = msg.log_time if first_ns is None else first_ns
        if n >= _HEAD_MESSAGES:
            break
    run = stream.metadata["run"]
    t0 = int(run["boot_epoch_ns"]) if "boot_epoch_ns" in run else (first_ns or 0)
    info = LogInfo(stream.metadata, set(stream.topics.values()), t0)
    summary = _summary(stream.path)
    if summary is not None and summary.statistics is not None:
        info.topics |= {c.topic for c in summary.channels.values()}
        info.end_ns = summary.statistics.message_end_time
        info.counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()
                       if cid in summary.channels}
    return info


def _summary(path: Path):
    from mcap.reader import SeekingReader

    try:
        with open_log(path) as fh:
            return SeekingReader(fh, record_size_limit=MAX_RECORD_BYTES).get_summary()
    except (*_CUT, OSError):
        return None  # no footer: a cut log


def check_window(start_s: float, end_s: float | None) -> None:
    """One-line errors for a bad ``--start``/``--end`` (not seconds >= 0, or start after end), before reading."""
    for name, value in (("--start", start_s), ("--end", end_s)):
        if value is not None and (not math.isfinite(value) or value < 0):
            raise UsageError(f"{name} must be a number of seconds >= 0, got {value}")
    if end_s is not None and start_s > end_s:
        raise UsageError(f"--start {start_s:g} s is after --end {end_s:g} s")


def parse_seconds(text: str | None, name: str) -> float | None:
    """``--start``/``--end`` as typed (None: not given); :func:`check_window` checks the range."""
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"{name} must be a number of seconds, got {text!r}") from None
