"""The autopilot's clock as the companion follows it: forward only, by at most :data:`MAX_TIME_JUMP_MS` at a
time, so a stranger's frame or a replay from another flight cannot move it, unless :data:`RESYNC_IN_A_ROW`
frames in a row carry on from a time farther ahead: then our clock, not theirs, fell behind (a companion that
cannot keep real time at a high speed-up, a link down for seconds) and we follow it."""

from __future__ import annotations

from collections.abc import Callable

MAX_TIME_JUMP_MS = 5000
RESYNC_IN_A_ROW = 10


class ClockGuard:
    """One clock's jump check (the companion keeps one for its estimates, one for every autopilot time).

    :param name: what the clock times, for the log line of a resync
    :param log: where that line goes
    """

    def __init__(self, name: str, log: Callable[[str], None]):
        self.name = name
        self.log = log
        self.resyncs = 0
        self._run: tuple[int, int, int] | None = None
        """Times refused as too far ahead: (first, last, how many distinct ones in a row)."""

    def admits(self, last_ms: int, t_ms: int) -> bool:
        """May the clock at ``last_ms`` (-1: none yet) move to ``t_ms`` (not before it: the caller's to check)?"""
        if last_ms < 0 or t_ms - last_ms <= MAX_TIME_JUMP_MS:
            return True
        first, last, n = self._run or (t_ms, t_ms, 0)
        if n and t_ms == last:
            return False  # the same time again (two messages of one tick): no step of the run
        if n and not 0 < t_ms - last <= MAX_TIME_JUMP_MS:
            first, n = t_ms, 0  # not a continuation: this one starts a new run
        self._run = (first, t_ms, n + 1)
        if n + 1 < RESYNC_IN_A_ROW:
            return False
        self._run = None
        self.resyncs += 1
        self.log(f"the autopilot's clock ({self.name}) ran {(first - last_ms) / 1000:.1f} s ahead of ours and "
                 f"{RESYNC_IN_A_ROW} times in a row carry on from it: following it (we fell behind, or the link "
                 "was down)")
        return True
