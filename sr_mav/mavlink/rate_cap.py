"""A token bucket per kind of message on the FC's clock: what a flood of bad input may cost the links.

Every refusal answers with a STATUSTEXT, so without a cap a peer sending junk makes the FC broadcast as
fast as the peer sends (4,414 ``refused:`` texts in one fuzz run). Each kind (``refused``, ``setpoint
refused``, ``param`` ...) may send :data:`BURST` at once and then one every :data:`REFILL_TICKS` control
ticks; what is over the cap is dropped and counted. The clock is the simulation tick, so a lockstep flight
is capped the same whatever the wall clock does (and a waiting lockstep FC refills nothing).
"""

from __future__ import annotations

#: Texts of one kind sent back to back before the cap applies.
BURST = 10
#: One more text of a kind per this many control ticks (100 ticks = 1 s of simulation time).
REFILL_TICKS = 100
#: Kinds tracked at most; any further kind shares one bucket (kinds come from code, so this is a backstop).
MAX_KINDS = 64
#: Frames the FC may send at once in answer to read-only requests (PARAM_REQUEST_LIST, PARAM_REQUEST_READ,
#: MISSION_REQUEST_LIST, TIMESYNC, MAVFTP) on one link: a ground station's parameter download at connect (12
#: frames) five times over. Such requests need no signature, so without a cap one datagram asking for the
#: parameter list made the FC send 12 and a flood took the tick's budget.
ANSWER_BURST = 64
#: ... then one more answer frame per this many control ticks (50 a second of simulation time per link).
ANSWER_REFILL_TICKS = 2


class RateCap:
    """Per-kind token buckets; :meth:`allow` spends a token if there is one."""

    def __init__(self, burst: int = BURST, refill_ticks: int = REFILL_TICKS):
        self.burst = burst
        self.refill_ticks = refill_ticks
        self._buckets: dict[str, tuple[float, int]] = {}
        """kind -> (tokens, tick they were counted at)."""
        self.dropped: dict[str, int] = {}
        """kind -> texts dropped since the last one of that kind went out."""
        self.dropped_total = 0

    def allow(self, kind: str, tick: int, cost: int = 1) -> bool:
        """Spend ``cost`` tokens of ``kind`` if it has them (all or nothing); else count one drop."""
        if kind not in self._buckets and len(self._buckets) >= MAX_KINDS:
            kind = "other"
        tokens, since = self._buckets.get(kind, (float(self.burst), tick))
        tokens = min(float(self.burst), tokens + (tick - since) / self.refill_ticks)
        if tokens >= cost:
            self._buckets[kind] = (tokens - cost, tick)
            return True
        self._buckets[kind] = (tokens, tick)
        self.dropped[kind] = self.dropped.get(kind, 0) + 1
        self.dropped_total += 1
        return False

    def take_dropped(self, kind: str) -> int:
        """How many texts of ``kind`` were dropped since the last one that went out (and reset it)."""
        return self.dropped.pop(kind, 0)
