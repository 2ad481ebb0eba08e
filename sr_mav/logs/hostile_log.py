"""A flight log read as hostile input: every limit a log reader keeps, in one place, and the checks behind them.

A log is a file a user hands in: it may be cut at any byte, have bits flipped, or be crafted with valid MCAP
framing around anything. Every reader of a log (``report``, ``replay``, the what-if, ``export-tlog``) goes
through this module, so that such a file gives either what was recorded before the damage (``truncated``) or
one :class:`LogRejected` line (exit code 2), never a traceback, a hang or unbounded memory:

* :class:`BoundedFile` refuses a read past the end of the file before anything is allocated (a length field
  of 2^64-1 is damage, not a 16-EiB ``read``); mcap's readers are given it and a record-size limit.
* :func:`records` and :func:`chunk_records` are mcap's own parsing with the decompression taken out of its
  hands: a chunk's declared size is checked against :data:`MAX_CHUNK_BYTES` first, then it is decompressed
  with that bound (a zstd or lz4 bomb stops at the bound) and its actual size, CRC and records checked.
* :func:`load_json` bounds a JSON payload's size and nesting; :func:`check_record`, :func:`check_event` and
  the metadata checks validate what the tools use (types, shapes, finiteness, ranges) before they use it.
"""

from __future__ import annotations

import io
import json
import math
import os
import zlib
from collections.abc import Iterator
from typing import Any

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Chunk, McapRecord
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from sr_mav.errors import UsageError

MiB = 1 << 20
MAX_RECORD_BYTES = 64 * MiB
"""Largest MCAP record read from the file (sr-mav writes chunks of 512 KiB before compression)."""
MAX_CHUNK_BYTES = 1 * MiB
"""Largest chunk, declared and decompressed (sr-mav writes 512 KiB, its largest 524,677 bytes): a decompression
bomb stops here, and parsing one chunk of the smallest records mcap knows (9 bytes each) stays near a second."""
MAX_INFLATE_RATIO = 32
"""Largest ratio of a chunk's declared size to its compressed size (sr-mav's chunks: 3.5 to 10): the records
parsed, and so the work, stay proportional to the file's size."""
MAX_PAYLOAD_BYTES = 256 * 1024
"""Largest JSON message payload parsed (sr-mav's largest, a 3D-scene update, is a few KiB)."""
MAX_METADATA_BYTES = 1 * MiB
"""Largest metadata value parsed (the design's matrices are about 20 KiB)."""
MAX_METADATA_RECORDS = 64
"""Metadata records a log may hold (sr-mav writes three: run, config, design)."""
MAX_JSON_DEPTH = 16
"""Deepest JSON nesting accepted (sr-mav's deepest record nests 5 levels)."""
MAX_FLIGHT_S = 86_400.0
"""Latest flight time (s) a record may carry: a day of flight."""
MAX_TICK = 10**9
"""Largest control tick an event may carry."""
STATE_DIM = 12
"""The state's size: P is STATE_DIM x STATE_DIM."""


class LogRejected(UsageError):
    """A log this sr-mav will not read on: over one of this module's limits, or content that is not what
    sr-mav writes (a crafted or foreign file). One line, exit code 2."""


# --- the file -------------------------------------------------------------------------------------
class BoundedFile:
    """A log file that refuses, as damage (:class:`~mcap.exceptions.EndOfFile`), any read that would run past
    its end: mcap reads a record's length field and then that many bytes, so a crafted length would otherwise
    ask Python for up to 2^64 - 1 bytes. (Not an ``io.RawIOBase``: mcap would buffer that, and the buffer
    would allocate what the length says.)"""

    def __init__(self, fh):
        self._fh = fh
        self.size = os.fstat(fh.fileno()).st_size
        self._at = fh.tell()  # kept here: a tell() per read would cost as much as the read

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        self._at = self._fh.seek(offset, whence)
        return self._at

    def tell(self) -> int:
        return self._at

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            n = max(self.size - self._at, 0)
        elif n > self.size - self._at:
            raise EndOfFile()  # a length field that runs past the end of the file: a cut or damaged record
        data = self._fh.read(n)
        self._at += len(data)
        return data

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> BoundedFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_log(path) -> BoundedFile:
    """The log at ``path`` for mcap's readers (pass ``record_size_limit=MAX_RECORD_BYTES`` too)."""
    return BoundedFile(open(path, "rb"))


# --- chunks ---------------------------------------------------------------------------------------
def _size(n: int) -> str:
    return f"{n / MiB:.1f} MiB" if n >= MiB else f"{n} bytes"


