"""argparse types of the command line: each turns a bad value into argparse's one-line error before any
command runs."""

from __future__ import annotations

import argparse
import math


def _whole_number(text: str, least: int, message: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{message}, got {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"{message}, got {value}")
    return value


def seed_arg(text: str) -> int:
    return _whole_number(text, 0, "seed must be a non-negative integer")


def noise_arg(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"noise must be a number of metres, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"noise must be a finite sigma >= 0 (metres), got {text}")
    return value


def positive_arg(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def count_arg(text: str) -> int:
    return _whole_number(text, 1, "expected a whole number >= 1")


def point_arg(text: str) -> tuple[float, float, float]:
    """``X,Y,Z``: three finite numbers (metres, mission coordinates: x, y, altitude up)."""
    parts = text.split(",")
    try:
        values = tuple(float(part) for part in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(value) for value in values):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z (three numbers in metres), got {text!r}")
    return values


def mocap_arg(text: str) -> tuple[float, int]:
    """``NOISE_M,LATENCY_MS``: the mocap feed's position noise (0-1 m) and latency (0-500 ms, whole)."""
    parts = text.split(",")
    try:
        noise, latency = float(parts[0]), int(parts[1]) if len(parts) == 2 else None
    except (ValueError, IndexError):
        noise, latency = math.nan, None
    if latency is None or not (math.isfinite(noise) and 0 <= noise <= 1 and 0 <= latency <= 500):
        raise argparse.ArgumentTypeError(f"expected NOISE_M,LATENCY_MS (noise 0-1 m, latency 0-500 whole ms, e.g. "
                                         f"0.005,20), got {text!r}")
    return noise, latency


def _checked(check, text: str, errors: type[Exception] | tuple[type[Exception], ...]):
    """``check(text)``, its error as argparse's (``argument --x: MESSAGE``, exit 2)."""
    try:
        return check(text)
    except errors as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def loss_arg(text: str) -> float:
    from sr_mav.mavlink.faults import parse_loss

    return _checked(parse_loss, text, ValueError)


def delay_arg(text: str) -> tuple[float, float]:
    from sr_mav.mavlink.faults import parse_delay

    return _checked(parse_delay, text, ValueError)


def url_arg(text: str) -> str:
    """A MAVLink endpoint URL (:func:`sr_mav.mavlink.endpoint.parse_endpoint`: scheme, host that resolves, port
    1-65535) or ``none``; kept as written (the link resolves it again when it opens)."""
    from sr_mav.errors import UsageError
    from sr_mav.mavlink.endpoint import NONE, parse_endpoint

    if text.lower() != NONE:
        _checked(lambda url: parse_endpoint(url, "URL"), text, UsageError)
    return text


def port_arg(text: str) -> int:
    from sr_mav.errors import UsageError
    from sr_mav.mavlink.endpoint import check_port

    return _checked(check_port, text, UsageError)


def address_arg(text: str) -> tuple[str, int]:
    """``HOST:PORT``, resolved to (IPv4, port)."""
    from sr_mav.errors import UsageError
    from sr_mav.mavlink.endpoint import parse_address

    return _checked(lambda address: parse_address(address, "the address"), text, UsageError)


#: ``sr-mav fly``'s per-flight nonce: this many lower-case hex digits (64 random bits).
FLIGHT_ID_HEX = 16


def flight_id_arg(text: str) -> str:
    """``--flight-id``, the nonce ``sr-mav fly`` gives both children for their summaries."""
    if len(text) != FLIGHT_ID_HEX or any(c not in "0123456789abcdef" for c in text):
        raise argparse.ArgumentTypeError(f"a flight id is {FLIGHT_ID_HEX} lower-case hex digits, got {text[:40]!r}")
    return text
