"""Where many independent jobs run: a process pool on this machine (the default) or Ray (a local instance
or an existing cluster).

A job is ``fn(shared, item)``. ``shared`` goes to each worker once (a campaign spec, a configuration); each
item is small (a cell and a seed). Results come back as they finish, each with its item's index, so a
caller streams them and still puts them back in order. The same items give the same results on either
backend and any number of workers, as long as ``fn`` depends only on its arguments. No sr-mav logic here:
``local`` and ``ray_tasks`` are thin shells around ``concurrent.futures`` and Ray.

May import: ``sr_mav.config``, ``sr_mav.errors``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Protocol

from sr_mav.errors import UsageError

BACKENDS = ("local", "ray")


class Runner(Protocol):
    """An open backend: jobs go in, ``(index, result)`` pairs come out as they finish."""

    def run(self, fn: Callable[[Any, Any], Any], shared: Any, items: Sequence) -> Iterator[tuple[int, Any]]: ...


@dataclass(frozen=True)
class Backend:
    """Which engine runs the jobs, how many at a time, and (Ray only) which cluster."""

    name: str = "local"
    workers: int | None = None  # None: every core (local), every CPU of the Ray cluster
    address: str | None = None  # None: a Ray instance started for this run and stopped after it

    def __post_init__(self) -> None:
        if self.name not in BACKENDS:
            raise UsageError(f"unknown backend {self.name!r} (choose from: {', '.join(BACKENDS)})")
        if self.workers is not None and self.workers < 1:
            raise UsageError(f"--workers must be at least 1, got {self.workers}")
        if self.address is not None and self.name != "ray":
            raise UsageError("--address is the Ray cluster's address: it needs --backend ray")

    def open(self) -> AbstractContextManager[Runner]:
        """Connect (Ray: import it, reach the cluster or start an instance): a :class:`BackendError` line
        here, before a caller writes any file; closed (Ray stopped or disconnected) on leaving."""
        if self.name == "ray":
            from sr_mav.backends.ray_tasks import RayRunner

            return RayRunner(self.workers, self.address)
        from sr_mav.backends.local import PoolRunner

        return PoolRunner(self.workers)

    def run(self, fn: Callable[[Any, Any], Any], shared: Any, items: Sequence) -> Iterator[tuple[int, Any]]:
        """Open, run every item, close: for a caller with nothing to prepare between connecting and running."""
        with self.open() as runner:
            yield from runner.run(fn, shared, items)


def in_order(results: Iterator[tuple[int, Any]], count: int) -> list:
    """The results of :meth:`Runner.run` put back in item order."""
    ordered: list = [None] * count
    for index, result in results:
        ordered[index] = result
    return ordered
