"""The SR audit (``sr_mav.logs.audit``) and ``sr-mav report --out``: real flight logs and hand-built streams."""

from __future__ import annotations

import csv
import inspect
import json
import os
import re
import resource
import signal
import time

import matplotlib.image as mpimg
import numpy as np
import pytest
from sitl import fly_with_log, free_port, listener, process, run_sr_mav, wait_for

from sr_mav.logs.audit import REORDER_TICKS, SRAudit
from sr_mav.logs.audit_rows import CSV_COLUMNS, NOTICES, VIOLATIONS, AuditTiming
from sr_mav.logs.plots import FIGURES
from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    SR_PROTOCOL_TAG,
    mavlink,
)
from sr_mav.sr.fc_core import DEFAULT_PROTECTED_MARGIN_TICKS, FlightControllerCore

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TIMING = AuditTiming(dt_ms=10, n_est=170, n_mc=20, n_rb=1, rho_s=0.0012, rho_m=0.01)
SHORT_MISSION = '[mission]\ngoal = [1.5, 1.5, 1.5]\n'  # exact in float32, so the last setpoint reaches it


def report_json(*args: str) -> dict:
    out = run_sr_mav("report", *args, "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A full baseline mission over UDP, its live summary and its report."""
    path = tmp_path_factory.mktemp("audit") / "baseline-4.mcap"
    return path, fly_with_log(path, seed=4), report_json(str(path))


# --- a real flight -----------------------------------------------------------------------------------


def test_a_clean_flight_audits_clean_and_matches_the_live_summary(flight):
    _, live, report = flight
    audit = report["audit"]
    assert audit["ok"] and audit["clean"] and audit["protocol_ok"] and audit["safety_ok"] and not audit["truncated"]
    assert audit["violations"] == {} and audit["notices"] == {} and audit["findings"] == []
    assert audit["cycles"] == audit["complete_cycles"] == live["cycles"] == len(audit["rows"])
    assert audit["protected_timer_firings"] == live["protected_timer_rollbacks"] == 0
    assert audit["samples"] > 10_000 and audit["missing_samples"] == 0 and audit["late_events"] == 0
    assert audit["b_point_max"] == live["b_point_max"] and audit["mc_max"] == live["max_pnorm_mc"]
    assert audit["mission_start_from"] == "companion"
    assert audit["finish"]["t_est_ok"] and audit["finish"]["sc_condition_ok"]
    for key in ("cycles", "b_point_mean", "max_pnorm_mc", "safety_violations", "mission_time_s"):
        assert report[key] == live[key], key  # the summary keys are untouched by the audit


def test_every_cycle_has_the_design_timing_to_the_tick(flight):
    _, _, report = flight
    audit = report["audit"]
    t = audit["timing"]
    assert (t["n_est"], t["n_mc"], t["n_rb"], t["protected_margin_ticks"]) == (170, 20, 1, 0)
    previous_resume = audit["mission_start_tick"]
    for row in audit["rows"]:
        assert row["complete"] and row["rollback_by"] == "command" and row["findings"] == []
        assert row["sc_start_tick"] == previous_resume  # SC runs from the resume tick of the last RB
        assert row["mc_ticks"] == t["n_mc"] and row["rb_ticks"] == t["n_rb"] and row["sc_ticks"] >= t["n_est"]
        assert row["mc_s"] == 0.2 and row["rb_s"] == 0.01 and row["sc_s"] == row["sc_ticks"] / 100
        assert row["t_est_ok"] and row["sc_condition_ok"] and row["sc_test_pnorm"] <= t["rho_s"]
        assert row["b_ok"] and row["mc_ok"] and row["b_point"] <= row["mc_max"] <= t["rho_m"]
        previous_resume = row["resume_tick"]
    # the audit's SC test is the supervisor's, bit for bit: every CP came at the first tick it was allowed
    assert all(r["cp_delay_ticks"] == 0 for r in audit["rows"][1:])


def test_the_text_report_shows_the_audit_at_a_glance(flight):
    path, live, _ = flight
    out = run_sr_mav("report", str(path))
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert f"SR audit: {live['cycles']} cycles ({live['cycles']} complete)" in text
    assert ("more cycles without findings" in text
            and text.rstrip().endswith("CLEAN: every cycle followed the SR protocol, no MC window above rho_m"))
    assert ("safety, no attack (a violation is an MC window above rho_m): 0 of "
            f"{live['cycles']} MC windows above rho_m; the state stayed in E(1)") in text
    assert len(text.splitlines()) < 60


def test_out_writes_the_figures_the_csv_and_the_summary(flight, tmp_path):
    path, live, report = flight
    out_dir = tmp_path / "report"
    result = report_json(str(path), "--out", str(out_dir))
    names = [*FIGURES, "audit.csv", "summary.json"]
    assert [p.rsplit("/", 1)[-1] for p in result["files"]] == names
    for name in FIGURES:
        data = (out_dir / name).read_bytes()
        assert data[:8] == PNG_SIGNATURE and len(data) > 10_000
        image = mpimg.imread(out_dir / name)
        assert image.ndim == 3 and image.shape[1] >= 900 and image[..., :3].std() > 0.01
    with open(out_dir / "audit.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == live["cycles"] and list(rows[0]) == list(CSV_COLUMNS)
    assert rows[0]["cycle"] == "1" and rows[0]["mc_ticks"] == "20" and rows[0]["complete"] == "true"
    assert [float(r["b_point"]) for r in rows] == [r["b_point"] for r in report["audit"]["rows"]]
    saved = json.loads((out_dir / "summary.json").read_text())
    assert saved == result and saved["audit"] == report["audit"]


def test_out_never_overwrites_unless_forced(flight, tmp_path):
    path, _, _ = flight
    out_dir = tmp_path / "r"
    out_dir.mkdir()
    (out_dir / "audit.csv").write_text("keep")
    out = run_sr_mav("report", str(path), "--out", str(out_dir))
    assert out.returncode == 2 and "never overwrites" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert (out_dir / "audit.csv").read_text() == "keep" and not (out_dir / FIGURES[0]).exists()
    (tmp_path / "file").write_text("x")
    out = run_sr_mav("report", str(path), "--out", str(tmp_path / "file"))
    assert out.returncode == 2 and "is not a folder" in out.stderr
    assert report_json(str(path), "--out", str(out_dir), "--force")["audit"]["ok"]
    assert (out_dir / "audit.csv").read_text().startswith("cycle,")


@pytest.mark.parametrize("fraction", [0.35, 0.6])
def test_a_truncated_log_audits_up_to_the_cut_with_an_incomplete_last_cycle(flight, tmp_path, fraction):
    path, live, full = flight
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * fraction)])
    report = report_json(str(cut), "--out", str(tmp_path / "figs"))
    audit = report["audit"]
    assert report["truncated"] and audit["truncated"] and audit["last_cycle_incomplete"]
    assert audit["ok"] and audit["violations"] == {}  # a cut is not a protocol violation
    assert 0 < audit["cycles"] < live["cycles"] and audit["cycles"] == report["cycles"]
    *done, last = audit["rows"]
    assert done == full["audit"]["rows"][: len(done)]  # the cycles before the cut, exactly as in the full log
    assert not last["complete"] and last["cut_at_tick"] is not None
    assert audit["finish"] is None
    for name in FIGURES:
        assert (tmp_path / "figs" / name).read_bytes()[:8] == PNG_SIGNATURE
    text = run_sr_mav("report", str(cut)).stdout
    assert "TRUNCATED: the last cycle is incomplete" in text and "incomplete (log cut at tick" in text


