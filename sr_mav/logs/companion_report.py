"""``sr-mav report`` on the companion's own log (``role: companion``): the SR audit of what the supervisor saw.

A real autopilot gives no ground truth and runs no SR image, so what the companion's log can show is what the
supervisor saw and did: the estimate it was sent (ATTITUDE paired with the latest LOCAL_POSITION_NED at most
:data:`PAIR_TOLERANCE_MS` older, as ``sr_mav.mavlink.companion_handlers.on_attitude`` pairs them; ``origin_ned``
taken off), the setpoint it gave (the latest tx SET_POSITION_TARGET_LOCAL_NED), the steps it took
(``/companion/sr_commands``: ``checkpoint`` or governor-only ``step``) and its end-of-mission report (the tx
``governor:`` STATUSTEXT and ``SR_*`` NAMED_VALUEs). Every pnorm here is ``||x_hat - x_sp||_P^2`` on the
*estimate*, with the design's P: an autopilot whose estimate is wrong would look safe.

The supervisor's timeline is replayed on the estimate ticks (MC ends at the first estimate ``T_MC`` after the
step, RB at the first ``T_RB`` after that), so each step's SC duration and T_est test are the ones the
supervisor decided on. A log written before governor-only steps were recorded (only the first checkpoint
on ``/companion/sr_commands``) has its steps read from the setpoint changes on the wire.

An autopilot that runs the SR half itself (ArduCopter with the ``sr_fc.lua`` applet, ``sr-mav sim``) tells its
checkpoints and rollbacks (rx NAMED_VALUE_INT ``SR_EVENT``): then the MC windows audited are its own
(:class:`~sr_mav.logs.companion_audit.AutopilotWindows`), with a simulator's truth (:class:`SimStateTruth`).

One streaming pass (:class:`~sr_mav.logs.log_reader.LogStream`: file order, a cut-off tail is the end); kept
are one row per step and a per-estimate trace (tick, pnorm, position, setpoint: 8 numbers, about 1 MB for a
150-s mission at 100 Hz) that the mission window, the final error and ``--out``'s figures need (and the
windows' own traces of time and pnorm).
"""

from __future__ import annotations

import json
from array import array
from collections import OrderedDict
from pathlib import Path

import numpy as np

from sr_mav.errors import UsageError
from sr_mav.logs.audit_rows import AuditTiming
from sr_mav.logs.companion_audit import PLAUSIBLE, AutopilotWindows, build_audit, time_ms
from sr_mav.logs.hostile_log import LogRejected, load_json
from sr_mav.logs.log_metadata import check_flight_metadata
from sr_mav.logs.log_reader import LogStream, logged_config
from sr_mav.logs.sim_truth import TRUTH_MESSAGES, SimStateTruth
from sr_mav.mavlink.protocol import APPLET_VERSION_NAME, PAIR_TOLERANCE_MS, SR_EVENT_NAME, paired
from sr_mav.vehicle.frames import paper_to_ned

SETPOINT_TOL_M = 1e-5
"""Two setpoints closer than this are one (the wire carries float32)."""
_RECENT = 64  # estimates kept by tick, for a step recorded a little after its estimate
_TOPICS = ("/companion/sr_commands", "/mavlink/decoded/ATTITUDE", "/mavlink/decoded/LOCAL_POSITION_NED",
           "/mavlink/decoded/SET_POSITION_TARGET_LOCAL_NED", "/mavlink/decoded/NAMED_VALUE_INT",
           "/mavlink/decoded/NAMED_VALUE_FLOAT", "/mavlink/decoded/STATUSTEXT", "/mavlink/decoded/SIM_STATE",
           "/mavlink/decoded/HIL_STATE_QUATERNION", "/mavlink/decoded/GPS_GLOBAL_ORIGIN",
           "/mavlink/decoded/HOME_POSITION")
_EVENT_NAME = SR_EVENT_NAME.decode()
def log_role(path: str | Path) -> str:
    """The ``role`` of a log's run metadata (``"fc"`` for logs that predate it); reads only the head, and
    raises the one-line errors of a missing, foreign or other-format log."""
    stream = LogStream(path)
    for _ in stream.messages():  # the run metadata is checked before the first message (or at the end)
        break
    return stream.metadata["run"].get("role", "fc")


