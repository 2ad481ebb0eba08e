"""ArduCopter SITL's achieved real-time factor on this machine: the reference for our own lockstep simulator.

For each speed-up and repeat, a fresh ArduCopter SITL (``-w``, the ``streams.parm`` stream rates, a free port and
instance, via ``tests/autopilots.py``) flies boot, EKF wait, GUIDED arm, take-off to 2 m, an 11-m move north
and LAND until it disarms. Simulated time is the autopilot's own clock (``time_boot_ms`` of ATTITUDE,
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, SYSTEM_TIME: last seen minus first seen), wall time is
``time.perf_counter`` over the same span; real-time factor = sim / wall. Also reported: the boot phase (process
start to first HEARTBEAT, wall), the EKF wait (autopilot clock when arming is accepted) and the flight phase
(arm accepted to disarmed, sim and wall). Command retries are paced on the autopilot's clock (1 s sim).

    python bench/arducopter_speed.py [--speedup 1000 | 10,100,1000] [--repeats 3] [--timeout 120] [--keep] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from resource import RUSAGE_CHILDREN, RUSAGE_SELF, getrusage

from pymavlink import mavutil

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
sys.path.insert(0, str(BENCH.parent / "tests"))
from autopilots import arducopter, find_ardupilot  # noqa: E402 - tests/autopilots.py
from bench_sitl import machine_info  # noqa: E402

M = mavutil.mavlink
STAMPED = {"ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SYSTEM_TIME"}
GUIDED = 4
ALT_M, MOVE_M, REACH_M = 2.0, 11.0, 0.5


@dataclass
class Clock:
    """The autopilot's clock as last seen, and the wall time of its first and last sighting."""

    first_ms: int | None = None
    last_ms: int | None = None
    first_wall: float = math.nan
    last_wall: float = math.nan
    armed: bool | None = None
    mode: int | None = None
    modes: list[tuple[float | None, int]] = field(default_factory=list)  # HEARTBEAT custom_mode changes: (sim s, mode)
    messages: int = 0
    texts: deque[str] = field(default_factory=lambda: deque(maxlen=12))  # the last STATUSTEXTs, with the sim s

    @property
    def sim_s(self) -> float:
        return math.nan if self.last_ms is None else self.last_ms / 1000.0


class Flight:
    """One connection to one autopilot, read as one message stream; every wait ends at the run's deadline."""

    def __init__(self, conn, deadline: float) -> None:
        self.conn, self.deadline, self.clock = conn, deadline, Clock()
        self.sent = (math.nan, 0.0)  # autopilot clock and wall time of the last (re)send
        self.phase, self.last_pos = "start", None
        self.counts: Counter[str] = Counter()

    def pump(self):
        if time.perf_counter() > self.deadline:
            raise TimeoutError(f"run timeout (autopilot clock {self.clock.sim_s:.1f} s)")
        msg = self.conn.recv_match(blocking=True, timeout=0.2)
        if msg is None or msg.get_srcSystem() != 1:
            return None
        c, kind, now = self.clock, msg.get_type(), time.perf_counter()
        c.messages += 1
        if kind in STAMPED:
            if c.first_ms is None:
                c.first_ms, c.first_wall = msg.time_boot_ms, now
            c.last_ms, c.last_wall = max(c.last_ms or 0, msg.time_boot_ms), now
        if kind == "LOCAL_POSITION_NED":
            self.last_pos = (round(msg.x, 2), round(msg.y, 2), round(msg.z, 2))
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            c.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            if msg.custom_mode != c.mode and len(c.modes) < 50:
                c.modes.append((None if c.last_ms is None else c.sim_s, msg.custom_mode))
            c.mode = msg.custom_mode
        elif kind == "STATUSTEXT":
            c.texts.append(f"{c.sim_s:.1f}: {msg.text}")
        return msg

    def diagnostics(self) -> dict:
        c = self.clock
        return {"commands": dict(self.counts), "modes": c.modes, "statustexts": list(c.texts), "messages": c.messages,
                "last_position": self.last_pos, "armed": c.armed}

    def disarmed(self) -> bool:
        return self.clock.armed is False

    def wait(self, pred, every_s: float = 0.0, resend=None, abort=None):
        """Until ``pred(msg)`` (that msg) or ``abort()`` (None); ``resend()`` every ``every_s`` sim s (or 1 s wall)."""
        self.sent = (self.clock.sim_s, time.perf_counter())
        while True:
            msg = self.pump()
            if msg is not None and pred(msg):
                return msg
            if abort is not None and abort():
                return None
            if resend is not None and (self.clock.sim_s - self.sent[0] >= every_s or
                                       time.perf_counter() - self.sent[1] >= 1.0):
                resend()
                self.sent = (self.clock.sim_s, time.perf_counter())

    def command(self, cmd: int, *params: float, retry_s: float = 1.0, abort=None) -> bool:
        """COMMAND_LONG until ACCEPTED (True) or ``abort()`` (False), a refusal retried after ``retry_s`` sim s."""
        p = (list(params) + [0.0] * 7)[:7]
        name = M.enums["MAV_CMD"][cmd].name.removeprefix("MAV_CMD_")
        refused_at = [math.inf]

        def send() -> None:
            self.counts[f"{name} sent"] += 1
            refused_at[0] = math.inf
            self.sent = (self.clock.sim_s, time.perf_counter())
            self.conn.mav.command_long_send(1, 1, cmd, 0, *p)

        def accepted(msg) -> bool:
            if msg.get_type() == "COMMAND_ACK" and msg.command == cmd:
                if msg.result == M.MAV_RESULT_ACCEPTED:
                    return True
                refused_at[0] = self.clock.sim_s
                self.counts[f"{name} {M.enums['MAV_RESULT'][msg.result].name.removeprefix('MAV_RESULT_')}"] += 1
            if refused_at[0] + retry_s <= self.clock.sim_s:
                send()
            return False

        send()
        return self.wait(accepted, every_s=max(retry_s, 2.0), resend=send, abort=abort) is not None


