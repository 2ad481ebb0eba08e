"""MCAP flight logs, read back with the mcap library itself."""

from __future__ import annotations

import json
import math
import signal
import time
from collections import Counter

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from sitl import fly_with_log, free_port, process, run_sr_mav

from sr_mav.mavlink.protocol import mavlink


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("log") / "flight.mcap"
    return path, fly_with_log(path, seed=2)


def test_log_reads_back_with_crc_validation_and_every_raw_record_is_one_frame(flight_log):
    path, summary = flight_log
    assert summary["log"] == str(path)
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        raw = decoded = 0
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "mavlink":
                assert schema is None and {"link", "direction", "dialect"} <= set(channel.metadata)
                parser = mavlink.MAVLink(None)
                parser.robust_parsing = True
                msgs = parser.parse_buffer(message.data) or []
                assert len(msgs) == 1 and msgs[0].get_type() != "BAD_DATA", channel.topic
                assert parser.buf_len() == 0  # nothing left over: exactly one frame
                raw += 1
            elif channel.topic.startswith("/mavlink/decoded/"):
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                json.loads(message.data)
                decoded += 1
    # the companion link carries the estimate at the ticks the FC waits at (quiet grants, docs/protocol.md)
    assert raw > 3_000 and decoded == raw


_JSON_TYPES = {"number": (int, float, type(None)), "integer": (int,), "string": (str,), "array": (list,)}


def _wire_value(value):
    """A decoded field as the log's JSON holds it (no NaN in JSON: null)."""
    if isinstance(value, list):
        return [_wire_value(v) for v in value]
    return None if isinstance(value, float) and not math.isfinite(value) else value


def test_every_decoded_record_is_its_raw_frame_as_pymavlink_decodes_it(flight_log):
    """The JSON next to each raw record has the values pymavlink decodes from those bytes (a sent frame's
    floats as the float32 that went out, not the float64 it was built from), with field types its schema names."""
    path, _ = flight_log
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    checked: Counter = Counter()
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        props = {sid: json.loads(s.data)["properties"] for sid, s in reader.get_summary().schemas.items()}
        raw = None
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "mavlink":
                raw = (channel.metadata["direction"], channel.metadata["link"], message)
                continue
            if not channel.topic.startswith("/mavlink/decoded/"):
                continue
            assert raw is not None, "a decoded record with no raw frame before it"
            direction, link, frame = raw
            raw = None
            msg = parser.decode(bytearray(frame.data))
            record = json.loads(message.data)
            assert channel.topic == f"/mavlink/decoded/{msg.get_type()}" and message.log_time == frame.log_time
            assert (record["_dir"], record["_link"]) == (direction, link)
            assert (record["_sysid"], record["_compid"]) == (msg.get_srcSystem(), msg.get_srcComponent())
            types = props[channel.schema_id]
            for field in msg.get_fieldnames():
                assert record[field] == _wire_value(getattr(msg, field)), (channel.topic, field)
                assert isinstance(record[field], _JSON_TYPES[types[field]["type"]]), (channel.topic, field)
            checked[msg.get_type(), direction] += 1
    assert checked["ATTITUDE", "tx"] > 300 and checked["LOCAL_POSITION_NED", "tx"] > 300  # (quiet grants)
    # the companion's answers: about 460 a flight (lockstep grants, docs/protocol.md)
    assert checked["SET_POSITION_TARGET_LOCAL_NED", "rx"] > 300 and checked["NAMED_VALUE_FLOAT", "rx"] > 10


def test_a_sent_frames_json_is_what_decoding_it_gives_for_any_value():
    """encode_sent (the sender's message, floats rounded to float32) against a decode of the frame, on values
    float32 cannot hold exactly, numpy scalars, non-finite floats, a bool in an integer field."""
    from sr_mav.logs.mcap_records import JsonDecoder

    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=191)
    parser = mavlink.MAVLink(None)
    cases = [mavlink.MAVLink_attitude_message(12, 0.1, np.float64(-1.4), 1e-30, float("nan"), float("inf"), -0.0),
             mavlink.MAVLink_local_position_ned_message(np.uint32(5), 1.4, 1.4, 1.4, 3.4e38, -1e-45, 2 / 3),
             mavlink.MAVLink_heartbeat_message(2, 3, True, 4, 4, 3),
             mavlink.MAVLink_system_time_message(2**63 + 1, 99)]
    for msg in cases:
        frame = msg.pack(mav)
        decoder = JsonDecoder(1, msg, "gcs", "tx")
        assert decoder.sent_ok
        assert decoder.encode_sent(msg) == decoder.encode(parser.decode(bytearray(frame))), msg.get_type()
    named = mavlink.MAVLink_named_value_float_message(1, b"CP_ALPHA", 0.3)
    assert not JsonDecoder(1, named, "gcs", "tx").sent_ok  # a string field: decoded from the frame instead


