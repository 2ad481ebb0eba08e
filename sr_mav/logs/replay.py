"""``sr-mav replay LOG``: a recorded flight streamed back out over MAVLink, and the governor what-if.

Replay: the raw frames the FC sent on one link (``/mavlink/<link>/tx``) are read from disk in file order
with :class:`mcap.stream_reader.StreamReader` (memory stays flat however long the log) and go out
through a pymavlink connection byte for byte, one frame per datagram, paced by their log time (the
simulated clock) divided by the speed. A ground station listening on UDP 14550 sees the recorded
vehicle: system id, sequence numbers and CRCs are those of the flight. :class:`Player` holds the
timing, pause and step logic and knows nothing of sockets or terminals; :func:`replay` wires it to a
log, a connection and the keyboard.

What-if: :func:`what_if` asks another governor what it would have commanded at each recorded decision
and compares with the setpoint the companion sent. Open loop: every decision starts from the recorded
state (the estimate at that tick, the setpoint before it), so it shows where the decisions part, not
where the flight would have gone; nothing is re-simulated.
"""

from __future__ import annotations

import json
import math
import os
import re
import select
import socket
import sys
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from sr_mav.errors import UsageError
from sr_mav.logs.recorder import LOG_DAMAGE_ERRORS, LOG_FORMAT_VERSION, check_log_file
from sr_mav.mavlink.protocol import (  # first: it sets MAVLINK20 before pymavlink loads
    CMD_SR_CHECKPOINT,
    SR_PROTOCOL_TAG,
    mavlink,
    setpoint_state,
)
from sr_mav.sr.wire import wire_round

DEFAULT_TO = "udpout:127.0.0.1:14550"
"""Where MAVProxy (``--master udpin:0.0.0.0:14550``) and QGroundControl listen by default."""
LINK_PREFERENCE = ("gcs", "companion")
"""Without ``--link``: the ground-station link if the FC had one (its telemetry is what a GCS saw)."""
STATE_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "p", "q", "r")
"""``/fc/estimate`` fields in state order (``docs/logs.md``)."""
_CUT = LOG_DAMAGE_ERRORS  # what a cut-off or damaged tail raises
_URL = re.compile(r"^(udpout|udpbcast):([^:\s]+):(\d{1,5})$")
_HEAD_MESSAGES = 5000  # enough to see every channel a flight opens at boot (both links send at tick 0)
_KEYS_STEP = (b"s", b".")
_MSG_COMMAND_LONG, _MSG_SET_POSITION_TARGET, _MSG_STATUSTEXT = 76, 84, 253


