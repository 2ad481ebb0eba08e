"""Differential conformance: one GCS session against `sr-mav sim` and the real ArduCopter SITL, and the diff.

    python bench/conformance_arducopter.py                    # --both: side-by-side, "same" / "DIFFERENT"
    python bench/conformance_arducopter.py --target sim       # one target's answers only
    python bench/conformance_arducopter.py --target arducopter --ardupilot PATH/run-arducopter
    python bench/conformance_arducopter.py --json             # one JSON object (tests/test_conformance.py)
    python bench/conformance_arducopter.py --parallel         # both targets at once (half the wall time)

The session (the same pymavlink client, `udpin:127.0.0.1:PORT`, for both): HEARTBEAT fields, SET_MESSAGE_INTERVAL,
REQUEST_MESSAGE, parameters, DO_SET_MODE GUIDED, arming (ArduCopter: retried every 1 s of wall time until
ACCEPTED, for up to 60 s), NAV_TAKEOFF to 5 m, modes in flight (LOITER, 99, GUIDED), position targets
(type masks x frames, judged by whether the vehicle moves toward the target), an unknown command and an SR
rollback. Both run at speed-up 10. Each item's answer is a short string; items whose answers differ are
printed as DIFFERENT. Intended differences are listed in docs/protocol.md ("Differences from ArduCopter").
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from bench_kill import stop  # noqa: E402 - TERM, then KILL after 10 s (the script's folder is on sys.path)
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_ARDUPILOT = [Path("/work/shared/ardupilot/run-arducopter"), ROOT.parent / "shared/ardupilot/run-arducopter"]
SPEEDUP = 10
RESULTS = {v: k[len("MAV_RESULT_"):] for k, v in vars(mavlink).items() if k.startswith("MAV_RESULT_")
           and isinstance(v, int) and k != "MAV_RESULT_ENUM_END"}
MASKS = [3576, 2552, 4088, 3064, 3527]  # pos; pos+yaw; pos+force(acc ignored); pos+yaw+force; velocity only
FRAMES = [1, 7, 8, 9]  # LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED
UNKNOWN_MSG_ID = 9999
UNKNOWN_COMMAND = 31999


def find_ardupilot() -> Path | None:
    return next((p for p in DEFAULT_ARDUPILOT if p.exists()), None)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mode_flags(base_mode: int) -> str:
    names = [n for bit, n in ((1, "CUSTOM"), (4, "AUTO"), (8, "GUIDED"), (16, "STABILIZE"), (32, "HIL"),
                              (64, "MANUAL"), (128, "ARMED")) if base_mode & bit]
    return f"{base_mode} ({'|'.join(names) or '-'})"


class Session:
    """A GCS (system 255) talking to the autopilot on ``conn``; ``answers`` maps item -> answer string."""

    def __init__(self, conn, name: str):
        self.conn, self.name, self.answers, self.pos, self.att = conn, name, {}, None, None
        self.texts: list[str] = []
        self.target = None  # last POSITION_TARGET_LOCAL_NED
        self.seen: list = []  # every message from the autopilot, in order

    def record(self, item: str, answer) -> None:
        self.answers[item] = str(answer)

    def pump(self, seconds: float, want=None, cond=lambda m: True):
        """Read for up to ``seconds``; return the first message of type ``want`` meeting ``cond`` (or None)."""
        deadline = time.monotonic() + seconds
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.05))
            if m is None:
                continue
            t = m.get_type()
            if m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                continue
            self.seen.append(m)
            if t == "LOCAL_POSITION_NED":
                self.pos = m
            elif t == "ATTITUDE":
                self.att = m
            elif t == "STATUSTEXT":
                self.texts.append(m.text)
            elif t == "POSITION_TARGET_LOCAL_NED":
                self.target = m
            if want is not None and t in want and cond(m):
                return m

    def requested(self, cmd: int, msg_id: int, kind: str) -> tuple:
        """REQUEST_MESSAGE: its ACK, and whether the message came (before or within 1 s after the ACK)."""
        mark = len(self.seen)
        ack = self.command(cmd, msg_id)
        got = any(m.get_type() == kind for m in self.seen[mark:]) or self.pump(1.0, {kind}) is not None
        return ack, next((m for m in reversed(self.seen[mark:]) if m.get_type() == kind), None), got

    def command(self, cmd: int, *params: float, wait: float = 2.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)
        ack = self.pump(wait, {"COMMAND_ACK"}, lambda m: m.command == cmd)
        return "no ACK" if ack is None else RESULTS.get(ack.result, ack.result)

    def heartbeat(self, item: str, cond=lambda m: True) -> None:
        hb = self.pump(3.0, {"HEARTBEAT"}, cond)
        if hb is None:
            self.record(item, "no HEARTBEAT")
            return
        self.record(f"{item}.type/autopilot", f"{hb.type}/{hb.autopilot}")
        self.record(f"{item}.base_mode", mode_flags(hb.base_mode))
        self.record(f"{item}.custom_mode", hb.custom_mode)
        self.record(f"{item}.system_status", hb.system_status)

    def set_mode(self, mode: int) -> str:
        ack = self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        hb = self.pump(2.5, {"HEARTBEAT"})
        return f"{ack}, then custom_mode {hb.custom_mode if hb else '?'}"

    def run(self) -> dict:
        t0 = time.monotonic()
        hb = self.pump(3.0, {"HEARTBEAT"})
        self.record("first HEARTBEAT system_status", hb.system_status if hb else "none")
        self.record("arm at boot (first HEARTBEAT)", self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        # sr-mav sim arms (and hovers at 1 m from boot, so only a forced disarm disarms it again)
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
        # streams and one-shot messages
        for name, msg_id in (("LOCAL_POSITION_NED", 32), ("ATTITUDE", 30), ("ODOMETRY", 331),
                             ("POSITION_TARGET_LOCAL_NED", 85), (f"unknown id {UNKNOWN_MSG_ID}", UNKNOWN_MSG_ID)):
            ack = self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 100_000)
            self.record(f"SET_MESSAGE_INTERVAL {name}", ack)
        got = self.pump(3.0, {"ATTITUDE"})
        self.record("ATTITUDE arrives after SET_MESSAGE_INTERVAL", got is not None)
        ack, av, got = self.requested(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                      "AUTOPILOT_VERSION")
        self.record("REQUEST_MESSAGE AUTOPILOT_VERSION", f"{ack}, message {'sent' if got else 'missing'}")
        if av is not None:
            caps = [k[len("MAV_PROTOCOL_CAPABILITY_"):] for k, v in vars(mavlink).items()
                    if k.startswith("MAV_PROTOCOL_CAPABILITY_") and k != "MAV_PROTOCOL_CAPABILITY_ENUM_END"
                    and av.capabilities & v]
            for cap in ("MAVLINK2", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "PARAM_FLOAT"):
                self.record(f"AUTOPILOT_VERSION capability {cap}", cap in caps)
            self.record("AUTOPILOT_VERSION capabilities (all)", "|".join(sorted(caps)))
        # parameters: SIM_SPEEDUP exists in both (ArduPilot's SITL has it too); the system id's name differs
        for name in ("SIM_SPEEDUP", "SYSID_THISMAV", "MAV_SYSID", "NO_SUCH_PARAM"):
            self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
            pv = self.pump(1.0, {"PARAM_VALUE"}, lambda m, name=name: m.param_id == name)
            self.record(f"PARAM_REQUEST_READ {name}",
                        f"{pv.param_value:g} (type {pv.param_type})" if pv else "no answer")
        for name, value in (("SIM_SPEEDUP", float(SPEEDUP)), ("NO_SUCH_PARAM", 1.0)):
            self.conn.mav.param_set_send(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
            pv = self.pump(1.0, {"PARAM_VALUE"}, lambda m, name=name: m.param_id == name)
            self.record(f"PARAM_SET {name} = {value:g}", f"echo {pv.param_value:g}" if pv else "no echo")
        self.heartbeat("heartbeat disarmed")
        # GUIDED while disarmed, then arm
        self.record("DO_SET_MODE GUIDED (4) disarmed", self.set_mode(4))
        self.heartbeat("heartbeat disarmed GUIDED")
        first, attempts, armed_after = None, 0, None
        arm_start = time.monotonic()
        while time.monotonic() - arm_start < 60:
            attempts += 1
            sent = time.monotonic()
            ack = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, wait=1.0)
            first = first or ack
            if ack == "ACCEPTED":
                armed_after = time.monotonic() - arm_start
                break
            self.pump(max(0.0, 1.0 - (time.monotonic() - sent)))
        self.record("arm: first ACK", first)
        self.record("arm: eventually", "ACCEPTED" if armed_after is not None else "never")
        self.record("arm: attempts (1 s apart)", attempts)
        if armed_after is None:
            return self.finish(t0, armed_after)
        self.record("NAV_TAKEOFF 5 m", self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5))
        up = self.pump(4.0, {"LOCAL_POSITION_NED"}, lambda m: m.z < -4.0)
        self.record("take-off reaches 4 m", up is not None)
        self.heartbeat("heartbeat armed GUIDED")
        ack, _, got = self.requested(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                                     "HOME_POSITION")
        self.record("REQUEST_MESSAGE HOME_POSITION", f"{ack}, message {'sent' if got else 'missing'}")
        self.record("DO_SET_MODE LOITER (5) flying", self.set_mode(5))
        self.heartbeat("heartbeat armed LOITER", lambda m: m.custom_mode == 5)
        self.record("DO_SET_MODE 99 (unknown) flying", self.set_mode(99))
        self.record("DO_SET_MODE GUIDED (4) flying", self.set_mode(4))
        self.position_targets()
        self.record(f"unknown command {UNKNOWN_COMMAND}", self.command(UNKNOWN_COMMAND))
        self.record("SR rollback (MAV_CMD_USER_2, tag 21330, cycle 5)",
                    self.command(mavlink.MAV_CMD_USER_2, 21330, 5, 2))
        return self.finish(t0, armed_after)

    def finish(self, t0: float, armed_after) -> dict:
        return {"answers": self.answers, "wall_s": round(time.monotonic() - t0, 1),
                "arm_wait_s": None if armed_after is None else round(armed_after, 1),
                "statustexts": self.texts[-40:]}

    def position_targets(self) -> None:
        """Each mask x frame once: a 2 m step (alternating +/-, north or body-forward), or 1 m/s for the
        velocity mask; 'moves' if the vehicle covers 0.8 m of it within 1 s of wall time (10 s simulated)."""
        sign = 1.0
        for mask in MASKS:
            for frame in FRAMES:
                self.pump(0.3)  # settle, fresh estimate
                if self.pos is None:
                    self.pump(2.0, {"LOCAL_POSITION_NED"})
                p, yaw = self.pos, self.att.yaw if self.att else 0.0
                body = frame in (8, 9)
                d = (math.cos(yaw), math.sin(yaw)) if body else (1.0, 0.0)  # direction in NED of "x"
                if mask == 3527:
                    args = (0, 0, 0, sign * 1.0, 0, 0)
                elif frame == 1:
                    args = (p.x + sign * 2.0, p.y, p.z, 0, 0, 0)
                else:
                    args = (sign * 2.0, 0, 0, 0, 0, 0)
                self.conn.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, *args, 0, 0, 0, yaw, 0)
                start = p

                def moved(m, start=start, d=d, sign=sign):
                    return sign * ((m.x - start.x) * d[0] + (m.y - start.y) * d[1]) > 0.8

                ok = self.pump(1.0, {"LOCAL_POSITION_NED"}, moved)
                self.record(f"SET_POSITION_TARGET mask {mask} ({mask:#06x}) frame {frame}",
                            "moves" if ok else "stays")
                sign = -sign
        # a position target ends any velocity motion before what follows; its echo
        self.target = None
        self.conn.mav.set_position_target_local_ned_send(0, 1, 1, 7, 3576, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        self.pump(0.5)
        echo = self.target  # the last one, sent after the target was taken
        self.record("POSITION_TARGET_LOCAL_NED echo (frame, type_mask)",
                    f"{echo.coordinate_frame}, {echo.type_mask}" if echo else "none")


def start_sim(port: int, workdir: str):
    cmd = [sys.executable, "-m", "sr_mav.cli", "sim", "--gcs", f"udpout:127.0.0.1:{port}", "--companion", "none",
           "--speedup", str(SPEEDUP)]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen(cmd, cwd=workdir, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            stdin=subprocess.DEVNULL)


def start_arducopter(port: int, workdir: str, binary: Path, instance: int):
    env = dict(os.environ, SPEEDUP=str(SPEEDUP), INSTANCE=str(instance))
    return subprocess.Popen([str(binary), str(port), "-w"], cwd=workdir, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)


def run_target(target: str, binary: Path | None, instance: int) -> dict:
    port = free_port()
    workdir = tempfile.mkdtemp(prefix=f"conform-{target}-")
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                      dialect="common")
    proc = start_sim(port, workdir) if target == "sim" else start_arducopter(port, workdir, binary, instance)
    try:
        if conn.wait_heartbeat(timeout=20) is None:
            return {"answers": {}, "error": "no HEARTBEAT within 20 s"}
        return Session(conn, target).run()
    finally:
        stop(proc)
        conn.close()
        shutil.rmtree(workdir, ignore_errors=True)


def diff(sim: dict, ac: dict) -> list[dict]:
    items = list(dict.fromkeys([*ac["answers"], *sim["answers"]]))
    rows = []
    for item in items:
        a, b = sim["answers"].get(item, "-"), ac["answers"].get(item, "-")
        rows.append({"item": item, "sim": a, "arducopter": b, "same": a == b})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--target", choices=("sim", "arducopter"), help="run one target only")
    ap.add_argument("--both", action="store_true", help="both targets and the diff (the default)")
    ap.add_argument("--ardupilot", type=Path, help="run-arducopter script (default: /work/shared/ardupilot or "
                    "../shared/ardupilot from the repository root)")
    ap.add_argument("--instance", type=int, default=7, help="ArduCopter INSTANCE (its RC port 5501 + 10 I)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--parallel", action="store_true", help="run the two targets at the same time (each on its "
                    "own port and process; the session mostly waits on the wire, so about half the wall time)")
    args = ap.parse_args(argv)
    targets = [args.target] if args.target and not args.both else ["sim", "arducopter"]
    binary = args.ardupilot or find_ardupilot()
    if "arducopter" in targets and (binary is None or not binary.exists()):
        print("no run-arducopter found (use --ardupilot PATH)", file=sys.stderr)
        return 2
    if args.parallel and len(targets) == 2:
        with ThreadPoolExecutor(max_workers=2) as pool:
            futures = {t: pool.submit(run_target, t, binary, args.instance) for t in targets}
            results = {t: f.result() for t, f in futures.items()}
    else:
        results = {t: run_target(t, binary, args.instance) for t in targets}
    out: dict = {"targets": results}
    if len(targets) == 2:
        out["diff"] = diff(results["sim"], results["arducopter"])
        out["different"] = [r["item"] for r in out["diff"] if not r["same"]]
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    for t, r in results.items():
        print(f"# {t}: {r.get('wall_s')} s wall, arm wait {r.get('arm_wait_s')} s {r.get('error', '')}")
    if len(targets) == 1:
        for item, answer in results[targets[0]]["answers"].items():
            print(f"{item:58} {answer}")
        return 0
    print(f"{'item':58} | {'sr-mav sim':30} | {'ArduCopter':30} |")
    for r in out["diff"]:
        print(f"{r['item']:58} | {r['sim']:30} | {r['arducopter']:30} | {'same' if r['same'] else 'DIFFERENT'}")
    print(f"# {len(out['different'])} of {len(out['diff'])} items differ")
    return 0


if __name__ == "__main__":
    sys.exit(main())