def test_every_chunk_has_its_message_indexes(flight_log):
    """Foxglove's indexed reader (foxglove/mcap TypeScript, ChunkCursor) refuses a chunk index with
    messages but no message indexes: every chunk of a flight log has them, for each of its channels."""
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    path, _ = flight_log
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert len(summary.chunk_indexes) > 5
    with open(path, "rb") as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == len(summary.chunk_indexes)
    truth_chunks = 0
    for chunk, index in zip(chunks, summary.chunk_indexes):
        in_chunk = {r.channel_id for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message)}
        assert index.message_index_length > 0 and in_chunk, index.chunk_start_offset
        assert in_chunk == set(index.message_index_offsets), index.chunk_start_offset
        truth_chunks += {"/sim/truth", "/viz/pose"} <= {summary.channels[c].topic for c in in_chunk}
    assert truth_chunks > len(chunks) // 2  # a flush can close a chunk that holds link frames only


def test_log_holds_metadata_events_and_state(flight_log):
    path, summary = flight_log
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert {"run", "config", "design"} <= set(meta)
        assert meta["run"]["seed"] == "2" and meta["run"]["format_version"] == "1"
        assert len(json.loads(meta["design"]["P"])) == 12
        events = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/sr/events"])]
        topics = set(reader.get_summary().channels[c].topic for c in reader.get_summary().channels)
    checkpoints = [e for e in events if e["kind"] == "checkpoint"]
    assert len(checkpoints) == summary["cycles"]
    assert {"/sim/truth", "/fc/estimate", "/sr/pnorm", "/mavlink/companion/tx", "/mavlink/companion/rx"} <= topics


def test_an_existing_log_is_never_overwritten(flight_log):
    path, _ = flight_log
    size = path.stat().st_size
    out = run_sr_mav("fly", "--log", str(path), timeout=120)
    assert out.returncode != 0 and "never overwrites" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert path.stat().st_size == size


