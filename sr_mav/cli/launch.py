"""``sr-mav fly``: the FC and the companion as two OS processes on localhost UDP, one summary.

The launcher owns both children: it picks a free port for the companion link, starts the FC, then the
companion, waits for the mission, stops the FC, merges the two halves of the summary, and never leaves a
process behind (Ctrl-C included). A child that fails is reported with its own last words.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sr_mav.cli.arg_types import FLIGHT_ID_HEX
from sr_mav.errors import SRMavError
from sr_mav.logs.feed_pipe import make_pipe
from sr_mav.mavlink.endpoint import bind_udp, parse_endpoint
from sr_mav.mavlink.signing_keys import key_pipe, new_passphrase
from sr_mav.progress_file import read_progress
from sr_mav.sr.summary import MissionSummary, summarize

#: ``fly`` gives up when the simulation has not advanced for this many wall seconds (``--timeout``).
STALL_S = 60.0
#: The companion's own wait for its FC's first heartbeat (``--connect-timeout``): long, because ``--timeout``
#: judges (a FC still starting on a loaded machine is slow, not absent).
CHILD_CONNECT_TIMEOUT_S = 3600.0
#: A child still running when ``fly`` ends gets SIGTERM, and SIGKILL after this many seconds.
CLEANUP_GRACE_S = 5.0


class FlightError(SRMavError):
    """A child process failed; the message carries its reason."""


_NAMES = {"fc": "flight controller", "companion": "companion"}


#: Both children's link sockets are on this address: the launcher binds them and hands them over.
LOCALHOST = "127.0.0.1"


def check_same_flight(flight_id: str, fc: dict, sup: dict) -> None:
    """Refuse two halves that are not of one flight: each child carries the launcher's nonce, and the
    companion's peer is the FC's own socket and the FC's the companion's (a crossed pair is one line)."""
    for who, half in (("flight controller", fc), ("companion", sup)):
        if half.get("flight_id") != flight_id:
            raise FlightError(f"the {who}'s summary is of another flight (flight id {half.get('flight_id')!r}, "
                              f"this flight's {flight_id!r}); nothing merged")
    fc_link, comp_link = fc.get("companion_link") or {}, sup.get("link") or {}

    def same(a, b) -> bool:
        return a is not None and b is not None and list(a) == list(b)

    if not (same(comp_link.get("peer"), fc_link.get("local")) and same(fc_link.get("peer"), comp_link.get("local"))):
        raise FlightError(f"the companion flew with another flight controller (its peer {comp_link.get('peer')}, "
                          f"this flight's FC at {fc_link.get('local')}); nothing merged")


@dataclass
class FlyOptions:
    governor: str = "baseline"
    policy: str | None = None
    seed: int = 0
    clock: str = "lockstep"
    speedup: float = 1.0
    attack: str | None = None
    noise: float | None = None
    config_path: str | None = None
    sc_exit: str | None = None
    """``--sc-exit``: given to both processes (None: the configuration's)."""
    companion_port: int | None = None
    gcs_url: str | None = None
    timeout_s: float | None = None
    verbose: bool = False
    log_path: str | None = None
    """The MCAP log; None: ``logs/<timestamp>-<governor>-<seed>.mcap``."""
    signed: bool = True
    """Sign both links (``--insecure``: False): with ``key_path``'s key, else a fresh one for this flight."""
    key_path: str | None = None
    link_loss: float = 0.0
    """``--link-loss``: each direction of the companion link drops datagrams with this probability."""
    link_delay: tuple[float, float] | None = None
    """``--link-delay``: (delay, jitter) in ms on each direction."""
    link_seed: int = 0


def _child_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sr_mav.cli.child", *args]  # sr-mav, ending without the interpreter's teardown


def _timing(wall0: float, fc: dict, sup: dict, summary: MissionSummary) -> dict:
    """Where a flight's wall time goes (perf_counter is one clock for every process of the machine): start-up
    (spawn to the FC's first tick; to the companion's SR loop, connect and arming included) and the SR loop
    itself, whose real-time factor is the SITL's speed."""
    first, span = fc.get("first_tick_perf_s"), sup.get("fly_perf_s")
    out = {"fc_first_tick_s": first - wall0 if first else None, "startup_s": None, "flight_loop_s": None,
           "flight_loop_realtime_factor": None}
    if span and span[0] and span[1]:
        loop = span[1] - span[0]
        out |= {"startup_s": span[0] - wall0, "flight_loop_s": loop,
                "flight_loop_realtime_factor": summary.mission_time_s / loop if loop > 0 else None}
    return out


def _starting(pid: int) -> str | None:
    """A child that has not reported progress yet, by its CPU time so far (``/proc/PID/stat``, Linux): imports on
    a loaded machine advance it, a stopped or blocked child does not. None where it cannot be read."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            fields = fh.read(1024).rsplit(")", 1)[1].split()
        return f"starting: {int(fields[11]) + int(fields[12])} CPU ticks"  # utime, stime (fields 14, 15)
    except (OSError, ValueError, IndexError):
        return None


#: The launcher's niceness once its children run: its own work (the checks, the summary) takes a core only when
#: the flight leaves one idle, as during the FC's start-up, where the companion waits for it.
LAUNCHER_NICENESS = 10


def yield_to_children() -> None:
    """Lower this process's priority (:data:`LAUNCHER_NICENESS`) for good: for ``sr-mav fly``'s own process,
    once its children run (the command ends with the flight), not for a program that embeds :func:`fly`."""
    try:
        os.nice(LAUNCHER_NICENESS)
    except OSError:
        pass  # not allowed here: the launcher competes with its children, nothing else changes


def _last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "(no output)"


class Flight:
    """One `fly` run; use :meth:`run`."""

    def __init__(self, options: FlyOptions, mission_time_hint_s: float, on_started: Callable[[], None] | None = None):
        self.o = options
        if options.gcs_url and options.gcs_url.lower() != "none":
            parse_endpoint(options.gcs_url, "--gcs")  # one line here, not in the FC child
        # Both link sockets are bound here, exclusively (no SO_REUSEADDR), and handed to the children: the port
        # is this flight's from now until its children exit (a second flight on it is "in use" at once), and the
        # companion knows its FC's source address before the first datagram (a --gcs reflecting the FC's own
        # frames to the companion's port is a stranger, signed or not).
        self.sockets: dict[str, socket.socket] = {}
        self.sockets["companion"] = bind_udp(LOCALHOST, options.companion_port or 0, "--port")
        self.sockets["fc"] = bind_udp(LOCALHOST, 0, "the FC's companion link")
        self.port = self.sockets["companion"].getsockname()[1]
        self.fc_port = self.sockets["fc"].getsockname()[1]
        self.flight_id = secrets.token_hex(FLIGHT_ID_HEX // 2)
        """This flight's nonce: both children write it into their summaries, which must carry it."""
        self.tmp = Path(tempfile.mkdtemp(prefix="sr-mav-fly-"))
        self.procs: dict[str, subprocess.Popen] = {}
        now = time.monotonic()
        self._progress: dict[str, tuple[int | str | None, float]] = {"fc": (None, now), "companion": (None, now)}
        """Each child's last reported progress (``--progress-out``; while starting, its CPU time) and when it
        changed."""
        self.logs: dict[str, Path] = {}
        self.signing = "insecure" if not options.signed else "key file" if options.key_path else "per-flight key"
        self.on_started = on_started
        """Run once both children are spawned, while they start (an exception stops them)."""
        self.stall_s = options.timeout_s or STALL_S
        """Give up once neither child has progressed for this long (wall seconds; :meth:`_stalled`)."""

    def _common(self) -> list[str]:
        out = ["--link-seed", str(self.o.link_seed)]
        if self.o.link_loss:
            out += ["--link-loss", repr(self.o.link_loss)]
        if self.o.link_delay:
            out += ["--link-delay", f"{self.o.link_delay[0]!r}:{self.o.link_delay[1]!r}"]
        if self.o.config_path:
            out += ["--config", self.o.config_path]
        if self.o.sc_exit:
            out += ["--sc-exit", self.o.sc_exit]
        if self.o.verbose:
            out += ["--verbose"]
        return out

    def _start(self, name: str, cmd: list[str], pass_fds: tuple[int, ...] = ()) -> None:
        log = self.tmp / f"{name}.stderr"
        self.logs[name] = log
        fh = open(log, "w", encoding="utf-8")
        self.procs[name] = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=fh, stdin=subprocess.DEVNULL,
                                            start_new_session=True, pass_fds=pass_fds)
        fh.close()

    def run(self) -> MissionSummary:
        wall0 = time.perf_counter()
        fc_out, comp_out = self.tmp / "fc.json", self.tmp / "companion.json"
        record = self.o.log_path != "none"  # "none": no log, the baseline of the recording benchmark
        log = Path(self.o.log_path) if self.o.log_path and record else Path("logs") / (
            f"{time.strftime('%Y%m%d-%H%M%S')}-{self.o.governor}-{self.o.seed}.mcap")
        if record and log.exists():
            raise FlightError(f"log {log} exists; sr-mav never overwrites a log (choose another --log)")
        gcs = self.o.gcs_url or "none"
        fc_cmd = _child_cmd("sim", "--clock", self.o.clock, "--speedup", repr(self.o.speedup),
                            "--seed", str(self.o.seed), "--companion", f"udpout:{LOCALHOST}:{self.port}",
                            "--companion-fd", str(self.sockets["fc"].fileno()), "--flight-id", self.flight_id,
                            "--gcs", gcs, "--summary-out", str(fc_out), "--progress-out", str(self.tmp / "fc.progress"),
                            *self._common())
        feed = make_pipe() if record else None
        if record:
            # the FC streams its records; the companion writes the MCAP while it waits for the FC, the
            # one idle core in lockstep (sr_mav.logs.feed)
            fc_cmd += ["--log", str(log.resolve()), "--log-feed", str(feed[1])]
        if self.o.noise is not None:
            fc_cmd += ["--noise", repr(self.o.noise)]

        if self.o.attack:
            fc_cmd += ["--attack", self.o.attack]
        comp_cmd = _child_cmd("companion", "--connect", f"udpin:{LOCALHOST}:{self.port}",
                              "--connect-fd", str(self.sockets["companion"].fileno()),
                              "--autopilot-address", f"{LOCALHOST}:{self.fc_port}", "--flight-id", self.flight_id,
                              "--progress-out", str(self.tmp / "companion.progress"),
                              "--connect-timeout", repr(max(self.stall_s, CHILD_CONNECT_TIMEOUT_S)), "--governor",
                              self.o.governor, "--summary-out", str(comp_out), "--clock", self.o.clock,
                              *self._common())
        if self.o.policy:
            comp_cmd += ["--policy", str(Path(self.o.policy).resolve())]
        if record:
            comp_cmd += ["--log-feed", str(feed[0])]
        key_fds: list[int] = []
        try:
            if self.o.signed and self.o.key_path:
                fc_cmd += ["--key", self.o.key_path]
                comp_cmd += ["--key", self.o.key_path]
            elif self.o.signed:
                # a fresh key per flight, handed over on a pipe each: never in a command line or environment
                passphrase = new_passphrase()
                key_fds = [key_pipe(passphrase), key_pipe(passphrase)]
                comp_cmd += ["--key-fd", str(key_fds[0])]
                fc_cmd += ["--key-fd", str(key_fds[1])]
            # the companion listens first, so the FC's first datagrams are not lost
            self._start("companion", comp_cmd, ((feed[0],) if record else ()) + tuple(key_fds[:1])
                        + (self.sockets["companion"].fileno(),))
            self._start("fc", fc_cmd, ((feed[1],) if record else ()) + tuple(key_fds[1:])
                        + (self.sockets["fc"].fileno(),))
            while key_fds:
                os.close(key_fds.pop())
            self._close_sockets()  # the children hold them now
            if feed:
                os.close(feed[0])
                os.close(feed[1])
                feed = None
            if self.on_started is not None:
                self.on_started()
            self._wait_companion(wall0, comp_out, early=record)
            self._stop("fc")
            self._wait_exit("fc", self.stall_s, "stop", ok=(0,))
            if record:  # the companion finishes the log once the FC has closed the feed
                self._wait_exit("companion", self.stall_s, "finish the flight log")
            sup, fc = self._read(comp_out, "companion"), self._read(fc_out, "fc")
            check_same_flight(self.flight_id, fc, sup)
        finally:
            self._close_sockets()
            if feed:
                os.close(feed[0])
                os.close(feed[1])
            for fd in key_fds:
                os.close(fd)
            self._cleanup()
        summary = summarize(sup, fc, self.o.seed, time.perf_counter() - wall0, log=fc.get("log"))
        self.extra = {"clock": self.o.clock, "signing": self.signing, "timing": _timing(wall0, fc, sup, summary),
                      "fc": {k: fc[k] for k in ("counters", "tick_lateness_ms", "fc_ticks")},
                      "companion": {k: sup[k] for k in ("acks", "ack_failures", "ack_retries", "reaction_latency_ms",
                                                        "timesync_rtt_ms", "bad_frames", "answer_repeats",
                                                        "clock_resyncs", "lost_cycles", "checkpoint_acks_lost",
                                                        "link_faults", "foreign_address")}}
        return summary

    def _wait_companion(self, wall0: float, summary: Path, early: bool = False) -> None:
        """Until the mission is over: the companion has exited (1 with its summary: the goal was not reached,
        a result like any other), or (``early``: while it writes the log) its summary is out."""
        comp, fc = self.procs["companion"], self.procs["fc"]
        while True:
            rc = comp.poll()
            if rc is not None:
                if rc != 0 and not (rc == 1 and summary.exists()):
                    raise FlightError(f"companion failed (exit {rc}): {_last_line(self.logs['companion'].read_text())}")
                return
            if early and summary.exists():
                return
            if fc.poll() is not None:
                raise FlightError(f"flight controller exited early (exit {fc.returncode}): "
                                  f"{_last_line(self.logs['fc'].read_text())}")
            stuck = self._stalled()
            if stuck:
                raise FlightError(f"the flight made no progress for {self.stall_s:g} s of wall time (--timeout): "
                                  + "; ".join(self._stuck_at(name) for name in stuck))
            time.sleep(0.02)

    def _stalled(self) -> list[str]:
        """The children that stopped the flight, or none. Each child's progress is its clock (its
        ``--progress-out`` file: the FC's tick, the autopilot time the companion has heard) or, until it writes
        one, its CPU time (start-up). The flight has stalled when neither child's progress changed for
        :attr:`stall_s`, from the launch on (start-up, handshake and flight alike: a child waiting for its peer is
        not stuck while that peer still starts), or, in real time, when the companion's did not while the FC's
        clock runs on its own. The limit follows progress, so a loaded machine makes a flight slow, never failed."""
        now = time.monotonic()
        stuck = []
        for name, (value, since) in self._progress.items():
            current = read_progress(self.tmp / f"{name}.progress")
            if current is None and name in self.procs:  # still starting: its CPU time is its progress
                current = _starting(self.procs[name].pid)
            if current != value:
                self._progress[name] = (current, now)
            elif now - since > self.stall_s:
                stuck.append(name)
        if len(stuck) == len(self._progress):
            return stuck
        fc_ticking = isinstance(self._progress["fc"][0], int) and self._progress["fc"][0] > 0
        return ["companion"] if self.o.clock == "realtime" and fc_ticking and "companion" in stuck else []

    def _wait_exit(self, name: str, timeout_s: float, what: str, ok: tuple[int, ...] = (0, 1)) -> None:
        """Wait for ``name`` to exit (to ``what``) at most ``timeout_s``; an exit code outside ``ok`` is its failure
        (1 from the companion: the mission ended without reaching the goal, which the summary reports)."""
        try:
            rc = self.procs[name].wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise FlightError(f"the {_NAMES[name]} did not {what} within {timeout_s:g} s (--timeout)") from None
        if rc not in ok:
            raise FlightError(f"{_NAMES[name]} failed (exit {rc}): {_last_line(self.logs[name].read_text())}")

    def _close_sockets(self) -> None:
        for sock in self.sockets.values():
            sock.close()
        self.sockets.clear()

    def _stuck_at(self, name: str) -> str:
        value = self._progress[name][0]
        if value is None or isinstance(value, str):
            return f"the {_NAMES[name]} never started"
        if value < 0:
            return "the companion has heard no autopilot"
        seconds = value / 100 if name == "fc" else value / 1000  # FC ticks of 10 ms; autopilot milliseconds
        return f"the {_NAMES[name]}'s clock stuck at {seconds:.2f} s"

    def _read(self, path: Path, who: str) -> dict:
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            raise FlightError(f"{who} left no summary: {_last_line(self.logs[who].read_text())}") from None

    def _stop(self, name: str) -> None:
        proc = self.procs.get(name)
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)

    def _cleanup(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                proc.send_signal(signal.SIGCONT)  # a stopped child (SIGSTOP, Ctrl-Z) ends now, not at the SIGKILL
        deadline = time.monotonic() + CLEANUP_GRACE_S
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        if self.o.verbose:
            for log in self.logs.values():
                sys.stderr.write(log.read_text())
        for path in self.tmp.iterdir():
            path.unlink()
        self.tmp.rmdir()


def fly(options: FlyOptions, mission_time_hint_s: float = 300.0,
        on_started: Callable[[], None] | None = None) -> tuple[MissionSummary, dict]:
    """Run the two-process mission; returns the merged summary and the transport figures. The ports are bound
    first (a port in use is an error before anything is said); ``on_started`` runs once both children are
    spawned, while they start (what it raises stops them and ends the flight)."""
    flight = Flight(options, mission_time_hint_s, on_started)

    def terminate(signum, frame):
        raise KeyboardInterrupt  # a `kill` ends the flight like Ctrl-C: children stopped, the log finished

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        summary = flight.run()
    finally:
        flight._close_sockets()
        signal.signal(signal.SIGTERM, previous)
    return summary, flight.extra