def fly(f: Flight, t_start: float) -> dict:
    """Boot to disarmed after landing; the phase times (wall relative to the process start)."""
    f.phase = "heartbeat"
    f.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1)
    boot_wall = time.perf_counter() - t_start
    f.phase = "streams"  # the first stamped message: the autopilot's clock is known from here on
    f.wait(lambda m: f.clock.first_ms is not None)
    # GUIDED accepted during the autopilot's start-up is undone by its initial mode (STABILIZE, seen at 2.6 s):
    # set it again whenever a HEARTBEAT says otherwise. A take-off refused (wrong mode, EKF) means it disarms.
    while True:
        f.phase = "guided"
        f.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        f.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.custom_mode == GUIDED)
        f.phase = "arm"
        if not f.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, abort=lambda: f.clock.mode != GUIDED):
            f.counts["left GUIDED before arming"] += 1
            continue
        f.clock.armed = True  # until a later HEARTBEAT says otherwise
        arm_sim, arm_wall = f.clock.sim_s, time.perf_counter()
        f.phase = "takeoff"
        if f.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, ALT_M, abort=f.disarmed):
            break
        f.counts["disarmed before take-off"] += 1
    f.phase = "climb"
    pos = f.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and abs(m.z + ALT_M) < 0.2, abort=f.disarmed)
    if pos is None:
        raise RuntimeError("disarmed while climbing")
    target = (pos.x + MOVE_M, pos.y, -ALT_M)

    def setpoint() -> None:
        f.conn.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3576, *target,
                                                      0, 0, 0, 0, 0, 0, 0, 0)

    f.phase = "move"
    setpoint()
    if f.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and math.dist((m.x, m.y, m.z), target) < REACH_M,
              every_s=2.0, resend=setpoint, abort=f.disarmed) is None:
        raise RuntimeError("disarmed while moving")
    move_sim = f.clock.sim_s
    f.phase = "land"
    f.command(M.MAV_CMD_NAV_LAND)
    f.phase = "disarm"
    f.wait(lambda m: f.disarmed())
    end_wall, c = time.perf_counter(), f.clock
    return {"boot_wall_s": boot_wall, "first_stamp_sim_s": c.first_ms / 1000.0,
            "first_stamp_wall_s": c.first_wall - t_start, "armed_at_sim_s": arm_sim,
            "armed_at_wall_s": arm_wall - t_start, "move_reached_sim_s": move_sim,
            "sim_s": (c.last_ms - c.first_ms) / 1000.0, "wall_s": c.last_wall - c.first_wall,
            "flight_sim_s": c.sim_s - arm_sim, "flight_wall_s": end_wall - arm_wall,
            "since_start_sim_s": c.sim_s, "since_start_wall_s": end_wall - t_start, **f.diagnostics()}


def _cpu() -> list[float]:
    """CPU s of the reaped children (per run just the autopilot: run-arducopter execs it) and of this process."""
    return [(r := getrusage(who)).ru_utime + r.ru_stime for who in (RUSAGE_CHILDREN, RUSAGE_SELF)]


