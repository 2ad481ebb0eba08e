"""``sr-mav report`` on the companion's own log (``sr-mav companion --log``): the governor-only audit on its estimate.

The log comes from a real flight: ``sr-mav sim --no-sr`` (a stock autopilot: the SR commands are answered
UNSUPPORTED) and ``sr-mav companion --log`` over localhost UDP in lockstep, on a short mission. The report,
read from the log alone, must agree with the companion's live summary, and every step the supervisor took
must pass the SC test it was taken on. A real ArduCopter flies the same check when its binary is present.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autopilots import SKIP_ARDUPILOT, arducopter, find_ardupilot  # noqa: E402
from sitl import WORKDIR, free_port, process, run_sr_mav, sr_mav_cmd  # noqa: E402

SHORT_MISSION = """
[mission]
start = [1.0, 1.0, 1.0]
goal = [2.0, 2.0, 2.0]
max_time_s = 120.0
"""


@pytest.fixture(scope="module")
def companion_log(tmp_path_factory) -> tuple[Path, dict]:
    """A companion log of a governor-only flight against our sim as a stock autopilot, and its live summary."""
    folder = tmp_path_factory.mktemp("companion-log")
    config = folder / "short.toml"
    config.write_text(SHORT_MISSION)
    log = folder / "companion.mcap"
    port = free_port()
    with process("sim", "--no-sr", "--seed", "3", "--clock", "lockstep", "--config", str(config),
                 "--companion", f"udpout:127.0.0.1:{port}", "--gcs", "none"):
        out = subprocess.run(sr_mav_cmd("companion", "--connect", f"udpin:127.0.0.1:{port}", "--clock", "lockstep",
                                        "--config", str(config), "--log", str(log), "--json"),
                             capture_output=True, text=True, timeout=180, cwd=WORKDIR)
    assert out.returncode == 0, out.stderr[-2000:]
    return log, json.loads(out.stdout)


def _report(*args: str) -> dict:
    out = run_sr_mav("report", *args, "--json")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert len(out.stdout.strip().splitlines()) == 1  # exactly one JSON object
    return json.loads(out.stdout)


def _check_against_live(report: dict, live: dict, truth: bool = False) -> None:
    """``truth``: the autopilot sent SIM_STATE (a SITL in real time), so the safety figures are on truth."""
    assert report["source"] == "companion" and report["ground_truth"] is truth
    assert report["sr_commands"] is False and live["sr_commands"] is False
    for key in ("cycles", "reached_goal", "mission_time_s", "governor"):
        assert report[key] == live[key], key
    assert report["alpha_mean"] == pytest.approx(live["alpha_mean"], rel=1e-6)  # SR_ALPHA travels as float32
    audit = report["audit"]
    assert audit["ground_truth"] is truth and audit["mission_start_from"] == "companion report"
    assert audit["cycles"] == live["cycles"] == len(audit["rows"])
    assert audit["steps_from_wire"] == 0  # every governor-only step is on /companion/sr_commands
    assert [r["kind"] for r in audit["rows"]] == ["checkpoint"] + ["step"] * (live["cycles"] - 1)
    for row in audit["rows"]:  # the supervisor steps only when T_est has passed and the SC condition holds
        assert row["t_est_ok"] and row["sc_condition_ok"], row
        assert row["sc_test_pnorm"] <= audit["timing"]["rho_s"]
        assert row["complete"] and row["mc_samples"] >= audit["timing"]["n_mc"] * 3 // 4  # ~all ticks seen
    assert audit["sc_test_failed"] == 0 and audit["no_estimate"] == 0


def test_the_report_of_a_companion_log_agrees_with_the_live_summary(companion_log):
    log, live = companion_log
    report = _report(str(log))
    _check_against_live(report, live)
    assert report["profile"] and report["autopilot_url"].startswith("udpin:")
    assert not report["truncated"] and report["companion_report"]
    assert report["final_error_m"] < 0.2 and not report["left_safe_set"]


def test_the_text_report_says_it_has_no_ground_truth(companion_log):
    log, _ = companion_log
    out = run_sr_mav("report", str(log))
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert "governor-only audit on the companion's estimate: no ground truth" in out.stdout
    assert "CLEAN on the estimate" in out.stdout
    from sr_mav.logs.companion_report import companion_report
    from sr_mav.logs.companion_report_output import format_companion_audit
    from sr_mav.logs.report_output import format_summary

    summary, audit, _ = companion_report(str(log))
    text = format_summary(summary) + "\n" + format_companion_audit(audit)
    numbers = re.findall(r"\d*\.\d+(?:e[-+]?\d+)?", text)  # none with more than 6 significant digits
    assert numbers and not [n for n in numbers if len(n.split("e")[0].replace(".", "").lstrip("0")) > 6]


@pytest.mark.parametrize("fraction", [0.3, 0.7])
def test_a_truncated_companion_log_is_reported_as_truncated(companion_log, tmp_path, fraction):
    log, live = companion_log
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    report = _report(str(cut))
    assert report["truncated"] and not report["companion_report"] and report["mission_time_s"] is None
    assert report["audit"]["mission_start_from"] != "companion report"
    assert report["cycles"] < live["cycles"]
    assert all(r["sc_condition_ok"] is not False for r in report["audit"]["rows"])


def test_report_out_writes_the_files_once_and_never_overwrites(companion_log, tmp_path):
    log, live = companion_log
    out_dir = tmp_path / "out"
    first = run_sr_mav("report", str(log), "--out", str(out_dir))
    assert first.returncode == 0, first.stderr[-2000:]
    names = sorted(p.name for p in out_dir.iterdir())
    assert names == ["audit.csv", "pnorm_estimate.png", "summary.json", "xyz_estimate.png"]
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["cycles"] == live["cycles"] and len(summary["audit"]["rows"]) == live["cycles"]
    assert len((out_dir / "audit.csv").read_text().splitlines()) == 1 + live["cycles"]
    before = {p.name: p.stat().st_mtime_ns for p in out_dir.iterdir()}
    again = run_sr_mav("report", str(log), "--out", str(out_dir))
    assert again.returncode == 2 and "Traceback" not in again.stderr
    assert "never overwrites" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert {p.name: p.stat().st_mtime_ns for p in out_dir.iterdir()} == before
    forced = run_sr_mav("report", str(log), "--out", str(out_dir), "--force", "--json")
    assert forced.returncode == 0 and json.loads(forced.stdout)["cycles"] == live["cycles"]


def _fly_arducopter(tmp_path: Path, name: str, applet=None) -> tuple[dict, dict]:
    """The short mission on a fresh ArduCopter (with the applet if given): the live summary, the log's report."""
    config = tmp_path / "short.toml"
    config.write_text(SHORT_MISSION)
    log = tmp_path / f"{name}.mcap"
    with arducopter(tmp_path / name, applet=applet) as ap:
        out = subprocess.run(sr_mav_cmd("companion", "--connect", ap.url, "--profile", "ardupilot", "--config",
                                        str(config), "--governor", "baseline", "--land", "--log", str(log), "--json"),
                             capture_output=True, text=True, timeout=180, cwd=WORKDIR)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout), _report(str(log))