def test_a_killed_run_leaves_a_log_readable_up_to_its_last_flush(tmp_path):
    path = tmp_path / "killed.mcap"
    with process("sim", "--companion", f"udpout:127.0.0.1:{free_port()}", "--gcs", "none", "--log", str(path)) as fc:
        deadline = time.monotonic() + 60.0  # start-up (imports, design) takes seconds on a loaded machine
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(4.0)  # the FC streams telemetry to a silent companion port; flushes once a second
        fc.send_signal(signal.SIGKILL)
        fc.wait()
    with open(path, "rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except Exception:  # noqa: BLE001 - the reader may refuse a file without a footer
            summary = None
    assert summary is None  # cut off: no summary section was ever written
    count = 0
    with open(path, "rb") as fh:
        try:
            for _ in NonSeekingReader(fh, validate_crcs=True).iter_messages(log_time_order=False):
                count += 1
        except Exception:  # noqa: BLE001 - the cut-off tail
            pass
    assert count > 100


def test_export_tlog_is_read_by_pymavlink_frame_for_frame(flight_log, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from pymavlink import mavutil

    path, _ = flight_log
    out = tmp_path / "flight.tlog"
    result = run_sr_mav("export-tlog", str(path), str(out), "--json")
    assert result.returncode == 0, result.stderr
    exported = json.loads(result.stdout)
    with open(path, "rb") as fh:
        raw = sum(1 for _, ch, _ in make_reader(fh).iter_messages(log_time_order=False)
                  if ch.message_encoding == "mavlink" and ch.metadata["direction"] != "rx_invalid")
    assert exported["frames"] == raw and not exported["truncated"]
    tlog = mavutil.mavlink_connection(str(out), dialect="common")
    count = 0
    while tlog.recv_msg() is not None:
        count += 1
    assert count == raw
    dump = subprocess.run([str(Path(sys.executable).with_name("mavlogdump.py")), "--types", "HEARTBEAT", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0 and "HEARTBEAT" in dump.stdout


def test_export_tlog_bad_inputs(tmp_path, flight_log):
    path, _ = flight_log
    assert "not found" in run_sr_mav("export-tlog", str(tmp_path / "no.mcap"), str(tmp_path / "a.tlog")).stderr
    (tmp_path / "text.mcap").write_text("hello")
    out = run_sr_mav("export-tlog", str(tmp_path / "text.mcap"), str(tmp_path / "b.tlog"))
    assert out.returncode == 2 and "is not an MCAP file" in out.stderr
    (tmp_path / "exists.tlog").write_bytes(b"keep")
    out = run_sr_mav("export-tlog", str(path), str(tmp_path / "exists.tlog"))
    assert out.returncode == 2 and "never overwrites" in out.stderr
    assert (tmp_path / "exists.tlog").read_bytes() == b"keep"
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    out = run_sr_mav("export-tlog", str(cut), str(tmp_path / "cut.tlog"), "--json")
    assert out.returncode == 0 and json.loads(out.stdout)["truncated"] and json.loads(out.stdout)["frames"] > 1000


def test_report_recomputes_the_live_summary_from_the_log_alone(flight_log):
    path, live = flight_log
    out = run_sr_mav("report", str(path), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["companion_report"] and not report["truncated"]
    for key in ("governor", "seed", "reached_goal", "mission_time_s", "cycles", "max_pnorm_mc", "max_pnorm",
                "b_point_mean", "b_point_max", "safety_violations", "left_safe_set", "terminated", "attack",
                "noise_sigma", "protected_timer_rollbacks", "shield_interventions", "final_error_m"):
        assert report[key] == live[key], key
    assert report["alpha_mean"] == pytest.approx(live["alpha_mean"], rel=1e-6)  # sent as float32


@pytest.mark.parametrize("fraction", [0.3, 0.5, 0.5 + 1e-6, 0.77])
def test_report_on_truncated_logs(flight_log, tmp_path, fraction):
    """Cut anywhere (inside a record too): the summary of what was recorded, no traceback."""
    path, live = flight_log
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * fraction)])
    out = run_sr_mav("report", str(cut), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["truncated"] and not report["companion_report"] and 0 < report["cycles"] < live["cycles"]


def test_report_on_bad_logs(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    for bad, fragment in ((tmp_path / "none.mcap", "not found"), (tmp_path / "junk.mcap", "no sr-mav run metadata")):
        out = run_sr_mav("report", str(bad))
        assert out.returncode == 2 and fragment in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_the_log_holds_foxglove_3d_view_channels_that_match_the_flight(flight_log, design):
    """/viz/pose per tick (ground truth), /viz/scene on each setpoint change with E(rho_m), /tf once,
    each with the verbatim Foxglove schema, each message valid against it."""
    from test_foxglove import assert_valid

    from sr_mav.logs import foxglove as fg

    path, summary = flight_log
    seen: dict[str, int] = {}
    truth, poses, scenes = {}, {}, []
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(
                topics=["/viz/pose", "/viz/scene", "/tf", "/sim/truth"], log_time_order=False):
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            data = json.loads(message.data)
            if channel.topic == "/sim/truth":
                truth[message.log_time] = data
                continue
            assert schema.name == {"/viz/pose": fg.POSE_IN_FRAME, "/viz/scene": fg.SCENE_UPDATE,
                                   "/tf": fg.FRAME_TRANSFORM}[channel.topic]
            assert schema.data == fg.schema_data(schema.name)
            if seen[channel.topic] <= 3 or channel.topic == "/viz/scene":
                assert_valid(data, schema.name)
            if channel.topic == "/viz/pose":
                poses[message.log_time] = data
            elif channel.topic == "/viz/scene":
                scenes.append(data)
    assert seen["/tf"] == 1 and seen["/viz/pose"] == seen["/sim/truth"]
    assert len(scenes) == summary["cycles"] + 1  # the start setpoint, then one per checkpoint
    t = sorted(truth)[len(truth) // 2]
    p = poses[t]["pose"]["position"]
    assert (p["x"], p["y"], p["z"]) == (truth[t]["x"], truth[t]["y"], truth[t]["z"])
    shadow = fg.ellipsoid_axes(design.p, design.config.sr.rho_m)
    sphere = {e["id"]: e for e in scenes[-1]["entities"]}[fg.ELLIPSOID_ID]["spheres"][0]
    assert [sphere["size"][k] for k in "xyz"] == pytest.approx(2 * shadow.semi_axes_m, rel=1e-12)


def test_a_log_of_another_format_version_gets_a_clear_message_and_its_frames_still_export(tmp_path):
    """report and replay refuse it in one line that says what still works; export-tlog recovers every frame."""
    from sr_mav.logs.recorder import FlightRecorder

    path = tmp_path / "old.mcap"
    recorder = FlightRecorder(path, {"run": {"format_version": "0", "boot_epoch_ns": 0}}, clock=lambda: 0)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for i in range(25):
        msg = mavlink.MAVLink_heartbeat_message(2, 3, 129, 4, 4, 3)
        recorder.frame("gcs", "tx", msg.pack(mav), msg, t_ns=i * 10_000_000)
        mav.seq = (mav.seq + 1) % 256
    recorder.close()
    for args in (("report", str(path)), ("replay", str(path), "--speed", "0", "--quiet")):
        out = run_sr_mav(*args)
        assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
        assert "log format '0'" in out.stderr and "export-tlog" in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1
    tlog = tmp_path / "old.tlog"
    out = run_sr_mav("export-tlog", str(path), str(tlog))
    assert out.returncode == 0, out.stderr
    assert tlog.stat().st_size == 25 * (8 + len(msg.pack(mavlink.MAVLink(None))))


def test_the_companion_records_its_own_view_with_log(tmp_path):
    """`sr-mav companion --log`: both directions of its link, decoded, its SR commands, readable with CRCs."""
    path = tmp_path / "companion.mcap"
    port = free_port()
    with process("companion", "--connect", f"udpin:127.0.0.1:{port}", "--clock", "lockstep",
                 "--log", str(path)) as comp:
        time.sleep(1.5)  # listening before the FC's first datagram
        fc = run_sr_mav("sim", "--clock", "lockstep", "--companion", f"udpout:127.0.0.1:{port}", "--gcs", "none",
                        "--duration", "12")
        assert fc.returncode == 0, fc.stderr[-2000:]
        comp.wait(timeout=60)  # it gives up on the silent FC after 5 s and closes its log
    counts: dict[str, int] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/companion/sr_commands":
                command = json.loads(message.data)
                assert command["kind"] in ("checkpoint", "rollback") and command["cycle"] >= 1
    assert meta["run"]["role"] == "companion" and meta["run"]["format_version"] == "1"
    # 12 s: the FC's telemetry at 100 Hz, the companion's answers once per lockstep grant or decision tick
    assert counts["/mavlink/fc/rx"] > 1000 and 40 < counts["/mavlink/fc/tx"] < counts["/mavlink/fc/rx"] / 10
    decoded = sum(n for topic, n in counts.items() if topic.startswith("/mavlink/decoded/"))
    assert decoded == counts["/mavlink/fc/rx"] + counts["/mavlink/fc/tx"]  # every frame decoded, once
    assert counts["/companion/sr_commands"] >= 8  # about 4 cycles in 12 s, a checkpoint and a rollback each


def test_a_corrupt_log_is_read_up_to_the_damage(flight_log, tmp_path):
    """Bytes flipped inside a chunk: the chunk CRC fails, and report / export-tlog keep what came before."""
    path, live = flight_log
    with open(path, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    chunk = chunks[len(chunks) // 2]  # the middle chunk of the flight: flip bytes inside its compressed data
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data = bytearray(path.read_bytes())
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    out = run_sr_mav("report", str(bad), "--json")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    summary = json.loads(out.stdout)
    assert summary["truncated"] and 0 < summary["cycles"] < live["cycles"]
    tlog = tmp_path / "corrupt.tlog"
    out = run_sr_mav("export-tlog", str(bad), str(tlog))
    assert out.returncode == 0 and "truncated" in out.stdout and tlog.stat().st_size > 0


def _children_with(text: str) -> list[int]:
    """Pids of processes whose command line contains ``text`` (from /proc)."""
    import os

    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as fh:
                    if text.encode() in fh.read():
                        pids.append(int(entry))
            except OSError:
                pass
    return pids


def test_a_fly_stopped_by_a_signal_leaves_no_process_and_a_finished_log(tmp_path):
    """SIGTERM to `sr-mav fly` mid-mission: both children stop, the companion finishes the MCAP from
    what the FC sent (summary section and all), and the launcher exits 130."""
    path = tmp_path / "stopped.mcap"
    with process("fly", "--governor", "baseline", "--seed", "1", "--log", str(path)) as fly:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 500_000):
            time.sleep(0.05)  # the mission is under way: the log has grown past its first flushes
        fly.send_signal(signal.SIGTERM)
        assert fly.wait(timeout=30) == 130
    assert _children_with(str(path)) == []
    with open(path, "rb") as fh:
        summary = make_reader(fh, validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics.message_count > 1000


def test_every_decisions_alpha_is_in_the_log(flight_log):
    """The companion sends CP_ALPHA with each checkpoint: one per cycle, their mean the summary's alpha_mean."""
    path, live = flight_log
    alphas = []
    with open(path, "rb") as fh:
        for _schema, _channel, message in make_reader(fh).iter_messages(
                topics=["/mavlink/decoded/NAMED_VALUE_FLOAT"], log_time_order=False):
            rec = json.loads(message.data)
            if rec["name"] == "CP_ALPHA" and rec["_dir"] == "rx":
                alphas.append(rec["value"])
    assert len(alphas) == live["cycles"] and all(0.0 <= a <= 1.0 for a in alphas)
    assert sum(alphas) / len(alphas) == pytest.approx(live["alpha_mean"], abs=1e-6)


def test_the_log_feed_carries_every_record_to_the_writing_process_in_order(tmp_path):
    """FlightRecorder -> FeedBackend -> pipe -> FeedSink in another process -> MCAP: rows travel as numbers
    (numpy scalars among them) and are written by the sink; frames, JSON and rows keep their order."""
    import os
    import subprocess
    import sys

    from sr_mav.logs.feed import FeedBackend, make_pipe
    from sr_mav.logs.recorder import FlightRecorder

    path = tmp_path / "fed.mcap"
    read_end, write_end = make_pipe()
    sink = subprocess.Popen([sys.executable, "-c", "import sys; from sr_mav.logs.feed import FeedSink; "
                             "FeedSink(int(sys.argv[1])).drain(10)", str(read_end)], pass_fds=(read_end,))
    os.close(read_end)
    recorder = FlightRecorder(path, {"run": {"format_version": "1"}}, clock=lambda: 0,
                              backend=FeedBackend(write_end, str(path)))
    rows = recorder.rows("/sim/truth", "sr_mav.State", {"t_s": {"type": "number"}, "x": {"type": "number"},
                                                         "phase": {"type": "string"}}, strings=("phase",))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for i in range(300):
        recorder.row(rows, i * 10_000_000, (i / 100, np.float64(0.1) * i, "MC"))
        msg = mavlink.MAVLink_attitude_message(i, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
        recorder.frame("gcs", "tx", msg.pack(mav), msg, t_ns=i * 10_000_000)
        recorder.work()
    recorder.close()
    assert sink.wait(timeout=30) == 0
    with open(path, "rb") as fh:
        seen = [(channel.topic, json.loads(m.data) if channel.message_encoding == "json" else m.data)
                for _, channel, m in make_reader(fh, validate_crcs=True).iter_messages(log_time_order=False)]
    assert [t for t, _ in seen[:3]] == ["/sim/truth", "/mavlink/gcs/tx", "/mavlink/decoded/ATTITUDE"]
    truth = [v for t, v in seen if t == "/sim/truth"]
    assert len(truth) == 300 and len(seen) == 900
    assert truth[7] == {"t_s": 0.07, "x": 0.1 * 7, "phase": "MC"}  # the same doubles, read back


def test_a_row_group_fed_to_another_process_is_written_as_the_same_rows_one_by_one(tmp_path):
    """A tick's rows as one record through the feed (numpy scalars among them): the file holds exactly what the
    recorder writes itself row by row, in the same order."""
    import os
    import subprocess
    import sys

    from sr_mav.logs.feed import FeedBackend, make_pipe
    from sr_mav.logs.recorder import FlightRecorder

    number = {"type": "number"}

    def record(path, backend=None):
        recorder = FlightRecorder(path, {"run": {"format_version": "1"}}, clock=lambda: 0, backend=backend)
        a = recorder.rows("/a", "A", {"t_s": number, "x": number})
        b = recorder.rows("/b", "B", {"t_s": number, "phase": {"type": "string"}, "v": number}, strings=("phase",))
        group = recorder.row_group((a, b))
        for i in range(200):
            recorder.group_row(group, i * 10_000_000, (i / 100, np.float64(0.3) * i, i / 100, "MC", float(-i)))
            if i % 50 == 0:
                recorder.json("/sr/events", "E", {"tick": i})
            recorder.work()
        recorder.close()

    def read(path):
        with open(path, "rb") as fh:
            return [(channel.topic, m.sequence, m.log_time, m.data)
                    for _, channel, m in make_reader(fh, validate_crcs=True).iter_messages(log_time_order=False)]

    read_end, write_end = make_pipe()
    sink = subprocess.Popen([sys.executable, "-c", "import sys; from sr_mav.logs.feed import FeedSink; "
                             "FeedSink(int(sys.argv[1])).drain(10)", str(read_end)], pass_fds=(read_end,))
    os.close(read_end)
    record(tmp_path / "fed.mcap", FeedBackend(write_end, str(tmp_path / "fed.mcap")))
    assert sink.wait(timeout=30) == 0
    record(tmp_path / "local.mcap")
    fed, local = read(tmp_path / "fed.mcap"), read(tmp_path / "local.mcap")
    assert fed == local and len(fed) == 404
    sequences = [s for t, s, _, _ in fed if t == "/b"]
    assert sequences == list(range(sequences[0], sequences[0] + 200))  # (the writer numbers them)
    assert [json.loads(d) for t, _, _, d in fed if t == "/a"][1] == {"t_s": 0.01, "x": 0.3}  # the same doubles


def test_a_feed_read_after_the_fc_closed_it_is_written_to_its_last_record(tmp_path):
    """The writer reads what the pipe holds at once, its end included: every record buffered before the end
    is still written (the whole feed here is in the pipe before the writer starts)."""
    from sr_mav.logs.feed import FeedBackend, FeedSink, make_pipe
    from sr_mav.logs.recorder import FlightRecorder

    path = tmp_path / "late.mcap"
    read_end, write_end = make_pipe()
    recorder = FlightRecorder(path, {"run": {"format_version": "1"}}, clock=lambda: 0,
                              backend=FeedBackend(write_end, str(path)))
    rows = recorder.rows("/sim/truth", "sr_mav.State", {"t_s": {"type": "number"}, "x": {"type": "number"}})
    group = recorder.row_group((rows,))
    for i in range(2000):
        recorder.group_row(group, i * 10_000_000, (i / 100, float(i)))
    recorder.close()  # the FC's end of the feed is closed: all of it waits in the pipe
    FeedSink(read_end).drain(5)
    with open(path, "rb") as fh:
        xs = [json.loads(m.data)["x"] for _, _, m in make_reader(fh, validate_crcs=True).iter_messages()]
    assert xs == [float(i) for i in range(2000)]


def test_a_truncated_frame_is_kept_as_rx_invalid_not_dropped():
    """A datagram that ends inside a frame: the valid frame before it is a message, the cut tail goes to the
    log's rx_invalid bytes (never a silent drop)."""
    from pymavlink import mavutil

    from sr_mav.mavlink.link import MavLink
    from sr_mav.mavlink.protocol import mavlink

    class Frames:
        def __init__(self):
            self.records = []

        def frame(self, link, direction, data, msg):
            self.records.append((direction, bytes(data), msg is None))

    port = free_port()
    link = MavLink(f"udpin:127.0.0.1:{port}", 1, 1, "gcs")
    link.recorder = Frames()
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, dialect="common")
    whole = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(peer.mav)
    cut = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(peer.mav)[:7]
    peer.write(whole + cut)
    deadline, got = time.monotonic() + 5, []
    while not got and time.monotonic() < deadline:
        got = link.receive()
        time.sleep(0.01)
    assert [m.get_type() for m in got] == ["HEARTBEAT"] and link.bad_reasons == {"truncated frame": 1}
    assert link.recorder.records[-1] == ("rx", cut, True)
    link.close()
