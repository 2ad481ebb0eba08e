"""Which lockstep ticks a companion setpoint acknowledges (docs/protocol.md, Clocks, items 3-5).

The FC's half: :func:`acknowledge` (a setpoint's stamp: this tick, or a grant through a later one),
:func:`on_level` (a grant that ends near the setpoint, or is quiet) and :func:`ends_here` (each stepped tick,
before :func:`sr_mav.mavlink.fc_telemetry.publish_tick` sends its telemetry). The companion's half:
:func:`level_message` and :func:`design_fingerprint`. Both sides judge "near" on the same numbers: the estimate
as the wire carries it and the setpoint the FC follows.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from sr_mav.control.sets import pnorm2
from sr_mav.mavlink import validate as v
from sr_mav.mavlink.protocol import LOCKSTEP_GRANT_MAX_TICKS, mavlink
from sr_mav.sr.wire import wire_round

LEVEL_PREFIX = b"LS"
"""NAMED_VALUE_FLOAT ``LS`` + the design's fingerprint, in front of a grant: its level."""
QUIET_PREFIX = b"LQ"
"""``LQ`` + the fingerprint: its level, and the grant is quiet (no estimate on the companion link at the ticks
the FC runs through; the GCS link and the FC's log still get every tick)."""
NEAR_MARGIN = 0.01
"""The companion asks the FC to stop at ``||x_hat - x_sp||_P^2 <= hint (1 + NEAR_MARGIN)`` and answers every
tick at or below ``hint (1 + 2 NEAR_MARGIN)``: a tick its supervisor may decide on always stops the FC, and
a tick the FC stops at is always answered, for any rounding between the two sides below 1 % of the level."""


def design_fingerprint(p: np.ndarray) -> bytes:
    """8 hex digits of the P matrix's bytes: a level is only meant for the design it was computed on."""
    return hashlib.blake2s(np.ascontiguousarray(p, dtype=np.float64).tobytes(), digest_size=4).hexdigest().encode()


def level_name(p: np.ndarray, quiet: bool = False) -> bytes:
    return (QUIET_PREFIX if quiet else LEVEL_PREFIX) + design_fingerprint(p)


def level_message(answered_ms: int, level: float, p: np.ndarray, quiet: bool = False):
    """The companion's, in front of its setpoint: the grant it stamps, made on tick ``answered_ms``'s estimate,
    ends at the first tick whose estimate is within ``level`` of the setpoint (0: runs to its stamp)."""
    return mavlink.MAVLink_named_value_float_message(answered_ms, level_name(p, quiet), level)


def acknowledge(ep, msg) -> None:
    """A companion setpoint stamped with the current tick's ``time_boot_ms`` acknowledges it; one stamped up
    to :data:`LOCKSTEP_GRANT_MAX_TICKS` ticks later acknowledges every tick through that one (a grant: the FC
    steps through them without waiting), ending early near the setpoint if a level came in front of it
    (:func:`on_level`). Other stamps acknowledge nothing."""
    core = ep.core
    stamp, now = msg.time_boot_ms, core.time_boot_ms
    level, ep.pending_level = ep.pending_level, None
    if not isinstance(stamp, int) or not now <= stamp <= now + LOCKSTEP_GRANT_MAX_TICKS * core.dt_ms:
        return
    if (stamp - now) % core.dt_ms:
        return
    through = core.tick + (stamp - now) // core.dt_ms
    answered, value, quiet = level if level is not None else (now, 0.0, False)
    if value is None:
        through, value = core.tick, 0.0  # a level for another design: nothing past this tick is granted
    elif value and ep.ack_tick < core.tick and answered < now and _near(ep, value):
        return  # made before the tick we wait at, which is near: the companion answers that tick itself
    if through > ep.ack_tick or (level is not None and through == ep.ack_tick):  # (an older grant: no change)
        ep.grant_level, ep.quiet_grant = value or None, quiet
    ep.ack_tick = max(ep.ack_tick, through)


def on_level(ep, msg) -> None:
    """NAMED_VALUE_FLOAT ``LS``/``LQ`` + fingerprint on the companion link: the level (0: none) of the grant in
    the setpoint that follows (in the same datagram), ``time_boot_ms`` the tick the companion decided it on;
    ``LQ`` also makes it quiet. Another fingerprint is counted and grants nothing past the tick; a level that
    is not a finite number >= 0, or a tick in the FC's future, is refused (:class:`~.validate.Refused`)."""
    name = v.text(msg.name, "name").encode()
    if not name.startswith((LEVEL_PREFIX, QUIET_PREFIX)):
        return  # another named value: for the log only
    answered = v.integer(msg.time_boot_ms, "time_boot_ms", v.UINT32)
    if answered > ep.core.time_boot_ms:
        raise v.Refused(v.OUT_OF_RANGE, "time_boot_ms", answered)
    level = v.finite(msg.value, "value", 0.0, math.inf)
    if name[2:] != design_fingerprint(ep.design.p):
        ep.counters["foreign_levels"] += 1
        if ep.counters["foreign_levels"] in (1, 100):
            ep.log(f"lockstep level {name.decode()} is for another design (ours: {level_name(ep.design.p).decode()}):"
                   " one tick at a time")
        ep.pending_level = (answered, None, False)
        return
    ep.pending_level = (answered, level, name.startswith(QUIET_PREFIX))


def _near(ep, level: float) -> bool:
    """The current tick's estimate as the wire carried it, against the setpoint the FC follows, within ``level``."""
    core = ep.core
    return pnorm2(wire_round(core.estimate) - core.legit_setpoint, ep.design.p) <= level


def ends_here(ep) -> bool:
    """After a granted tick's step, before its telemetry: does a grant with a level stop here (its estimate as
    the wire carries it, against the setpoint the FC follows, within the level)? Then the tick waits for its
    answer."""
    core = ep.core
    if ep.grant_level is None or ep.ack_tick < core.tick or not _near(ep, ep.grant_level):
        return False
    ep.ack_tick, ep.grant_level = core.tick - 1, None
    return True
