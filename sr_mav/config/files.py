"""The one reader of the files a user hands in: configurations, campaign and sweep specs, design files and
airframes.

Each is hostile until checked: read only up to :data:`MAX_FILE_BYTES` from a regular file, decoded as UTF-8,
its nesting bounded before the parser recurses (a TOML text by a linear pre-scan, a JSON one by the
parser's RecursionError and a walk of the result), its top level a table. Every failure is one line of the
caller's error class naming the file; what the values mean is the caller's to check.
"""

from __future__ import annotations

import json
import os
import re
import stat
from pathlib import Path
from typing import Any

from sr_mav.errors import ConfigError, SRMavError

MAX_FILE_BYTES = 256 * 1024
"""A config, spec, design or airframe file is read only up to this size (the shipped ones are below 13 KB)."""
MAX_NESTING = 16
"""Deepest nesting of tables, arrays and dotted-key parts a file may have (the shipped ones: 4)."""


def read_document(path: str | Path, what: str, error: type[SRMavError] = ConfigError,
                  syntax: str | None = None) -> dict[str, Any]:
    """The one reader of the files a user hands in (configs, specs, design files): a regular file of at most
    :data:`MAX_FILE_BYTES`, UTF-8, TOML or JSON (``syntax``; default by the suffix) nested at most
    :data:`MAX_NESTING` deep, whose top level is a table. Each failure is one ``error`` line naming the file."""
    path = Path(path)
    syntax = syntax or ("JSON" if path.suffix.lower() == ".json" else "TOML")
    text = _read_bounded(path, what, error)
    if syntax == "TOML" and _toml_nesting(text) > MAX_NESTING:
        raise error(f"{what} {_shown(path)} nests tables, arrays or dotted keys deeper than {MAX_NESTING}")
    try:
        doc = json.loads(text, parse_constant=_no_constant) if syntax == "JSON" else load_toml(text)
    except RecursionError:
        raise error(f"{what} {_shown(path)} nests deeper than {MAX_NESTING}") from None
    except ValueError as exc:  # json.JSONDecodeError and tomllib.TOMLDecodeError are ValueErrors
        raise error(f"{what} {_shown(path)} is not valid {syntax}: {exc}") from None
    if _depth(doc) > MAX_NESTING:
        raise error(f"{what} {_shown(path)} nests deeper than {MAX_NESTING}")
    if not isinstance(doc, dict):
        raise error(f"{what} {_shown(path)}: the top level must be a {'JSON object' if syntax == 'JSON' else 'table'}")
    return doc


def load_toml(text: str) -> dict[str, Any]:
    """TOML text as a dict (tomllib; tomli on Python 3.10): configuration files and campaign specs."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    return tomllib.loads(text)


def _read_bounded(path: Path, what: str, error: type[SRMavError]) -> str:
    """At most :data:`MAX_FILE_BYTES` + 1 bytes of a regular file (never a FIFO, a device or /dev/zero)."""
    shown = _shown(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))  # a FIFO without a writer: no wait
    except FileNotFoundError:
        raise error(f"cannot read {what} {shown}: it does not exist") from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
        raise error(f"cannot read {what} {shown}: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise error(f"cannot read {what} {shown}: not a regular file")
        with open(fd, "rb", closefd=False) as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise error(f"cannot read {what} {shown}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_FILE_BYTES:
        raise error(f"{what} {shown} is larger than {MAX_FILE_BYTES:,} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{what} {shown} is not UTF-8 text: {exc}") from None


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")


def _depth(doc: Any) -> int:
    """Nesting depth of parsed tables and arrays, walked without recursion, stopping past :data:`MAX_NESTING`."""
    deepest, todo = 0, [(doc, 1)]
    while todo:
        value, depth = todo.pop()
        if not isinstance(value, (dict, list)):
            continue
        deepest = max(deepest, depth)
        if depth > MAX_NESTING:
            break
        todo.extend((v, depth + 1) for v in (value.values() if isinstance(value, dict) else value))
    return deepest


_TOML_KEY_MARKS = re.compile(r"[\"'#\n.=}]")
_TOML_VALUE_MARKS = re.compile(r"[\"'#\n\[\]{}]")
_TOML_TABLE_VALUE_MARKS = re.compile(r"[\"'#\n\[\]{},]")


def _toml_nesting(text: str) -> int:
    """The deepest bracket nesting or longest dotted key of a TOML text, by one scan that stops past
    :data:`MAX_NESTING`: tomllib recurses on nesting and is quadratic in a dotted key's length (a
    100,000-part key takes minutes and gigabytes), so both are bounded before it parses."""
    deepest, stack, in_key, parts, i = 0, [], True, 1, 0
    while deepest <= MAX_NESTING:
        marks = (_TOML_KEY_MARKS if in_key else
                 _TOML_TABLE_VALUE_MARKS if stack and stack[-1] == "{" else _TOML_VALUE_MARKS)
        match = marks.search(text, i)
        if match is None:
            break
        i, ch = match.start(), match.group()
        if ch in "\"'":
            i = _toml_string_end(text, i)
            continue
        if ch == "#":
            i = text.find("\n", i)
            if i < 0:
                break
            continue
        if ch == "\n" and not stack:
            in_key, parts = True, 1
        elif ch == ".":
            parts += 1
            deepest = max(deepest, parts)
        elif ch == "=":
            in_key, parts = False, 1
        elif ch in "[{":
            stack.append(ch)
            deepest = max(deepest, len(stack) + 1)
            in_key = ch == "{"
        elif ch in "]}" and stack:
            stack.pop()
            in_key = False
        elif ch == ",":
            in_key, parts = True, 1
        i += 1
    return deepest


def _toml_string_end(text: str, i: int) -> int:
    """The index after the TOML string opening at ``i`` (basic or literal, one- or multi-line)."""
    quote = text[i]
    if text.startswith(quote * 3, i):
        end, j = quote * 3, i + 3
    else:
        end, j = quote, i + 1
    stop = len(text)
    if len(end) == 1:  # a one-line string ends at its line at the latest: tomllib refuses it there
        line_end = text.find("\n", j)
        stop = stop if line_end < 0 else line_end
    while True:
        k = text.find(end, j, stop)
        if k < 0:
            return stop
        slashes = 0
        while quote == '"' and k - 1 - slashes >= j and text[k - 1 - slashes] == "\\":
            slashes += 1
        if slashes % 2:
            j = k + 1  # an escaped quote
            continue
        return k + len(end)


def _shown(path: Path, limit: int = 200) -> str:
    """A path for a one-line message: as typed, or its cut repr if it is long or holds control characters."""
    text = str(path)
    return text if len(text) <= limit and text.isprintable() else repr(text)[:limit] + "..."
