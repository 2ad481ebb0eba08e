"""``sr-mav replay LOG``: a recorded flight streamed back out over MAVLink to a ground station.

It sends the telemetry a live GCS link would have had (:func:`~sr_mav.logs.replay_telemetry.choose_source`
picks and names the mode): the FC's recorded GCS stream byte for byte if the log has one (system id,
sequence numbers and CRCs those of the flight); in a companion's log the autopilot's frames as received;
otherwise every tick's telemetry rebuilt from the log's state rows. The messages are read from disk in file
order (:class:`~sr_mav.logs.log_reader.LogStream`: memory stays flat however long the log) and go out through
a pymavlink connection, one frame per datagram, paced by their log time (the simulated clock) divided by the
speed. :class:`Player` holds the timing, pause and step logic and knows nothing of sockets or terminals;
:func:`replay` wires it to a log, a connection and the keyboard. ``sr-mav replay LOG --governor NAME`` is the
what-if instead (:mod:`sr_mav.logs.what_if`), which sends nothing.
"""

from __future__ import annotations

import math
import os
import re
import select
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TextIO

from sr_mav.errors import UsageError
from sr_mav.logs.log_reader import LogStream, check_window, logged_config, scan_log
from sr_mav.logs.replay_telemetry import EVENTS_TOPIC, choose_source
from sr_mav.mavlink import protocol  # noqa: F401  (sets MAVLINK20 before pymavlink is imported)
from sr_mav.mavlink.endpoint import parse_endpoint

DEFAULT_TO = "udpout:127.0.0.1:14550"
"""Where MAVProxy (``--master udpin:0.0.0.0:14550``) and QGroundControl listen by default."""
_URL = re.compile(r"^(udpout|udpbcast):([^:\s]+):(\d{1,5})$")
_KEYS_STEP = (b"s", b".")


def parse_speed(text: str) -> float:
    """``--speed``: flight seconds per wall second; ``0`` or ``max`` = as fast as possible."""
    if text.strip().lower() == "max":
        return 0.0
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"--speed must be a number >= 0 or 'max', got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise UsageError(f"--speed must be a number >= 0 or 'max', got {text}")
    return value


# --- timing ----------------------------------------------------------------------------------------
class NoKeys:
    """No keyboard (stdin is not a terminal): waiting is sleeping."""

    interactive = False

    def wait(self, timeout_s: float) -> bytes | None:
        if timeout_s > 0:
            time.sleep(timeout_s)
        return None

    def close(self) -> None:
        pass


class Keyboard:
    """Single key presses from a terminal in cbreak mode (no Enter needed, Ctrl-C still interrupts).

    :meth:`close` restores the terminal; call it in a ``finally``.
    """

    interactive = True

    def __init__(self, fd: int):
        import termios
        import tty

        self.fd = fd
        self._termios = termios
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self._eof = False

    def wait(self, timeout_s: float) -> bytes | None:
        if self._eof:
            return NoKeys().wait(timeout_s)
        ready, _, _ = select.select([self.fd], [], [], max(timeout_s, 0.0))
        if not ready:
            return None
        try:
            key = os.read(self.fd, 1)
        except OSError:  # EIO: the terminal went away
            key = b""
        self._eof = not key  # no more keys: keep playing
        return key or None

    def close(self) -> None:
        try:
            self._termios.tcsetattr(self.fd, self._termios.TCSADRAIN, self._saved)
        except (self._termios.error, OSError):
            pass  # the terminal is gone; nothing left to restore


def open_keys(stream: TextIO | None = None) -> Keyboard | NoKeys:
    """The keyboard if ``stream`` (default stdin) is a terminal we may take over, else :class:`NoKeys`."""
    stream = sys.stdin if stream is None else stream
    try:
        if stream is None or not stream.isatty():
            return NoKeys()
        import termios
    except (ImportError, ValueError, OSError):  # no termios (Windows), or a closed stdin
        return NoKeys()
    fd = stream.fileno()
    try:
        if os.tcgetpgrp(fd) != os.getpgrp():
            return NoKeys()  # a background job: changing the terminal would stop us (SIGTTOU)
    except OSError:
        pass  # a terminal that is not our controlling one: no job control to mind
    try:
        return Keyboard(fd)
    except (termios.error, OSError):
        return NoKeys()


