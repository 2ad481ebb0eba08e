"""Helpers for tests that run real FC and companion processes on localhost UDP."""

from __future__ import annotations

import atexit
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: Children run here, so the logs `sr-mav fly` always writes land in a scratch folder, not in the repo.
WORKDIR = tempfile.mkdtemp(prefix="sr-mav-tests-")


SHORT_GOAL_M = 2.0
"""The short mission flies from (1, 1, 1) to this on every axis, a quarter of the reference path to (5, 5, 5):
baseline 14 SR cycles in 36.5 s (seed 3) instead of 54 in 138 s, every phase flown. For the checks that hold
tick by tick or cycle by cycle, whatever the mission's length."""


def mission_section(goal_m: float = SHORT_GOAL_M) -> dict:
    """The ``[mission]`` from (1, 1, 1) to ``goal_m`` on every axis, within 120 s (``SRMavConfig().replace``)."""
    return {"start": [1.0, 1.0, 1.0], "goal": [goal_m] * 3, "max_time_s": 120.0}


def short_mission(goal_m: float = SHORT_GOAL_M) -> str:
    """The path of a config file (``--config``) with :func:`mission_section`, written once per session."""
    path = Path(WORKDIR) / f"mission-to-{goal_m:g}.json"
    if not path.exists():
        path.write_text(json.dumps({"mission": mission_section(goal_m)}))
    return str(path)


def sr_mav_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sr_mav.cli", *args]


def run_sr_mav(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(sr_mav_cmd(*args), capture_output=True, text=True, timeout=timeout, cwd=WORKDIR)


_MISSIONS: dict[tuple[str, ...], str] = {}
_STARTED: dict[tuple[str, ...], subprocess.Popen] = {}


def communicate_or_kill(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """``proc.communicate(timeout)``; a process still running after it (a timeout, a failed assert) is killed."""
    try:
        return proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def _mission_stdout(args: tuple[str, ...]) -> str:
    if args not in _MISSIONS:
        proc = _STARTED.pop(args, None)
        if proc is None:
            out = run_sr_mav("mission", *args, "--json")
        else:
            stdout, stderr = communicate_or_kill(proc, timeout=240)
            out = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
        assert out.returncode == 0, out.stderr[-2000:]
        _MISSIONS[args] = out.stdout
    return _MISSIONS[args]


def start_mission(*args: str) -> None:
    """Start ``sr-mav mission ARGS --json`` in the background unless this session has it already, so that it
    runs beside a flight (a lockstep flight keeps about one core busy); :func:`mission_summary` reads it."""
    if args not in _MISSIONS and args not in _STARTED:
        _STARTED[args] = subprocess.Popen(sr_mav_cmd("mission", *args, "--json"), stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, cwd=WORKDIR)


@atexit.register
def _stop_started_missions() -> None:  # started by a test that failed before it read them
    for proc in _STARTED.values():
        if proc.poll() is None:
            proc.kill()


def mission_summary(*args: str) -> dict:
    """``sr-mav mission ARGS --json`` (the in-process mission a flight must reproduce), run once per test
    session for each ARGS: the mission is seeded, so a second run prints the same (all but its wall time)."""
    return json.loads(_mission_stdout(args))


def fly_with_log(path: Path, seed: int, governor: str = "baseline") -> dict:
    """One full `sr-mav fly` over UDP that records to ``path``; returns its live summary."""
    out = run_sr_mav("fly", "--governor", governor, "--seed", str(seed), "--log", str(path), "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


@contextmanager
def process(*args: str, stderr_path: Path | None = None):
    """A child ``sr-mav`` process that is always stopped (TERM, then KILL) when the block ends."""
    err = open(stderr_path, "w") if stderr_path else subprocess.DEVNULL
    proc = subprocess.Popen(sr_mav_cmd(*args), stdout=subprocess.DEVNULL, stderr=err, stdin=subprocess.DEVNULL,
                            cwd=WORKDIR)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if stderr_path:
            err.close()


def listener(port: int):
    """A pymavlink endpoint bound on ``port`` (the FC sends there with udpout)."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191,
                                      dialect="common")
    return conn


def wait_for(conn, kind: str, timeout: float = 20.0, condition=lambda m: True):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=kind, blocking=True, timeout=0.2)
        if msg is not None and condition(msg):
            return msg
    raise AssertionError(f"no {kind} within {timeout} s")


def read_json(path: Path) -> dict:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size > 0:
            return json.loads(path.read_text())
        time.sleep(0.05)
    raise AssertionError(f"{path} was not written")
