"""A flood of unsigned PARAM_REQUEST_LIST at the FC's GCS port in a real-time flight: what it costs the tick.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_amplification.py [--rate 600] [--speedup 1] [--before/--after REV]

PARAM_REQUEST_LIST is read-only, so a signed FC answers it unsigned; each answer is the whole parameter table
(12 PARAM_VALUE frames). One run flies ``sr-mav fly --clock realtime --gcs udpout:...`` (signed, the default)
three times with a ground station on the GCS port: listening only (the baseline), and firing ``--rate``
PARAM_REQUEST_LIST a second of wall time from the FC's first datagram to the mission's end, once with the code
of ``--before`` (a git worktree of that revision, default the commit before the answer cap) and once with this
checkout. Compared: datagrams the station received from the FC, the FC's tick lateness (p50, p99, max: how late
each control tick ran against the wall-clock schedule), protected-timer rollbacks (the FC's MC window ended by
its own timer because the companion's rollback came late), ``answers_rate_limited``, and the mission's result.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from sr_mav.mavlink.protocol import mavlink  # noqa: E402

BEFORE = "406d1d1"
"""The last commit without the answer cap (the rest of the FC as it is here)."""


class Station(threading.Thread):
    """Counts the FC's datagrams; with ``rate`` > 0 fires unsigned PARAM_REQUEST_LIST at the FC, paced."""

    def __init__(self, rate: float):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.settimeout(0.005)
        self.port = self.sock.getsockname()[1]
        self.rate = rate
        packer = mavlink.MAVLink(None, srcSystem=66, srcComponent=190)
        self.request = mavlink.MAVLink_param_request_list_message(1, 1).pack(packer)
        self.received = 0
        self.sent = 0
        self.done = threading.Event()

    def run(self) -> None:
        fc, start = None, None
        while not self.done.is_set():
            try:
                _, address = self.sock.recvfrom(65536)
                self.received += 1
                if fc is None:
                    fc, start = address, time.monotonic()
            except (TimeoutError, OSError):
                pass
            if fc is not None and self.rate > 0:
                due = int((time.monotonic() - start) * self.rate)
                while self.sent < due:
                    self.sock.sendto(self.request, fc)
                    self.sent += 1

    def stop(self) -> None:
        self.done.set()
        self.join(timeout=5)
        self.sock.close()


def fly(code: Path, rate: float, speedup: float, seed: int) -> dict:
    station = Station(rate)
    station.start()
    env = {**os.environ, "PYTHONPATH": str(code)}
    cmd = [sys.executable, "-m", "sr_mav.cli", "fly", "--clock", "realtime", "--speedup", f"{speedup:g}",
           "--governor", "baseline", "--seed", str(seed), "--gcs", f"udpout:127.0.0.1:{station.port}",
           "--log", "none", "--json", "--timeout", "1200"]
    wall0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=code)
    wall = time.monotonic() - wall0
    station.stop()
    if out.returncode != 0:
        return {"error": out.stderr[-800:], "sent": station.sent, "received": station.received, "wall_s": wall}
    s = json.loads(out.stdout)
    fc = s["fc"]
    return {"requests": station.sent, "received": station.received, "wall_s": round(wall, 1),
            "lateness_ms": {k: round(v, 2) for k, v in fc["tick_lateness_ms"].items() if k != "n"},
            "protected_timer": s["protected_timer_rollbacks"],
            "answers_rate_limited": fc["counters"].get("answers_rate_limited"),
            "reached_goal": s["reached_goal"], "mission_time_s": s["mission_time_s"], "cycles": s["cycles"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=600.0, help="PARAM_REQUEST_LIST a second of wall time")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--before", default=BEFORE, help="the revision to compare against (a git worktree of it)")
    ap.add_argument("--after", default=None, help="a revision for the other two flights (default: this checkout)")
    ap.add_argument("--out", type=Path, default=None, help="write the result JSON here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="sr-mav-amp-") as tmp:
        before = Path(tmp) / "before"
        after = Path(tmp) / "after" if args.after else ROOT
        for path, rev in ((before, args.before), (after, args.after)):
            if rev:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(path), rev],
                               check=True)
        try:
            runs = {}
            for name, code, rate in (("baseline", after, 0.0), ("flood, before", before, args.rate),
                                     ("flood, after", after, args.rate)):
                runs[name] = fly(code, rate, args.speedup, args.seed)
                print(f"{name:14s} {json.dumps(runs[name])}", flush=True)
        finally:
            for path in {before, after} - {ROOT}:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], check=False)
    result = {"rate": args.rate, "speedup": args.speedup, "seed": args.seed, "before": args.before,
              "after": args.after or "checkout", "runs": runs}
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
