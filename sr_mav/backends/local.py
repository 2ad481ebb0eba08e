"""The default backend: a process pool on this machine (in this process with one worker).

The workers come from a fork server, not a fork of this process: a fork copies whatever locks this
process's threads hold at that moment (tqdm's monitor, a torch or Ray thread), and a worker that needs one
waits for ever. The server imports the job's module once, so each worker starts warm, and before it
:mod:`sr_mav.backends.one_thread`, so each worker does its linear algebra on one thread.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

_JOB: tuple[Callable, Any] | None = None
"""A pool worker's ``(fn, shared)``, set once by :func:`_start_worker`."""


def _start_worker(fn: Callable, shared: Any) -> None:
    global _JOB
    _JOB = (fn, shared)


def _call(index: int, item: Any) -> tuple[int, Any]:
    fn, shared = _JOB
    return index, fn(shared, item)


class PoolRunner:
    """A fresh pool per :meth:`run`, of ``workers`` processes (default: every core, at most one per item)."""

    def __init__(self, workers: int | None = None):
        self.workers = workers

    def __enter__(self) -> PoolRunner:
        return self

    def __exit__(self, *exc) -> None:
        return None

    def run(self, fn: Callable[[Any, Any], Any], shared: Any, items: Sequence) -> Iterator[tuple[int, Any]]:
        workers = self.workers or min(os.cpu_count() or 1, max(1, len(items)))
        if workers <= 1 or len(items) <= 1:
            for index, item in enumerate(items):
                yield index, fn(shared, item)
            return
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(["sr_mav.backends.one_thread", fn.__module__])
        with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_start_worker,
                                 initargs=(fn, shared)) as pool:
            futures = [pool.submit(_call, i, item) for i, item in enumerate(items)]
            try:
                for future in as_completed(futures):
                    yield future.result()
            finally:  # an error or a consumer that stops early: drop what has not started
                for future in futures:
                    future.cancel()
