"""``sr-mav export-tlog``: the MCAP log's raw MAVLink frames as a standard telemetry log.

A ``.tlog`` is the concatenation of records ``8-byte big-endian microseconds since the epoch`` +
``one raw frame`` (MAVProxy, QGroundControl, pymavlink's ``mavlogdump.py``, MAVExplorer read it). Every
frame of the log's ``mavlink`` channels (both directions, every link) becomes one record, in file
order, with its log time; bytes that never parsed (``rx_invalid``) are not frames and are left out.
"""

from __future__ import annotations

import struct
from pathlib import Path

from mcap.reader import NonSeekingReader

from sr_mav.errors import UsageError
from sr_mav.logs.recorder import LOG_DAMAGE_ERRORS, check_log_file


def export_tlog(log_path: str | Path, out_path: str | Path) -> dict:
    """Write the tlog; returns ``{"frames", "truncated", "out"}``. Never overwrites ``out_path``."""
    log_path, out_path = Path(log_path), Path(out_path)
    check_log_file(log_path)
    try:
        out = open(out_path, "xb")
    except FileExistsError:
        raise UsageError(f"{out_path} exists; sr-mav never overwrites a file") from None
    frames, truncated = 0, False
    with open(log_path, "rb") as fh, out:
        reader = NonSeekingReader(fh, validate_crcs=True)
        try:
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.message_encoding != "mavlink" or channel.metadata.get("direction") == "rx_invalid":
                    continue
                out.write(struct.pack(">Q", message.log_time // 1000) + message.data)
                frames += 1
        except LOG_DAMAGE_ERRORS:
            truncated = True  # a cut-off or damaged tail: everything before it is exported
    return {"frames": frames, "truncated": truncated, "out": str(out_path)}
