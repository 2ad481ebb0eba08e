"""A finished log read on two cores yields exactly what one StreamReader pass yields, damaged or not."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
from mcap.reader import make_reader

from sr_mav.logs import split_read
from sr_mav.logs.plots import can_fork_helpers
from sr_mav.logs.recorder import FlightRecorder
from sr_mav.logs.split_read import TopicMessages
from sr_mav.mavlink.protocol import mavlink

TOPICS = ("/sim/truth", "/sr/events")
pytestmark = pytest.mark.skipif(not can_fork_helpers(), reason="the split read needs fork and two CPUs")


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """A flight's kinds of records, enough for a dozen zstd chunks."""
    path = tmp_path_factory.mktemp("split") / "flight.mcap"
    recorder = FlightRecorder(path, {"run": {"format_version": "1", "seed": "3"}, "config": {"x": "1"}},
                              clock=lambda: 0)
    rows = recorder.rows("/sim/truth", "sr_mav.State", {f"v{i}": {"type": "number"} for i in range(12)})
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = np.random.default_rng(0)
    for i in range(30000):
        t = i * 10_000_000
        recorder.row(rows, t, tuple(rng.normal(size=12)))
        msg = mavlink.MAVLink_attitude_message(i, *rng.normal(size=6))
        recorder.frame("gcs", "tx", msg.pack(mav), msg, t_ns=t)
        mav.seq = (mav.seq + 1) % 256
        if i % 250 == 0:
            recorder.json("/sr/events", "sr_mav.Event", {"tick": i, "kind": "checkpoint"}, t_ns=t)
        recorder.work()
    recorder.close()
    with open(path, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 8
    return path, chunks


def one_pass(path, topics=TOPICS, json_topics=()) -> tuple[list, bool, dict]:
    """What the single StreamReader pass gives (the reference)."""
    reader = TopicMessages(path, topics, json_topics)
    messages = list(reader._stream())
    return messages, reader.truncated, reader.metadata


def split(path, topics=TOPICS, json_topics=()) -> tuple[list, bool, dict, bool]:
    reader = TopicMessages(path, topics, json_topics)
    messages = list(reader)
    return messages, reader.truncated, reader.metadata, reader.split


@pytest.mark.parametrize("topics, json_topics", [(TOPICS, ()), (None, ()), (TOPICS, TOPICS)])
def test_a_finished_log_read_on_two_cores_equals_one_pass(log, topics, json_topics):
    path, _ = log
    messages, truncated, metadata, was_split = split(path, topics, json_topics)
    assert was_split
    assert (messages, truncated, metadata) == one_pass(path, topics, json_topics)
    assert not truncated and len(messages) > 30000
    if topics is not None:
        assert {t for t, _, _ in messages} == set(TOPICS)
    else:
        assert len({t for t, _, _ in messages}) > len(TOPICS)
    decoded = [type(d) for t, _, d in messages if t in TOPICS]
    assert set(decoded) == ({dict} if json_topics else {bytes})


def test_a_cut_log_has_no_summary_and_is_read_in_one_pass(log, tmp_path):
    path, _ = log
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    messages, truncated, metadata, was_split = split(cut)
    assert not was_split and truncated and metadata
    full = one_pass(path)[0]
    assert 0 < len(messages) < len(full) and messages == full[: len(messages)]


def flip_byte(path, offset: int, mask: int = 0xFF) -> None:
    with open(path, "r+b") as fh:
        fh.seek(offset)
        byte = fh.read(1)
        fh.seek(offset)
        fh.write(bytes([byte[0] ^ mask]))


def drop_data_section_crc(path) -> None:
    """Zero DataEnd's CRC, as a writer that does not compute it leaves it (0: not written)."""
    summary_start = summary_start_of(path)
    with open(path, "r+b") as fh:
        fh.seek(summary_start - 13)
        assert fh.read(1) == b"\x0f"  # DataEnd's opcode
        fh.seek(summary_start - 4)
        fh.write(b"\0\0\0\0")


def summary_start_of(path) -> int:
    """The footer's summary_start: the footer record (29 bytes) ends before the closing magic (8)."""
    with open(path, "rb") as fh:
        fh.seek(-(8 + 29), os.SEEK_END)
        return int.from_bytes(fh.read(29)[9:17], "little")


@pytest.mark.parametrize("where", [0.2, 0.85])  # in the child's part, in this process's part
@pytest.mark.parametrize("data_crc", [True, False])
def test_a_damaged_chunk_ends_the_log_where_one_pass_ends_it(log, tmp_path, where, data_crc):
    """With the data section's CRC the damage is seen first and one pass reads the log; without it (a
    writer may leave it 0) the split read meets the chunk's own CRC and stops there, as one pass does."""
    path, chunks = log
    bad = tmp_path / "bad.mcap"
    shutil.copy(path, bad)
    chunk = chunks[int(len(chunks) * where)]
    flip_byte(bad, chunk.chunk_start_offset + chunk.chunk_length // 2)  # inside the compressed records
    if not data_crc:
        drop_data_section_crc(bad)
    messages, truncated, _, was_split = split(bad)
    reference, ref_truncated, _ = one_pass(bad)
    assert was_split is not data_crc
    assert truncated and ref_truncated
    assert messages == reference
    assert 0 < len(messages) < len(one_pass(path)[0])


def test_a_damaged_message_index_fails_the_data_section_crc(log, tmp_path):
    path, chunks = log
    bad = tmp_path / "index.mcap"
    shutil.copy(path, bad)
    first = chunks[0]
    flip_byte(bad, first.chunk_start_offset + first.chunk_length + 20)  # the message indexes after it
    messages, truncated, _, was_split = split(bad)
    # every chunk is whole, the data section is not: the indexes are not trusted, one pass reads the log
    assert not was_split and truncated
    assert messages == one_pass(path)[0]


def test_a_damaged_summary_is_not_trusted(log, tmp_path):
    path, chunks = log
    bad = tmp_path / "summary.mcap"
    shutil.copy(path, bad)
    flip_byte(bad, summary_start_of(path) + 100, 0x01)  # in the summary section: schemas, channels, chunk indexes
    messages, truncated, _, was_split = split(bad)
    assert not was_split
    assert messages == one_pass(bad)[0]


def test_a_child_that_dies_leaves_its_part_to_this_process(log, monkeypatch):
    path, _ = log
    monkeypatch.setattr(split_read, "_child", lambda *args: os._exit(1))
    messages, truncated, _, was_split = split(path)
    assert was_split and not truncated
    assert messages == one_pass(path)[0]


def test_a_reader_stopped_early_leaves_no_child_behind(log):
    """A consumer that stops after a few messages closes the generator: the child, maybe blocked on a full
    pipe, is ended, not waited for forever (run in a process of its own, with a timeout)."""
    import subprocess
    import sys

    path, _ = log
    code = (f"import os\nfrom sr_mav.logs.split_read import TopicMessages\n"
            f"reader = TopicMessages({str(path)!r}, None)\nmessages = iter(reader)\n"
            f"first = [next(messages) for _ in range(10)]\nmessages.close()\nassert reader.split\n"
            f"try:\n    os.waitpid(-1, os.WNOHANG)\nexcept ChildProcessError:\n    print('no child left')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "no child left"