class Player:
    """Sends frames at their log time divided by ``speed``; space pauses, ``s`` or ``.`` steps one
    frame while paused, ``q`` quits.

    :param send: called with the bytes of each frame
    :param speed: flight seconds per wall second; 0 = as fast as possible
    :param keys: a :class:`Keyboard`, or :class:`NoKeys` (then waiting is sleeping)
    :param on_progress: called with the player at most every ``progress_s`` wall seconds and on pause
    """

    def __init__(self, send: Callable[[bytes], object], speed: float = 1.0, keys: Keyboard | NoKeys | None = None,
                 on_progress: Callable[[Player], None] | None = None, progress_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic):
        self.send = send
        self.speed = speed
        self.keys = keys or NoKeys()
        self.on_progress = on_progress
        self.progress_s = progress_s
        self.clock = clock
        self.frames = 0
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.paused = False
        self.quit = False
        self.wall_s = 0.0
        self._anchor: tuple[float, int] | None = None  # (wall, log time) the pacing counts from
        self._last_progress = -math.inf

    def play(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """Send ``(log_time_ns, frame)`` pairs until they run out or ``q``; Ctrl-C propagates, with the
        counters kept.

        In the main thread Ctrl-C only asks to stop, and the loop raises it between frames: a frame sent
        is a frame counted (a KeyboardInterrupt between ``send`` and the count made them differ by one)."""
        wall0 = self.clock()
        interrupted = []

        def on_sigint(signum, frame) -> None:
            interrupted.append(signum)
            self.quit = True

        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, on_sigint) if main else None
        try:
            for t_ns, data in frames:
                if not self._wait_until_due(t_ns):
                    break
                self.send(data)
                self.frames += 1
                self.first_ns = t_ns if self.first_ns is None else self.first_ns
                self.last_ns = t_ns
                self._progress()
        finally:
            self.wall_s = self.clock() - wall0
            if main:
                signal.signal(signal.SIGINT, previous)
        if interrupted:
            self.quit = False  # not the user's ``q``: the caller sees a Ctrl-C
            raise KeyboardInterrupt

    def _wait_until_due(self, t_ns: int) -> bool:
        """Wait for the frame's time (handling keys meanwhile); True to send it, False to stop."""
        while not self.quit:
            if self._anchor is None:
                self._anchor = (self.clock(), t_ns)
            if self.paused:
                key = self.keys.wait(self.progress_s)
                if key in _KEYS_STEP:
                    return True  # one frame, still paused
                self._key(key)
                self._progress()
                continue
            if self.speed <= 0:
                if self.keys.interactive and self.frames % 256 == 0:  # look at the keys without slowing down
                    self._key(self.keys.wait(0.0))
                    if self.paused or self.quit:
                        continue
                return True
            wall0, log0 = self._anchor
            remaining = wall0 + (t_ns - log0) / 1e9 / self.speed - self.clock()
            if remaining <= 0:
                return True
            self._key(self.keys.wait(min(remaining, self.progress_s)))
            self._progress()
        return False

    def _key(self, key: bytes | None) -> None:
        if key == b" ":
            self.paused = not self.paused
            self._anchor = None  # resume counts from the next frame, now
            self._progress(force=True)
        elif key in (b"q", b"Q"):
            self.quit = True

    def _progress(self, force: bool = False) -> None:
        if self.on_progress is None:
            return
        now = self.clock()
        if force or now - self._last_progress >= self.progress_s:
            self._last_progress = now
            self.on_progress(self)


