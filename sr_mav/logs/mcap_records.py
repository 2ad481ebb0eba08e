"""How a flight log's records become MCAP: their JSON text, their schemas, and the file they go in.

:class:`RowChannel` (fixed-field state rows) and :class:`JsonDecoder` (one MAVLink message type on one
link and direction) write JSON text from printf templates, several times faster than ``json.dumps`` of a
dict and with the same values; :func:`decoded_properties` types a message's fields for its JSON Schema;
:class:`McapFile` is the file itself. What a flight records, and when, is
:class:`sr_mav.logs.recorder.FlightRecorder`'s job; :mod:`sr_mav.logs.feed` uses these same pieces in the
process that writes the FC's log.
"""

from __future__ import annotations

import json
import math
import operator
import struct
from pathlib import Path

from mcap.writer import CompressionType, IndexType, Writer

from sr_mav import __version__
from sr_mav.errors import UsageError

_JSON_TYPES = {"float": "number", "double": "number", "char": "string"}


def _json_type(fieldtype: str) -> str:
    return _JSON_TYPES.get(fieldtype, "integer")


def json_safe(value):
    """``value`` as JSON can carry it: no NaN or infinity (null), bytes as ASCII text, lists item by item."""
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN; the raw frame keeps the exact bits
    if isinstance(value, (bytes, bytearray)):
        return value.decode("ascii", "replace")
    if isinstance(value, list):
        return [json_safe(v) for v in value]
    return value


NUMBER = "%.17g"
"""How the templates write a float: 17 significant digits always read back as the same double (and a
float32 as itself), and printf's fixed precision is about twice as fast as ``repr``'s shortest digits."""


class RowChannel:
    """A JSON channel whose records all have the same fields (per-tick state): encoded from a template,
    several times faster than ``json.dumps`` of a dict, with the same values."""

    def __init__(self, channel: int, fields: tuple[str, ...], strings: tuple[str, ...] = ()):
        self.channel = channel
        self.fields = fields
        self.strings = strings
        parts = [f'"{f}": "%s"' if f in strings else f'"{f}": {NUMBER}' for f in fields]
        self.template = "{" + ", ".join(parts) + "}"
        self.fast = "nan" not in self.template and "inf" not in self.template

    def encode(self, values: tuple) -> bytes:
        try:
            text = self.template % values if self.fast else ""
        except TypeError:  # not a number where one belongs (None, say): the dict path writes what it is
            text = ""
        if not text or "nan" in text or "inf" in text:
            text = json.dumps({f: json_safe(v) for f, v in zip(self.fields, values)})
        return text.encode()


def field_array_lengths(msg) -> dict[str, int]:
    """Array length of each field (0: a scalar). pymavlink lists ``array_lengths`` in wire order
    (``ordered_fieldnames``), not in the declared order of ``fieldnames``."""
    return dict(zip(getattr(msg, "ordered_fieldnames", ()), getattr(msg, "array_lengths", ())))


def decoded_properties(msg) -> dict:
    """The JSON Schema properties of one message type's ``/mavlink/decoded/<MSG>`` records (a message or
    its pymavlink class: only the field lists count): its fields, then ``_link _dir _sysid _compid``."""
    fields = msg.fieldnames
    props = {f: {"type": _json_type(t)} for f, t in zip(fields, msg.fieldtypes)}
    lengths = field_array_lengths(msg)
    for f in fields:
        if lengths.get(f) and props[f]["type"] != "string":
            props[f] = {"type": "array", "items": {"type": props[f]["type"]}}
    props.update({"_link": {"type": "string"}, "_dir": {"type": "string"}, "_sysid": {"type": "integer"},
                  "_compid": {"type": "integer"}})
    return props


