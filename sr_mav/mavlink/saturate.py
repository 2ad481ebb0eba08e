"""Telemetry that saturates instead of raising: any state the plant reaches can still be packed.

A MAVLink field has a fixed C type. ``struct`` raises on an integer outside it (a vehicle 330 m/s fast
overflows GLOBAL_POSITION_INT's int16 cm/s), ``int()`` raises on NaN, and a float64 beyond float32's range
cannot be packed as a ``float`` either. A flight controller must go on reporting whatever its estimate
says, so the builders convert with :func:`sat_int`, and :func:`saturated_copy` is the fallback
:class:`~sr_mav.mavlink.link.MavLink` packs with (:func:`pack_saturating`) when a message still does not
fit: every field clamped to its type. Values that fit are never changed, so valid traffic packs bit for bit as before.
"""

from __future__ import annotations

import copy
import math
import struct

_F32_MAX = 3.4028234663852886e38

_INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1), "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1),
}


def sat_int(value: float, lo: int, hi: int, nan: int = 0) -> int:
    """``int(value)`` (truncated toward zero) clamped to ``[lo, hi]``; NaN gives ``nan``."""
    if value != value:  # NaN
        return nan
    if value >= hi:
        return hi
    if value <= lo:
        return lo
    return int(value)


def sat_f32(value: float) -> float:
    """``value`` clamped to the finite float32 range (NaN and infinities pack as they are)."""
    if math.isinf(value) or value != value or -_F32_MAX <= value <= _F32_MAX:
        return value
    return _F32_MAX if value > 0 else -_F32_MAX


def _sat_field(value, ftype: str):
    if ftype in _INT_RANGES:
        lo, hi = _INT_RANGES[ftype]
        try:
            return sat_int(float(value), lo, hi)
        except (TypeError, ValueError):
            return 0
    if ftype in ("float", "double"):
        try:
            return sat_f32(float(value)) if ftype == "float" else float(value)
        except (TypeError, ValueError):
            return math.nan
    return value


def saturated_copy(msg):
    """A copy of pymavlink message ``msg`` with every numeric field clamped to its C type."""
    out = copy.copy(msg)
    lengths = dict(zip(msg.ordered_fieldnames, msg.array_lengths))  # ordered_fieldnames' order, not fieldnames'
    for name, ftype in zip(msg.fieldnames, msg.fieldtypes):
        value, length = getattr(msg, name), lengths[name]
        if length and ftype != "char":
            setattr(out, name, [_sat_field(v, ftype) for v in value])
        else:
            setattr(out, name, _sat_field(value, ftype))
    return out


def pack_saturating(msg, mav) -> tuple[bytes, bool]:
    """``msg.pack(mav)``, or, if a field does not fit its type, the pack of :func:`saturated_copy`; and
    whether it had to be clamped. The first attempt is the plain pack, so valid traffic costs nothing more."""
    try:
        return msg.pack(mav), False
    except (struct.error, OverflowError, ValueError, TypeError):
        return saturated_copy(msg).pack(mav), True