# --- reading a log ---------------------------------------------------------------------------------
class LogStream:
    """The messages of one log in file order, streamed from disk.

    Metadata and channels are collected on the way; a cut-off or damaged tail ends the stream and sets
    ``truncated`` (everything before it counts). The run metadata is checked before the first message.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        check_log_file(self.path)
        self.metadata: dict[str, dict[str, str]] = {}
        self.topics: dict[int, str] = {}
        self.truncated = False

    def messages(self) -> Iterator[tuple[str, Message]]:
        checked = False
        with open(self.path, "rb") as fh:
            try:
                for record in StreamReader(fh, validate_crcs=True).records:
                    if isinstance(record, Message):
                        if not checked:
                            check_run_metadata(self.path, self.metadata)
                            checked = True
                        yield self.topics.get(record.channel_id, ""), record
                    elif isinstance(record, Channel):
                        self.topics[record.id] = record.topic
                    elif isinstance(record, Metadata):
                        self.metadata[record.name] = dict(record.metadata)
            except _CUT:
                self.truncated = True
        if not checked:
            check_run_metadata(self.path, self.metadata)


    def messages_from(self, topic: str, start_ns: int) -> Iterator[tuple[str, Message]]:
        """The messages of ``topic`` from ``start_ns`` on, in file order, read through the chunk index of a
        finished log: the chunks that end before ``start_ns`` are never read (``--start`` late in a long
        flight starts at once). A damaged chunk ends the stream and sets ``truncated``, as in :meth:`messages`."""
        from mcap.reader import SeekingReader

        with open(self.path, "rb") as fh:
            try:
                for _, channel, msg in SeekingReader(fh, validate_crcs=True).iter_messages(
                        topics=[topic], start_time=start_ns, log_time_order=False):
                    yield channel.topic, msg
            except _CUT:
                self.truncated = True


def check_run_metadata(path: Path, metadata: dict) -> None:
    """A one-line error unless the log is an sr-mav flight log of the format this version reads."""
    if "run" not in metadata:
        raise UsageError(f"{path} has no sr-mav run metadata (not an sr-mav flight log, or cut before it)")
    version = metadata["run"].get("format_version")
    if version != LOG_FORMAT_VERSION:
        raise UsageError(f"{path} is log format {version!r}; this sr-mav reads format {LOG_FORMAT_VERSION!r} "
                         f"(its raw MAVLink frames do not depend on it: `sr-mav export-tlog` still exports them)")


@dataclass
class LogInfo:
    """What replay needs to know before it sends anything: metadata, topics, time base and, for a
    finished log, its length (from the MCAP summary; a cut log has none)."""

    metadata: dict[str, dict[str, str]]
    topics: set[str]
    t0_ns: int
    end_ns: int | None = None
    counts: dict[str, int] = field(default_factory=dict)


def scan_log(path: str | Path) -> LogInfo:
    """Read the head of the log (metadata, the channels opened at boot) and, if it is finished, its
    summary. Raises the one-line errors (missing, not MCAP, not sr-mav, other format) before any replay."""
    stream = LogStream(path)
    first_ns = None
    for n, (_, msg) in enumerate(stream.messages()):
        first_ns = msg.log_time if first_ns is None else first_ns
        if n >= _HEAD_MESSAGES:
            break
    run = stream.metadata["run"]
    t0 = int(run["boot_epoch_ns"]) if "boot_epoch_ns" in run else (first_ns or 0)
    info = LogInfo(stream.metadata, set(stream.topics.values()), t0)
    summary = _summary(stream.path)
    if summary is not None and summary.statistics is not None:
        info.topics |= {c.topic for c in summary.channels.values()}
        info.end_ns = summary.statistics.message_end_time
        info.counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()
                       if cid in summary.channels}
    return info


def _summary(path: Path):
    from mcap.reader import SeekingReader

    try:
        with open(path, "rb") as fh:
            return SeekingReader(fh).get_summary()
    except (*_CUT, OSError):
        return None  # no footer: a cut log


def tx_topic(info: LogInfo, link: str | None) -> str:
    """The raw channel of what the FC sent on ``link`` (default: gcs if there, else companion)."""
    links = sorted(t.split("/")[2] for t in info.topics if re.fullmatch(r"/mavlink/[^/]+/tx", t))
    if not links:
        raise UsageError("the log has no transmitted MAVLink frames (no /mavlink/<link>/tx channel)")
    if link is None:
        link = next((name for name in LINK_PREFERENCE if name in links), links[0])
    if link not in links:
        raise UsageError(f"the log has no frames sent on link {link!r} (links: {', '.join(links)})")
    return f"/mavlink/{link}/tx"


def check_window(start_s: float, end_s: float | None) -> None:
    for name, value in (("--start", start_s), ("--end", end_s)):
        if value is not None and (not math.isfinite(value) or value < 0):
            raise UsageError(f"{name} must be a number of seconds >= 0, got {value}")
    if end_s is not None and start_s > end_s:
        raise UsageError(f"--start {start_s:g} s is after --end {end_s:g} s")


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


def parse_seconds(text: str | None, name: str) -> float | None:
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"{name} must be a number of seconds, got {text!r}") from None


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
        counters kept."""
        wall0 = self.clock()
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
    try:
        socket.getaddrinfo(match.group(2), int(match.group(3)), socket.AF_INET, socket.SOCK_DGRAM)
    except OSError as exc:
        raise UsageError(f"--to {url!r}: cannot resolve host {match.group(2)!r} ({exc})") from None
    from pymavlink import mavutil  # sr_mav.mavlink.protocol, imported above, has set MAVLINK20

    try:
        conn = mavutil.mavlink_connection(url, dialect="common", autoreconnect=False)
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot open {url!r}: {exc}") from None
    # pymavlink's write swallows socket errors: a blocking socket waits for a full buffer instead of
    # dropping a frame silently at --speed max
    conn.port.setblocking(True)
    return conn


