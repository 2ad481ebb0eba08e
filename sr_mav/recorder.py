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
import math
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from sr_mav import __version__
from sr_mav.errors import UsageError

LOG_FORMAT_VERSION = "1"
MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_log_file(path: Path) -> None:
    """A one-line error unless ``path`` exists and starts like an MCAP file."""
    if not path.exists():
        raise UsageError(f"log {path} not found")
    with open(path, "rb") as fh:
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise UsageError(f"{path} is not an MCAP file")
_JSON_TYPES = {"float": "number", "double": "number", "char": "string"}


def _json_type(fieldtype: str) -> str:
    return _JSON_TYPES.get(fieldtype, "integer")


def _clean(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN; the raw frame keeps the exact bits
    if isinstance(value, (bytes, bytearray)):
        return value.decode("ascii", "replace")
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


class FlightRecorder:
    """Writes one flight's MCAP log; call :meth:`close` at the end (a crash leaves the last flush).

    :param path: the new file (refused if it exists)
    :param metadata: name -> flat dict of strings, stored as MCAP metadata records
    :param flush_interval_s: close the chunk and flush at least this often (wall clock)
    :param clock: log time in ns for records stamped "now" (the FC passes its simulated clock, boot epoch +
        ``time_boot_ms``); ``publish_time`` is always the wall clock
    """

    def __init__(self, path: str | Path, metadata: dict[str, dict[str, str]], flush_interval_s: float = 1.0,
                 clock=time.time_ns):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "xb")
        except FileExistsError:
            raise UsageError(f"log {self.path} exists; sr-mav never overwrites a log (choose another --log)") from None
        except OSError as exc:
            raise UsageError(f"cannot create log {self.path}: {exc.strerror or exc}") from None
        self._w = Writer(self._fh, chunk_size=512 * 1024, compression=CompressionType.ZSTD, enable_crcs=True,
                         enable_data_crcs=True)
        self._w.start(profile="", library=f"sr-mav {__version__}")
        for name, data in metadata.items():
            self._w.add_metadata(name, {k: str(v) for k, v in data.items()})
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.frames = 0
        self.closed = False
        self.clock = clock

    # --- channels ---------------------------------------------------------------------------
    def _raw_channel(self, link: str, direction: str) -> int:
        topic = f"/mavlink/{link}/{direction}"
        if topic not in self._channels:
            self._channels[topic] = self._w.register_channel(
                topic, "mavlink", 0, {"link": link, "direction": direction, "dialect": "common", "mavlink": "2"})
        return self._channels[topic]

    def _json_channel(self, topic: str, schema_name: str, properties: dict) -> int:
        if topic not in self._channels:
            schema = {"type": "object", "title": schema_name, "properties": properties}
            schema_id = self._w.register_schema(schema_name, "jsonschema", json.dumps(schema).encode())
            self._channels[topic] = self._w.register_channel(topic, "json", schema_id)
        return self._channels[topic]

    def _put(self, channel: int, t_ns: int, data: bytes) -> None:
        seq = self._seq.get(channel, 0)
        self._seq[channel] = seq + 1
        self._w.add_message(channel, t_ns, data, time.time_ns(), seq)

    # --- records ----------------------------------------------------------------------------
    def frame(self, link: str, direction: str, raw: bytes, msg, t_ns: int | None = None) -> None:
        """One MAVLink frame in its wire bytes, and its decoded JSON (``msg`` None: bytes that did not parse)."""
        t_ns = self.clock() if t_ns is None else t_ns
        if msg is None:
            self._put(self._raw_channel(link, "rx_invalid"), t_ns, bytes(raw))
            return
        self._put(self._raw_channel(link, direction), t_ns, bytes(raw))
        self.frames += 1
        kind = msg.get_type()
        fields = msg.get_fieldnames()
        topic = f"/mavlink/decoded/{kind}"
        channel = self._channels.get(topic)
        if channel is None:
            props = {f: {"type": _json_type(t)} for f, t in zip(fields, msg.fieldtypes)}
            for f, length in zip(fields, getattr(msg, "array_lengths", [0] * len(fields))):
                if length and props[f]["type"] != "string":
                    props[f] = {"type": "array", "items": {"type": props[f]["type"]}}
            props.update({"_link": {"type": "string"}, "_dir": {"type": "string"}, "_sysid": {"type": "integer"},
                          "_compid": {"type": "integer"}})
            channel = self._json_channel(topic, f"mavlink.{kind}", props)
        record = {f: _clean(getattr(msg, f)) for f in fields}
        record.update(_link=link, _dir=direction, _sysid=msg.get_srcSystem(), _compid=msg.get_srcComponent())
        self._put(channel, t_ns, json.dumps(record).encode())
        self.maybe_flush()

    def json(self, topic: str, schema_name: str, record: dict, t_ns: int | None = None,
             properties: dict | None = None) -> None:
        """A JSON record on a topic of its own; the schema is ``properties``, or inferred from the first record."""
        t_ns = self.clock() if t_ns is None else t_ns
        channel = self._channels.get(topic)
        if channel is None:
            props = properties or {k: {"type": "number" if isinstance(v, float) else "integer" if isinstance(v, int)
                                       else "array" if isinstance(v, list) else "string"} for k, v in record.items()}
            channel = self._json_channel(topic, schema_name, props)
        self._put(channel, t_ns, json.dumps({k: _clean(v) for k, v in record.items()}).encode())

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval_s:
            self._w.flush()
            self._fh.flush()
            self._last_flush = now

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._w.finish()
            self._fh.close()
