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

This module reads; what the report prints and writes (the audit as text, ``--out``'s figures,
``audit.csv`` and ``summary.json``) is :mod:`sr_mav.logs.report_output`.
"""

from __future__ import annotations

import gc
import json
from array import array
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from sr_mav.errors import UsageError
from sr_mav.logs.audit import SRAudit
from sr_mav.logs.audit_rows import AuditTiming
from sr_mav.logs.hostile_log import (
    LogRejected,
    check_event,
    check_record,
    is_number,
    load_json,
)
from sr_mav.logs.log_metadata import check_flight_metadata
from sr_mav.logs.log_reader import check_run_metadata, logged_config
from sr_mav.logs.recorder import STATE_FIELDS, check_log_file
from sr_mav.logs.split_read import TopicMessages
from sr_mav.vehicle.frames import paper_to_ned

_COMPANION_TOPICS = ("/mavlink/decoded/NAMED_VALUE_INT", "/mavlink/decoded/NAMED_VALUE_FLOAT",
                     "/mavlink/decoded/STATUSTEXT")
#: What the report reads of a log (a third of its records): everything else is never decoded.
REPORT_TOPICS = ("/sr/pnorm", "/fc/estimate", "/sim/truth", "/sr/events", "/mavlink/decoded/PARAM_VALUE",
                 *_COMPANION_TOPICS)
_PHASE_CODES = {"SC": 0, "MC": 1, "RB": 2}
_PNORM_NUMBERS = ("t_s", "pnorm", "sp_x", "sp_y", "sp_z")
_STATE_NUMBERS = ("t_s", *STATE_FIELDS)
MAX_FILLED_TICKS = 100_000
"""Ticks :class:`LogTraces` may fill in for gaps and a late first tick (sr-mav logs have none): about 13 MB."""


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
            self.filled = max(tick, 0)  # mission_trace holds the first sample back to tick 0
        n = len(self.pnorm)
        if tick < self.first_tick + n:
            return  # a repeated tick
        self.filled += tick - self.first_tick - n
        if self.filled > MAX_FILLED_TICKS:
            raise LogRejected(f"the log's /sr/pnorm ticks skip {self.filled} ticks in all (over {MAX_FILLED_TICKS}; "
                              "sr-mav writes every tick): a damaged or crafted log")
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
                if e["value"] is not None:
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

    def __init__(self, path: Path, audit: bool, traces: bool):
        self.path = path
        self.want_audit = audit
        self.out = {"metadata": {}, "events": [], "pnorm_max": 0.0, "last_truth": None, "companion": {},
                    "truncated": False, "audit": None, "traces": LogTraces() if traces else None}
        self.audit: SRAudit | None = None
        self.timing: AuditTiming | None = None
        self._started = False
        self._estimate: dict | None = None
        self._truth: dict | None = None
        self._last_truth_raw: bytes | dict | None = None
        self._boot_ns = 0

    def _start(self) -> None:
        """At the first message: the metadata records (written first) are known; set up the audit."""
        self._started = True
        meta = self.out["metadata"]
        check_run_metadata(self.path, meta)
        check_flight_metadata(self.path, meta)  # every field used below, in range
        try:
            self.timing = AuditTiming.from_metadata(meta["run"], meta["design"])
        except ValueError as exc:  # a timing that is not a whole number of ticks
            raise LogRejected(f"the log's SR timing does not fit its tick: {exc}") from None
        self._boot_ns = int(meta["run"].get("boot_epoch_ns", 0))
        if self.want_audit:
            self.audit = SRAudit(self.timing, np.array(json.loads(meta["design"]["P"])))
            self.out["audit"] = self.audit

    def take(self, topic: str, log_time: int, data) -> None:
        """One message: its JSON already decoded, except ``/sim/truth`` without traces (only the last is)."""
        if not self._started:
            self._start()
        audit, traces = self.audit, self.out["traces"]
        if topic == "/sr/pnorm":
            d = check_record(data, _PNORM_NUMBERS, ("phase",), topic, log_time)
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
                self._estimate = check_record(data, _STATE_NUMBERS, (), topic, log_time)
        elif topic == "/sim/truth":
            if traces is not None:
                self._truth = check_record(data, _STATE_NUMBERS, (), topic, log_time)
            self._last_truth_raw = data  # decoded once, at the end, when it comes as text
        elif topic == "/sr/events":
            e = check_event(data, topic, log_time)
            self.out["events"].append(e)
            if audit is not None:
                audit.event(e)
        elif topic in _COMPANION_TOPICS:
            rec = data  # what the companion sent, as decoded: anything else in its place is not its report
            if type(rec) is not dict or rec.get("_dir") != "rx" or rec.get("_link") != "companion":
                return
            comp = self.out["companion"]
            if type(rec.get("name")) is str and rec["name"].startswith("SR_"):
                if is_number(rec.get("value")):
                    comp[rec["name"]] = rec["value"]
            elif type(rec.get("text")) is str and rec["text"].startswith("governor: "):
                comp["governor"] = rec["text"][len("governor: "):].strip()
        elif topic == "/mavlink/decoded/PARAM_VALUE" and audit is not None:
            rec = data
            if type(rec) is dict and rec.get("_dir") == "tx" and self.timing is not None \
                    and is_number(rec.get("param_value")) and abs(rec["param_value"]) < 2**31:
                tick = (log_time - self._boot_ns) // (self.timing.dt_ms * 1_000_000)
                audit.parameter(int(tick), str(rec.get("param_id", "")), rec["param_value"])

    def close(self) -> None:
        last = self._last_truth_raw
        if last is not None and not isinstance(last, dict):
            try:
                last = load_json(last, "the last /sim/truth record")
            except ValueError:
                last = None
        if last is not None:
            self.out["last_truth"] = check_record(last, ("x", "y", "z"), (), "the last /sim/truth record")


def read_log(path: str | Path, audit: bool = False, traces: bool = False) -> dict:
    """Metadata, events, per-tick maxima and the companion's report of one log, streamed from disk.

    :param audit: also feed an :class:`~sr_mav.logs.audit.SRAudit` (``out["audit"]``, not finished yet)
    :param traces: also keep the per-tick :class:`LogTraces` for the figures (``out["traces"]``)
    """
    path = Path(path)
    check_log_file(path)
    state = _LogPass(path, audit, traces)
    # the topics read, in file order, on two cores for a finished log; a cut-off or damaged tail ends
    # them (everything before it counts)
    topics = [t for t in REPORT_TOPICS if audit or t not in ("/fc/estimate", "/mavlink/decoded/PARAM_VALUE")]
    messages = TopicMessages(path, topics, [t for t in topics if traces or t != "/sim/truth"])
    state.out["metadata"] = messages.metadata
    collecting = gc.isenabled()
    gc.disable()  # tens of thousands of decoded rows and no cycles: the collector's passes cost ~7 % of the report
    try:
        for topic, log_time, data in messages:
            state.take(topic, log_time, data)
    finally:
        if collecting:
            gc.enable()
    state.out["truncated"] = messages.truncated
    if not state._started:  # no message before the cut: the metadata still says what it can
        state._start()
    state.close()
    return state.out


def _summary(log: dict, path: Path) -> dict:
    meta = log["metadata"]
    run, design = meta["run"], meta["design"]
    config = logged_config(meta)
    rho_m = json.loads(design["rho_m"])
    rho_terminate = config["sr"]["rho_terminate"]
    events = log["events"]
    b_points = [e["value"] for e in events if e["kind"] == "checkpoint" and e["value"] is not None]
    windows = [e["value"] for e in events if e["kind"] in ("rollback", "protected_timer") and e["value"] is not None]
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
    """The mission summary (the keys of ``sr-mav fly``) from the log alone: the FC's log, or the companion's
    (``role: companion``, its governor-only summary on the estimate)."""
    from sr_mav.logs.companion_report import companion_report, log_role

    if log_role(path) == "companion":
        return companion_report(path)[0]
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