@pytest.mark.skipif(find_ardupilot() is None, reason=SKIP_ARDUPILOT)
def test_the_report_of_a_companion_log_on_arducopter(tmp_path):
    live, report = _fly_arducopter(tmp_path, "ap")
    _check_against_live(report, live, truth=True)
    assert report["profile"] == "ardupilot" and report["companion_report"]
    audit = report["audit"]  # governor-only, and every step's T_MC window and cycle also on SIM_STATE's truth
    assert audit["source"] == "estimate and truth" and audit["truth_samples"] > 100
    for row in audit["rows"]:
        assert row["mc_truth_samples"] >= 5 and row["mc_max_truth"] <= row["cycle_max_truth"], row
    assert report["max_pnorm_mc"] == max(r["mc_max_truth"] for r in audit["rows"])
    assert report["safety_violations"] == sum(r["mc_max_truth"] > audit["timing"]["rho_m"] for r in audit["rows"])
    assert report["max_pnorm_mc_estimate"] == max(r["mc_max"] for r in audit["rows"])


def test_a_companion_log_without_its_design_is_one_line(tmp_path):
    from sr_mav.logs.recorder import LOG_FORMAT_VERSION, FlightRecorder

    path = tmp_path / "no-design.mcap"
    rec = FlightRecorder(path, {"run": {"format_version": LOG_FORMAT_VERSION, "role": "companion",
                                        "dt_control_s": "0.01"}})
    rec.json("/companion/sr_commands", "sr_mav.SRCommand",
             {"fc_tick": 170, "kind": "step", "cycle": 1, "setpoint": [1.0, 1.0, -1.0], "alpha": 0.07}, t_ns=1)
    rec.close()
    out = run_sr_mav("report", str(path))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines() == [out.stderr.strip()] and "no SR audit" in out.stderr