def run_once(speedup: int, repeat: int, timeout_s: float, params: dict[str, float], keep: bool = False) -> dict:
    """A fresh autopilot in a fresh scratch folder, one flight; it is stopped whatever happens. The folder (its
    flight log, about 4 MB) is removed after a good run unless ``keep``."""
    row: dict = {"speedup": speedup, "repeat": repeat, "loadavg_1min_before": os.getloadavg()[0]}
    workdir = Path(tempfile.mkdtemp(prefix=f"arducopter-speed-{speedup}-"))
    cpu0 = _cpu()
    t_start = time.perf_counter()
    try:
        with arducopter(workdir, speedup=speedup, params=params) as ap:
            conn = mavutil.mavlink_connection(ap.url, source_system=255, source_component=190)
            flight = Flight(conn, t_start + timeout_s)
            try:
                row.update(fly(flight, t_start))
            except (TimeoutError, OSError, RuntimeError) as exc:
                row["error"] = f"{type(exc).__name__} in phase {flight.phase}: {exc}"
                row.update(flight.diagnostics(), output_tail=ap.tail(5))
            finally:
                conn.close()
    except Exception as exc:  # the stop itself (StrayProcess) or the start
        row.setdefault("error", f"{type(exc).__name__}: {exc}")
    row["autopilot_cpu_s"], row["reader_cpu_s"] = (b - a for a, b in zip(cpu0, _cpu()))
    if row.get("since_start_wall_s"):
        row["autopilot_cpu_share"] = row["autopilot_cpu_s"] / row["since_start_wall_s"]
    if keep or "error" in row:
        row["workdir"] = str(workdir)
    else:
        shutil.rmtree(workdir, ignore_errors=True)
    for key in ("sim_s", "flight_sim_s", "since_start_sim_s"):
        wall = row.get(key.replace("sim", "wall"))
        if wall:
            row[key.replace("sim_s", "factor")] = row[key] / wall
    return row


def stream_params(script: Path) -> dict[str, float]:
    """The stream rates the SITL folder's ``streams.parm`` sets (name value per line)."""
    return {name: float(value) for name, value in
            (line.split()[:2] for line in (script.parent / "streams.parm").read_text().splitlines() if line.strip())}


def _fmt(v) -> str:
    return "" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


COLUMNS = (("speedup", "speedup"), ("repeat", "repeat"), ("sim s", "sim_s"), ("wall s", "wall_s"),
           ("factor", "factor"), ("flight sim s", "flight_sim_s"), ("flight wall s", "flight_wall_s"),
           ("flight factor", "flight_factor"), ("boot wall s", "boot_wall_s"), ("armed at sim s", "armed_at_sim_s"),
           ("armed at wall s", "armed_at_wall_s"), ("autopilot CPU share", "autopilot_cpu_share"), ("error", "error"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speedup", default="1000", help="SPEEDUP value(s), a comma list such as 10,100,1000")
    ap.add_argument("--repeats", type=int, default=3, help="fresh autopilots per speed-up (default 3)")
    ap.add_argument("--timeout", type=float, default=120.0, metavar="S", help="wall-time limit of one run")
    ap.add_argument("--keep", action="store_true", help="keep the scratch folders (failed runs' are always kept)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (rows, machine_info) instead")
    args = ap.parse_args(argv)
    script = find_ardupilot()
    if script is None:
        print("no ArduCopter SITL (../shared/ardupilot/run-arducopter)", file=sys.stderr)
        return 2
    params = stream_params(script)
    rows = []
    for speedup in (int(s) for s in args.speedup.split(",")):
        for repeat in range(1, args.repeats + 1):
            row = run_once(speedup, repeat, args.timeout, params, args.keep)
            rows.append(row)
            print(f"SPEEDUP={speedup} #{repeat}: " + ", ".join(f"{k} {_fmt(row.get(k))}" for _, k in COLUMNS[2:]
                                                            if row.get(k) is not None), file=sys.stderr)
    if args.json:
        print(json.dumps({"machine": machine_info(), "binary": str(script.parent / "arducopter"),
                          "stream_params": params, "rows": rows}, indent=1))
    else:
        print("| " + " | ".join(name for name, _ in COLUMNS) + " |")
        print("|" + " --- |" * len(COLUMNS))
        for row in rows:
            print("| " + " | ".join(_fmt(row.get(k)) for _, k in COLUMNS) + " |")
    return 1 if any("error" in row for row in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