def chunk_data(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed with a bound: :class:`LogRejected` when it declares or inflates to more
    than :data:`MAX_CHUNK_BYTES`; damage (an mcap or decompression error) when its size or CRC is not the one
    it declares, or its compression is not one sr-mav reads."""
    declared = chunk.uncompressed_size
    if declared > MAX_CHUNK_BYTES:
        raise LogRejected(f"a chunk declares {_size(declared)} of records, over the {_size(MAX_CHUNK_BYTES)} "
                          "a log chunk may hold (sr-mav writes 512 KiB): a damaged or crafted log")
    if chunk.compression and declared > MAX_INFLATE_RATIO * len(chunk.data) + 64 * 1024:
        raise LogRejected(f"a chunk of {_size(len(chunk.data))} declares {_size(declared)} of records, more than "
                          f"{MAX_INFLATE_RATIO} times its size (sr-mav's compress 3 to 10 times): a decompression "
                          "bomb")
    if chunk.compression == "zstd":
        data = _zstd(chunk.data, declared)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=declared + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"a chunk compressed with {chunk.compression[:40]!r}, which sr-mav does not read")
    if len(data) != declared:
        raise McapError(f"a chunk inflates to {'more than ' if len(data) > declared else ''}{len(data)} bytes, "
                        f"not the {declared} it declares")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise CRCValidationError(chunk.uncompressed_crc, zlib.crc32(data), chunk)
    return data


def _zstd(data: bytes, declared: int) -> bytes:
    """At most ``declared + 1`` bytes of the zstd frame in ``data`` (one more says it is bigger than declared)."""
    import zstandard

    out, want = [], declared + 1
    with zstandard.ZstdDecompressor().stream_reader(data) as reader:
        while want > 0:
            block = reader.read(want)
            if not block:
                break
            out.append(block)
            want -= len(block)
    return b"".join(out)


def chunk_records(chunk: Chunk) -> list[McapRecord]:
    """The records of a chunk, parsed by mcap from its bounded decompression (:func:`chunk_data`)."""
    plain = Chunk(compression="", data=chunk_data(chunk), message_end_time=chunk.message_end_time,
                  message_start_time=chunk.message_start_time, uncompressed_crc=0,
                  uncompressed_size=chunk.uncompressed_size)
    return breakup_chunk(plain, validate_crc=False)


def records(fh: BoundedFile, skip_magic: bool = False) -> Iterator[McapRecord]:
    """The records of a log in file order, as :class:`mcap.stream_reader.StreamReader` gives them (data-section
    CRC checked), each chunk's through :func:`chunk_records`; at most :data:`MAX_METADATA_RECORDS` metadata."""
    metadata = 0
    reader = StreamReader(fh, skip_magic=skip_magic, emit_chunks=True, validate_crcs=True,
                          record_size_limit=MAX_RECORD_BYTES)
    for record in reader.records:
        if isinstance(record, Chunk):
            yield from chunk_records(record)
            continue
        if type(record).__name__ == "Metadata":
            metadata += 1
            if metadata > MAX_METADATA_RECORDS:
                raise LogRejected(f"the log holds more than {MAX_METADATA_RECORDS} metadata records "
                                  "(sr-mav writes three): a crafted log")
        yield record


# --- JSON -----------------------------------------------------------------------------------------
def load_record(data: bytes, what: str) -> Any:
    """:func:`load_json` for a reader that cannot end the log there: text that is no JSON is refused too."""
    try:
        return load_json(data, what)
    except ValueError:
        raise LogRejected(f"{what} is not JSON: not a record sr-mav writes") from None


def load_json(data: bytes | str, what: str, limit: int = MAX_PAYLOAD_BYTES) -> Any:
    """``data`` parsed as JSON, at most ``limit`` bytes and :data:`MAX_JSON_DEPTH` deep (else
    :class:`LogRejected`, naming ``what``); text that is not JSON raises ``ValueError`` (damage)."""
    if len(data) > limit:
        raise LogRejected(f"{what} is {_size(len(data))} of JSON, over the {_size(limit)} limit")
    try:
        value = json.loads(data)
    except RecursionError:
        raise LogRejected(f"{what} nests JSON deeper than {MAX_JSON_DEPTH} levels") from None
    opens = data.count(b"[" if isinstance(data, bytes) else "[") + data.count(b"{" if isinstance(data, bytes) else "{")
    if opens > MAX_JSON_DEPTH and _depth(value) > MAX_JSON_DEPTH:
        raise LogRejected(f"{what} nests JSON deeper than {MAX_JSON_DEPTH} levels")
    return value


def _depth(value: Any) -> int:
    """Nesting depth of a parsed JSON value (iterative: no recursion on hostile depth)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict):
            item = list(item.values())
        elif not isinstance(item, list):
            continue
        deepest = max(deepest, depth)
        if deepest > MAX_JSON_DEPTH:
            break
        stack.extend((v, depth + 1) for v in item if isinstance(v, (list, dict)))
    return deepest


# --- records --------------------------------------------------------------------------------------
def is_number(value: Any) -> bool:
    """A finite JSON number (a bool is not one)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and _finite(value)


def _finite(value: int | float) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond float range
        return False


def numbers_ok(rec: Any, fields: tuple[str, ...]) -> bool:
    """``rec`` is a dict whose ``fields`` are all finite numbers (one C-speed sum: this runs on every row)."""
    try:
        return type(rec) is dict and math.isfinite(math.fsum([rec[f] for f in fields]))
    except (KeyError, TypeError, OverflowError, ValueError):
        return False


def check_record(rec: Any, numbers: tuple[str, ...], strings: tuple[str, ...], what: str,
                 log_time: int | None = None) -> dict:
    """``rec`` if it is a dict with finite numbers in ``numbers`` (``t_s`` in [0, MAX_FLIGHT_S] if there)
    and strings in ``strings``; else :class:`LogRejected` naming ``what`` (a topic with ``log_time``: its
    record then) and the first field that is not."""
    if numbers_ok(rec, numbers) and all(type(rec.get(f)) is str for f in strings) \
            and 0 <= rec.get("t_s", 0) <= MAX_FLIGHT_S:
        return rec
    raise LogRejected(f"{_name(what, log_time)} {_first_bad(rec, numbers, strings)}: not a record sr-mav writes")


def _name(what: str, log_time: int | None) -> str:
    return what if log_time is None else f"the {what} record at log time {log_time} ns"


def _first_bad(rec: Any, numbers: tuple[str, ...], strings: tuple[str, ...]) -> str:
    if type(rec) is not dict:
        return f"is a JSON {type(rec).__name__}, not an object"
    for f in (*numbers, *strings):
        if f not in rec:
            return f"has no {f!r}"
    for f in numbers:
        if not is_number(rec[f]):
            return f"has {f} = {_short(rec[f])}, not a finite number"
        if f == "t_s" and not 0 <= rec[f] <= MAX_FLIGHT_S:
            return f"has t_s = {rec[f]!r}, outside [0, {MAX_FLIGHT_S:g}] s"
    for f in strings:
        if type(rec[f]) is not str:
            return f"has {f} = {_short(rec[f])}, not a string"
    return "is malformed"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _tick(value: Any) -> bool:
    return type(value) is int and 0 <= value <= MAX_TICK


def check_event(rec: Any, what: str, log_time: int | None = None) -> dict:
    """An ``/sr/events`` record: ``tick`` a whole number in [0, MAX_TICK], ``kind`` a string, ``value`` a finite
    number or null, ``detail`` a string or null, ``decided_tick`` (if
    there) as ``tick``; else :class:`LogRejected` as :func:`check_record`."""
    if type(rec) is not dict:
        raise LogRejected(f"{_name(what, log_time)} is a JSON {type(rec).__name__}, not an object: not a record "
                          "sr-mav writes")
    value = rec.get("value")
    checks = (("tick", _tick(rec.get("tick"))), ("kind", type(rec.get("kind")) is str),
              ("value", value is None or is_number(value)),
              ("detail", rec.get("detail") is None or type(rec["detail"]) is str),
              ("decided_tick", rec.get("decided_tick") is None or _tick(rec["decided_tick"])))
    for name, ok in checks:
        if not ok:
            raise LogRejected(f"{_name(what, log_time)} has {name} = {_short(rec.get(name))}: not an event "
                              "sr-mav writes")
    rec.setdefault("value", None)  # absent is null, as the readers take it
    rec.setdefault("detail", None)
    return rec


# --- metadata -------------------------------------------------------------------------------------
def metadata_section(metadata: dict, name: str, path) -> dict[str, str]:
    """The metadata record ``name`` (a dict of strings), or :class:`LogRejected` saying it is missing."""
    section = metadata.get(name)
    if section is None:
        raise LogRejected(f"{path} has no {name!r} metadata (cut before it was written, or not a flight log "
                          "sr-mav wrote)")
    return section


def metadata_json(section: dict[str, str], name: str, key: str) -> Any:
    """``key`` of a metadata record, parsed as bounded JSON; :class:`LogRejected` if absent or not JSON."""
    if key not in section:
        raise LogRejected(f"the log's {name} metadata has no {key!r}")
    try:
        return load_json(section[key], f"the log's {name}.{key}", MAX_METADATA_BYTES)
    except ValueError:
        raise LogRejected(f"the log's {name}.{key} = {_short(section[key])} is not JSON") from None


def metadata_number(section: dict[str, str], name: str, key: str, low: float, high: float,
                    whole: bool = False) -> float:
    """``key`` of a metadata record as a finite number in [low, high] (a whole one if ``whole``)."""
    value = metadata_json(section, name, key)
    if not is_number(value) or not low <= value <= high or (whole and type(value) is not int):
        kind = "a whole number" if whole else "a number"
        raise LogRejected(f"the log's {name}.{key} = {_short(section[key])} is not {kind} in [{low:g}, {high:g}]")
    return value


def metadata_matrix(section: dict[str, str], name: str, key: str, n: int) -> list[list[float]]:
    """``key`` of a metadata record as an ``n`` x ``n`` matrix of finite numbers."""
    value = metadata_json(section, name, key)
    if not (type(value) is list and len(value) == n
            and all(type(row) is list and len(row) == n and all(map(is_number, row)) for row in value)):
        raise LogRejected(f"the log's {name}.{key} is not a {n} x {n} matrix of finite numbers")
    return value


def metadata_vector(section: dict, name: str, key: str, n: int) -> list[float]:
    """``key`` of a parsed section (a dict) as ``n`` finite numbers."""
    value = section.get(key) if type(section) is dict else None
    if not (type(value) is list and len(value) == n and all(map(is_number, value))):
        raise LogRejected(f"the log's {name}.{key} is not a list of {n} finite numbers")
    return value
