"""Hostile flight logs, made from a real one: the generator of tests/test_hostile_logs.py and bench/bench_fuzz_logs.py.

:func:`small_log` rewrites the first seconds of a real ``sr-mav fly`` log with mcap's writer in small chunks
(the same records: metadata, channels, schemas, messages), so that each tool reads a log of several chunks in
milliseconds. :func:`mutations` draws seeded mutations of it: byte flips, cuts, chunk fields set to extremes,
chunks that inflate past any bound (zstd bombs), and metadata and message payloads rewritten with valid MCAP
framing (mcap's writer). :func:`run_tool` runs one of the four log tools in this process, as the CLI does
(``sr_mav.cli.main``), and says how it ended: ``ok``, ``error`` (one line, exit 2), ``traceback`` or ``hang``.
"""

from __future__ import annotations

import contextlib
import io
import json
import random
import signal
import socket
import struct
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import zstandard
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.writer import CompressionType, Writer

CHUNK_BYTES = 64 * 1024
"""The small log's chunk size: several chunks for a few seconds of flight."""
TOOLS = ("report", "replay", "what-if", "export-tlog")
HANG_S = 20.0
"""A tool still running after this many seconds on one small file is a hang."""
EXTREMES = (2**64 - 1, 2**63, 2**63 - 1, 2**32, 2**32 - 1, 2**31, 0, 1)
HOSTILE_JSON = ("NaN", "Infinity", "-Infinity", "1e400", '"text"', "null", "true", "[]", "{}", "[[1, 2], [3, 4]]",
                "-1", "0", "1e308", "abc", "", '"' + "9" * 5000 + '"', "9" * 5000, "[" * 100_000,
                "[" * 20 + "]" * 20, '{"a": ' * 30 + "1" + "}" * 30)
HOSTILE_VALUES = (float("nan"), float("inf"), -1e308, 1e308, "1", None, True, [], {}, [1.0, 2.0], -1, 2**70,
                  "\u0000", 1e300)


@dataclass
class FlightLog:
    """A log's records in memory, to write back with changes."""

    metadata: list[tuple[str, dict[str, str]]]
    schemas: dict[int, tuple[str, str, bytes]]
    channels: dict[int, tuple[str, str, int, dict[str, str]]]
    messages: list[tuple[int, int, int, int, bytes]]  # channel, log time, publish time, sequence, data
    chunk_bytes: int = CHUNK_BYTES

    @classmethod
    def read(cls, path: Path, seconds: float | None = None, chunk_bytes: int = CHUNK_BYTES,
             skip: tuple[float, float] | None = None) -> FlightLog:
        """The log's records up to ``seconds`` of flight, without those in the ``skip`` window (seconds)."""
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
            schemas = {s.id: (s.name, s.encoding, s.data) for s in summary.schemas.values()}
            channels = {c.id: (c.topic, c.message_encoding, c.schema_id, dict(c.metadata))
                        for c in summary.channels.values()}
            messages, t0 = [], None
            for _, channel, m in reader.iter_messages(log_time_order=False):
                t0 = m.log_time if t0 is None else t0
                if seconds is not None and m.log_time - t0 > seconds * 1e9:
                    break
                if skip is not None and skip[0] * 1e9 < m.log_time - t0 < skip[1] * 1e9:
                    continue
                messages.append((channel.id, m.log_time, m.publish_time, m.sequence, m.data))
        return cls(metadata, schemas, channels, messages, chunk_bytes)

    def write(self, compression: CompressionType = CompressionType.ZSTD) -> bytes:
        out = io.BytesIO()
        w = Writer(out, chunk_size=self.chunk_bytes, compression=compression, enable_crcs=True, enable_data_crcs=True)
        w.start(profile="", library="sr-mav hostile logs")
        for name, data in self.metadata:
            w.add_metadata(name, data)
        ids = {sid: w.register_schema(*s) for sid, s in sorted(self.schemas.items())}
        chans = {cid: w.register_channel(topic, enc, ids.get(sid, 0), meta)
                 for cid, (topic, enc, sid, meta) in sorted(self.channels.items())}
        for cid, t, pt, seq, data in self.messages:
            w.add_message(chans[cid], t, data, pt, seq)
        w.finish()
        return out.getvalue()

    def topic_ids(self, topic: str) -> set[int]:
        return {cid for cid, c in self.channels.items() if c[0] == topic}


