"""``sr-mav replay LOG --governor NAME``: what another governor would have commanded, decision by decision.

:func:`what_if` asks the governor what it would have commanded at each recorded decision and compares
with the setpoint the companion sent. Open loop: every decision starts from the recorded state (the
estimate at that tick, the setpoint before it), so it shows where the decisions part, not where the
flight would have gone; nothing is re-simulated.
"""

from __future__ import annotations

import math
import re
from collections import OrderedDict
from pathlib import Path

import numpy as np

from sr_mav.errors import UsageError
from sr_mav.logs.companion_audit import PLAUSIBLE
from sr_mav.logs.hostile_log import STATE_DIM, LogRejected, check_event, check_record, load_record, metadata_matrix
from sr_mav.logs.log_reader import LogStream, check_run_metadata, check_window, logged_config
from sr_mav.logs.recorder import STATE_FIELDS
from sr_mav.mavlink.protocol import CMD_SR_CHECKPOINT, SR_PROTOCOL_TAG, mavlink, setpoint_state
from sr_mav.sr.wire import wire_round

_MSG_COMMAND_LONG, _MSG_SET_POSITION_TARGET, _MSG_STATUSTEXT = 76, 84, 253


def _msg_id(frame: bytes) -> int:
    if frame[:1] == b"\xfd" and len(frame) >= 10:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if frame[:1] == b"\xfe" and len(frame) >= 6:
        return frame[5]
    return -1


def _finite(*values: float) -> bool:
    """Every field a finite number (a crafted frame carries NaN as easily as a setpoint)."""
    return all(math.isfinite(v) for v in values)


def _decode(frame: bytes):
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    msgs = parser.parse_buffer(frame) or []
    return msgs[0] if msgs and msgs[0].get_type() != "BAD_DATA" else None


def design_from_log(metadata: dict):
    """The flight's design, rebuilt from the log's ``config`` metadata; and whether its P equals the
    logged one (it would not if this sr-mav designs differently from the one that flew)."""
    from sr_mav.config import SRMavConfig
    from sr_mav.control.design import build_design

    if "config" not in metadata:
        raise UsageError("the log has no config metadata: the what-if cannot rebuild the design")
    try:  # the config's types are checked by SRMavConfig (ConfigError); what is left is a design that fails
        design = build_design(SRMavConfig().replace(**logged_config(metadata)))
    except (ArithmeticError, ValueError, TypeError) as exc:  # LinAlgError is a ValueError
        raise LogRejected(f"the log's config metadata does not make a design ({type(exc).__name__}: "
                          f"{str(exc)[:120]})") from None
    design_meta = metadata.get("design", {})
    same = "P" in design_meta and np.allclose(np.array(metadata_matrix(design_meta, "design", "P", STATE_DIM)),
                                              design.p, rtol=1e-9, atol=1e-12)
    return design, same


