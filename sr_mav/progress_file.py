"""``--progress-out``: a child of ``sr-mav fly`` says how far its clock has come, so the launcher gives up on a
flight that stopped advancing (``--timeout``) rather than on one that is merely slow.

One whole number per file (the FC's tick; the companion's last heard autopilot ``time_boot_ms``), written
atomically at most every :data:`WRITE_EVERY_S` of wall time; the launcher reads it with :func:`read_progress`.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

#: A child rewrites its file at most this often (wall seconds).
WRITE_EVERY_S = 0.5
#: The file holds one number of at most this many characters (a hostile or torn file is "no progress").
MAX_CHARS = 24


class Progress:
    """The writer: :meth:`tick` with the current value (a no-op without a path)."""

    def __init__(self, path: str | None):
        self.path = path
        self._last = 0.0
        self._value: int | None = None

    def tick(self, value: int, force: bool = False) -> None:
        if self.path is None or value == self._value:
            return
        now = time.monotonic()
        if not force and now - self._last < WRITE_EVERY_S:
            return
        self._last, self._value = now, value
        tmp = f"{self.path}.tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(str(int(value)))
        os.replace(tmp, self.path)


def read_progress(path: Path) -> int | None:
    """The value last written to ``path``, or None (not written yet, or not one number)."""
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read(MAX_CHARS + 1).strip()
    except OSError:
        return None
    if not text or len(text) > MAX_CHARS or not text.lstrip("-").isdigit():
        return None
    return int(text)
