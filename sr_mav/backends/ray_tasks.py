"""The Ray backend: each job a Ray task of one CPU, on a Ray instance started for the run or on a cluster.

What goes over the wire: ``(fn, shared)`` once, through Ray's object store; per job its index and item
(pickled); per result the job's return value and the worker's sr-mav version. A worker with another
version stops the run, so one cluster never mixes two codes' results.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import sr_mav
from sr_mav.errors import BackendError, SRMavError

INSTALL_HINT = "--backend ray needs Ray: pip install 'sr-mav[ray]'"
CONNECT_TIMEOUT_S = 5.0
"""How long the cluster's port may take to answer before the address counts as unreachable (Ray itself
would wait minutes)."""
QUEUE_PER_CPU = 4
"""Jobs submitted ahead per CPU: enough to keep every worker busy, few enough for a huge campaign."""
AUTH_HINT = (" (a cluster with token authentication, Ray's default, wants RAY_AUTH_MODE=token and its token "
             "in ~/.ray/auth_token or RAY_AUTH_TOKEN: docs/campaign.md)")
TOKEN_NOTICE_LOGGER = "ray._private.authentication.authentication_token_setup"
"""Ray warns there, on every new local instance, that token authentication is on (its default)."""


def import_ray():
    """Ray, or the one line that says how to install it."""
    try:
        import ray
    except ModuleNotFoundError:
        raise BackendError(INSTALL_HINT) from None
    return ray


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Fail in one line, within ``timeout_s``, when nothing answers at ``HOST:PORT`` (or ``ray://HOST:PORT``)."""
    if address == "auto":
        return
    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise BackendError(f"--address wants HOST:PORT, ray://HOST:PORT or auto, got {address!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise BackendError(f"no Ray cluster answers at {address} ({reason}); start one with "
                           f"'ray start --head' there, or leave out --address for a local instance") from None


def _job(job: tuple[Callable, Any], index: int, item: Any) -> tuple[str, int, Any]:
    fn, shared = job
    return sr_mav.__version__, index, fn(shared, item)


class RayRunner:
    """Connected on entering (one :class:`BackendError` line if it cannot), stopped or disconnected on leaving,
    also after an error or a consumer that stops early."""

    def __init__(self, workers: int | None = None, address: str | None = None):
        self.workers, self.address = workers, address
        self.ray = None

    def __enter__(self) -> RayRunner:
        ray = import_ray()
        if self.address is not None:
            check_reachable(self.address)
        options = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": False}
        notice = logging.getLogger(TOKEN_NOTICE_LOGGER)
        level = notice.level
        try:
            if self.address is None:  # a fresh instance on this machine, never someone's running cluster
                notice.setLevel(logging.ERROR)  # token authentication is on; docs/campaign.md says so
                ray.init(address="local", num_cpus=self.workers, **options)
            else:
                ray.init(address=self.address, **options)
        except Exception as exc:  # noqa: BLE001 -- whatever Ray raises while connecting is this one line
            where = f"the cluster at {self.address}" if self.address else "a local Ray instance"
            hint = AUTH_HINT if self.address not in (None, "auto") and "RAY_AUTH_MODE" not in os.environ else ""
            raise BackendError(f"cannot connect to {where}: {_first_line(exc)}{hint}") from None
        finally:
            notice.setLevel(level)
        self.ray = ray
        return self

    def __exit__(self, *exc) -> None:
        self.ray.shutdown()

    @property
    def cpus(self) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def run(self, fn: Callable[[Any, Any], Any], shared: Any, items: Sequence) -> Iterator[tuple[int, Any]]:
        """``(index, fn(shared, items[index]))`` as the tasks finish. On a cluster, ``--workers`` caps the
        tasks in flight; a local instance has exactly that many CPUs."""
        ray = self.ray
        ahead = self.workers if (self.workers and self.address is not None) else QUEUE_PER_CPU * self.cpus
        remote = ray.remote(num_cpus=1)(_job)
        job = ray.put((fn, shared))
        todo = iter(enumerate(items))
        pending: list = []
        try:
            while True:
                for index, item in todo:
                    pending.append(remote.remote(job, index, item))
                    if len(pending) >= ahead:
                        break
                if not pending:
                    return
                ready, pending = ray.wait(pending, num_returns=1)
                version, index, result = _get(ray, ready[0])
                if version != sr_mav.__version__:
                    raise BackendError(f"a Ray worker runs sr-mav {version}, this machine {sr_mav.__version__}: "
                                       "install the same sr-mav on every node")
                yield index, result
        finally:
            for ref in pending:  # a consumer that stops early or an error: nothing left running
                ray.cancel(ref)


def _get(ray, ref):
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:  # the job's own error: raised here as it was there
        cause = getattr(exc, "cause", None)
        if isinstance(cause, SRMavError):
            raise cause from None
        raise
    except ray.exceptions.RayError as exc:  # a worker or node lost beyond Ray's retries
        raise BackendError(f"Ray lost a job: {_first_line(exc)}") from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