def test_summary_from_log_reads_a_companion_log_too(companion_log):
    from sr_mav.logs.report import summary_from_log

    log, live = companion_log
    summary = summary_from_log(log)
    assert summary["source"] == "companion" and summary["cycles"] == live["cycles"]
    assert summary["reached_goal"] == live["reached_goal"] and summary["mission_time_s"] == live["mission_time_s"]


# --- full SR onboard: the autopilot's own MC windows (SR_EVENT) and truth (SIM_STATE) ----------------------
ORIGIN_E7 = (-353632621, 1491652374, 584.09)  # ArduCopter SITL's EKF origin (CMAC), as GPS_GLOBAL_ORIGIN says
EVENT = {"checkpoint": 1, "rollback": 2, "restored": 3, "protected_timer": 4, "failsafe": 5}


@pytest.fixture(scope="module")
def companion_metadata(tmp_path_factory) -> dict:
    """The metadata ``sr-mav companion --log`` writes (default configuration and design), read back."""
    from sr_mav.config import SRMavConfig
    from sr_mav.control.design import build_design
    from sr_mav.logs.companion_log import open_companion_log
    from sr_mav.logs.log_reader import LogStream

    path = tmp_path_factory.mktemp("companion-meta") / "meta.mcap"
    config = SRMavConfig()
    open_companion_log(str(path), config, build_design(config), "baseline", "udpin:127.0.0.1:1", "ardupilot").close()
    stream = LogStream(path)
    list(stream.messages())
    return stream.metadata