class CompanionPass:
    """The state of one streaming pass over a companion log."""

    def __init__(self, metadata: dict, path: Path):
        try:
            check_flight_metadata(path, metadata, companion=True)  # types, shapes and ranges of what is read here
            run, design = metadata["run"], metadata["design"]
            self.timing = AuditTiming.from_metadata(run, design)
            self.p = np.array(json.loads(design["P"]), dtype=np.float64)
            self.config = logged_config(metadata)
            self.origin = np.array(json.loads(run.get("origin_ned", "[0, 0, 0]")), dtype=np.float64)
            start = self.config["mission"]["start"]
        except (LogRejected, KeyError, ValueError, TypeError) as exc:
            raise UsageError(f"the companion log's metadata is incomplete, damaged or cut off ({exc}): "
                             f"no SR audit") from None
        self.run = run
        self.sp = np.zeros(12)
        self.sp[:3] = paper_to_ned(start)
        self.lpos: dict | None = None
        self.last_t_ms = -1
        self.recent: OrderedDict[int, np.ndarray] = OrderedDict()
        self.steps: list[dict] = []
        self.wire_steps: list[dict] = []
        self.kinds: dict[str, int] = {}
        self.report: dict = {}
        self.ticks, self.pnorms = array("q"), array("d")
        self.xyz, self.sp_xyz = array("d"), array("d")
        self.autopilot = AutopilotWindows(self.p, self.sp)
        self.truth = SimStateTruth(self.origin)
        self.rx_ms: int | None = None  # time_boot_ms of the last rx ATTITUDE / LOCAL_POSITION_NED: SIM_STATE's stamp

    def pnorm(self, x: np.ndarray, sp: np.ndarray) -> float:
        e = x - sp
        return float(e @ self.p @ e)

    def take(self, topic: str, data: bytes) -> None:
        rec = load_json(data, f"a {topic} record")
        if topic == "/companion/sr_commands":
            self._on_command(rec)
            return
        rx = rec.get("_dir") == "rx"
        if topic.endswith("/LOCAL_POSITION_NED"):
            if rx:
                self.lpos = rec
                self.rx_ms = time_ms(rec.get("time_boot_ms"), self.rx_ms)
        elif topic.endswith("/ATTITUDE"):
            t = rec.get("time_boot_ms", -1)
            if rx:
                self.rx_ms = time_ms(t, self.rx_ms)
            if rx and self.lpos is not None and paired(self.lpos["time_boot_ms"], t, PAIR_TOLERANCE_MS):
                self._on_estimate(t, rec)
        elif topic.endswith("/SET_POSITION_TARGET_LOCAL_NED"):
            if not rx:
                self._on_setpoint(rec)
        elif rx:
            self._on_autopilot(topic, rec)
        else:  # the companion's end-of-mission report
            if "name" in rec and str(rec["name"]).startswith("SR_"):
                self.report[rec["name"]] = rec["value"]
            elif str(rec.get("text", "")).startswith("governor: "):
                self.report["governor"] = rec["text"][len("governor: "):].strip()

    def _on_autopilot(self, topic: str, rec: dict) -> None:
        """What the autopilot says of its SR (SR_EVENT, SR_APPLET) and a simulator's truth and origin."""
        name = topic.rsplit("/", 1)[-1]
        if name in TRUTH_MESSAGES:
            x = self.truth.state(rec, self.lpos, name)
            if x is not None and self.rx_ms is not None:
                self.autopilot.truth(self.rx_ms, x)
        elif topic.endswith(("/GPS_GLOBAL_ORIGIN", "/HOME_POSITION")):
            self.truth.reference(topic, rec)
        elif topic.endswith("/NAMED_VALUE_INT"):
            name = rec.get("name")
            if name == _EVENT_NAME:
                self.autopilot.event(rec, self._claim_step())
            elif name == APPLET_VERSION_NAME:
                self.autopilot.applet(rec.get("value"))

    def _claim_step(self) -> dict | None:
        """The latest step, if no SR_EVENT has claimed it: the checkpoint one arriving now answers (recorded when
        sent, a checkpoint is always before its event in the file)."""
        step = self.steps[-1] if self.steps else None
        return None if step is None or step.get("claimed") or step["kind"] != "checkpoint" else step

    def _on_estimate(self, t_ms: int, att: dict) -> None:
        if t_ms <= self.last_t_ms:
            return  # a repeated or stale tick: the supervisor saw the first only
        self.last_t_ms = t_ms
        lp = self.lpos
        try:
            x = np.array([lp["x"], lp["y"], lp["z"], lp["vx"], lp["vy"], lp["vz"], att["roll"], att["pitch"],
                          att["yaw"], att["rollspeed"], att["pitchspeed"], att["yawspeed"]], dtype=np.float64)
        except (KeyError, TypeError):
            return  # a non-finite field (null): the companion refused it too
        if not np.abs(x).max() <= PLAUSIBLE:
            return  # a crafted one (NaN, or a number whose square overflows)
        x[:3] -= self.origin
        tick = t_ms // self.timing.dt_ms
        if (t := time_ms(t_ms)) is not None:
            self.autopilot.estimate(t, x)
        self.recent[tick] = x
        if len(self.recent) > _RECENT:
            self.recent.popitem(last=False)
        value = self.pnorm(x, self.sp)
        self.ticks.append(tick)
        self.pnorms.append(value)
        self.xyz.extend(x[:3])
        self.sp_xyz.extend(self.sp[:3])
        for step in self.steps[-1:] + self.wire_steps[-1:]:
            self._advance(step, tick, x)

    def _advance(self, step: dict, tick: int, x: np.ndarray) -> None:
        """The step's MC window maximum, and the supervisor's timeline after it (MC -> RB -> SC)."""
        t = self.timing
        if tick <= step["tick"]:
            return
        if tick <= step["tick"] + t.n_mc:
            step["mc_max"] = max(step["mc_max"] if step["mc_max"] is not None else 0.0, self.pnorm(x, step["sp"]))
            step["mc_samples"] += 1
        if step["rb_tick"] is None:
            if tick - step["tick"] >= t.n_mc:
                step["rb_tick"] = tick
        elif step["resume_tick"] is None and tick - step["rb_tick"] >= t.n_rb:
            step["resume_tick"] = tick

    def _new_step(self, tick: int, kind: str, cycle, new_xyz, alpha) -> dict:
        sp = self.sp.copy()
        sp[:3] = new_xyz
        x = self.recent.get(tick)
        step = {"cycle": cycle, "kind": kind, "tick": tick, "sp": sp, "old_sp": self.sp.copy(), "alpha": alpha,
                "sc_test_pnorm": None if x is None else self.pnorm(x, self.sp),
                "b_point": None if x is None else self.pnorm(x, sp), "mc_max": None, "mc_samples": 0,
                "rb_tick": None, "resume_tick": None,
                "step_m": float(np.linalg.norm(sp[:3] - self.sp[:3]))}
        step["mc_max"] = step["b_point"]
        self._catch_up(step)
        return step

    def _catch_up(self, step: dict) -> None:
        """Estimates of ticks after the step that came before it in the file (the companion logs a tx frame a
        few ticks late when frames arrive in bursts): their pnorm is against the new setpoint, and they count
        in its MC window."""
        n = 0
        while n < len(self.ticks) and n < len(self.recent) and self.ticks[-1 - n] > step["tick"]:
            n += 1
        for i in range(len(self.ticks) - n, len(self.ticks)):
            tick = self.ticks[i]
            x = self.recent.get(tick)
            if x is None:
                continue
            self.pnorms[i] = self.pnorm(x, step["sp"])
            self.sp_xyz[3 * i:3 * i + 3] = array("d", step["sp"][:3])
            self._advance(step, tick, x)

    def _on_command(self, rec: dict) -> None:
        kind = rec.get("kind")
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if kind not in ("checkpoint", "step") or rec.get("setpoint") is None:
            return
        step = self._new_step(int(rec["fc_tick"]), kind, rec.get("cycle"), rec["setpoint"], rec.get("alpha"))
        self.steps.append(step)
        self.sp = step["sp"].copy()

    def _on_setpoint(self, rec: dict) -> None:
        try:
            xyz = np.array([rec["x"], rec["y"], rec["z"]], dtype=np.float64) - self.origin
        except (KeyError, TypeError):
            return
        if np.max(np.abs(xyz - self.sp[:3])) <= SETPOINT_TOL_M:
            return  # the setpoint already known (the step recorded just before it went out)
        tick = int(rec.get("time_boot_ms", 0)) // self.timing.dt_ms
        self.wire_steps.append(self._new_step(tick, "setpoint", None, xyz, None))
        self.sp[:3] = xyz

    def result(self, path: Path, truncated: bool) -> tuple[dict, dict]:
        """The summary (the FC report's keys where they make sense) and the governor-only audit."""
        audit = build_audit(self, truncated)
        return build_summary(self, audit, path, truncated), audit