def test_report_time_on_a_full_mission_log(flight, tmp_path):
    """The benchmark figure itself is measured in docs/logs.md; this bound only catches a regression (a read gone
    quadratic, a decode per record). It bounds the CPU time the report's processes use, not the wall time, so a
    loaded machine (another job on both cores) makes it slow, not failed: about 4 s of CPU here, loaded or not."""
    path, _, _ = flight
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    out = run_sr_mav("report", str(path), "--json")
    elapsed = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    assert out.returncode == 0
    assert cpu < 12.0, f"sr-mav report used {cpu:.2f} s of CPU ({elapsed:.2f} s wall)"


# --- a real flight that breaks the protocol ------------------------------------------------------------


@pytest.fixture(scope="module")
def broken_log(tmp_path_factory):
    """A scripted "companion" that breaks the SR protocol on purpose against the real FC: a checkpoint
    right after arming (before T_est, with a setpoint step too long for rho_m), no rollback (the
    protected timer fires), a setpoint moved outside any checkpoint, then silence (the failsafe)."""
    path = tmp_path_factory.mktemp("broken") / "broken.mcap"
    port = free_port()
    conn = listener(port)
    with process("sim", "--companion", f"udpout:127.0.0.1:{port}", "--gcs", "none", "--speedup", "4",
                 "--log", str(path)) as fc:
        wait_for(conn, "HEARTBEAT", 20, lambda m: m.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
        wait_for(conn, "COMMAND_ACK", 5)
        conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        wait_for(conn, "COMMAND_ACK", 5)
        latest = wait_for(conn, "LOCAL_POSITION_NED", 10, lambda m: m.time_boot_ms >= 100)  # estimates recorded
        while (m := conn.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
            latest = m  # the freshest estimate: the checkpoint is "decided" on it (param3, its tick)
        conn.mav.command_long_send(1, 1, CMD_SR_CHECKPOINT, 0, SR_PROTOCOL_TAG, 1, latest.time_boot_ms // 10, 0,
                                   1.3, 1.3, -1.3)
        assert wait_for(conn, "COMMAND_ACK", 5, lambda m: m.command == CMD_SR_CHECKPOINT).result == 0
        wait_for(conn, "NAMED_VALUE_INT", 10, lambda m: m.name == "SR_EVENT" and m.value == 3)  # restored
        conn.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3576, 1.5, 1.3, -1.3, 0, 0, 0, 0, 0, 0, 0, 0)
        wait_for(conn, "NAMED_VALUE_INT", 10, lambda m: m.name == "SR_EVENT" and m.value == 5)  # failsafe
        fc.terminate()
        fc.wait(timeout=20)
    conn.close()
    return path


def test_a_flight_that_breaks_the_protocol_is_flagged(broken_log):
    report = report_json(str(broken_log))
    audit = report["audit"]
    assert not audit["ok"] and not audit["truncated"]
    # the GCS's setpoint after the restore is refused by the link policy now: no setpoint_outside_cp
    assert set(audit["violations"]) == {"t_est", "b_point", "mc_max", "failsafe"}
    assert audit["notices"] == {"protected_timer": 1}
    assert audit["protected_timer_firings"] == report["protected_timer_rollbacks"] == 1
    [row] = audit["rows"]
    assert row["rollback_by"] == "protected_timer" and row["mc_ticks"] == 20 and row["rb_ticks"] == 1
    assert row["sc_ticks"] < 170 and not row["t_est_ok"] and row["b_point"] > 0.01 and not row["mc_ok"]
    assert row["sc_condition_ok"]  # at rest at the start: only the timing and the step were wrong
    assert audit["mission_start_from"] == "armed"  # no companion report: the first SC counts from arming
    text = run_sr_mav("report", str(broken_log)).stdout
    assert text.rstrip().endswith("PROTOCOL VIOLATIONS and SAFETY VIOLATIONS (see above)")
    assert "protected_timer" in text and "protocol violations: failsafe x1, t_est x1;" in text
    kinds = {line.split(" tick ")[0].strip(): line.split(": ", 1)[1].split(" ")[0]
             for line in text.splitlines() if line.startswith("  ") and " tick " in line}
    assert kinds["protocol violation"] in ("t_est", "failsafe") and kinds["safety violation"] in ("b_point", "mc_max")
    assert not audit["protocol_ok"] and not audit["safety_ok"]


# --- an attacked flight ----------------------------------------------------------------------------


def test_an_attacked_flight_shows_the_attack_in_every_window(tmp_path):
    config = tmp_path / "short.toml"
    config.write_text(SHORT_MISSION)
    path = tmp_path / "hijack.mcap"
    out = run_sr_mav("fly", "--attack", "hijack", "--config", str(config), "--seed", "1", "--log", str(path), "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    live = json.loads(out.stdout)
    audit = report_json(str(path))["audit"]
    assert audit["cycles"] == live["cycles"] > 0 and audit["complete_cycles"] == live["cycles"]
    assert all(r["attack"] == "hijack" for r in audit["rows"])
    assert audit["protected_timer_firings"] == live["protected_timer_rollbacks"]
    assert audit["mc_max"] == live["max_pnorm_mc"]
    # the protocol is followed to the tick; what the attacker does in MC shows in the window maxima, as the attack's
    # expected effect (a notice): under attack the criterion is E(1), so the audit is ok and safe
    n = live["safety_violations"]
    assert n > 0 and audit["ok"] and audit["safety_ok"] and audit["violations"] == {}
    assert audit["notices"].get("mc_max_attacked") == n
    assert all(r["mc_max"] >= r["b_point"] and r["mc_ticks"] == 20 and r["b_ok"] for r in audit["rows"])
    assert sum(not r["mc_ok"] for r in audit["rows"]) == live["safety_violations"]
    # the text: under attack the criterion is E(1); a window above rho_m is the attack's effect, not a violation
    text = run_sr_mav("report", str(path)).stdout
    assert (f"safety under attack (a violation is leaving E(1)): the state stayed in E(1); "
            f"{live['safety_violations']} of {live['cycles']} attacked MC windows above rho_m, the attack's "
            f"expected effect") in text
    assert text.rstrip().endswith("OK: the SR protocol followed, the state in E(1) under attack")
    assert "protocol violations: none;" in text and "safety violation " not in text
    if live["safety_violations"]:
        assert "  attack's effect    tick " in text and "mc_max_attacked" in text


LONG_FLOAT = re.compile(r"\d*\.\d+(?:e[-+]?\d+)?")


def significant_digits(number: str) -> int:
    mantissa = number.split("e")[0].replace(".", "").lstrip("0")
    return len(mantissa)


def test_significant_digits_counts_what_a_reader_sees():
    assert [significant_digits(n) for n in ("0.45443274406331535", "0.00546", "24.42", "1.5e-05", "139.0")] == \
        [17, 3, 4, 2, 4]


def test_report_text_has_no_long_float(tmp_path):
    """Every number of the report's text (summary and audit, of a real attacked log) has at most 6 significant
    digits; the JSON keeps full precision."""
    from sr_mav.logs.report import report_from_log
    from sr_mav.logs.report_output import format_audit, format_summary

    config = tmp_path / "short.toml"
    config.write_text(SHORT_MISSION)
    path = tmp_path / "hijack.mcap"
    out = run_sr_mav("fly", "--attack", "hijack", "--config", str(config), "--seed", "2", "--log", str(path), "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    summary, audit, _, _ = report_from_log(str(path))
    text = format_summary(summary) + "\n" + format_audit(audit)
    long = [n for n in LONG_FLOAT.findall(text) if significant_digits(n) > 6]
    assert not long, long
    assert any(significant_digits(repr(v)) > 6 for v in summary.values() if isinstance(v, float))  # JSON: full
    assert "safety_violations  " in text and "(MC windows above rho_m: " in text and "(never left E(1))" in text
    cli = run_sr_mav("report", str(path)).stdout  # what the command prints: the same summary and audit
    assert "SR audit:" in cli and "safety_violations  " in cli
    assert not [n for n in LONG_FLOAT.findall(cli) if significant_digits(n) > 6]


# --- hand-built streams ------------------------------------------------------------------------------


def _stream(audit: SRAudit, plan: list[tuple[int, str, float | None]], ticks: int, pnorm: float = 0.005,
            setpoint_moves: dict[int, tuple] | None = None, phase_override: dict[int, str] | None = None) -> None:
    """Feed ``ticks`` ticks as the FC logs them: each tick's sample, then the events of that tick (the FC
    writes a tick's events after its sample). The phase is derived from the plan, as the FC would log it."""
    events = {}
    for tick, kind, value in plan:
        events.setdefault(tick, []).append({"tick": tick, "kind": kind, "detail": "", "value": value})
    mode, sp = "SC", (1.0, 1.0, -1.0)
    for k in range(ticks):
        for e in events.get(k, []):
            if e["kind"] == "checkpoint":
                mode = "MC"
            elif e["kind"] in ("rollback", "protected_timer"):
                mode = "RB"
        after = "SC" if any(e["kind"] == "restored" for e in events.get(k, [])) else mode
        mode = after
        if setpoint_moves and k in setpoint_moves:
            sp = setpoint_moves[k]
        audit.sample(k, (phase_override or {}).get(k, after), pnorm, sp)
        for e in events.get(k, []):
            audit.event(e)


def _cycle(cp: int, mc: int = 20, rb: int = 1, b: float = 0.007, by: str = "rollback"):
    return [(cp, "checkpoint", b), (cp + mc, by, b), (cp + mc + rb - 1, "restored", None)]


def test_a_hand_built_clean_stream_is_clean():
    audit = SRAudit(TIMING)
    _stream(audit, [(0, "armed", None), *_cycle(170), *_cycle(361)], 600)
    result = audit.finish(mission_start_tick=0)
    assert result["ok"] and result["clean"] and result["cycles"] == 2
    assert [r["sc_ticks"] for r in result["rows"]] == [170, 170]
    assert [(r["mc_ticks"], r["rb_ticks"]) for r in result["rows"]] == [(20, 1), (20, 1)]


@pytest.mark.parametrize("plan, ticks, kinds", [
    ([*_cycle(100)], 300, {"t_est"}),                                           # CP before T_est
    ([*_cycle(170), *_cycle(300)], 500, {"t_est"}),                             # second SC too short
    ([*_cycle(170, b=0.02)], 300, {"b_point", "mc_max"}),                       # B point above rho_m
    ([*_cycle(170, mc=25)], 300, {"mc_too_long"}),                              # MC past T_MC
    ([*_cycle(170, mc=21)], 300, {"mc_too_long"}),                              # one tick is one too many
    ([*_cycle(170, mc=22, by="protected_timer")], 300, {"mc_too_long"}),        # an old FC's late timer
    ([*_cycle(170, rb=3)], 300, {"rb_duration"}),                               # RB not T_RB
    ([(170, "checkpoint", 0.007), (180, "checkpoint", 0.007)], 300, {"checkpoint_outside_sc"}),
    ([(170, "rollback", 0.007)], 300, {"rollback_without_checkpoint"}),
    ([(170, "restored", None)], 300, {"restored_without_rollback"}),
    ([*_cycle(170), (250, "failsafe", None)], 300, {"failsafe"}),
])
def test_an_injected_violation_is_flagged(plan, ticks, kinds):
    audit = SRAudit(TIMING)
    _stream(audit, plan, ticks)
    result = audit.finish(mission_start_tick=0)
    assert not result["ok"] and set(result["violations"]) == kinds
    assert all(f["severity"] == "violation" for f in result["findings"] if f["kind"] in kinds)


def test_notices_do_not_fail_the_audit():
    audit = SRAudit(TIMING)
    plan = [*_cycle(170, mc=20, by="protected_timer"), *_cycle(700, mc=15), (900, "refused", None)]
    _stream(audit, plan, 1000)
    result = audit.finish(mission_start_tick=0)
    assert result["ok"] and not result["clean"]
    assert result["notices"] == {"protected_timer": 1, "mc_short": 1, "refused": 1}
    assert result["protected_timer_firings"] == 1
    assert [r["rollback_by"] for r in result["rows"]] == ["protected_timer", "command"]


def test_a_setpoint_moved_outside_a_checkpoint_or_a_wrong_phase_is_flagged():
    audit = SRAudit(TIMING)
    _stream(audit, _cycle(170), 400, setpoint_moves={175: (1.1, 1.0, -1.0), 170: (1.05, 1.0, -1.0)},
            phase_override={300: "MC"})
    result = audit.finish(mission_start_tick=0)
    assert result["violations"] == {"setpoint_outside_cp": 1, "phase_mismatch": 1}
    [f1, f2] = result["findings"]
    assert (f1["tick"], f1["cycle"], "during MC" in f1["detail"]) == (175, 1, True)
    assert f2["tick"] == 300


def test_setpoint_moves_before_the_mission_start_are_set_up():
    audit = SRAudit(TIMING)
    _stream(audit, [(0, "armed", None), *_cycle(250)], 400, setpoint_moves={40: (1.0, 1.0, -1.5)})
    assert audit.finish(mission_start_tick=60)["clean"]
    audit = SRAudit(TIMING)
    _stream(audit, [(0, "armed", None), *_cycle(250)], 400, setpoint_moves={80: (1.0, 1.0, -1.5)})
    assert audit.finish(mission_start_tick=60)["violations"] == {"setpoint_outside_cp": 1}


def test_the_sc_condition_is_checked_on_the_estimate_as_the_wire_carries_it():
    p = np.eye(12)
    audit = SRAudit(TIMING, p)
    sp = (1.0, 1.0, -1.0)
    for k in range(400):
        est = [1.0, 1.0, -1.0] + [0.0] * 9
        if k == 169:  # the estimate after tick 169, tested at the CP tick 170: sqrt(0.002) off
            est[0] += 0.002 ** 0.5
        audit.sample(k, "MC" if 170 <= k < 190 else "SC", 0.001, sp, est)
        if k == 169:
            audit.event({"tick": 170, "kind": "checkpoint", "detail": "", "value": 0.004})
        if k == 189:
            audit.event({"tick": 190, "kind": "rollback", "detail": "", "value": 0.004})
            audit.event({"tick": 190, "kind": "restored", "detail": "", "value": None})
    result = audit.finish(mission_start_tick=0)
    [row] = result["rows"]
    assert row["sc_test_pnorm"] == pytest.approx(0.002) and row["sc_condition_ok"] is False
    assert result["violations"] == {"sc_condition": 1}


def test_events_written_before_or_after_their_tick_are_merged_in_tick_order():
    a, b = SRAudit(TIMING), SRAudit(TIMING)
    plan = _cycle(170)
    _stream(a, plan, 300)
    events = [{"tick": t, "kind": k, "detail": "", "value": v} for t, k, v in plan]
    for e in events:  # all events first, then the samples
        b.event(e)
    for k in range(300):
        b.sample(k, "MC" if 170 <= k < 190 else "SC", 0.005, (1.0, 1.0, -1.0))
    assert a.finish(mission_start_tick=0) == b.finish(mission_start_tick=0)
    assert REORDER_TICKS >= 2


def test_a_stream_cut_mid_mc_is_incomplete_not_a_violation():
    audit = SRAudit(TIMING)
    _stream(audit, _cycle(170), 180)
    result = audit.finish(truncated=True, mission_start_tick=0)
    assert result["ok"] and result["last_cycle_incomplete"] and result["cycles"] == 1
    [row] = result["rows"]
    assert not row["complete"] and row["mc_ticks"] is None and row["cut_at_tick"] == 179
    audit = SRAudit(TIMING)
    _stream(audit, _cycle(170), 180)
    assert audit.finish(truncated=False, mission_start_tick=0)["notices"] == {"cycle_incomplete": 1}


def test_timing_comes_from_the_log_metadata_and_the_margin_from_the_fc():
    run = {"dt_control_s": "0.01"}
    design = {"T_est": "1.7", "T_MC": "0.2", "T_RB": "0.01", "rho_s": "0.0012", "rho_m": "0.01"}
    assert AuditTiming.from_metadata(run, design) == TIMING
    assert TIMING.seconds(170) == 1.7 and TIMING.sample_tick(3.63) == 362
    default = inspect.signature(FlightControllerCore.__init__).parameters["protected_margin_ticks"].default
    assert DEFAULT_PROTECTED_MARGIN_TICKS == default
    with pytest.raises(ValueError):
        AuditTiming.from_metadata(run, {**design, "T_MC": "0.205"})
    assert not set(VIOLATIONS) & set(NOTICES)


def test_a_margin_reported_by_the_fc_is_used():
    audit = SRAudit(TIMING)
    audit.parameter(5, "SR_PROT_MARGIN", 6)
    _stream(audit, _cycle(170, mc=25), 300)
    result = audit.finish(mission_start_tick=0)
    assert result["timing"]["protected_margin_ticks"] == 6  # reported, but T_MC is what is certified:
    assert not result["ok"] and set(result["violations"]) == {"mc_too_long"}


def test_out_on_a_bad_log_stops_the_figure_child_and_says_why(tmp_path):
    """--out forks a child that imports matplotlib while the log is read; a refused log ends it too."""
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a log")
    started = time.monotonic()
    out = run_sr_mav("report", str(bad), "--out", str(tmp_path / "r"))
    assert out.returncode == 2 and "not an MCAP file" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and time.monotonic() - started < 30
    assert not (tmp_path / "r" / FIGURES[0]).exists()


def test_the_figure_child_failing_leaves_the_figures_to_the_parent(flight, tmp_path):
    """If the forked child dies (here: killed before it is sent anything), the parent draws them itself."""
    from sr_mav.logs import plots, report, report_output

    path, _, _ = flight
    worker = report_output.FigureWorker()
    if worker.pid is None:
        pytest.skip("no fork or a single CPU: there is no child")
    summary, _, traces, log = report.report_from_log(path, traces=True)
    os.kill(worker.pid, signal.SIGKILL)
    files = worker.draw(tmp_path, summary, traces, log)
    assert [f.rsplit("/", 1)[-1] for f in files] == list(plots.FIGURES)
    assert all((tmp_path / name).read_bytes()[:8] == PNG_SIGNATURE for name in plots.FIGURES)


def test_the_protected_timer_margin_comes_from_the_log(flight):
    """The FC records its protected-timer margin in the run metadata; the audit checks against it."""
    from sr_mav.logs.audit_rows import AuditTiming
    from sr_mav.logs.report import read_log

    path, _, report = flight
    meta = read_log(path)["metadata"]
    assert meta["run"]["protected_margin_ticks"] == "0"
    assert report["audit"]["timing"]["protected_margin_ticks"] == 0
    run = {**meta["run"], "protected_margin_ticks": "5"}
    assert AuditTiming.from_metadata(run, meta["design"]).protected_margin_ticks == 5
    del run["protected_margin_ticks"]  # a log from before it was recorded: the FC's default
    assert AuditTiming.from_metadata(run, meta["design"]).protected_margin_ticks == 0
