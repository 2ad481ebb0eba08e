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


def loss_arg(text: str) -> float:
    from sr_mav.mavlink.faults import parse_loss

    try:
        return parse_loss(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def delay_arg(text: str) -> tuple[float, float]:
    from sr_mav.mavlink.faults import parse_delay

    try:
        return parse_delay(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