def replay(path: str | Path, to: str = DEFAULT_TO, speed: float = 1.0, start_s: float = 0.0,
           end_s: float | None = None, link: str | None = None, quiet: bool = False,
           keys: Keyboard | NoKeys | None = None, err: TextIO = sys.stderr) -> dict:
    """Stream the FC's recorded telemetry of one link to ``to``; returns the summary.

    :param start_s: flight seconds (from the FC's boot, the log's first record) to begin at
    :param end_s: flight seconds after which to stop (None: the end of the log)
    :param keys: the keyboard (default: the terminal on stdin if there is one)
    """
    check_window(start_s, end_s)
    info = scan_log(path)
    topic = tx_topic(info, link)
    if info.end_ns is not None and start_s > (info.end_ns - info.t0_ns) / 1e9:
        raise UsageError(f"--start {start_s:g} s is past the end of the flight "
                         f"({(info.end_ns - info.t0_ns) / 1e9:.2f} s)")
    conn = open_connection(to)
    stream = LogStream(path)
    t0 = info.t0_ns
    start_ns = t0 + round(start_s * 1e9)
    end_ns = None if end_s is None else t0 + round(end_s * 1e9)
    span = {"first": None, "last": None}

    # a finished log has a chunk index: from --start on, only the chunks from there are read
    seek = start_ns > t0 and info.end_ns is not None

    def frames() -> Iterator[tuple[int, bytes]]:
        for name, msg in stream.messages_from(topic, start_ns) if seek else stream.messages():
            if name != topic:
                continue
            span["first"] = msg.log_time if span["first"] is None else span["first"]
            span["last"] = msg.log_time
            if msg.log_time < start_ns:
                continue  # before --start: skipped without pacing
            if end_ns is not None and msg.log_time > end_ns:
                return
            yield msg.log_time, msg.data

    total_s = None if info.end_ns is None else (info.end_ns - t0) / 1e9
    progress = Progress(err, t0, total_s, info.counts.get(topic), speed) if not quiet else None
    link_name = topic.split("/")[2]
    interrupted = False
    keys = keys if keys is not None else open_keys()  # the terminal is restored in the finally below
    player = Player(conn.write, speed, keys, progress)
    try:
        if progress is not None:
            hint = "; keys: space pause/resume, s step, q quit" if keys.interactive else ""
            print(f"replaying {path} ({link_name} link{f', {_mmss(total_s)}' if total_s else ''}) to {to} at "
                  f"{progress.speed}{hint}", file=err, flush=True)
        player.play(frames())
    except KeyboardInterrupt:
        interrupted = True
    finally:
        keys.close()
        if progress is not None:
            progress(player)
            progress.done()
        conn.close()
    if player.frames == 0 and not (interrupted or player.quit):
        if span["first"] is None and seek:
            raise UsageError(f"no frames on {topic} after --start {start_s:g} s")
        if span["first"] is None:
            raise UsageError(f"{path} has no frames on {topic}" + (" before its cut" if stream.truncated else ""))
        window = f"after --start {start_s:g} s" + ("" if end_s is None else f" up to --end {end_s:g} s")
        raise UsageError(f"no frames {window} (the {topic} frames span {(span['first'] - t0) / 1e9:.2f} to "
                         f"{(span['last'] - t0) / 1e9:.2f} s{' before the cut' if stream.truncated else ''})")
    first = None if player.first_ns is None else round((player.first_ns - t0) / 1e9, 6)
    last = None if player.last_ns is None else round((player.last_ns - t0) / 1e9, 6)
    return {"log": str(path), "link": link_name, "to": to, "speed": speed, "frames_sent": player.frames,
            "first_s": first, "last_s": last,
            "flight_s": 0.0 if first is None else round(last - first, 6), "wall_s": round(player.wall_s, 3),
            "truncated": stream.truncated, "interrupted": interrupted, "quit": player.quit}


def format_replay(result: dict) -> str:
    speed = "max" if result["speed"] <= 0 else f"x{result['speed']:g}"
    window = "" if result["first_s"] is None else f", {result['first_s']:.2f} to {result['last_s']:.2f} s of flight"
    lines = [(f"sent {result['frames_sent']} frames of the {result['link']} link{window} to {result['to']} "
              f"in {result['wall_s']:.2f} s (speed {speed})")]
    if result["interrupted"]:
        lines.append("interrupted (Ctrl-C)")
    elif result["quit"]:
        lines.append("stopped (q)")
    if result["truncated"]:
        lines.append("note: the log is truncated; replayed up to the cut")
    return "\n".join(lines)