def build_summary(state, audit: dict, path: Path, truncated: bool) -> dict:
    """The mission summary: the FC report's keys where they make sense (``source: companion``)."""
    rep, t, rows = state.report, state.timing, audit["rows"]
    b_points = [r["b_point"] for r in rows if r["b_point"] is not None]
    windows = [r["mc_max"] for r in rows if r["mc_max"] is not None]
    max_pnorm = max([audit["max_pnorm"], *windows])
    has_report = {"SR_START", "SR_END", "SR_DONE"} <= set(rep)
    alphas = [r["alpha"] for r in rows if r["alpha"] is not None]
    goal = paper_to_ned(state.config["mission"]["goal"]) if "mission" in state.config else None
    final = audit["final_position_ned"]
    rho_terminate = state.config.get("sr", {}).get("rho_terminate", 10.0)
    summary = {
        "governor": rep.get("governor", state.run.get("governor")),
        "source": "companion",
        "ground_truth": False,
        "sr_commands": audit["sr_commands"],
        "reached_goal": bool(rep.get("SR_DONE", 0)),
        "mission_time_s": round((rep["SR_END"] - rep["SR_START"]) * t.dt_ms / 1000, 9) if has_report else None,
        "cycles": int(rep["SR_CYCLES"]) if "SR_CYCLES" in rep else len(rows),
        "max_pnorm_mc": max(windows, default=0.0),
        "max_pnorm": max_pnorm,
        "b_point_mean": float(np.mean(b_points)) if b_points else 0.0,
        "b_point_max": max(b_points, default=0.0),
        "safety_violations": audit["mc_above_rho_m"],
        "left_safe_set": max_pnorm > 1.0,
        "terminated": max_pnorm > rho_terminate,
        "alpha_mean": rep["SR_ALPHA"] if "SR_ALPHA" in rep else (float(np.mean(alphas)) if alphas else None),
        "shield_interventions": rep.get("SR_SHIELD"),
        "final_error_m": (float(np.linalg.norm(np.array(final) - goal))
                          if final is not None and goal is not None else None),
        "profile": state.run.get("profile"),
        "autopilot_url": state.run.get("autopilot_url"),
        "log": str(path),
        "truncated": truncated,
        "companion_report": has_report,
    }
    if audit.get("sr_events"):
        _autopilot_summary(summary, audit, state, goal, rho_terminate)
    elif audit["ground_truth"]:
        rows = audit["rows"]
        summary.update(max_pnorm_mc_estimate=summary["max_pnorm_mc"], max_pnorm_estimate=summary["max_pnorm"])
        _truth_summary(summary, audit, [r["mc_max_truth"] for r in rows if r.get("mc_max_truth") is not None],
                       goal, rho_terminate)
    return summary