def _mmss(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    minutes, sec = divmod(max(seconds, 0.0), 60.0)
    return f"{int(minutes):02d}:{sec:04.1f}"


class Progress:
    """The status line on stderr: flight time / total, frames, speed, state (live on a terminal only)."""

    def __init__(self, stream: TextIO, t0_ns: int, total_s: float | None, total_frames: int | None, speed: float):
        self.stream = stream
        self.t0_ns = t0_ns
        self.total_s = total_s
        self.total_frames = total_frames
        self.speed = "max" if speed <= 0 else f"x{speed:g}"
        self.live = stream.isatty()
        self._width = 0

    def __call__(self, player: Player) -> None:
        if not self.live:
            return
        t_s = None if player.last_ns is None else (player.last_ns - self.t0_ns) / 1e9
        frames = f"{player.frames}" + (f"/{self.total_frames}" if self.total_frames else "")
        state = "PAUSED  space resume, s step, q quit" if player.paused else "playing"
        line = f"replay {_mmss(t_s)} / {_mmss(self.total_s)}  frames {frames}  {self.speed}  {state}"
        self._width = max(self._width, len(line))
        self.stream.write("\r" + line.ljust(self._width))
        self.stream.flush()

    def done(self) -> None:
        if self.live and self._width:
            self.stream.write("\n")
            self.stream.flush()


# --- replay ----------------------------------------------------------------------------------------
def open_connection(url: str):
    """A pymavlink connection to send to; only sending URLs (``udpout:``, ``udpbcast:``) are accepted."""
    match = _URL.match(url)
    if match is None or not 0 < int(match.group(3)) < 65536:
        raise UsageError(f"--to {url!r} is not a URL replay can send to: use udpout:HOST:PORT (a ground station "
                         f"listening there, e.g. {DEFAULT_TO}) or udpbcast:HOST:PORT")
    endpoint = parse_endpoint(url, "--to")  # the host resolved once, within the endpoints' time bound
    from pymavlink import mavutil  # sr_mav.mavlink.protocol, imported above, has set MAVLINK20

    try:
        conn = mavutil.mavlink_connection(endpoint.pymavlink_url, dialect="common", autoreconnect=False)
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot open {url!r}: {exc}") from None
    # pymavlink's write swallows socket errors: a blocking socket waits for a full buffer instead of
    # dropping a frame silently at --speed max
    conn.port.setblocking(True)
    return conn


def replay(path: str | Path, to: str = DEFAULT_TO, speed: float = 1.0, start_s: float = 0.0,
           end_s: float | None = None, link: str | None = None, quiet: bool = False,
           keys: Keyboard | NoKeys | None = None, err: TextIO = sys.stderr) -> dict:
    """Stream to ``to`` the telemetry a ground station would have had (:func:`.replay_telemetry.choose_source`);
    returns the summary.

    :param start_s: flight seconds (from the FC's boot, the log's first record) to begin at
    :param end_s: flight seconds after which to stop (None: the end of the log)
    :param link: ``--link``: that link's frames as recorded
    :param keys: the keyboard (default: the terminal on stdin if there is one)
    """
    check_window(start_s, end_s)
    info = scan_log(path)
    config = logged_config(info.metadata) if "config" in info.metadata else {}
    source = choose_source(info.metadata, info.topics, link, config)
    if info.end_ns is not None and start_s > (info.end_ns - info.t0_ns) / 1e9:
        raise UsageError(f"--start {start_s:g} s is past the end of the flight "
                         f"({(info.end_ns - info.t0_ns) / 1e9:.2f} s)")
    conn = open_connection(to)
    stream = LogStream(path)
    t0 = info.t0_ns
    start_ns = t0 + round(start_s * 1e9)
    end_ns = None if end_s is None else t0 + round(end_s * 1e9)
    span = {"first": None, "last": None}
    topics = set(source.topics)

    # a finished log has a chunk index: from --start on, only the chunks from there are read
    seek = start_ns > t0 and info.end_ns is not None

    def messages() -> Iterator[tuple[str, object]]:
        for name, msg in stream.messages_from(topics, start_ns) if seek else stream.messages():
            if name in topics and (msg.log_time >= start_ns or name == EVENTS_TOPIC):
                yield name, msg  # (the events before --start, where read, count the rollbacks)

    def frames() -> Iterator[tuple[int, bytes]]:
        for t_ns, data in source.frames(messages()):
            span["first"] = t_ns if span["first"] is None else span["first"]
            span["last"] = t_ns
            if t_ns < start_ns:
                continue
            if end_ns is not None and t_ns > end_ns:
                return
            yield t_ns, data

    total_s = None if info.end_ns is None else (info.end_ns - t0) / 1e9
    total_frames = info.counts.get(source.topic) if source.topic else None
    progress = Progress(err, t0, total_s, total_frames, speed) if not quiet else None
    interrupted = False
    keys = keys if keys is not None else open_keys()  # the terminal is restored in the finally below
    player = Player(conn.write, speed, keys, progress)
    try:
        if progress is not None:
            hint = "; keys: space pause/resume, s step, q quit" if keys.interactive else ""
            print(f"replaying {path}{f' ({_mmss(total_s)})' if total_s else ''} to {to} at {progress.speed}{hint}",
                  file=err, flush=True)
            print(source.line, file=err, flush=True)
            if source.link == "companion" and info.metadata.get("run", {}).get("clock") == "lockstep":
                print("note: in lockstep the companion link carried the estimate only at the ticks the FC waited "
                      "at (quiet grants, docs/protocol.md); without --link, replay rebuilds every tick's telemetry "
                      "from the log's rows", file=err, flush=True)
        player.play(frames())
    except KeyboardInterrupt:
        interrupted = True
    finally:
        keys.close()
        if progress is not None:
            progress(player)
            progress.done()
        conn.close()
    what = source.topic or "the per-tick rows"
    if player.frames == 0 and not (interrupted or player.quit):
        if span["first"] is None and seek:
            raise UsageError(f"nothing to send from {what} after --start {start_s:g} s")
        if span["first"] is None:
            cut = " before its cut" if stream.truncated else ""
            raise UsageError(f"{path} has nothing to send from {what}{cut}")
        window = f"after --start {start_s:g} s" + ("" if end_s is None else f" up to --end {end_s:g} s")
        raise UsageError(f"no frames {window} (the frames from {what} span {(span['first'] - t0) / 1e9:.2f} to "
                         f"{(span['last'] - t0) / 1e9:.2f} s{' before the cut' if stream.truncated else ''})")
    first = None if player.first_ns is None else round((player.first_ns - t0) / 1e9, 6)
    last = None if player.last_ns is None else round((player.last_ns - t0) / 1e9, 6)
    return {"log": str(path), "mode": source.mode, "link": source.link, "to": to, "speed": speed,
            "frames_sent": player.frames, "first_s": first, "last_s": last,
            "flight_s": 0.0 if first is None else round(last - first, 6), "wall_s": round(player.wall_s, 3),
            "truncated": stream.truncated, "interrupted": interrupted, "quit": player.quit}


def format_replay(result: dict) -> str:
    speed = "max" if result["speed"] <= 0 else f"x{result['speed']:g}"
    window = "" if result["first_s"] is None else f", {result['first_s']:.2f} to {result['last_s']:.2f} s of flight"
    what = ("rebuilt GCS telemetry" if result["mode"] == "rebuilt" else
            f"the {result['link']} link ({result['mode']})")
    lines = [(f"sent {result['frames_sent']} frames of {what}{window} to {result['to']} "
              f"in {result['wall_s']:.2f} s (speed {speed})")]
    if result["interrupted"]:
        lines.append("interrupted (Ctrl-C)")
    elif result["quit"]:
        lines.append("stopped (q)")
    if result["truncated"]:
        lines.append("note: the log is truncated; replayed up to the cut")
    return "\n".join(lines)