class JsonDecoder:
    """How one message type on one link and direction becomes JSON: a template for the common case
    (numbers and short strings), ``json.dumps`` of a cleaned dict for arrays and non-finite values.

    :meth:`encode` takes a message decoded from the wire. :meth:`encode_sent` takes the message a frame
    was packed from, for types whose fields are all scalar numbers (:attr:`sent_ok`): its ``float``
    fields are rounded to float32 as the wire carries them, so the text is the one decoding the frame
    gives, without decoding it again (a test checks this on every frame of a flight).
    """

    def __init__(self, channel: int, msg, link: str, direction: str):
        self.channel = channel
        self.fields = tuple(msg.get_fieldnames())
        lengths = field_array_lengths(msg)
        types = tuple(msg.fieldtypes)
        self.chars = tuple(i for i, t in enumerate(types) if t == "char")
        arrays = any(lengths.get(f) and t != "char" for f, t in zip(self.fields, types))
        self.get = (lambda m, f=self.fields[0]: (getattr(m, f),)) if len(self.fields) == 1 \
            else operator.attrgetter(*self.fields)
        self.suffix = {"_link": link, "_dir": direction}
        slots = (NUMBER if t in ("float", "double") else "%s" if t == "char" else "%d" for t in types)
        self.template = ("{" + ", ".join(f'"{f}": {slot}' for f, slot in zip(self.fields, slots))
                         + f', "_link": {json.dumps(link)}, "_dir": {json.dumps(direction)}'
                           f', "_sysid": %d, "_compid": %d}}')
        self.fast = not arrays and "nan" not in self.template and "inf" not in self.template
        self.sent_ok = self.fast and not self.chars
        """Every field a scalar number: :meth:`encode_sent` applies."""
        self._floats = tuple(i for i, t in enumerate(types) if t == "float")
        self._f32 = struct.Struct(f"<{len(self._floats)}f")

    def encode(self, msg) -> bytes:
        return self._text(msg, self.get(msg))

    def encode_sent(self, msg) -> bytes:
        """The JSON of the frame packed from ``msg`` (requires :attr:`sent_ok`; raises ``struct.error``
        or ``OverflowError`` for a value the frame could not have carried)."""
        values = self.get(msg)
        if self._floats:
            values = list(values)
            f32 = self._f32
            for i, v in zip(self._floats, f32.unpack(f32.pack(*[values[i] for i in self._floats]))):
                values[i] = v
        return self._text(msg, values)

    def _text(self, msg, values) -> bytes:
        ids = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.fast:
            if self.chars:
                values = list(values)
                for i in self.chars:
                    values[i] = json.dumps(json_safe(values[i]))
            text = self.template % (*values, *ids)
            if "nan" not in text and "inf" not in text:
                return text.encode()
        record = {f: json_safe(v) for f, v in zip(self.fields, values)}
        record.update(self.suffix, _sysid=ids[0], _compid=ids[1])
        return json.dumps(record).encode()


class McapFile:
    """The MCAP file itself: mcap's :class:`~mcap.writer.Writer` on a new file, which is never an existing one.

    zstd chunks of 512 KiB, chunk and data-section CRCs on, chunk and message indexes.
    :class:`sr_mav.logs.recorder.FlightRecorder` writes through this interface;
    :class:`sr_mav.logs.feed.FeedBackend` offers the same one across a pipe.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "xb")
        except FileExistsError:
            raise UsageError(f"log {self.path} exists; sr-mav never overwrites a log (choose another --log)") from None
        except OSError as exc:
            raise UsageError(f"cannot create log {self.path}: {exc.strerror or exc}") from None
        # every index, message indexes included: Foxglove's indexed reader refuses a chunk without them
        self._w = Writer(self._fh, chunk_size=512 * 1024, compression=CompressionType.ZSTD, enable_crcs=True,
                         enable_data_crcs=True, index_types=IndexType.ALL)
        self._w.start(profile="", library=f"sr-mav {__version__}")
        self.register_schema = self._w.register_schema
        self.register_channel = self._w.register_channel
        self.add_message = self._w.add_message
        self.add_metadata = self._w.add_metadata

    def flush(self) -> None:
        """Close the open chunk and push it to disk: what a killed run leaves readable."""
        self._w.flush()
        self._fh.flush()

    def finish(self) -> None:
        self._w.finish()
        self._fh.close()