def _autopilot_summary(s: dict, audit: dict, state, goal, rho_terminate: float) -> None:
    """The FC report's keys with their meanings there where the log has truth (``max_pnorm_mc``,
    ``max_pnorm``, ``safety_violations``, ``final_error_m`` on truth), the estimate's beside them."""
    windows = state.autopilot.windows
    on_estimate = [w["mc_max"] for w in windows if w["mc_max"] is not None] or [0.0]
    s.update(max_pnorm_mc_estimate=max(on_estimate), max_pnorm_estimate=max([s["max_pnorm"], *on_estimate]),
             max_pnorm_mc=max(on_estimate), safety_violations=audit["mc_above_rho_m"],
             ground_truth=audit["ground_truth"], protected_timer_rollbacks=audit["protected_timer_firings"],
             sr_applet=audit["sr_applet"])
    s["max_pnorm"] = s["max_pnorm_estimate"]
    if audit["ground_truth"]:
        _truth_summary(s, audit, [w["mc_max_truth"] for w in windows if w["mc_max_truth"] is not None], goal,
                       rho_terminate)
    s.update(left_safe_set=s["max_pnorm"] > 1.0, terminated=s["max_pnorm"] > rho_terminate)


def _truth_summary(s: dict, audit: dict, on_truth: list[float], goal, rho_terminate: float) -> None:
    """The FC report's safety keys on truth (the estimate's stay in the ``*_estimate`` keys)."""
    final = np.array(audit["final_position_ned_truth"])
    s.update(ground_truth=True, max_pnorm_mc=max(on_truth, default=0.0),
             max_pnorm=max([audit["max_pnorm_truth"], *on_truth]), safety_violations=audit["mc_above_rho_m_truth"],
             final_error_m=None if goal is None else float(np.linalg.norm(final - goal)))
    s.update(left_safe_set=s["max_pnorm"] > 1.0, terminated=s["max_pnorm"] > rho_terminate)


def companion_report(path: str | Path) -> tuple[dict, dict, CompanionPass]:
    """Summary, audit and the pass itself (its traces, for ``--out``'s figures) from one pass over the log."""
    path = Path(path)
    stream = LogStream(path)
    state: CompanionPass | None = None
    for topic, record in stream.messages():
        if topic not in _TOPICS:
            continue
        if state is None:
            state = CompanionPass(stream.metadata, path)
        try:
            state.take(topic, record.data)
        except (ValueError, KeyError, TypeError, AttributeError):
            continue  # a record damaged inside (its chunk's CRC held) or crafted (fields missing): skipped
    if state is None:  # no record of interest (the log was cut early): the metadata still says what it can
        state = CompanionPass(stream.metadata, path)
    summary, audit = state.result(path, stream.truncated)
    return summary, audit, state
