"""``sr-mav report LOG``: the mission summary and the SR audit recomputed from a flight log alone.

The FC's half comes from its own records (checkpoint events carry the B points, rollback and
protected-timer events the MC-window maxima, ``/sr/pnorm`` every tick, ``/sim/truth`` the last state);
the companion's half from what it told the FC at the end of the mission (``governor:`` STATUSTEXT and
the ``SR_*`` NAMED_VALUE messages, logged as received frames). The per-cycle SR audit
(:mod:`sr_mav.logs.audit`) is fed in the same pass from ``/sr/events``, ``/sr/pnorm`` and ``/fc/estimate``.
A truncated log is read up to its cut and the report says so.

One streaming pass in file order; only the topics used are decoded. Memory stays flat (events and one
row per SR cycle), except with ``--out``: the figures need the per-tick traces, which are then kept
in flat arrays (16 doubles a tick, about 1.8 MB for a 140-s mission).
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import traceback
from array import array
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from sr_mav.errors import UsageError
from sr_mav.logs.audit import CSV_COLUMNS, AuditTiming, SRAudit, csv_value
from sr_mav.logs.recorder import LOG_DAMAGE_ERRORS, LOG_FORMAT_VERSION, check_log_file
from sr_mav.vehicle.frames import paper_to_ned

STATE_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "p", "q", "r")
"""The fields of ``/sim/truth`` and ``/fc/estimate`` in state order (``docs/logs.md``)."""

_COMPANION_TOPICS = ("/mavlink/decoded/NAMED_VALUE_INT", "/mavlink/decoded/NAMED_VALUE_FLOAT",
                     "/mavlink/decoded/STATUSTEXT")
_PHASE_CODES = {"SC": 0, "MC": 1, "RB": 2}
AUDIT_CSV = "audit.csv"
SUMMARY_JSON = "summary.json"


class LogTraces:
    """Per-tick traces of a log, for the figures: ground truth, setpoint position, pnorm, phase."""

    def __init__(self) -> None:
        self.first_tick: int | None = None
        self.truth = array("d")
        self.setpoint = array("d")
        self.pnorm = array("d")
        self.phase = bytearray()

    def add(self, tick: int, pnorm: float, phase: str, sp: tuple, truth: list[float] | None) -> None:
        if self.first_tick is None:
            self.first_tick = tick
        n = len(self.pnorm)
        if tick < self.first_tick + n:
            return  # a repeated tick
        while tick > self.first_tick + n:  # a gap (never seen in sr-mav logs): hold the last values
            self._repeat()
            n += 1
        if truth is None:
            truth = self.truth[-12:].tolist() if n else [float("nan")] * 12
        self.truth.extend(truth)
        self.setpoint.extend(sp)
        self.pnorm.append(pnorm)
        self.phase.append(_PHASE_CODES.get(phase, 0))

    def _repeat(self) -> None:
        self.truth.extend(self.truth[-12:])
        self.setpoint.extend(self.setpoint[-3:])
        self.pnorm.append(self.pnorm[-1])
        self.phase.append(self.phase[-1])

    def __len__(self) -> int:
        return len(self.pnorm)

    def mission_trace(self, events: list[dict], dt_s: float, finish_tick: int | None) -> SimpleNamespace:
        """The structure of ``sr_mav.sr.mission.MissionTrace`` that :mod:`sr_mav.logs.plots` draws: sample ``k`` is
        tick ``k`` (the log's ticks start at 0), ``mode`` the SR mode during the tick."""
        pad = self.first_tick or 0
        n = pad + len(self.pnorm)
        state = np.frombuffer(self.truth, dtype=np.float64).reshape(-1, 12)
        sp = np.zeros((len(self.pnorm), 12))
        sp[:, :3] = np.frombuffer(self.setpoint, dtype=np.float64).reshape(-1, 3)
        pnorm = np.frombuffer(self.pnorm, dtype=np.float64)
        names = ("SC", "MC", "RB")
        after = [names[c] for c in self.phase]
        if pad:  # hold the first sample back to tick 0
            state = np.vstack([np.repeat(state[:1], pad, axis=0), state])
            sp = np.vstack([np.repeat(sp[:1], pad, axis=0), sp])
            pnorm = np.concatenate([np.repeat(pnorm[:1], pad), pnorm])
            after = [after[0]] * pad + after
        # the log's phase is the mode after each tick; the mode during tick k is the one after k - 1,
        # changed at the start of k by a checkpoint (MC) or a rollback (RB)
        mode = ["SC", *after[:-1]]
        trace_events, b_points = [], []
        for e in events:
            k, kind = e["tick"], e["kind"]
            if kind == "checkpoint":
                trace_events.append((k, "checkpoint"))
                b_points.append(e["value"])
            elif kind in ("rollback", "protected_timer"):
                trace_events.append((k, "rollback"))
            elif kind == "restored":
                trace_events.append((k + 1, "resume"))
            else:
                continue
            if 0 <= k < n:
                mode[k] = {"checkpoint": "MC", "rollback": "RB", "protected_timer": "RB"}.get(kind, mode[k])
        if finish_tick is not None:
            trace_events.append((finish_tick, "finish"))
        return SimpleNamespace(t_s=(np.arange(n) + 1) * dt_s, mode=mode, pnorm=pnorm, state=state, setpoint=sp,
                               events=trace_events, b_points=b_points)


class _LogPass:
    """The state of one streaming pass over a log."""

    def __init__(self, audit: bool, traces: bool):
        self.want_audit = audit
        self.out = {"metadata": {}, "events": [], "pnorm_max": 0.0, "last_truth": None, "companion": {},
                    "truncated": False, "records": 0, "audit": None, "traces": LogTraces() if traces else None}
        self.channels: dict[int, str] = {}
        self.audit: SRAudit | None = None
        self.timing: AuditTiming | None = None
        self._started = False
        self._estimate: dict | None = None
        self._truth: dict | None = None
        self._last_truth_raw: bytes | None = None
        self._boot_ns = 0

    def _start(self) -> None:
        """At the first message: the metadata records (written first) are known; set up the audit."""
        self._started = True
        meta = self.out["metadata"]
        if "run" not in meta or "design" not in meta:
            return
        try:
            self.timing = AuditTiming.from_metadata(meta["run"], meta["design"])
            self._boot_ns = int(meta["run"].get("boot_epoch_ns", 0))
            if self.want_audit:
                self.audit = SRAudit(self.timing, np.array(json.loads(meta["design"]["P"])))
                self.out["audit"] = self.audit
        except (KeyError, ValueError):
            self.timing = None  # metadata of another kind of log: the version check below reports it

    def take(self, record: Message) -> None:
        if not self._started:
            self._start()
        self.out["records"] += 1
        topic = self.channels.get(record.channel_id, "")
        data = record.data
        audit, traces = self.audit, self.out["traces"]
        if topic == "/sr/pnorm":
            d = json.loads(data)
            self.out["pnorm_max"] = max(self.out["pnorm_max"], d["pnorm"])
            if self.timing is None or (audit is None and traces is None):
                return
            tick = self.timing.sample_tick(d["t_s"])
            sp = (d["sp_x"], d["sp_y"], d["sp_z"])
            if audit is not None:
                est = self._estimate
                estimate = [est[f] for f in STATE_FIELDS] if est is not None and est["t_s"] == d["t_s"] else None
                audit.sample(tick, d["phase"], d["pnorm"], sp, estimate)
            if traces is not None:
                tr = self._truth
                truth = [tr[f] for f in STATE_FIELDS] if tr is not None and tr["t_s"] == d["t_s"] else None
                traces.add(tick, d["pnorm"], d["phase"], sp, truth)
        elif topic == "/fc/estimate":
            if audit is not None:
                self._estimate = json.loads(data)
        elif topic == "/sim/truth":
            if traces is not None:
                self._truth = json.loads(data)
            self._last_truth_raw = data  # decoded once, at the end
        elif topic == "/sr/events":
            e = json.loads(data)
            self.out["events"].append(e)
            if audit is not None:
                audit.event(e)
        elif topic in _COMPANION_TOPICS:
            rec = json.loads(data)
            if rec["_dir"] != "rx" or rec["_link"] != "companion":
                return
            comp = self.out["companion"]
            if "name" in rec and rec["name"].startswith("SR_"):
                comp[rec["name"]] = rec["value"]
            elif "text" in rec and rec["text"].startswith("governor: "):
                comp["governor"] = rec["text"][len("governor: "):].strip()
        elif topic == "/mavlink/decoded/PARAM_VALUE" and audit is not None:
            rec = json.loads(data)
            if rec["_dir"] == "tx" and self.timing is not None:
                tick = (record.log_time - self._boot_ns) // (self.timing.dt_ms * 1_000_000)
                audit.parameter(int(tick), str(rec.get("param_id", "")), rec["param_value"])

    def close(self) -> None:
        if self._last_truth_raw is not None:
            try:
                self.out["last_truth"] = json.loads(self._last_truth_raw)
            except ValueError:
                pass


def read_log(path: str | Path, audit: bool = False, traces: bool = False) -> dict:
    """Metadata, events, per-tick maxima and the companion's report of one log, streamed from disk.

    :param audit: also feed an :class:`~sr_mav.logs.audit.SRAudit` (``out["audit"]``, not finished yet)
    :param traces: also keep the per-tick :class:`LogTraces` for the figures (``out["traces"]``)
    """
    path = Path(path)
    check_log_file(path)
    state = _LogPass(audit, traces)
    with open(path, "rb") as fh:
        try:  # one pass over the records in file order: memory stays flat, a cut-off tail is tolerated
            for record in StreamReader(fh, validate_crcs=True).records:
                if isinstance(record, Message):
                    state.take(record)
                elif isinstance(record, Channel):
                    state.channels[record.id] = record.topic
                elif isinstance(record, Metadata):
                    state.out["metadata"][record.name] = dict(record.metadata)
        except LOG_DAMAGE_ERRORS:
            state.out["truncated"] = True  # a cut-off or damaged tail: everything before it counts
    state.close()
    out = state.out
    if "run" not in out["metadata"]:
        raise UsageError(f"{path} has no sr-mav run metadata (not an sr-mav flight log, or cut before it)")
    version = out["metadata"]["run"].get("format_version")
    if version != LOG_FORMAT_VERSION:
        raise UsageError(f"{path} is log format {version!r}; this sr-mav reads format {LOG_FORMAT_VERSION!r} "
                         f"(its raw MAVLink frames do not depend on it: `sr-mav export-tlog` still exports them)")
    return out


def _summary(log: dict, path: Path) -> dict:
    meta = log["metadata"]
    run, design = meta["run"], meta["design"]
    config = {k: json.loads(v) for k, v in meta["config"].items()}
    rho_m = json.loads(design["rho_m"])
    rho_terminate = config["sr"]["rho_terminate"]
    events = log["events"]
    b_points = [e["value"] for e in events if e["kind"] == "checkpoint"]
    windows = [e["value"] for e in events if e["kind"] in ("rollback", "protected_timer")]
    if len(windows) < len(b_points):  # a window still open when the log ends
        windows.append(b_points[-1])
    comp = log["companion"]
    dt = float(run["dt_control_s"])
    max_pnorm = max([log["pnorm_max"], *b_points]) if b_points else log["pnorm_max"]
    goal = paper_to_ned(config["mission"]["goal"])
    truth = log["last_truth"]
    final_error = (float(np.linalg.norm(np.array([truth["x"], truth["y"], truth["z"]]) - goal))
                   if truth is not None else None)
    has_report = {"SR_START", "SR_END", "SR_DONE"} <= set(comp)
    return {
        "governor": comp.get("governor"),
        "seed": int(run["seed"]),
        "reached_goal": bool(comp.get("SR_DONE", 0)),
        "mission_time_s": round((comp["SR_END"] - comp["SR_START"]) * dt, 9) if has_report else None,
        "cycles": int(comp["SR_CYCLES"]) if "SR_CYCLES" in comp else len(b_points),
        "max_pnorm_mc": max(windows, default=0.0),
        "max_pnorm": max_pnorm,
        "b_point_mean": float(np.mean(b_points)) if b_points else 0.0,
        "b_point_max": max(b_points, default=0.0),
        "safety_violations": int(sum(w > rho_m for w in windows)),
        "left_safe_set": max_pnorm > 1.0,
        "terminated": max_pnorm > rho_terminate,
        "protected_timer_rollbacks": sum(e["kind"] == "protected_timer" for e in events),
        "attack": run["attack"],
        "noise_sigma": config["noise"]["sigma"],
        "alpha_mean": comp.get("SR_ALPHA"),
        "shield_interventions": comp.get("SR_SHIELD"),
        "final_error_m": final_error,
        "log": str(path),
        "truncated": log["truncated"],
        "companion_report": has_report,
    }


def summary_from_log(path: str | Path) -> dict:
    """The mission summary (the keys of ``sr-mav fly``) from the log alone."""
    return _summary(read_log(path), Path(path))


def report_from_log(path: str | Path, traces: bool = False) -> tuple[dict, dict, LogTraces | None, dict]:
    """Summary, SR audit (``sr_mav.logs.audit.SRAudit.finish``), the per-tick traces if asked for, and the
    log's metadata, from one pass over the log."""
    path = Path(path)
    log = read_log(path, audit=True, traces=traces)
    summary = _summary(log, path)
    comp = log["companion"]
    audit = log["audit"]
    if audit is None:
        raise UsageError(f"{path} has no design metadata: the SR audit needs the SR timing and P")
    result = audit.finish(truncated=log["truncated"], mission_start_tick=comp.get("SR_START"),
                          mission_end_tick=comp.get("SR_END"), reached_goal=bool(comp.get("SR_DONE", 0)))
    return summary, result, log["traces"], log


# --- output -----------------------------------------------------------------------------------------


def _num(value, spec: str = ".5f") -> str:
    return "-" if value is None else format(value, spec)


def _flag(ok) -> str:
    return "-" if ok is None else ("ok" if ok else "NO")


def format_audit(audit: dict, max_rows: int = 12) -> str:
    """The audit as text: the timing checked against, one row per cycle (the first ``max_rows`` and
    every cycle with a finding), the findings, and a one-line verdict."""
    t = audit["timing"]
    lines = [(f"SR audit: {audit['cycles']} cycles ({audit['complete_cycles']} complete); checked against "
              f"T_est {t['n_est']}, T_MC {t['n_mc']}, T_RB {t['n_rb']} ticks of {t['dt_control_s'] * 1000:g} ms, "
              f"protected margin {t['protected_margin_ticks']} ticks, rho_s {t['rho_s']:g}, rho_m {t['rho_m']:g}; "
              f"first SC from tick {audit['mission_start_tick']} ({audit['mission_start_from']})")]
    head = (f"{'cycle':>5} {'t_start':>8} {'SC s':>6} {'MC s':>5} {'RB s':>5} {'T_est':>5} {'SC test':>8} "
            f"{'cond':>4} {'B':>8} {'MC max':>8} {'<=rho_m':>7} {'rollback':>9}  findings")
    lines.append(head)
    rows = audit["rows"]
    skipped = 0

    def more(n: int) -> None:
        if n:
            lines.append(f"  ... {n} more cycle{'s' if n > 1 else ''} without findings (all in --json and audit.csv)")

    for i, r in enumerate(rows):
        if i >= max_rows and not r["findings"] and r["complete"]:
            skipped += 1
            continue
        more(skipped)
        skipped = 0
        safe = None if r["b_ok"] is None and r["mc_ok"] is None else bool(r["b_ok"] is not False and r["mc_ok"])
        extra = ",".join(r["findings"]) or "-"
        if not r["complete"]:
            cut = "" if r["cut_at_tick"] is None else f" (log cut at tick {r['cut_at_tick']})"
            extra = "incomplete" + cut + ("" if extra == "-" else ", " + extra)
        lines.append(f"{r['cycle']:>5} {_num(r['t_start_s'], '.2f'):>8} {_num(r['sc_s'], '.2f'):>6} "
                     f"{_num(r['mc_s'], '.2f'):>5} {_num(r['rb_s'], '.2f'):>5} {_flag(r['t_est_ok']):>5} "
                     f"{_num(r['sc_test_pnorm']):>8} {_flag(r['sc_condition_ok']):>4} {_num(r['b_point']):>8} "
                     f"{_num(r['mc_max']):>8} {_flag(safe):>7} {r['rollback_by'] or '-':>9}  {extra}")
    more(skipped)
    if audit["finish"] is not None:
        f = audit["finish"]
        lines.append(f"finish at tick {f['tick']}: SC {f['sc_ticks']} ticks ({_flag(f['t_est_ok'])}), "
                     f"SC test {_num(f['sc_test_pnorm'])} ({_flag(f['sc_condition_ok'])})")
    for f in audit["findings"]:
        lines.append(f"  {f['severity']:<9} tick {f['tick']} (t {f['t_s']:.2f} s)"
                     + (f", cycle {f['cycle']}" if f["cycle"] is not None else "") + f": {f['kind']}"
                     + (f" ({f['detail']})" if f["detail"] else ""))
    if audit["findings_total"] > len(audit["findings"]):
        lines.append(f"  ... {audit['findings_total'] - len(audit['findings'])} more findings (counted below)")

    def counts(d: dict) -> str:
        return ", ".join(f"{k} x{v}" for k, v in sorted(d.items())) or "none"

    lines.append(f"violations: {counts(audit['violations'])}; notices: {counts(audit['notices'])}; "
                 f"protected-timer firings: {audit['protected_timer_firings']}")
    if audit["clean"]:
        verdict = "CLEAN: every cycle followed the SR protocol"
    elif audit["ok"]:
        verdict = "OK: no violation (notices only)"
    else:
        broken = [what for what, ok in (("the SR protocol", audit["protocol_ok"]),
                                        ("the safety levels", audit["safety_ok"])) if not ok]
        verdict = "VIOLATIONS: " + " and ".join(broken) + " broken (see above)"
    if audit["truncated"]:
        verdict += ("; the log is TRUNCATED"
                    + (": the last cycle is incomplete" if audit["last_cycle_incomplete"] else ""))
    lines.append(verdict)
    return "\n".join(lines)


def output_files(out_dir: str | Path) -> list[Path]:
    """The files ``--out`` writes: the paper's figures, ``audit.csv``, ``summary.json``."""
    from sr_mav.logs.plots import FIGURES

    out = Path(out_dir)
    return [out / name for name in (*FIGURES, AUDIT_CSV, SUMMARY_JSON)]


def check_out_dir(out_dir: str | Path, force: bool) -> list[Path]:
    """The target files; a one-line error if ``out_dir`` is a file or, without ``force``, a target exists."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is not a folder")
    files = output_files(out)
    existing = [p.name for p in files if p.exists()]
    if existing and not force:
        raise UsageError(f"{out} already holds {', '.join(existing)}; sr-mav report never overwrites "
                         f"(use --force or another --out)")
    return files


def write_audit_csv(path: Path, audit: dict, force: bool = False) -> None:
    import csv

    with open(path, "w" if force else "x", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for row in audit["rows"]:
            w.writerow([csv_value(row[c]) for c in CSV_COLUMNS])


class FigureWorker:
    """``report --out``: a forked child imports matplotlib (a third of a second) while this process reads
    the log, then draws the figures of what it is sent (:func:`write_figures`, two at a time). Without
    fork or a second CPU, :meth:`draw` draws here."""

    def __init__(self) -> None:
        from sr_mav.logs.plots import can_fork_helpers  # plots imports matplotlib only to draw

        self.pid: int | None = None
        if not can_fork_helpers():
            return
        job_r, self._job_w = os.pipe()
        self._files_r, files_w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(self._job_w)
            os.close(self._files_r)
            self._child(job_r, files_w)
        os.close(job_r)
        os.close(files_w)
        self.pid = pid

    @staticmethod
    def _child(job_r: int, files_w: int) -> None:
        code = 1
        try:
            from sr_mav.logs.plots import pyplot

            pyplot()  # what this child is for: the import, while the parent reads the log

            with os.fdopen(job_r, "rb") as fh:
                job = fh.read()
            if job:  # empty: the parent gave up (a bad log)
                files = write_figures(*pickle.loads(job))
                with os.fdopen(files_w, "wb") as fh:
                    fh.write(pickle.dumps(files))
            code = 0
        except BaseException:  # noqa: BLE001 - reported; the parent draws the figures itself then
            traceback.print_exc()
        finally:
            sys.stderr.flush()
            os._exit(code)

    def draw(self, out_dir: Path, summary: dict, traces: LogTraces, log: dict) -> list[str]:
        """The figures, drawn by the child (or here, if there is none or it failed: errors raise here)."""
        if self.pid is None:
            return write_figures(out_dir, summary, traces, log)
        slim = {k: log[k] for k in ("metadata", "companion", "events")}
        try:
            with os.fdopen(self._job_w, "wb") as fh:
                fh.write(pickle.dumps((out_dir, summary, traces, slim)))
        except BrokenPipeError:
            pass  # the child died; drawn here below
        with os.fdopen(self._files_r, "rb") as fh:
            files = fh.read()
        _, status = os.waitpid(self.pid, 0)
        self.pid = None
        if status == 0 and files:
            return pickle.loads(files)
        return write_figures(out_dir, summary, traces, log)

    def cancel(self) -> None:
        """No figures after all (the log was refused): the child sees the pipe close and exits."""
        if self.pid is not None:
            os.close(self._job_w)
            os.close(self._files_r)
            os.waitpid(self.pid, 0)
            self.pid = None


def write_figures(out_dir: Path, summary: dict, traces: LogTraces, log: dict) -> list[str]:
    """The paper's figures (:mod:`sr_mav.logs.plots`) of the logged flight; none without per-tick samples."""
    if len(traces) < 2:
        return []
    from sr_mav.config import SRMavConfig
    from sr_mav.logs.plots import Run
    from sr_mav.logs.plots import write_figures as draw

    meta = log["metadata"]
    config = SRMavConfig().replace(**{k: json.loads(v) for k, v in meta["config"].items()})
    dt = config.control.dt_control_s
    comp = log["companion"]
    finish = comp.get("SR_END") if comp.get("SR_DONE") else None
    trace = traces.mission_trace(log["events"], dt, finish)
    mission_time = summary["mission_time_s"] if summary["mission_time_s"] is not None else len(trace.pnorm) * dt
    outcome = SimpleNamespace(mission_time_s=mission_time, cycles=summary["cycles"], terminated=summary["terminated"],
                              reached_goal=summary["reached_goal"], b_point_mean=summary["b_point_mean"])
    run = Run(summary["governor"] or "flight", outcome, trace)
    attack = summary["attack"] if summary["attack"] != "none" else None
    return draw(out_dir, [run], config, summary["seed"], attack)