class AppletFlight:
    """A companion log of an applet flight, written record by record with the project's recorder: the decoded
    frames as ``sr-mav companion --log`` records them (rx from the autopilot, tx its own), at chosen times."""

    def __init__(self, path: Path, metadata: dict):
        from sr_mav.logs.recorder import FlightRecorder

        self.rec = FlightRecorder(path, metadata)
        self.t_ns = 0

    def frame(self, name: str, fields: dict, direction: str = "rx") -> None:
        self.t_ns += 1_000
        self.rec.json(f"/mavlink/decoded/{name}", f"mavlink.{name}",
                      {**fields, "_link": "fc", "_dir": direction, "_sysid": 1, "_compid": 1}, t_ns=self.t_ns)

    def estimate(self, t_ms: int, x) -> None:
        self.frame("LOCAL_POSITION_NED", dict(zip(("time_boot_ms", "x", "y", "z", "vx", "vy", "vz"), (t_ms, *x[:6]))))
        self.frame("ATTITUDE", dict(zip(("time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed",
                                         "yawspeed"), (t_ms, *x[6:]))))

    def origin(self) -> None:
        lat, lon, alt = ORIGIN_E7
        self.frame("GPS_GLOBAL_ORIGIN", {"latitude": lat, "longitude": lon, "altitude": round(alt * 1000),
                                         "time_usec": 0})

    def truth(self, x):
        """SIM_STATE of the state ``x`` (NED from the origin), degE7 as ArduPilot's ``Location::offset``;
        returns the state it carries (the position on the 1e-7 degree grid)."""
        import math

        lat0, lon0, alt0 = ORIGIN_E7
        scale_m = 0.011131884502145034
        dlat = round(x[0] / scale_m)
        east_m = scale_m * math.cos(math.radians((lat0 + dlat / 2) * 1e-7))
        dlon = round(x[1] / east_m)
        self.frame("SIM_STATE", {"roll": x[6], "pitch": x[7], "yaw": x[8], "xgyro": x[9], "ygyro": x[10],
                                 "zgyro": x[11], "alt": alt0 - x[2], "vn": x[3], "ve": x[4], "vd": x[5],
                                 "lat_int": lat0 + dlat, "lon_int": lon0 + dlon})
        carried = x.copy()
        carried[:2] = dlat * scale_m, dlon * east_m
        return carried

    def event(self, t_ms, code) -> None:
        self.frame("NAMED_VALUE_INT", {"time_boot_ms": t_ms, "name": "SR_EVENT",
                                       "value": EVENT.get(code, code)})

    def checkpoint(self, tick: int, cycle: int, sp) -> None:
        self.t_ns += 1_000
        self.rec.json("/companion/sr_commands", "sr_mav.SRCommand", {"fc_tick": tick, "kind": "checkpoint",
                      "cycle": cycle, "setpoint": [float(v) for v in sp[:3]], "alpha": 0.07}, t_ns=self.t_ns)

    def report(self, start: int, end: int, cycles: int) -> None:
        for name, value in (("SR_START", start), ("SR_END", end), ("SR_DONE", 1), ("SR_CYCLES", cycles)):
            self.frame("NAMED_VALUE_INT", {"time_boot_ms": end * 10, "name": name, "value": value}, "tx")
        self.frame("STATUSTEXT", {"severity": 6, "text": "governor: baseline"}, "tx")

    def close(self) -> None:
        self.rec.close()


def _design_p(metadata: dict):
    import numpy as np

    return np.array(json.loads(metadata["design"]["P"]))


