"""Every log tool treats an MCAP file as hostile: a cut, damaged or crafted log gives what was recorded before the
damage (``truncated``) or one ``sr-mav: error:`` line with exit code 2, never a traceback, a hang or unbounded
memory. The tester's findings each as a test, a seeded fuzz of a few hundred mutated files (the CI-sized
``bench/bench_fuzz_logs.py``) and hypothesis cuts and flips; the mutations are ``tests/hostile_logs.py``'s.
"""

from __future__ import annotations

import json
import random
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hostile_logs import (
    TOOLS,
    Drain,
    FlightLog,
    bomb_chunk,
    mutations,
    run_all,
    run_tool,
    set_chunk_field,
    small_log,
    with_chunk,
    with_metadata,
    with_payload,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sitl import WORKDIR, run_sr_mav

from sr_mav.logs.hostile_log import MAX_JSON_DEPTH, MAX_PAYLOAD_BYTES, LogRejected, load_json
from sr_mav.logs.recorder import STATE_FIELDS

TINY_CHUNK = 8 * 1024
FUZZ_FILES = 28
FAST = settings(max_examples=20, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    """A real flight log: ``sr-mav fly`` stopped at 2.5 s of a short mission (one SR cycle, about 200 KB)."""
    work = tmp_path_factory.mktemp("hostile_logs")
    config = work / "short.toml"
    config.write_text("[mission]\ngoal = [1.2, 1.2, 1.2]\nmax_time_s = 2.5\n")
    path = work / "flight.mcap"
    out = run_sr_mav("fly", "--governor", "baseline", "--seed", "1", "--config", str(config), "--log", str(path),
                     "--json")
    assert out.returncode == 1 and json.loads(out.stdout)["cycles"] == 1, out.stderr[-2000:]  # 1: goal not reached
    return path


@pytest.fixture(scope="module")
def base(flight, tmp_path_factory) -> tuple[bytes, FlightLog]:
    """Its first 1.95 s (the cycle: checkpoint at 1.7 s, rollback at 1.9 s) in 64-KiB chunks, for the findings."""
    path = small_log(flight, tmp_path_factory.mktemp("base") / "base.mcap")
    return path.read_bytes(), FlightLog.read(path)


@pytest.fixture(scope="module")
def tiny(flight, tmp_path_factory) -> tuple[bytes, FlightLog]:
    """Its first 0.4 s in 8-KiB chunks (ten of them): what the CI fuzz mutates, a few ms a tool."""
    path = small_log(flight, tmp_path_factory.mktemp("tiny") / "tiny.mcap", 0.4, TINY_CHUNK)
    return path.read_bytes(), FlightLog.read(path, chunk_bytes=TINY_CHUNK)


@pytest.fixture(scope="module")
def drain():
    d = Drain()
    yield d
    d.close()


def _one_line_error(out: subprocess.CompletedProcess) -> str:
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and lines[0].startswith("sr-mav: error: "), out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    return lines[0]


def _each_tool(path: Path, work: Path, drain: Drain) -> dict[str, object]:
    """Every tool on ``path`` in-process: each ends ok or with one error line."""
    outcomes = {tool: run_tool(tool, path, work, drain.port) for tool in TOOLS}
    for tool, outcome in outcomes.items():
        assert outcome.kind in ("ok", "error"), (tool, outcome.detail)
    return outcomes


# --- the tester's findings -------------------------------------------------------------------------
def test_a_log_cut_at_6200_bytes_is_one_line_naming_what_is_missing(flight, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(flight.read_bytes()[:6200])
    line = _one_line_error(run_sr_mav("report", str(cut)))
    assert "metadata" in line and "cut" in line


@pytest.mark.parametrize("field", ["data_length", "record_length", "uncompressed_size"])
def test_a_chunk_length_of_2_64_minus_1_is_damage_in_every_tool(base, tmp_path, drain, field):
    data, _ = base
    path = tmp_path / "long.mcap"
    path.write_bytes(set_chunk_field(data, 1, field, 2**64 - 1))
    outcomes = _each_tool(path, tmp_path, drain)
    if field == "uncompressed_size":
        assert "over the" in outcomes["report"].detail  # a declared size over the cap is refused, said so
    else:
        assert outcomes["export-tlog"].kind == "ok"  # the first chunk is read, the rest is the cut


def test_the_cli_reports_a_2_64_chunk_length_as_truncated(base, tmp_path):
    data, _ = base
    path = tmp_path / "long.mcap"
    path.write_bytes(set_chunk_field(data, 2, "data_length", 2**64 - 1))
    out = run_sr_mav("report", str(path), "--json")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    assert json.loads(out.stdout)["truncated"]


_BOUNDED_RUN = """
import json, resource, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from hostile_logs import TOOLS, Drain, run_tool
drain = Drain()
out = {{tool: run_tool(tool, Path({path!r}), Path({work!r}), drain.port).__dict__ for tool in TOOLS}}
drain.close()
print(json.dumps({{"outcomes": out, "maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""


def _limits() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))  # 1 GiB of address space
    resource.setrlimit(resource.RLIMIT_CPU, (30, 31))


@pytest.mark.parametrize("declared", ["honestly", "as 64 KiB"])
def test_a_zstd_bomb_of_2_2_gib_is_stopped_in_bounded_time_and_memory(base, tmp_path, declared):
    """A 70-KB chunk that inflates to 2.2 GiB, declared as such (refused before decompressing) or as 64 KiB
    (decompression stops at 64 KiB + 1: damage, the log is truncated there). The four tools run in one child
    under a 1-GiB address-space limit and a 30-s CPU limit; its peak RSS stays under 300 MiB."""
    data, _ = base
    size = 2_200 << 20
    path = tmp_path / "bomb.mcap"
    path.write_bytes(with_chunk(data, 1, bomb_chunk(size, size if declared == "honestly" else 64 * 1024)))
    assert path.stat().st_size < 1 << 20
    code = _BOUNDED_RUN.format(tests=str(Path(__file__).parent), path=str(path), work=str(tmp_path))
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=WORKDIR,
                         preexec_fn=_limits)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout)
    assert time.perf_counter() - t0 < 30 and result["maxrss_mib"] < 300, result
    for tool, outcome in result["outcomes"].items():
        assert outcome["kind"] in ("ok", "error"), (tool, outcome)
    if declared == "honestly":
        assert "2200.0 MiB" in result["outcomes"]["report"]["detail"]
        assert "2200.0 MiB" in _one_line_error(run_sr_mav("report", str(path)))  # and so says the CLI
    else:
        assert result["outcomes"]["export-tlog"]["kind"] == "ok"  # the frames before the bomb


MALFORMED_METADATA = {
    "P not square": ("design", "P", json.dumps([[1.0] * 12] * 11)),
    "P a string": ("design", "P", '"identity"'),
    "P with NaN": ("design", "P", json.dumps([[float("nan")] * 12] * 12)),
    "dt 0": ("run", "dt_control_s", "0"),
    "seed as text": ("run", "seed", "seven"),
    "boot epoch negative": ("run", "boot_epoch_ns", "-5"),
    "T_MC NaN": ("design", "T_MC", "NaN"),
    "config.sr missing": ("config", "sr", None),
    "config.mission a number": ("config", "mission", "3"),
    "design missing": ("design", None, None),
    "deep JSON": ("config", "noise", "[" * 100_000),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_METADATA))
def test_malformed_metadata_is_one_line_in_every_tool(base, tmp_path, drain, case):
    data, log = base
    name, key, value = MALFORMED_METADATA[case]
    path = tmp_path / "meta.mcap"
    path.write_bytes(with_metadata(log, name, key, value))
    outcomes = _each_tool(path, tmp_path, drain)
    assert outcomes["report"].kind == "error" and "log" in outcomes["report"].detail
    assert outcomes["export-tlog"].kind == "ok"  # the raw frames do not depend on the metadata


def test_malformed_metadata_through_the_cli(base, tmp_path):
    _, log = base
    for case, fragment in (("P not square", "12 x 12"), ("dt 0", "dt_control_s")):
        name, key, value = MALFORMED_METADATA[case]
        path = tmp_path / f"{case.replace(' ', '_')}.mcap"
        path.write_bytes(with_metadata(log, name, key, value))
        assert fragment in _one_line_error(run_sr_mav("report", str(path))), case


PNORM = '{{"t_s": {t}, "pnorm": {p}, "phase": "SC", "sp_x": 1, "sp_y": 1, "sp_z": -1, "rho_s": 0.0012, "rho_m": 0.01}}'
MALFORMED_MESSAGES = {
    "missing key": ("/sr/pnorm", b'{"t_s": 0.5, "phase": "SC", "sp_x": 1, "sp_y": 1, "sp_z": -1}', "pnorm"),
    "pnorm a string": ("/sr/pnorm", PNORM.format(t=0.5, p='"0.1"').encode(), "pnorm"),
    "NaN t_s": ("/sr/pnorm", PNORM.format(t="NaN", p=0.1).encode(), "t_s"),
    "a list": ("/sr/pnorm", b"[1, 2, 3]", "list"),
    "estimate null": ("/fc/estimate", json.dumps({"t_s": 0.5, **dict.fromkeys(STATE_FIELDS, 0.0), "x": None}).encode(),
                      "x = None"),
    "event tick text": ("/sr/events", b'{"tick": "170", "kind": "checkpoint", "value": 0.1, "detail": ""}', "tick"),
    "event value text": ("/sr/events", b'{"tick": 170, "kind": "checkpoint", "value": "big"}', "value"),
    "a 320-KB record": ("/sr/pnorm", json.dumps({"t_s": random.Random(0).randbytes(160_000).hex()}).encode(),
                        "limit"),
    "deep": ("/sr/events", b"[" * (MAX_JSON_DEPTH + 2) + b"]" * (MAX_JSON_DEPTH + 2), "deeper"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_MESSAGES))
def test_malformed_messages_are_one_line_naming_the_record(base, tmp_path, drain, case):
    _, log = base
    topic, payload, fragment = MALFORMED_MESSAGES[case]
    path = tmp_path / "msg.mcap"
    path.write_bytes(with_payload(log, topic, 3, payload))
    outcomes = _each_tool(path, tmp_path, drain)
    assert outcomes["report"].kind == "error", outcomes["report"]
    assert topic in outcomes["report"].detail and fragment in outcomes["report"].detail


@pytest.mark.parametrize("where", ["message", "metadata"])
def test_a_50_mb_bracket_payload_is_refused_at_once_through_the_cli(base, tmp_path, where):
    """50 MB of ``[`` (which would make the JSON parser recurse): as a message its chunk is over the chunk limit,
    as a metadata value it is over the JSON limit; refused before any parsing, one line."""
    _, log = base
    path = tmp_path / "brackets.mcap"
    brackets = "[" * (50 << 20)
    path.write_bytes(with_payload(log, "/sr/pnorm", 3, brackets.encode()) if where == "message"
                     else with_metadata(log, "config", "noise", brackets))
    t0 = time.perf_counter()
    line = _one_line_error(run_sr_mav("report", str(path)))
    assert ("over the 1.0 MiB limit" if where == "metadata" else "over the 1.0 MiB a log chunk") in line
    assert time.perf_counter() - t0 < 20


@pytest.mark.parametrize("kind", ["checkpoint", "rollback"])
def test_an_event_without_its_value_or_detail_is_taken_as_null(base, tmp_path, drain, kind):
    """Found by the bench: a checkpoint or rollback event with no ``value`` key (KeyError in report and what-if)."""
    _, log = base
    nth = 2 if kind == "checkpoint" else 3  # the base's events: mode, armed, checkpoint, rollback, restored
    path = tmp_path / "event.mcap"
    path.write_bytes(with_payload(log, "/sr/events", nth, json.dumps({"tick": 170 + 20 * (nth - 2),
                                                                       "kind": kind}).encode()))
    outcomes = _each_tool(path, tmp_path, drain)
    assert outcomes["report"].kind == "ok" and outcomes["what-if"].kind == "ok"


def test_an_estimate_beyond_float32_is_one_line_in_the_what_if(base, tmp_path, drain):
    """Found by the bench: 1e300 is a finite double, inf as the float32 the companion saw (the governor raised
    ValueError on the NaN alpha it made)."""
    _, log = base
    ids = log.topic_ids("/fc/estimate")
    at = next(i for i, m in enumerate(log.messages) if m[0] in ids and b'"t_s": 1.7,' in m[4])  # the decision's
    rec = json.loads(log.messages[at][4])
    payload = json.dumps({**rec, "x": 1e300}).encode()
    path = tmp_path / "huge.mcap"
    path.write_bytes(with_payload(log, "/fc/estimate", sum(m[0] in ids for m in log.messages[:at]), payload))
    outcome = _each_tool(path, tmp_path, drain)["what-if"]
    assert outcome.kind == "error" and "beyond any flight" in outcome.detail, outcome


def test_companion_values_that_are_not_numbers_are_not_the_report(base, tmp_path, drain):
    """A NAMED_VALUE_FLOAT the companion sent as NaN is logged as null: not a report value, and no error."""
    _, log = base
    payload = b'{"time_boot_ms": 0, "name": "SR_START", "value": null, "_link": "companion", "_dir": "rx"}'
    path = tmp_path / "nv.mcap"
    path.write_bytes(with_payload(log, "/mavlink/decoded/NAMED_VALUE_FLOAT", 0, payload))
    assert run_tool("report", path, tmp_path, drain.port).kind == "ok"


def test_json_limits():
    assert load_json(b'{"a": [1, {"b": 2}]}', "x") == {"a": [1, {"b": 2}]}
    assert load_json(b"[" * MAX_JSON_DEPTH + b"]" * MAX_JSON_DEPTH, "x") is not None
    for bad in (b"[" * (MAX_JSON_DEPTH + 1) + b"]" * (MAX_JSON_DEPTH + 1), b"[" * 5000 + b"]" * 5000,
                b" " * (MAX_PAYLOAD_BYTES + 1)):
        with pytest.raises(LogRejected):
            load_json(bad, "x")
    with pytest.raises(ValueError):
        load_json(b"{not json", "x")


# --- the fuzz, CI-sized ----------------------------------------------------------------------------
def test_a_seeded_fuzz_of_mutated_logs_gives_no_traceback_and_no_hang(tiny, tmp_path):
    """28 files (4 of each mutation kind) through the four tools: ok or one line, each in under 20 s
    (``bench/bench_fuzz_logs.py`` runs 10,000)."""
    data, log = tiny
    result = run_all(mutations(data, log, FUZZ_FILES, seed=11, bomb_bytes=16 << 20), tmp_path)
    assert not result["failures"], result["failures"][:3]
    assert result["files"] == FUZZ_FILES
    for tool, counts in result["counts"].items():
        assert counts["ok"] + counts["error"] == FUZZ_FILES, (tool, counts)
        assert counts["error"] > 0 and (counts["ok"] > 0 or tool == "what-if"), (tool, counts)  # both paths taken
        # (0.4 s of flight hold no decision: the what-if says so, one line)


@FAST
@given(at=st.integers(min_value=0, max_value=10**9))
def test_a_cut_at_any_byte_is_a_truncated_report_or_one_line(tiny, tmp_path, drain, at):
    data, _ = tiny
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:at % (len(data) + 1)])
    for tool in ("report", "export-tlog"):
        outcome = run_tool(tool, path, tmp_path, drain.port)
        assert outcome.kind in ("ok", "error"), outcome.detail


@FAST
@given(flips=st.lists(st.tuples(st.integers(min_value=0), st.integers(min_value=0, max_value=255)), min_size=1,
                      max_size=6))
def test_bytes_overwritten_anywhere_give_a_report_or_one_line(tiny, tmp_path, drain, flips):
    data, _ = tiny
    mutated = bytearray(data)
    for at, value in flips:
        mutated[at % len(mutated)] = value
    path = tmp_path / "flipped.mcap"
    path.write_bytes(bytes(mutated))
    for tool in ("report", "export-tlog"):
        outcome = run_tool(tool, path, tmp_path, drain.port)
        assert outcome.kind in ("ok", "error"), outcome.detail


def test_the_good_logs_report_is_unchanged_by_the_checks(flight):
    """The checks refuse nothing sr-mav writes: the flight reports its cycle, clean."""
    out = run_sr_mav("report", str(flight), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert not report["truncated"] and report["companion_report"] and report["audit"]["ok"]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
