"""Every field from the wire, checked before it is used: the one place the handlers of both ends share.

A MAVLink frame with a valid CRC still carries whatever its sender chose: NaN, infinities, 1e38 in a
float32, a value no enum has. Python's ``int()`` raises on NaN and infinity, ``struct`` raises on an
integer out of its field's range, so an unchecked field is a way to stop the process. Each helper here
returns the checked value or raises :class:`Refused`, which names one of a small fixed set of reason
classes (:data:`REASONS`): counters keyed by them stay bounded whatever arrives. The dispatch points
(``fc_messages.handle``, ``fc_commands.run_command``, the companion's ``dispatch``) catch it, answer with
the documented refusal and change no state.

Integer conversions truncate toward zero, as the C casts of a real autopilot do (ArduPilot reads a mode
or a message id from a float param as ``(uint32_t)param``), so every value valid traffic sends converts
exactly as before.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from sr_mav.mavlink.protocol import mavlink

NON_FINITE = "non-finite"
OUT_OF_RANGE = "out of range"
WRONG_TYPE = "wrong type"
UNKNOWN_VALUE = "unknown value"
REASONS = (NON_FINITE, OUT_OF_RANGE, WRONG_TYPE, UNKNOWN_VALUE)
"""The reason classes refusals are counted by; no other key is ever counted."""

# integer ranges of MAVLink field types
UINT8 = (0, 2**8 - 1)
INT16 = (-(2**15), 2**15 - 1)
UINT16 = (0, 2**16 - 1)
INT32 = (-(2**31), 2**31 - 1)
UINT32 = (0, 2**32 - 1)
INT64 = (-(2**63), 2**63 - 1)
MSG_ID = (0, 2**24 - 1)
"""MAVLink 2 message ids are 24 bits."""
SR_CYCLE_ID = (0, 2**24)
"""Cycle ids travel in a float32 param: integers are exact up to 2**24."""
SR_TICK = (0, 2**32 - 1)
"""A checkpoint's decision tick (float32 param3): exact up to 2**24 ticks (46 h at 100 Hz), beyond that
within the float32 spacing (2 ticks up to 93 h)."""
MAX_YAW_RAD = 2 * math.pi
"""A yaw setpoint beyond one turn either way is refused (the controller would spin to an unwrapped angle)."""

_REAL_TYPES = (int, float, np.integer, np.floating)


class Refused(Exception):
    """A field that cannot be used: ``reason`` is one of :data:`REASONS`; ``result`` the MAV_RESULT a command
    is answered with (DENIED, or UNSUPPORTED for a command that is not ours)."""

    def __init__(self, reason: str, field: str, value: object, result: int = mavlink.MAV_RESULT_DENIED):
        assert reason in REASONS
        super().__init__(f"{field} {_short(value)}: {reason}")
        self.reason = reason
        self.field = field
        self.result = result

    @property
    def text(self) -> str:
        return str(self)


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 16 else text[:13] + "..."


def real(value: object, field: str) -> float:
    """Any number (NaN and infinities included) as a float; anything else is the wrong type."""
    if isinstance(value, bool) or not isinstance(value, _REAL_TYPES):
        raise Refused(WRONG_TYPE, field, value)
    try:
        return float(value)
    except OverflowError:  # an int beyond the float range
        raise Refused(OUT_OF_RANGE, field, value) from None


def finite(value: object, field: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    """A finite float in ``[lo, hi]``."""
    v = real(value, field)
    if not math.isfinite(v):
        raise Refused(NON_FINITE, field, value)
    if not lo <= v <= hi:
        raise Refused(OUT_OF_RANGE, field, value)
    return v


def integer(value: object, field: str, bounds: tuple[int, int]) -> int:
    """An integer in ``bounds`` (inclusive); a float is truncated toward zero first, as a C cast does.

    Never raises anything but :class:`Refused`: NaN and infinities are refused before ``int()``."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        v = int(value)
    else:
        f = real(value, field)
        if not math.isfinite(f):
            raise Refused(NON_FINITE, field, value)
        v = int(f)
    if not bounds[0] <= v <= bounds[1]:
        raise Refused(OUT_OF_RANGE, field, value)
    return v


def member(value: int, field: str, allowed: Iterable[int]) -> int:
    """``value`` if it is one of ``allowed``."""
    if value not in allowed:
        raise Refused(UNKNOWN_VALUE, field, value)
    return value


def text(value: object, field: str, max_len: int = 16) -> str:
    """A string field (pymavlink decodes char arrays to ``str``) of at most ``max_len`` characters."""
    if not isinstance(value, str):
        raise Refused(WRONG_TYPE, field, value)
    if len(value) > max_len:
        raise Refused(OUT_OF_RANGE, field, value)
    return value


def byte_array(value: object, field: str, min_len: int) -> bytes:
    """A uint8 array of at least ``min_len`` bytes (a list of ints 0-255, as pymavlink decodes one)."""
    if not isinstance(value, (list, tuple, bytes, bytearray)):  # bytes(n) of an int would allocate n bytes
        raise Refused(WRONG_TYPE, field, value)
    try:
        data = bytes(value)
    except (TypeError, ValueError):
        raise Refused(WRONG_TYPE, field, value) from None
    if len(data) < min_len:
        raise Refused(OUT_OF_RANGE, field, value)
    return data


def command_params(params: list) -> list[float]:
    """COMMAND_LONG's seven params (COMMAND_INT's x, y as params 5-6) as floats: numbers of any value,
    NaN included (each command checks the ones it reads); a param of another type refuses the command."""
    if not isinstance(params, (list, tuple)) or len(params) != 7:
        raise Refused(WRONG_TYPE, "params", params)
    return [real(v, f"param{i + 1}") for i, v in enumerate(params)]


def yaw(value: object, field: str = "yaw") -> float:
    """A yaw angle (rad), finite and within one turn either way (:data:`MAX_YAW_RAD`)."""
    return finite(value, field, -MAX_YAW_RAD, MAX_YAW_RAD)


# --- bad frames ------------------------------------------------------------------------------------
FRAME_ERRORS = ("bad CRC", "bad prefix", "bad length", "bad flags", "bad signature", "undecodable",
                "truncated frame", "other")
"""The classes :func:`frame_error_class` maps a parser's complaint to (``link.bad_reasons``' keys)."""

_FRAME_PATTERNS = (("crc", "bad CRC"), ("prefix", "bad prefix"), ("length", "bad length"),
                   ("incompat_flags", "bad flags"), ("signature", "bad signature"), ("unpack", "undecodable"),
                   ("instantiate", "undecodable"), ("truncated", "truncated frame"))


def frame_error_class(reason: str) -> str:
    """One of :data:`FRAME_ERRORS` for pymavlink's reason text (which embeds CRC values and lengths)."""
    low = reason.lower()
    for pattern, cls in _FRAME_PATTERNS:
        if pattern in low:
            return cls
    return "other"