def _applet_flight(path: Path, metadata: dict, truth: bool = True, open_last: bool = True,
                   hostile: bool = False) -> dict:
    """Three cycles of 10-ms estimates (and 20-ms SIM_STATE truth): cycle 1 a 200-ms window ended by the
    rollback, with a truth excursion in it; cycle 2 ended by the protected timer after 260 ms, its event frame
    arriving 200 ms late; cycle 3 never rolled back (open at the end), unless ``open_last`` is False. Spikes
    in vx on both sides of every window's end; an SR_EVENT with an unknown code and a malformed one between.
    Returns what the report must find."""
    import numpy as np

    from sr_mav.vehicle.frames import paper_to_ned

    flight = AppletFlight(path, metadata)
    sp = [np.zeros(12) for _ in range(4)]
    sp[0][:3] = paper_to_ned((1.0, 1.0, 1.0))
    for i in range(1, 4):
        sp[i] = sp[i - 1].copy()
        sp[i][:3] += (0.05, 0.05, -0.05)
    steps = {280: 1, 480: 2, 680: 3}                   # decision tick -> cycle
    taken = {2830: 1, 4830: 2, 6830: 3}                # the autopilot's checkpoint (ms) -> cycle
    est_spike = {2900: 0.10, 3100: 0.30, 5080: 0.12, 5100: 0.20, 7000: 0.05}
    truth_spike = {2960: 0.20, 3200: 0.25}
    late = []                                          # frames to write once the estimates are past a time
    p = _design_p(metadata)
    truth_pnorm = {}                                   # ms -> ||x - x_sp||_P^2 of the truth logged then
    if truth:
        flight.origin()
    flight.event(900, 3)  # a restore with no rollback before it (a log that starts mid-cycle)
    cycle = 0
    for t in range(1000, 7510, 10):
        tick = t // 10
        if tick in steps:
            flight.checkpoint(tick, steps[tick], sp[steps[tick]])
        if t in taken:
            cycle = taken[t]
        x = sp[cycle].copy()
        x[3] = est_spike.get(t, 0.0)
        flight.estimate(t, x)
        if truth and t % 20 == 0:
            xt = sp[cycle].copy()
            xt[3] = truth_spike.get(t, 0.0)
            e = flight.truth(xt) - sp[cycle]
            truth_pnorm[t] = float(e @ p @ e)
        for when, ev_t, kind in list(late):
            if t >= when:
                flight.event(ev_t, kind)
                late.remove((when, ev_t, kind))
        if t - 10 in taken:                              # each checkpoint event a tick after its moment
            flight.event(t - 10, "checkpoint")
        if t == 3030:
            flight.event(3030, "rollback")
        if t == 3040:
            flight.event(3040, "restored")
        if t == 5090:  # the protected timer's frames arrive 200 ms late, after the restore that follows it
            late += [(5290, 5100, "restored"), (5300, 5090, "protected_timer")]
        if t == 5500:
            flight.event(5500, 42)                      # a code the report does not know
            flight.event(None, "rollback")              # no time (NaN on the wire)
            flight.event(5600, "garbage")
        if t == 7100 and not open_last:
            flight.event(7100, "rollback")
        if hostile and t == 6000:
            flight.frame("SIM_STATE", {"lat_int": None, "alt": "high"})
            flight.frame("ATTITUDE", {"time_boot_ms": None, "roll": 0.0})
            flight.estimate(6005, [1e300] * 12)                # its square overflows: not an estimate
            flight.frame("NAMED_VALUE_INT", {"time_boot_ms": 2 ** 40, "name": "SR_EVENT", "value": True})
            flight.frame("NAMED_VALUE_INT", {"name": ["SR_EVENT"], "value": 1})
            flight.event(5990, "rollback")              # out of order: before a checkpoint it cannot end
            flight.frame("GPS_GLOBAL_ORIGIN", {"latitude": 10 ** 12, "longitude": 0, "altitude": 0})
    flight.frame("NAMED_VALUE_INT", {"time_boot_ms": 7000, "name": "SR_APPLET", "value": 10000})
    flight.report(100, 750, 3)
    flight.close()
    return {"p_vx": p[3, 3], "sp": sp, "truth": truth_pnorm}


def _near(value: float):
    """Equal as the report computes it: from the states kept as float32 (the wire's precision)."""
    return pytest.approx(value, rel=1e-6, abs=1e-9)


def _max_between(pnorms: dict, lo_ms: int, hi_ms: int) -> float:
    return max(v for t, v in pnorms.items() if lo_ms <= t <= hi_ms)


def _applet_report(path: Path) -> tuple[dict, dict]:
    from sr_mav.logs.companion_report import companion_report

    summary, audit, _ = companion_report(path)
    return summary, audit


