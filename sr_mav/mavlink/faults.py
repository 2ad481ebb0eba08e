"""Seeded fault injection on a link's outgoing datagrams: loss, delay and jitter (``--link-loss``, ``--link-delay``).

Each process applies its own :class:`LinkFaults` to what it sends, so one flight's two directions are
faulted independently (the FC and the companion seed theirs differently). A delayed datagram waits in
a queue that the link releases whenever its owner polls it (:meth:`MavLink.receive`, :meth:`MavLink.flush`):
no thread, and the order of two datagrams can change when jitter exceeds their spacing, as on a real
radio. The same seed drops and delays the same datagrams, in the same order of sending.
"""

from __future__ import annotations

import heapq
import math
import random
import time
from dataclasses import dataclass, field

#: Added to ``--seed`` per direction, so that the FC's and the companion's faults are independent.
DIRECTION_SEEDS = {"companion": 0x5EED0, "fc": 0x5EED1}


def parse_loss(text: str) -> float:
    """``--link-loss P``: a probability in [0, 1); ValueError with a one-line reason otherwise."""
    try:
        p = float(text)
    except ValueError:
        raise ValueError(f"link loss must be a probability in [0, 1), got {text!r}") from None
    if not math.isfinite(p) or not 0.0 <= p < 1.0:
        raise ValueError(f"link loss must be a probability in [0, 1), got {text}")
    return p


def parse_delay(text: str) -> tuple[float, float]:
    """``--link-delay MS[:JITTER]``: (delay, jitter) in milliseconds, both finite and >= 0."""
    parts = text.split(":")
    if len(parts) > 2:
        raise ValueError(f"link delay must be MS or MS:JITTER (milliseconds), got {text!r}")
    try:
        values = [float(part) for part in parts]
    except ValueError:
        raise ValueError(f"link delay must be MS or MS:JITTER (milliseconds), got {text!r}") from None
    if any(not math.isfinite(v) or v < 0 for v in values):
        raise ValueError(f"link delay and jitter must be >= 0 milliseconds, got {text}")
    return values[0], values[1] if len(values) == 2 else 0.0


@dataclass
class LinkFaults:
    """Loss probability, delay and uniform jitter (ms) of one direction, from one seed.

    :meth:`outgoing` decides each datagram's fate; :meth:`due` hands back the delayed ones whose time has come.
    """

    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    seed: int = 0
    sent: int = 0
    dropped: int = 0
    delayed: int = 0
    _rng: random.Random = field(init=False, repr=False)
    _queue: list = field(init=False, repr=False, default_factory=list)
    _order: int = field(init=False, repr=False, default=0)

    def __post_init__(self):
        self._rng = random.Random(self.seed)

    @property
    def active(self) -> bool:
        return self.loss > 0 or self.delay_ms > 0 or self.jitter_ms > 0

    def outgoing(self, data: bytes, now: float | None = None) -> bytes | None:
        """``data`` to send now, or None: dropped, or queued for :meth:`due`."""
        self.sent += 1
        rng = self._rng
        # one loss draw and one jitter draw per datagram, whatever the settings: a seed means the same fates
        lost = rng.random() < self.loss
        jitter = rng.random() * self.jitter_ms
        if lost:
            self.dropped += 1
            return None
        delay_s = (self.delay_ms + jitter) / 1000.0
        if delay_s <= 0:
            return data
        self.delayed += 1
        now = time.monotonic() if now is None else now
        self._order += 1
        heapq.heappush(self._queue, (now + delay_s, self._order, data))
        return None

    def due(self, now: float | None = None) -> list[bytes]:
        """The delayed datagrams whose release time has passed, in release order."""
        if not self._queue:
            return []
        now = time.monotonic() if now is None else now
        out = []
        while self._queue and self._queue[0][0] <= now:
            out.append(heapq.heappop(self._queue)[2])
        return out

    def next_release_in(self, now: float | None = None) -> float | None:
        """Seconds until the next delayed datagram is due (0 if overdue), None if none waits."""
        if not self._queue:
            return None
        now = time.monotonic() if now is None else now
        return max(self._queue[0][0] - now, 0.0)

    def counters(self) -> dict:
        return {"sent": self.sent, "dropped": self.dropped, "delayed": self.delayed}


def make_faults(loss: float, delay: tuple[float, float] | None, seed: int, direction: str) -> LinkFaults | None:
    """The faults of the ``direction`` (the link's name) of a process, or None when there are none."""
    delay_ms, jitter_ms = delay or (0.0, 0.0)
    faults = LinkFaults(loss, delay_ms, jitter_ms, seed + DIRECTION_SEEDS.get(direction, 0))
    return faults if faults.active else None