def small_log(source: Path, out: Path, seconds: float = 1.95, chunk_bytes: int = CHUNK_BYTES,
              skip: tuple[float, float] | None = None) -> Path:
    """The first ``seconds`` of the real log ``source`` (one SR cycle: checkpoint at 1.7 s, rollback at 1.9 s),
    rewritten in small chunks."""
    out.write_bytes(FlightLog.read(source, seconds, chunk_bytes, skip).write())
    return out


# --- mutations -------------------------------------------------------------------------------------
def chunk_offsets(data: bytes) -> list[int]:
    """Where each chunk record starts (from the summary of an intact log)."""
    with io.BytesIO(data) as fh:
        return sorted(c.chunk_start_offset for c in make_reader(fh).get_summary().chunk_indexes)


def bomb(size: int) -> bytes:
    """A zstd frame of ``size`` zero bytes (compressed in pieces: the input is never held)."""
    cobj = zstandard.ZstdCompressor(level=1).compressobj(size=size)
    block, parts = bytes(1 << 20), []
    for i in range(0, size, len(block)):
        parts.append(cobj.compress(block[:min(len(block), size - i)]))
    parts.append(cobj.flush())
    return b"".join(parts)


_BOMBS: dict[int, bytes] = {}


def bomb_chunk(size: int, declared: int | None = None) -> bytes:
    """A whole chunk record whose data inflates to ``size`` bytes and that declares ``declared`` (default: size)."""
    if size not in _BOMBS:
        _BOMBS[size] = bomb(size)
    from mcap.data_stream import RecordBuilder

    builder = RecordBuilder()
    Chunk(compression="zstd", data=_BOMBS[size], message_end_time=0, message_start_time=0, uncompressed_crc=0,
          uncompressed_size=size if declared is None else declared).write(builder)
    return builder.end()


def plain_chunk(data: bytes) -> bytes:
    """A whole uncompressed chunk record holding ``data``."""
    from mcap.data_stream import RecordBuilder

    builder = RecordBuilder()
    Chunk(compression="", data=data, message_end_time=0, message_start_time=0, uncompressed_crc=0,
          uncompressed_size=len(data)).write(builder)
    return builder.end()


def with_chunk(data: bytes, index: int, record: bytes) -> bytes:
    """``data`` with its ``index``-th chunk record replaced by ``record``."""
    at = chunk_offsets(data)[index]
    length = struct.unpack_from("<Q", data, at + 1)[0]
    return data[:at] + record + data[at + 9 + length:]


def set_chunk_field(data: bytes, index: int, field: str, value: int) -> bytes:
    """A chunk's record length, uncompressed size, compression-name length or data length set to ``value``."""
    at = chunk_offsets(data)[index]
    name_len = struct.unpack_from("<I", data, at + 9 + 28)[0]
    where, fmt = {"record_length": (at + 1, "<Q"), "uncompressed_size": (at + 9 + 16, "<Q"),
                  "compression_length": (at + 9 + 28, "<I"), "data_length": (at + 9 + 32 + name_len, "<Q")}[field]
    value &= (1 << (8 * struct.calcsize(fmt))) - 1
    return data[:where] + struct.pack(fmt, value) + data[where + struct.calcsize(fmt):]


def with_metadata(log: FlightLog, name: str, key: str | None, value: str | None) -> bytes:
    """The log with ``name.key`` of its metadata set to the text ``value`` (None: deleted; key None: the record)."""
    metadata = []
    for n, d in log.metadata:
        if n == name:
            if key is None:
                continue
            d = dict(d)
            if value is None:
                d.pop(key, None)
            else:
                d[key] = value
        metadata.append((n, d))
    return FlightLog(metadata, log.schemas, log.channels, log.messages, log.chunk_bytes).write()


def with_payload(log: FlightLog, topic: str, nth: int, payload: bytes) -> bytes:
    """The log with the ``nth`` message of ``topic`` (modulo their number) carrying ``payload``."""
    ids = log.topic_ids(topic)
    where = [i for i, m in enumerate(log.messages) if m[0] in ids]
    messages = list(log.messages)
    if where:
        i = where[nth % len(where)]
        messages[i] = (*messages[i][:4], payload)
    return FlightLog(log.metadata, log.schemas, log.channels, messages, log.chunk_bytes).write()