def test_the_autopilot_windows_replace_the_replayed_ones(companion_metadata, tmp_path):
    path = tmp_path / "applet.mcap"
    flight = _applet_flight(path, companion_metadata)
    summary, audit = _applet_report(path)
    p_vx = flight["p_vx"]
    assert audit["sr_events"] and audit["sr_applet"] == "1.0.0" and audit["ground_truth"]
    assert audit["truth_origin"] == "GPS_GLOBAL_ORIGIN" and audit["truth"] == "SIM_STATE"
    rows = audit["rows"]
    assert [r["cycle"] for r in rows] == [1, 2, 3]
    one, two, three = rows
    # cycle 1: from its checkpoint to the rollback command, 200 ms; the estimate's spike at 3100 ms is after it
    assert (one["cp_ms"], one["rb_ms"], one["resume_ms"], one["mc_ms"]) == (2830, 3030, 3040, 200)
    assert one["rollback_by"] == "command" and one["cp_age_ms"] == 30 and one["complete"]
    assert one["mc_max"] == _near(p_vx * 0.10 ** 2) and one["mc_ok"]
    truth = flight["truth"]
    assert one["mc_max_truth"] == _near(_max_between(truth, 2830, 3030))
    assert one["mc_max_truth"] == pytest.approx(p_vx * 0.20 ** 2, rel=0.05)  # the spike (degE7: ~1 cm off)
    assert one["mc_truth_ok"] is False and "mc_max_truth" in one["findings"]
    assert one["cycle_max_truth"] == _near(_max_between(truth, 2830, 4829))  # after the window
    assert one["cycle_max_truth"] == pytest.approx(p_vx * 0.25 ** 2, rel=0.05)
    assert two["mc_max_truth"] == _near(_max_between(truth, 4830, 5090))
    assert one["truth_pnorm_at_cp"] == _near(truth[2820])  # point A: the last truth before it
    assert one["mc_samples"] == 21 and one["mc_truth_samples"] == 10  # 2830 .. 3030 ms: every 10 and 20 ms
    # cycle 2: the protected timer, 260 ms, logged 200 ms late and after its restore: 5080 in, 5100 out
    assert (two["cp_ms"], two["rb_ms"], two["mc_ms"], two["rollback_by"]) == (4830, 5090, 260, "protected_timer")
    assert two["resume_ms"] == 5100 and two["complete"]
    assert two["mc_max"] == _near(p_vx * 0.12 ** 2)
    # cycle 3: no rollback before the log ends: open, its maximum up to the mission's end
    assert three["rb_ms"] is None and three["mc_ms"] is None and not three["complete"]
    assert "open_window" in three["findings"]
    assert three["mc_max"] == _near(p_vx * 0.05 ** 2)
    assert audit["mc_windows"] == 3 and audit["open_windows"] == 1 and audit["all_rolled_back"] is False
    assert (audit["mc_ms_min"], audit["mc_ms_median"], audit["mc_ms_max"]) == (200, 230.0, 260)
    assert audit["mc_longer_than_t_mc"] == 1
    assert audit["rollbacks_by_command"] == 1 and audit["protected_timer_firings"] == 1
    assert audit["mc_above_rho_m_truth"] == 1 and audit["mc_above_rho_m"] == 0
    assert audit["unknown_events"] == 1 and audit["malformed_events"] == 2
    assert audit["restored_without_rollback"] == 1 and audit["out_of_order_events"] == 1
    assert audit["not_taken"] == 0 and audit["unmatched_windows"] == 0
    assert audit["truth_period_ms"] == 20 and audit["outside_e1_truth_s"] == 0
    # the summary: the FC report's keys with their meanings there, on truth
    assert summary["ground_truth"] and summary["safety_violations"] == 1
    assert summary["max_pnorm_mc"] == one["mc_max_truth"]
    assert summary["max_pnorm_mc_estimate"] == _near(p_vx * 0.12 ** 2)
    assert summary["protected_timer_rollbacks"] == 1 and summary["sr_applet"] == "1.0.0"
    assert summary["final_error_m"] == pytest.approx(float(((flight["sp"][3][:3] - [5, 5, -5]) ** 2).sum()) ** 0.5,
                                                     abs=0.02)


def test_every_checkpoint_rolled_back_without_truth(companion_metadata, tmp_path):
    path = tmp_path / "applet-no-truth.mcap"
    flight = _applet_flight(path, companion_metadata, truth=False, open_last=False)
    summary, audit = _applet_report(path)
    assert audit["sr_events"] and not audit["ground_truth"] and audit["truth"] is None
    assert audit["open_windows"] == 0 and audit["all_rolled_back"]
    assert audit["rows"][2]["rb_ms"] == 7100 and audit["rows"][2]["mc_truth_samples"] == 0
    assert all(r["mc_max_truth"] is None for r in audit["rows"])
    assert not summary["ground_truth"] and summary["safety_violations"] == 0
    assert summary["max_pnorm_mc"] == summary["max_pnorm_mc_estimate"] == pytest.approx(flight["p_vx"] * 0.12 ** 2)


