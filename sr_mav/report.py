"""``sr-mav report LOG``: the mission summary recomputed from a flight log alone.

The FC's half comes from its own records (checkpoint events carry the B points, rollback and
protected-timer events the MC-window maxima, ``/sr/pnorm`` every tick, ``/sim/truth`` the last state);
the companion's half from what it told the FC at the end of the mission (``governor:`` STATUSTEXT and
the ``SR_*`` NAMED_VALUE messages, logged as received frames). A truncated log is read up to its cut and
the report says so.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from sr_mav.errors import UsageError
from sr_mav.frames import paper_to_ned
from sr_mav.recorder import LOG_FORMAT_VERSION, check_log_file


def read_log(path: str | Path) -> dict:
    """Metadata, events, per-tick samples and the companion's report of one log (streamed from disk)."""
    path = Path(path)
    check_log_file(path)
    out = {"metadata": {}, "events": [], "pnorm_max": 0.0, "last_truth": None, "companion": {},
           "truncated": False, "records": 0}
    channels: dict[int, str] = {}
    with open(path, "rb") as fh:
        try:  # one pass over the records in file order: memory stays flat, a cut-off tail is tolerated
            for record in StreamReader(fh, validate_crcs=True).records:
                if isinstance(record, Metadata):
                    out["metadata"][record.name] = dict(record.metadata)
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    out["records"] += 1
                    _take(out, channels.get(record.channel_id, ""), record.data)
        except (McapError, EOFError, ValueError, struct.error):
            out["truncated"] = True  # a cut-off or damaged tail: everything before it counts
    if "run" not in out["metadata"]:
        raise UsageError(f"{path} has no sr-mav run metadata (not an sr-mav flight log, or cut before it)")
    version = out["metadata"]["run"].get("format_version")
    if version != LOG_FORMAT_VERSION:
        raise UsageError(f"{path} is log format {version!r}; this sr-mav reads format {LOG_FORMAT_VERSION!r}")
    return out


def _take(out: dict, topic: str, data: bytes) -> None:
    if topic == "/sr/events":
        out["events"].append(json.loads(data))
    elif topic == "/sr/pnorm":
        out["pnorm_max"] = max(out["pnorm_max"], json.loads(data)["pnorm"])
    elif topic == "/sim/truth":
        out["last_truth"] = json.loads(data)
    elif topic in ("/mavlink/decoded/NAMED_VALUE_INT", "/mavlink/decoded/NAMED_VALUE_FLOAT",
                   "/mavlink/decoded/STATUSTEXT"):
        rec = json.loads(data)
        if rec["_dir"] != "rx" or rec["_link"] != "companion":
            return
        if "name" in rec and rec["name"].startswith("SR_"):
            out["companion"][rec["name"]] = rec["value"]
        elif "text" in rec and rec["text"].startswith("governor: "):
            out["companion"]["governor"] = rec["text"][len("governor: "):].strip()


def summary_from_log(path: str | Path) -> dict:
    """The mission summary (the keys of ``sr-mav fly``) from the log alone."""
    log = read_log(path)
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