def json_rewrite(rng: random.Random, data: bytes) -> bytes:
    """A JSON record with a field deleted, set to a hostile value, or the whole text replaced."""
    choice = rng.random()
    if choice < 0.25:
        return rng.choice(HOSTILE_JSON).encode()
    try:
        rec = json.loads(data)
    except ValueError:
        return data[: rng.randrange(len(data) + 1)]
    if not isinstance(rec, dict) or not rec:
        return b"{}"
    key = rng.choice(sorted(rec))
    if choice < 0.45:
        del rec[key]
    else:
        rec[key] = rng.choice(HOSTILE_VALUES)
    return json.dumps(rec).encode()


JSON_TOPICS = ("/sr/pnorm", "/sr/events", "/fc/estimate", "/sim/truth", "/mavlink/decoded/NAMED_VALUE_INT",
               "/mavlink/decoded/NAMED_VALUE_FLOAT", "/mavlink/decoded/STATUSTEXT", "/mavlink/decoded/PARAM_VALUE")
METADATA_FIELDS = (("run", "dt_control_s"), ("run", "seed"), ("run", "boot_epoch_ns"), ("run", "format_version"),
                   ("run", "protected_margin_ticks"), ("run", "attack"), ("design", "P"), ("design", "T_est"),
                   ("design", "T_MC"), ("design", "rho_m"), ("design", "rho_s"), ("design", "sc_exit"),
                   ("config", "sr"), ("config", "mission"), ("config", "noise"), ("config", "control"))
KINDS = ("flip", "cut", "chunk_field", "inflate", "metadata", "payload", "frame")