def test_the_text_report_of_an_applet_flight_says_where_its_windows_and_truth_come_from(companion_metadata,
                                                                                        tmp_path):
    path = tmp_path / "applet.mcap"
    _applet_flight(path, companion_metadata)
    out = run_sr_mav("report", str(path))
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    text = out.stdout
    assert ("full SR with the autopilot's sr_fc applet: MC windows from its SR_EVENTs; truth from SIM_STATE"
            in text) and "governor-only" not in text
    assert "1 ended by the rollback command, 1 by the protected timer; 1 OPEN" in text
    assert "length min/median/max 200/230/260 ms" in text
    assert "MC windows above rho_m: 1 on truth, 0 on the estimate" in text
    assert "1 with an unknown code, 2 malformed" in text
    assert "FINDINGS on truth and the estimate (see above): protocol violations and safety violations" in text
    out_dir = tmp_path / "out"
    again = run_sr_mav("report", str(path), "--json", "--out", str(out_dir))
    assert again.returncode == 0, again.stderr[-2000:]
    assert json.loads(again.stdout)["audit"]["rows"][1]["rollback_by"] == "protected_timer"
    assert sorted(p.name for p in out_dir.iterdir()) == ["audit.csv", "pnorm_estimate.png", "summary.json",
                                                         "xyz_estimate.png"]


def test_a_hostile_or_cut_applet_log_is_a_report_or_one_line(companion_metadata, tmp_path):
    path = tmp_path / "hostile.mcap"
    _applet_flight(path, companion_metadata, hostile=True)
    summary, audit = _applet_report(path)
    assert audit["rollback_without_checkpoint"] == 1 and audit["malformed_events"] == 3  # a list name: no event
    assert audit["truth_origin"] == "GPS_GLOBAL_ORIGIN" and audit["rows"][1]["rb_ms"] == 5090
    assert summary["max_pnorm_estimate"] < 1.0
    whole = run_sr_mav("report", str(path))
    assert whole.returncode == 0 and not whole.stderr, whole.stderr[-2000:]  # not even a numpy warning
    data = path.read_bytes()
    for fraction in (0.05, 0.5, 0.8, 0.97):
        cut = tmp_path / f"cut-{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        out = run_sr_mav("report", str(cut), "--json")
        assert "Traceback" not in out.stderr, out.stderr[-2000:]
        if out.returncode == 2:  # cut before the metadata: one line
            assert len(out.stderr.strip().splitlines()) == 1
            continue
        assert out.returncode == 0, out.stderr[-2000:]
        report = json.loads(out.stdout)
        assert report["truncated"] and report["audit"].get("open_windows", 0) <= 1


def test_sim_state_becomes_the_truth_in_mission_coordinates():
    import numpy as np

    from sr_mav.logs.companion_report import SimStateTruth

    truth = SimStateTruth(np.array([1.0, 0.0, 0.0]))
    lat0, lon0, alt0 = ORIGIN_E7
    record = {"lat_int": lat0 + 898, "lon_int": lon0 + 1097, "alt": alt0 + 2.5, "vn": 0.1, "ve": -0.2, "vd": 0.3,
              "roll": 0.01, "pitch": -0.02, "yaw": 0.03, "xgyro": 0.4, "ygyro": 0.5, "zgyro": 0.6}
    lpos = {"x": 0.2, "y": 0.0, "z": -1.0}
    first = truth.state(record, lpos)  # no origin heard: the estimate's position at the first SIM_STATE
    assert truth.source == "first SIM_STATE vs LOCAL_POSITION_NED"
    assert first[:3] == pytest.approx([0.2 - 1.0, 0.0, -1.0])
    truth.reference("/mavlink/decoded/GPS_GLOBAL_ORIGIN", {"latitude": lat0, "longitude": lon0,
                                                          "altitude": round(alt0 * 1000)})
    x = truth.state(record, lpos)
    assert truth.source == "GPS_GLOBAL_ORIGIN"
    assert x[:3] == pytest.approx([898 * 0.011131884502145034 - 1.0, 1097 * 0.011131884502145034
                                   * np.cos(np.radians((lat0 + 449) * 1e-7)), -2.5], abs=1e-6)
    assert list(x[3:]) == pytest.approx([0.1, -0.2, 0.3, 0.01, -0.02, 0.03, 0.4, 0.5, 0.6])
    truth.reference("/mavlink/decoded/HOME_POSITION", {"latitude": lat0, "longitude": lon0, "altitude": 0,
                                                      "x": 5.0, "y": 0.0, "z": 0.0})
    assert truth.source == "GPS_GLOBAL_ORIGIN"  # the EKF origin is exact: a home does not replace it
    for bad in ({**record, "lat_int": None}, {**record, "vn": float("nan")}, {**record, "lat_int": 0, "lon_int": 0},
                {**record, "alt": True}, {k: v for k, v in record.items() if k != "zgyro"}):
        assert truth.state(bad, lpos) is None
    assert truth.refused == 5


