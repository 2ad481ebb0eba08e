"""The real autopilots of ``../shared/``: ArduCopter SITL and PX4 SITL, started in scratch folders on free ports.

Used by the tests that fly the companion against them (``tests/test_real_autopilots.py``) and by the
benches (``bench/bench_real_autopilots.py``, ``bench/conformance_arducopter.py``). Each context manager starts
one autopilot in its own process group (ArduCopter with sr-mav's SR applet in one line:
``arducopter(workdir, applet=AppletSettings())``) and, on exit, stops it (ArduCopter: TERM; PX4: SIGINT, as its
README asks), KILLs what is left after 10 s, and checks that no process of the group is left and that its
ports can be bound again (:class:`StrayProcess` otherwise).

The PX4 runtime's ``bin/px4-*`` command links can arrive as plain 3-byte files holding the link target
(a copy that did not keep symlinks, as on this project's machines): :func:`px4_runtime` then makes a
private copy with the links restored, since PX4's start-up script runs them as commands.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from sr_mav.autopilots.applet import AppletSettings, applet_parameters, write_applet
from sr_mav.config import SRMavConfig

ROOT = Path(__file__).resolve().parent.parent


def _first_existing(*candidates: Path) -> Path | None:
    return next((p.resolve() for p in candidates if p.exists()), None)


def find_ardupilot() -> Path | None:
    """``run-arducopter`` of ``../shared/ardupilot`` (seen from the repository root), or None."""
    return _first_existing(ROOT / "../shared/ardupilot/run-arducopter", Path("/work/shared/ardupilot/run-arducopter"))


def find_px4() -> Path | None:
    """``run-px4`` of ``../shared/px4``, or None."""
    return _first_existing(ROOT / "../shared/px4/run-px4", Path("/work/shared/px4/run-px4"))


SKIP_ARDUPILOT = ("no ArduCopter SITL: ../shared/ardupilot/run-arducopter (from the repository root) does not "
                  "exist (a fresh clone outside CI)")
SKIP_PX4 = "no PX4 SITL: ../shared/px4/run-px4 (from the repository root) does not exist (a fresh clone outside CI)"


class StrayProcess(RuntimeError):
    """An autopilot left a process or a bound port behind after it was stopped."""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def udp_port_free(port: int, host: str = "0.0.0.0") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


@dataclass
class RunningAutopilot:
    """One started autopilot: where the companion connects, its process, its folder and its output."""

    name: str
    url: str
    """What ``sr-mav companion --connect`` takes."""
    proc: subprocess.Popen
    workdir: Path
    output: Path
    ports: tuple[int, ...]
    """The UDP ports it binds: they must be free again once it is stopped."""
    gcs_url: str | None = None
    """A second MAVLink link a test can talk on as a ground station (ArduCopter: serial1), or None."""
    instance: int = 0
    """The SITL instance (its ports are shifted by it; PX4's system id is instance + 1)."""

    def tail(self, n: int = 20) -> str:
        try:
            return "\n".join(self.output.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def _stop(ap: RunningAutopilot, sig: int) -> None:
    """``sig`` to the process group, KILL after 10 s; then no process of the group and no bound port is left."""
    pgid = ap.proc.pid
    for s in (sig, signal.SIGKILL):
        try:
            os.killpg(pgid, s)
        except ProcessLookupError:
            break
        try:
            ap.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            continue
        deadline = time.monotonic() + 5  # the group's other members (PX4's start-up commands) end with it
        while time.monotonic() < deadline:
            try:
                os.killpg(pgid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            continue
        break
    try:
        os.killpg(pgid, 0)
        raise StrayProcess(f"{ap.name}: process group {pgid} still alive after SIGKILL")
    except ProcessLookupError:
        pass
    deadline = time.monotonic() + 5
    busy = list(ap.ports)
    while busy and time.monotonic() < deadline:
        busy = [p for p in busy if not udp_port_free(p)]
        if busy:
            time.sleep(0.1)
    if busy:
        raise StrayProcess(f"{ap.name}: UDP port(s) {busy} still bound after it stopped")


def udp_port_bound(port: int, timeout_s: float) -> bool:
    """Whether a socket binds UDP ``port`` within ``timeout_s`` (from /proc/net/udp: probing it with a bind of
    our own could take it from the process about to bind it)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            rows = Path("/proc/net/udp").read_text().splitlines()[1:]
        except OSError:
            rows = []
        if any(int(row.split()[1].rsplit(":", 1)[1], 16) == port for row in rows):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


def _free_instance(ports_of, lock_of=None) -> int:
    for instance in range(1, 10):
        if all(udp_port_free(p) for p in ports_of(instance)) and (lock_of is None or not lock_of(instance).exists()):
            return instance
    raise RuntimeError("no free SITL instance (1-9): every one has a bound port or a lock")


@contextmanager
def arducopter(workdir: Path, speedup: int = 10, params: dict[str, float] | None = None, gcs_link: bool = False,
               applet: AppletSettings | None = None, config: SRMavConfig | None = None, port: int | None = None):
    """ArduCopter SITL (``-w``: default parameters, plus ``params``) sending to a free port on 127.0.0.1.

    ``gcs_link``: also open serial1 as a second link to another free port (:attr:`RunningAutopilot.gcs_url`).
    ``applet``: boot with sr-mav's onboard SR applet (``AppletSettings()``: no attack): ``write_applet`` puts
    ``workdir/scripts/sr_fc.lua`` where SITL looks for scripts (its current folder) and its parameters
    (scripting on, ``SRFC_*`` from ``config``, default :class:`SRMavConfig`) go first into the defaults, so
    ``params`` can still override any of them. ``port``: where it sends (default: a free one), for a companion
    started before the boot."""
    script = find_ardupilot()
    if script is None:
        raise FileNotFoundError(SKIP_ARDUPILOT)
    workdir.mkdir(parents=True, exist_ok=True)
    if applet is not None:
        config = SRMavConfig() if config is None else config
        write_applet(workdir, config, applet)
        params = {**applet_parameters(config, applet), **(params or {})}
    port = free_udp_port() if port is None else port
    instance = _free_instance(lambda i: (5501 + 10 * i,))
    env = dict(os.environ, SPEEDUP=str(speedup), INSTANCE=str(instance))
    if params:
        extra = workdir / "extra.parm"
        extra.write_text("".join(f"{name} {value}\n" for name, value in params.items()))
        env["EXTRA_DEFAULTS"] = str(extra)
    args = [str(script), str(port), "-w"]
    gcs_url = None
    if gcs_link:
        gcs_port = free_udp_port()
        args += ["--serial1", f"udpclient:127.0.0.1:{gcs_port}"]  # after the script's "--serial1 none": wins
        gcs_url = f"udpin:127.0.0.1:{gcs_port}"
    output = workdir / "arducopter.out"
    with open(output, "w") as out:
        proc = subprocess.Popen(args, cwd=workdir, env=env, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    ap = RunningAutopilot("ArduCopter", f"udpin:127.0.0.1:{port}", proc, workdir, output, (5501 + 10 * instance,),
                          gcs_url, instance)
    try:
        yield ap
    finally:
        _stop(ap, signal.SIGTERM)


def px4_runtime(script: Path, into: Path) -> Path:
    """The ``run-px4`` to start: the shared one, or a private copy when its command links are not links."""
    bin_dir = script.parent / "runtime" / "bin"
    link = bin_dir / "px4-param"
    if link.is_symlink() or not link.exists() or link.stat().st_size > 16:
        return script
    copy = into / "px4"
    if not (copy / "run-px4").exists():
        shutil.copytree(script.parent, copy, symlinks=True)
        for path in (copy / "runtime" / "bin").iterdir():
            if path.name.startswith("px4-") and not path.is_symlink() and path.stat().st_size <= 16:
                target = path.read_text().strip()
                if target and "/" not in target:
                    path.chmod(0o644)
                    path.unlink()
                    path.symlink_to(target)
        for path in copy.rglob("*"):
            if not path.is_symlink():
                path.chmod(path.stat().st_mode | 0o200)
    return copy / "run-px4"


def _px4_ports(instance: int) -> tuple[int, ...]:
    return (14580 + instance, 18570 + instance, 14540 + instance)


@contextmanager
def px4(workdir: Path, speed_factor: int = 3, params: str | None = None):
    """PX4 SITL (SIH quadrotor, no flight log) on a free instance; the companion listens on 14540 + instance."""
    script = find_px4()
    if script is None:
        raise FileNotFoundError(SKIP_PX4)
    workdir.mkdir(parents=True, exist_ok=True)
    run = px4_runtime(script, workdir)
    instance = _free_instance(_px4_ports, lambda i: Path(f"/tmp/px4_lock-{i}"))
    env = dict(os.environ, PX4_NO_ULOG="1", PX4_SIM_SPEED_FACTOR=str(speed_factor), PX4_INSTANCE=str(instance))
    if params is not None:
        env["PX4_PARAMS"] = params
    output = workdir / "px4.out"
    with open(output, "w") as out:
        proc = subprocess.Popen([str(run), str(workdir / "work")], cwd=workdir, env=env, stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
    ap = RunningAutopilot("PX4", f"udpin:127.0.0.1:{14540 + instance}", proc, workdir, output,
                          _px4_ports(instance)[:2], instance=instance)
    try:
        yield ap
    finally:
        _stop(ap, signal.SIGINT)
        for leftover in (Path(f"/tmp/px4_lock-{instance}"), Path(f"/tmp/px4-sock-{instance}")):
            try:
                leftover.unlink()
            except OSError:
                pass


def start_companion(url: str, profile: str, config: Path, *extra: str, stderr=subprocess.PIPE) -> subprocess.Popen:
    """``sr-mav companion --json`` (baseline) against the autopilot at ``url``, in the tests' working folder."""
    from sitl import WORKDIR, sr_mav_cmd

    return subprocess.Popen(sr_mav_cmd("companion", "--connect", url, "--profile", profile, "--config", str(config),
                                       "--governor", "baseline", "--json", *extra),
                            stdout=subprocess.PIPE, stderr=stderr, stdin=subprocess.DEVNULL, text=True, cwd=WORKDIR)


def finish_companion(proc: subprocess.Popen, timeout: float) -> tuple[int, dict | None, str]:
    """Its exit code, its summary (None if it printed none) and its stderr, which holds no traceback; the test
    fails if it has not finished within ``timeout`` wall seconds."""
    import pytest

    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"the companion did not finish within {timeout} s:\n{(err or '')[-3000:]}")
    err = err or ""
    assert "Traceback" not in err, err[-3000:]
    return proc.returncode, (json.loads(out) if out.strip() else None), err