def mutations(base: bytes, log: FlightLog, n: int, seed: int = 0,
              bomb_bytes: int = 256 << 20) -> Iterator[tuple[str, bytes]]:
    """``n`` mutated files of the log ``base`` (``log``: its records), seeded, the kinds in turn: (kind, bytes)."""
    rng = random.Random(seed)
    chunks = len(chunk_offsets(base))
    for i in range(n):
        kind = KINDS[i % len(KINDS)]
        if kind == "flip":
            data = bytearray(base)
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            yield kind, bytes(data)
        elif kind == "cut":
            yield kind, base[:rng.randrange(len(base))]
        elif kind == "chunk_field":
            field = rng.choice(("record_length", "uncompressed_size", "compression_length", "data_length"))
            value = rng.choice(EXTREMES) if rng.random() < 0.7 else rng.randrange(1 << 20)
            yield kind, set_chunk_field(base, rng.randrange(chunks), field, value)
        elif kind == "inflate":
            if rng.random() < 0.05:  # no compression: 1 MiB of the smallest records mcap parses (9 zero bytes)
                zeros = bytes(9 * (116_508 // rng.choice((1, 4))))
                yield kind, with_chunk(base, rng.randrange(chunks), plain_chunk(zeros))
                continue
            size = rng.choice((bomb_bytes, 1 << 20, CHUNK_BYTES * 4))
            declared = rng.choice((size, 100, CHUNK_BYTES, 2**64 - 1, None))
            yield kind, with_chunk(base, rng.randrange(chunks), bomb_chunk(size, declared))
        elif kind == "metadata":
            name, key = rng.choice(METADATA_FIELDS)
            r = rng.random()
            value = None if r < 0.15 else rng.choice(HOSTILE_JSON)
            yield kind, with_metadata(log, name, None if r < 0.05 else key, value)
        elif kind == "payload":
            topic = rng.choice(JSON_TOPICS)
            ids = log.topic_ids(topic)
            pool = [m[4] for m in log.messages if m[0] in ids] or [b"{}"]
            nth = rng.randrange(len(pool))
            yield kind, with_payload(log, topic, nth, json_rewrite(rng, pool[nth]))
        else:  # a raw MAVLink frame on the companion link mutated, with valid MCAP framing
            topic = rng.choice(("/mavlink/companion/rx", "/mavlink/companion/tx"))
            ids = log.topic_ids(topic)
            pool = [m[4] for m in log.messages if m[0] in ids] or [b""]
            nth = rng.randrange(len(pool))
            frame = bytearray(pool[nth])
            for _ in range(rng.randint(1, 4)):
                if frame:
                    frame[rng.randrange(len(frame))] = rng.randrange(256)
            yield kind, with_payload(log, topic, nth, bytes(frame[:rng.randrange(len(frame) + 1)]))


# --- running the tools -----------------------------------------------------------------------------
class Hang(Exception):
    """The tool ran past its time bound."""


class Drain:
    """A UDP socket that swallows what ``replay`` sends it."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                self.sock.recv(65536)
            except OSError:
                pass

    def close(self) -> None:
        self._stop = True
        self._thread.join()
        self.sock.close()


def tool_argv(tool: str, path: Path, out_dir: Path, port: int) -> list[str]:
    """The CLI arguments of one of :data:`TOOLS` on ``path``."""
    if tool == "report":
        return ["report", str(path), "--json"]
    if tool == "replay":
        return ["replay", str(path), "--to", f"udpout:127.0.0.1:{port}", "--speed", "max", "--quiet", "--json"]
    if tool == "what-if":
        return ["replay", str(path), "--governor", "baseline", "--json"]
    out = out_dir / "out.tlog"
    out.unlink(missing_ok=True)
    return ["export-tlog", str(path), str(out), "--json"]


@dataclass
class Outcome:
    kind: str  # ok, error, traceback, hang
    seconds: float
    detail: str = ""


_PARSED: dict[tuple[str, ...], object] = {}


def run_tool(tool: str, path: Path, out_dir: Path, port: int, hang_s: float = HANG_S) -> Outcome:
    """One tool on ``path`` in this process: its command function on the arguments the CLI parses (parsed once
    per command line: building the parser costs more than a small log), errors mapped as ``sr_mav.cli.main``
    maps them (an :class:`~sr_mav.errors.SRMavError` is one line and exit code 2)."""
    from sr_mav.cli import EXIT_USAGE
    from sr_mav.cli.parser import build_parser
    from sr_mav.errors import SRMavError

    argv = tuple(tool_argv(tool, path, out_dir, port))
    if argv not in _PARSED:
        _PARSED[argv] = build_parser().parse_args(argv)
    args = _PARSED[argv]
    out, err = io.StringIO(), io.StringIO()

    def alarm(signum, frame):
        raise Hang()

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, hang_s)
    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = args.func(args)
            except SRMavError as exc:
                print(f"sr-mav: error: {exc}", file=sys.stderr)
                code = EXIT_USAGE
    except Hang:
        return Outcome("hang", time.perf_counter() - t0, " ".join(argv))
    except BaseException:  # noqa: BLE001 - what the fuzz counts
        return Outcome("traceback", time.perf_counter() - t0, traceback.format_exc(limit=-3))
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    seconds = time.perf_counter() - t0
    lines = err.getvalue().strip().splitlines()
    if code == EXIT_USAGE and len(lines) == 1 and lines[0].startswith("sr-mav: error: ") and "\n" not in lines[0]:
        return Outcome("error", seconds, lines[0])
    if code == 0:
        return Outcome("ok", seconds)
    return Outcome("traceback", seconds, f"exit {code}, stderr {err.getvalue()[-500:]!r}")


def run_all(files: Iterator[tuple[str, bytes]], work: Path, tools: tuple[str, ...] = TOOLS,
            on_outcome: Callable[[str, str, Outcome], None] | None = None) -> dict:
    """Each file through each tool: counts by tool and outcome, the slowest run, the first failures."""
    drain = Drain()
    counts: dict[str, dict[str, int]] = {t: {"ok": 0, "error": 0, "traceback": 0, "hang": 0} for t in tools}
    slowest, failures, n = 0.0, [], 0
    path = work / "mutated.mcap"
    try:
        for kind, data in files:
            path.write_bytes(data)
            n += 1
            for tool in tools:
                outcome = run_tool(tool, path, work, drain.port)
                counts[tool][outcome.kind] += 1
                slowest = max(slowest, outcome.seconds)
                if outcome.kind in ("traceback", "hang") and len(failures) < 20:
                    failures.append({"tool": tool, "mutation": kind, "kind": outcome.kind, "detail": outcome.detail})
                if on_outcome is not None:
                    on_outcome(kind, tool, outcome)
    finally:
        drain.close()
    return {"files": n, "counts": counts, "slowest_s": slowest, "failures": failures}
