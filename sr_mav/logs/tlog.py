"""``sr-mav export-tlog``: the MCAP log's raw MAVLink frames as a standard telemetry log.

A ``.tlog`` is the concatenation of records ``8-byte big-endian microseconds since the epoch`` +
``one raw frame`` (MAVProxy, QGroundControl, pymavlink's ``mavlogdump.py``, MAVExplorer read it). Every
frame of the log's ``mavlink`` channels (both directions, every link) becomes one record, in file
order, with its log time; bytes that never parsed (``rx_invalid``) are not frames and are left out.
"""

from __future__ import annotations

import struct
from pathlib import Path

from mcap.records import Channel, Message

from sr_mav.errors import UsageError
from sr_mav.logs.hostile_log import open_log, records
from sr_mav.logs.recorder import LOG_DAMAGE_ERRORS, check_log_file


def export_tlog(log_path: str | Path, out_path: str | Path) -> dict:
    """Write the tlog; returns ``{"frames", "truncated", "out"}``. Never overwrites ``out_path``."""
    log_path, out_path = Path(log_path), Path(out_path)
    check_log_file(log_path)
    try:
        out = open(out_path, "xb")
    except FileExistsError:
        raise UsageError(f"{out_path} exists; sr-mav never overwrites a file") from None
    try:
        frames, truncated = _copy_frames(log_path, out)
    except BaseException:  # refused (a limit), or interrupted: no half-written tlog is left behind
        out.close()
        out_path.unlink(missing_ok=True)
        raise
    return {"frames": frames, "truncated": truncated, "out": str(out_path)}


def _copy_frames(log_path: Path, out) -> tuple[int, bool]:
    """Every frame of the log's raw channels to ``out``, in file order: (frames, truncated)."""
    frames, truncated = 0, False
    raw: set[int] = set()  # the ids of the channels whose messages are frames
    with open_log(log_path) as fh, out:
        try:
            for record in records(fh):
                if isinstance(record, Channel):
                    if record.message_encoding == "mavlink" and record.metadata.get("direction") != "rx_invalid":
                        raw.add(record.id)
                    else:
                        raw.discard(record.id)
                elif isinstance(record, Message) and record.channel_id in raw:
                    out.write(struct.pack(">Q", record.log_time // 1000) + record.data)
                    frames += 1
        except LOG_DAMAGE_ERRORS:
            truncated = True  # a cut-off or damaged tail: everything before it is exported
    return frames, truncated