# --- what-if ---------------------------------------------------------------------------------------
def _msg_id(frame: bytes) -> int:
    if frame[:1] == b"\xfd" and len(frame) >= 10:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if frame[:1] == b"\xfe" and len(frame) >= 6:
        return frame[5]
    return -1


def _decode(frame: bytes):
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    msgs = parser.parse_buffer(frame) or []
    return msgs[0] if msgs and msgs[0].get_type() != "BAD_DATA" else None


def design_from_log(metadata: dict):
    """The flight's design, rebuilt from the log's ``config`` metadata; and whether its P equals the
    logged one (it would not if this sr-mav designs differently from the one that flew)."""
    from sr_mav.config import SRMavConfig
    from sr_mav.control.design import build_design

    if "config" not in metadata:
        raise UsageError("the log has no config metadata: the what-if cannot rebuild the design")
    config = SRMavConfig().replace(**{k: json.loads(v) for k, v in metadata["config"].items()})
    design = build_design(config)
    logged = metadata.get("design", {}).get("P")
    same = logged is not None and np.allclose(np.array(json.loads(logged)), design.p, rtol=1e-9, atol=1e-12)
    return design, same


def what_if(path: str | Path, governor_name: str, policy: str | None = None, tol_m: float = 1e-6,
            start_s: float = 0.0, end_s: float | None = None) -> dict:
    """Re-run ``governor_name`` open loop at every recorded decision and compare setpoints.

    A decision is the companion's first checkpoint COMMAND_LONG of a cycle (its setpoint in param5-7,
    yaw in param4); the SET_POSITION_TARGET_LOCAL_NED that follows it in the same datagram carries the
    ``time_boot_ms`` of the estimate it was decided on. The governor sees what the companion saw: the
    ``/fc/estimate`` of that tick as LOCAL_POSITION_NED and ATTITUDE carried it (float32), the setpoint
    of the previous decision (the start for the first) and the goal of the log's configuration.
    """
    from sr_mav.control.sets import pnorm
    from sr_mav.sr.governors import make_governor
    from sr_mav.sr.supervisor import governed_step

    check_window(start_s, end_s)
    if not math.isfinite(tol_m) or tol_m < 0:
        raise UsageError(f"--tol must be a number of metres >= 0, got {tol_m}")
    governor = make_governor(governor_name, policy)  # fails before reading
    stream = LogStream(path)
    design = None
    recent: OrderedDict[int, bytes] = OrderedDict()  # /fc/estimate by time_boot_ms, the last few seconds
    rows: list[dict] = []
    by_cycle: dict[int, dict] = {}
    b_points: dict[int, float] = {}
    seen_cycles: set[int] = set()
    pending = None
    previous = None
    recorded_governor = None
    missing = 0
    t0 = 0
    for topic, msg in stream.messages():
        if design is None:
            design, design_same = design_from_log(stream.metadata)
            run = stream.metadata["run"]
            t0 = int(run.get("boot_epoch_ns", msg.log_time))
            previous = design.start_state
            sr = design.config.sr
        if topic == "/fc/estimate":
            recent[(msg.log_time - t0) // 1_000_000] = msg.data
            if len(recent) > 2000:
                recent.popitem(last=False)
        elif topic == "/sr/events":
            event = json.loads(msg.data)
            match = re.match(r"cycle (\d+)", event.get("detail") or "")
            if event["kind"] == "checkpoint" and match:
                b_points[int(match.group(1))] = event["value"]
                if int(match.group(1)) in by_cycle:
                    by_cycle[int(match.group(1))]["b_point"] = event["value"]
        elif topic == "/mavlink/companion/rx":
            kind = _msg_id(msg.data)
            if kind not in (_MSG_COMMAND_LONG, _MSG_SET_POSITION_TARGET, _MSG_STATUSTEXT):
                continue
            m = _decode(msg.data)
            if m is None:
                continue
            if kind == _MSG_COMMAND_LONG and m.command == CMD_SR_CHECKPOINT and abs(m.param1 - SR_PROTOCOL_TAG) < 0.5:
                cycle = int(m.param2)
                if cycle not in seen_cycles:  # retries repeat a decision, they are not new ones
                    seen_cycles.add(cycle)
                    yaw = m.param4 if math.isfinite(m.param4) else 0.0
                    pending = (cycle, setpoint_state(np.array([m.param5, m.param6, m.param7]), yaw))
            elif kind == _MSG_SET_POSITION_TARGET and pending is not None:
                cycle, recorded = pending
                pending = None
                t_ms = int(m.time_boot_ms)
                t_s = t_ms / 1000
                in_window = t_s >= start_s and (end_s is None or t_s <= end_s)
                data = recent.get(t_ms)
                if in_window and data is None:
                    missing += 1
                elif in_window:
                    est = json.loads(data)
                    estimate = wire_round(np.array([est[f] for f in STATE_FIELDS], dtype=np.float64))
                    new, _ = governed_step(governor, estimate, previous, design.goal_state, design.p, sr.rho_s,
                                           sr.rho_m)
                    diff = float(np.linalg.norm(new[:3] - recorded[:3]))
                    row = {"cycle": cycle, "t_s": t_s, "recorded": recorded[:3].tolist(), "what_if": new[:3].tolist(),
                           "diff_m": diff, "differs": diff > tol_m,
                           "recorded_alpha": pnorm(recorded - previous, design.p),
                           "what_if_alpha": pnorm(new - previous, design.p), "b_point": b_points.get(cycle)}
                    rows.append(row)
                    by_cycle[cycle] = row
                previous = recorded  # the flight went on from what was recorded: open loop
            elif kind == _MSG_STATUSTEXT:
                text = m.text if isinstance(m.text, str) else m.text.decode("ascii", "replace")
                if text.startswith("governor: "):
                    recorded_governor = text[len("governor: "):].strip()
    if design is None:
        check_run_metadata(stream.path, stream.metadata)
        raise UsageError(f"{path} has no records")
    if not seen_cycles:
        raise UsageError(f"{path} has no recorded decisions (no SR checkpoint commands from the companion on "
                         "/mavlink/companion/rx)" + (" before its cut" if stream.truncated else ""))
    worst = max(rows, key=lambda r: r["diff_m"], default=None)
    worst = worst if worst is not None and worst["diff_m"] > 0 else None
    return {
        "log": str(path), "governor": governor.name, "recorded_governor": recorded_governor, "open_loop": True,
        "tol_m": tol_m, "decisions": len(rows), "differ": sum(r["differs"] for r in rows),
        "max_diff_m": worst["diff_m"] if worst else 0.0, "max_diff_cycle": worst["cycle"] if worst else None,
        "missing_estimates": missing, "design_matches_log": design_same, "truncated": stream.truncated,
        "rows": rows,
    }


def format_what_if(result: dict) -> str:
    """The per-decision table and the summary lines."""
    flown = result["recorded_governor"] or "unknown (the log has no companion report)"
    lines = [(f"what-if: governor {result['governor']} at the recorded decisions of {result['log']} (flown with "
              f"{flown}); open loop on the recorded estimates, the flight is not re-simulated"),
             (f"{'cycle':>5} {'t_s':>8}  {'recorded setpoint NED (m)':>29}  {'what-if setpoint NED (m)':>29}  "
              f"{'diff_m':>9}")]
    for r in result["rows"]:
        rec = " ".join(f"{v:9.5f}" for v in r["recorded"])
        new = " ".join(f"{v:9.5f}" for v in r["what_if"])
        lines.append(f"{r['cycle']:>5} {r['t_s']:>8.2f}  {rec}  {new}  "
                     f"{r['diff_m']:9.3g}{' *' if r['differs'] else ''}")
    worst = "" if result["max_diff_cycle"] is None else f" (cycle {result['max_diff_cycle']})"
    lines.append(f"{result['decisions']} decisions compared, {result['differ']} differ by more than "
                 f"{result['tol_m']:g} m (marked *), max difference {result['max_diff_m']:.3g} m{worst}")
    if result["missing_estimates"]:
        lines.append(f"note: {result['missing_estimates']} decisions had no recorded estimate at their tick and "
                     "were skipped")
    if not result["design_matches_log"]:
        lines.append("note: the design rebuilt from the log's config differs from the logged one (another sr-mav "
                     "version?): the what-if uses the rebuilt one")
    if result["truncated"]:
        lines.append("note: the log is truncated; the decisions before the cut are compared")
    return "\n".join(lines)
