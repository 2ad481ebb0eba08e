"""A disk memo for the design's solvers: every process of a flight (launcher, FC, companion) and every later
run with the same inputs reads P (and the Riccati and matrix-exponential results) instead of importing cvxpy
and scipy and solving (about 1.5 s for the SDPs, 0.2-0.4 s for scipy's import).

The key is a SHA-256 of the inputs' bytes, shapes and dtypes, the function's own source and the cvxpy,
Clarabel, scipy and numpy versions: any change to what the solver sees, to the call, or to the solver is a
new entry.
What is stored is what the solver returned (the same bits a fresh solve gives on this machine, tested).
``SR_MAV_CACHE_DIR`` moves the folder (default ``$XDG_CACHE_HOME/sr-mav``, else ``~/.cache/sr-mav``);
``SR_MAV_CACHE_DIR=off`` solves every time. An unreadable or damaged entry is solved again and rewritten.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
import tempfile
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import numpy as np


def cache_dir() -> Path | None:
    where = os.environ.get("SR_MAV_CACHE_DIR", "")
    if where == "off":
        return None
    if where:
        return Path(where)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "sr-mav"


def _versions() -> str:
    out = []
    for dist in ("cvxpy", "clarabel", "scipy", "numpy"):
        try:
            out.append(f"{dist}={metadata.version(dist)}")
        except metadata.PackageNotFoundError:
            out.append(f"{dist}=none")
    return ",".join(out)


@functools.cache
def _code_tag(fn: Callable) -> bytes:
    """The function's source and the solver versions: read once per process (about 10 ms), not per call."""
    try:
        code = inspect.getsource(fn).encode()
    except (OSError, TypeError):  # no source on disk (a frozen install): its bytecode then
        code = fn.__code__.co_code
    return code + _versions().encode()


def _key(fn: Callable, args: tuple) -> str:
    h = hashlib.sha256(_code_tag(fn))
    for arg in args:
        if arg is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(arg, dtype=float)
        h.update(f"{a.shape}|{a.dtype}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def disk_memo(fn: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """Memoize ``fn(*arrays) -> array`` on disk (positional array or None arguments only)."""
    @functools.wraps(fn)
    def memo(*args):
        folder = cache_dir()
        if folder is None:
            return fn(*args)
        path = folder / f"{fn.__name__}-{_key(fn, args)}.npy"
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError):
            pass  # not there yet, or damaged: solve and (re)write
        result = fn(*args)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=folder, suffix=".tmp", delete=False) as fh:
                np.save(fh, result, allow_pickle=False)
            os.replace(fh.name, path)  # atomic: a parallel reader sees the whole entry or none
        except OSError:
            pass  # a read-only home: solve every time, as without a cache
        return result

    memo.uncached = fn
    return memo
