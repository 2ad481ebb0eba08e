"""foxglove-sdk's MCAP writer behind the recorder's file interface writes today's format (issue 14, step 1)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from sr_mav.logs.mcap_foxglove import FoxgloveMcapFile, available
from sr_mav.logs.mcap_records import McapFile
from sr_mav.logs.recorder import FlightRecorder
from sr_mav.mavlink.protocol import mavlink

pytestmark = pytest.mark.skipif(not available(), reason="foxglove-sdk is not installed (pip install foxglove-sdk)")


def record(path, backend) -> None:
    """A short flight's worth of every kind of record: raw and decoded frames, state rows, JSON events."""
    recorder = FlightRecorder(path, {"run": {"format_version": "1", "seed": "3"}, "config": {"x": "1"}},
                              clock=lambda: 0, backend=backend)
    rows = recorder.rows("/sim/truth", "sr_mav.State", {"t_s": {"type": "number"}, "x": {"type": "number"},
                                                         "phase": {"type": "string"}}, strings=("phase",))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for i in range(3000):
        t = i * 10_000_000
        recorder.row(rows, t, (i / 100, np.float64(0.1) * i, "MC" if i % 7 else "SC"))
        msg = mavlink.MAVLink_attitude_message(i, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
        recorder.frame("gcs", "tx", msg.pack(mav), msg, t_ns=t)
        mav.seq = (mav.seq + 1) % 256
        if i % 200 == 0:
            recorder.json("/sr/events", "sr_mav.Event", {"tick": i, "kind": "checkpoint"}, t_ns=t)
            recorder.maybe_flush()
        recorder.work()
    recorder.close()


def contents(path) -> dict:
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        channels = {c.topic: (c.message_encoding, dict(c.metadata),
                              None if c.schema_id == 0 else (summary.schemas[c.schema_id].name,
                                                             summary.schemas[c.schema_id].encoding,
                                                             summary.schemas[c.schema_id].data))
                    for c in summary.channels.values()}
        messages = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        chunks = summary.chunk_indexes
        return {"channels": channels, "messages": messages, "metadata": metadata,
                "count": summary.statistics.message_count,
                "zstd": {c.compression for c in chunks}, "indexed": all(c.message_index_offsets for c in chunks),
                "chunks": len(chunks)}


def test_foxglove_writes_the_same_channels_schemas_metadata_and_records(tmp_path):
    ours, theirs = tmp_path / "mcap.mcap", tmp_path / "foxglove.mcap"
    record(ours, McapFile(ours))
    record(theirs, FoxgloveMcapFile(theirs))
    a, b = contents(ours), contents(theirs)
    assert b["channels"] == a["channels"]  # raw frames without a schema, JSON with theirs, metadata kept
    assert b["channels"]["/mavlink/gcs/tx"][2] is None
    assert b["metadata"] == a["metadata"] and b["count"] == a["count"] == len(a["messages"])
    assert sorted(b["messages"]) == sorted(a["messages"])
    assert b["zstd"] == a["zstd"] == {"zstd"} and b["indexed"] and a["indexed"] and b["chunks"] > 1
    decoded = [json.loads(d) for t, _, d in b["messages"] if t == "/mavlink/decoded/ATTITUDE"]
    assert len(decoded) == 3000 and decoded[5]["time_boot_ms"] == 5


def test_foxglove_never_overwrites_a_log(tmp_path):
    from sr_mav.errors import UsageError

    path = tmp_path / "taken.mcap"
    path.write_bytes(b"someone's flight")
    with pytest.raises(UsageError, match="never overwrites"):
        FoxgloveMcapFile(path)
    assert path.read_bytes() == b"someone's flight"


def test_a_flushed_foxglove_log_is_readable_up_to_its_flush_while_still_open(tmp_path):
    """The flush guarantee: what a killed run leaves is readable up to its last flush (no footer yet)."""
    import io

    from mcap.exceptions import McapError
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    path = tmp_path / "open.mcap"
    f = FoxgloveMcapFile(path)
    channel = f.register_channel("/mavlink/gcs/tx", "mavlink", 0, {"link": "gcs"})
    for i in range(100):
        f.add_message(channel, i, bytes([i]))
    f.flush()
    cut = path.read_bytes()  # the file as a kill now would leave it
    f.finish()
    got = []
    with pytest.raises((McapError, EOFError, ValueError)):  # it ends where the writer stood
        for r in StreamReader(io.BytesIO(cut)).records:
            if isinstance(r, Message):
                got.append(r.data)
    assert got == [bytes([i]) for i in range(100)]