def what_if(path: str | Path, governor_name: str, policy: str | None = None, tol_m: float = 1e-6,
            start_s: float = 0.0, end_s: float | None = None) -> dict:
    """Re-run ``governor_name`` open loop at every recorded decision and compare setpoints.

    A decision is the companion's first checkpoint COMMAND_LONG of a cycle (its setpoint in param5-7,
    yaw in param4, the tick of the estimate it was decided on in param3; for a checkpoint without it, the
    SET_POSITION_TARGET_LOCAL_NED that follows in the same datagram, stamped with that tick before lockstep
    grants). The governor sees what the companion saw: the
    ``/fc/estimate`` of that tick as LOCAL_POSITION_NED and ATTITUDE carried it (float32), the setpoint
    of the previous decision (the start for the first) and the goal of the log's configuration.
    """
    from sr_mav.control.sets import pnorm
    from sr_mav.sr.governors import make_governor
    from sr_mav.sr.sc_exit import SCExitRule
    from sr_mav.sr.supervisor import governed_step

    check_window(start_s, end_s)
    if not math.isfinite(tol_m) or tol_m < 0:
        raise UsageError(f"--tol must be a number of metres >= 0, got {tol_m}")
    governor = make_governor(governor_name, policy)  # fails before reading
    stream = LogStream(path)
    design = None
    recent: OrderedDict[int, bytes] = OrderedDict()  # /fc/estimate by time_boot_ms, the last few seconds
    rows: list[dict] = []
    by_cycle: dict[int, dict] = {}
    b_points: dict[int, float] = {}
    seen_cycles: set[int] = set()
    pending = None
    previous = None
    recorded_governor = None
    missing = 0
    t0 = 0
    for topic, msg in stream.messages():
        if design is None:
            design, design_same = design_from_log(stream.metadata)
            run = stream.metadata["run"]
            t0 = int(run.get("boot_epoch_ns", msg.log_time))
            previous = design.start_state
            rule = SCExitRule.from_design(design)
            dt_ms = int(round(design.ticks.dt_control_s * 1000))
        if topic == "/fc/estimate":
            recent[(msg.log_time - t0) // 1_000_000] = msg.data  # checked when used
            if len(recent) > 2000:
                recent.popitem(last=False)
        elif topic == "/sr/events":
            event = check_event(load_record(msg.data, f"the {topic} record at log time {msg.log_time} ns"), topic,
                                msg.log_time)
            match = re.match(r"cycle (\d{1,9})\b", event.get("detail") or "")
            if event["kind"] == "checkpoint" and match:
                b_points[int(match.group(1))] = event["value"]
                if int(match.group(1)) in by_cycle:
                    by_cycle[int(match.group(1))]["b_point"] = event["value"]
        elif topic == "/mavlink/companion/rx":
            kind = _msg_id(msg.data)
            if kind not in (_MSG_COMMAND_LONG, _MSG_SET_POSITION_TARGET, _MSG_STATUSTEXT):
                continue
            m = _decode(msg.data)
            if m is None:
                continue
            decided = None
            if (kind == _MSG_COMMAND_LONG and m.command == CMD_SR_CHECKPOINT and abs(m.param1 - SR_PROTOCOL_TAG) < 0.5
                    and _finite(m.param2, m.param5, m.param6, m.param7) and 0 <= m.param2 < 2**31
                    and max(abs(m.param5), abs(m.param6), abs(m.param7)) <= PLAUSIBLE):
                cycle = int(m.param2)
                if cycle not in seen_cycles:  # retries repeat a decision, they are not new ones
                    seen_cycles.add(cycle)
                    yaw = m.param4 if math.isfinite(m.param4) else 0.0
                    pending = (cycle, setpoint_state(np.array([m.param5, m.param6, m.param7]), yaw))
                    if math.isfinite(m.param3) and m.param3 >= 0 and design is not None:
                        decided = int(round(m.param3)) * dt_ms  # the tick it was decided on (param3)
            elif kind == _MSG_SET_POSITION_TARGET and pending is not None:
                decided = int(m.time_boot_ms)  # logs whose checkpoint lacks the tick: the answer's stamp
            if decided is not None and pending is not None:
                cycle, recorded = pending
                pending = None
                t_ms = decided
                t_s = t_ms / 1000
                in_window = t_s >= start_s and (end_s is None or t_s <= end_s)
                data = recent.get(t_ms)
                if in_window and data is None:
                    missing += 1
                elif in_window:
                    est = check_record(load_record(data, f"the /fc/estimate record of {t_ms} ms"), STATE_FIELDS, (),
                                       f"the /fc/estimate record of {t_ms} ms")
                    estimate = wire_round(np.array([est[f] for f in STATE_FIELDS], dtype=np.float64))
                    if not np.abs(estimate).max() <= PLAUSIBLE:  # beyond float32, or any flight: no decision on it
                        raise LogRejected(f"the /fc/estimate record of {t_ms} ms is beyond any flight (a field over "
                                          f"{PLAUSIBLE:g} as float32): not a record sr-mav writes")
                    new, _, _ = governed_step(governor, estimate, previous, design.goal_state, design.p, rule)
                    diff = float(np.linalg.norm(new[:3] - recorded[:3]))
                    row = {"cycle": cycle, "t_s": t_s, "recorded": recorded[:3].tolist(), "what_if": new[:3].tolist(),
                           "diff_m": diff, "differs": diff > tol_m,
                           "recorded_alpha": pnorm(recorded - previous, design.p),
                           "what_if_alpha": pnorm(new - previous, design.p), "b_point": b_points.get(cycle)}
                    rows.append(row)
                    by_cycle[cycle] = row
                previous = recorded  # the flight went on from what was recorded: open loop
            elif kind == _MSG_STATUSTEXT:
                text = m.text if isinstance(m.text, str) else m.text.decode("ascii", "replace")
                if text.startswith("governor: "):
                    recorded_governor = text[len("governor: "):].strip()
    if design is None:
        check_run_metadata(stream.path, stream.metadata)
        raise UsageError(f"{path} has no records")
    if not seen_cycles:
        raise UsageError(f"{path} has no recorded decisions (no SR checkpoint commands from the companion on "
                         "/mavlink/companion/rx)" + (" before its cut" if stream.truncated else ""))
    worst = max(rows, key=lambda r: r["diff_m"], default=None)
    worst = worst if worst is not None and worst["diff_m"] > 0 else None
    return {
        "log": str(path), "governor": governor.name, "recorded_governor": recorded_governor, "open_loop": True,
        "tol_m": tol_m, "decisions": len(rows), "differ": sum(r["differs"] for r in rows),
        "max_diff_m": worst["diff_m"] if worst else 0.0, "max_diff_cycle": worst["cycle"] if worst else None,
        "missing_estimates": missing, "design_matches_log": design_same, "truncated": stream.truncated,
        "rows": rows,
    }


def format_what_if(result: dict) -> str:
    """The per-decision table and the summary lines."""
    flown = result["recorded_governor"] or "unknown (the log has no companion report)"
    lines = [(f"what-if: governor {result['governor']} at the recorded decisions of {result['log']} (flown with "
              f"{flown}); open loop on the recorded estimates, the flight is not re-simulated"),
             (f"{'cycle':>5} {'t_s':>8}  {'recorded setpoint NED (m)':>29}  {'what-if setpoint NED (m)':>29}  "
              f"{'diff_m':>9}")]
    for r in result["rows"]:
        rec = " ".join(f"{v:9.5f}" for v in r["recorded"])
        new = " ".join(f"{v:9.5f}" for v in r["what_if"])
        lines.append(f"{r['cycle']:>5} {r['t_s']:>8.2f}  {rec}  {new}  "
                     f"{r['diff_m']:9.3g}{' *' if r['differs'] else ''}")
    worst = "" if result["max_diff_cycle"] is None else f" (cycle {result['max_diff_cycle']})"
    lines.append(f"{result['decisions']} decisions compared, {result['differ']} differ by more than "
                 f"{result['tol_m']:g} m (marked *), max difference {result['max_diff_m']:.3g} m{worst}")
    if result["missing_estimates"]:
        lines.append(f"note: {result['missing_estimates']} decisions had no recorded estimate at their tick and "
                     "were skipped")
    if not result["design_matches_log"]:
        lines.append("note: the design rebuilt from the log's config differs from the logged one (another sr-mav "
                     "version?): the what-if uses the rebuilt one")
    if result["truncated"]:
        lines.append("note: the log is truncated; the decisions before the cut are compared")
    return "\n".join(lines)