def test_the_verdict_says_when_only_truth_has_findings():
    """Truth above rho_m while the estimate passed every check is the autopilot's estimation error: the verdict
    names it apart from a finding on the estimate, which would be the supervisor's."""
    from sr_mav.logs.companion_report_output import _autopilot_verdict

    keys = ("sc_test_failed", "no_estimate", "not_taken", "mc_above_rho_m", "outside_e1_ticks", "open_windows",
            "unknown_events", "malformed_events", "rollback_without_checkpoint", "failsafe", "mc_above_rho_m_truth",
            "outside_e1_truth_samples")
    clean = dict.fromkeys(keys, 0) | {"ground_truth": True, "truncated": False}
    assert _autopilot_verdict(clean).startswith("CLEAN on truth and the estimate")
    assert _autopilot_verdict(clean | {"mc_above_rho_m_truth": 3}).startswith("FINDINGS on truth only")
    assert _autopilot_verdict(clean | {"mc_above_rho_m": 1}).startswith("FINDINGS on truth and the estimate")
    assert _autopilot_verdict(clean | {"open_windows": 1, "mc_above_rho_m_truth": 3}).startswith(
        "FINDINGS on truth and the estimate")
    assert _autopilot_verdict(clean | {"ground_truth": False, "failsafe": 1}).startswith("FINDINGS on the estimate")
    assert _autopilot_verdict(clean | {"failsafe": 1}).endswith(": protocol violations")
    assert _autopilot_verdict(clean | {"outside_e1_ticks": 4}).endswith(": safety violations")


def test_under_attack_a_window_above_rho_m_is_the_attacks_effect_and_e1_the_criterion():
    """An attacked MC window above rho_m (on truth and the estimate) is what the attack is expected to do: the
    verdict stays CLEAN while the state is in E(1), and says so; one outside E(1) is a safety violation."""
    from sr_mav.logs.companion_report_output import _autopilot_verdict, attack_effect

    keys = ("sc_test_failed", "no_estimate", "not_taken", "outside_e1_ticks", "open_windows", "unknown_events",
            "malformed_events", "rollback_without_checkpoint", "failsafe", "outside_e1_truth_samples")
    rows = [{"attack": "attack", "mc_ok": False, "mc_truth_ok": False}, {"attack": None, "mc_ok": True}]
    attacked = dict.fromkeys(keys, 0) | {"ground_truth": True, "truncated": False, "rows": rows,
                                         "mc_above_rho_m": 1, "mc_above_rho_m_truth": 1}
    assert attack_effect(attacked) == (1, 1)
    verdict = _autopilot_verdict(attacked)
    assert verdict.startswith("CLEAN on truth and the estimate") and verdict.endswith(
        "the state in E(1) under attack (1 attacked MC windows above rho_m, the attack's expected effect)")
    assert _autopilot_verdict(attacked | {"outside_e1_truth_samples": 3}).endswith(": safety violations")
    unattacked = attacked | {"rows": [{"attack": None, "mc_ok": False, "mc_truth_ok": False}]}
    assert _autopilot_verdict(unattacked).endswith(": safety violations")
