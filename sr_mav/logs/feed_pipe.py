"""The pipe of a flight log's feed (:mod:`sr_mav.logs.feed`), made by ``sr-mav fly``'s launcher before it
spawns the FC and the writer: nothing here imports the log's writers.
"""

from __future__ import annotations

import fcntl
import os

PIPE_BYTES = 1 << 20  # a megabyte of pipe: several hundred ticks of records


def make_pipe() -> tuple[int, int]:
    """(read end, write end), enlarged where Linux allows (F_SETPIPE_SZ) so a busy writer rarely blocks the FC."""
    r, w = os.pipe()
    try:
        fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
    except OSError:
        pass  # a smaller pipe still works, with more back-pressure
    return r, w
