"""A companion killed mid-MC, and an FC killed mid-flight, N times each (issue 11, must-show).

    PYTHONPATH=$PWD .venv/bin/python bench/bench_kill.py [--runs 20] [--speedup 2] [--json]

Companion killed: `sr-mav sim` (realtime) and `sr-mav companion` over UDP; at the k-th checkpoint (k cycles
through 1-3) the companion gets SIGKILL, its rollback 200 ms away. Per run: the protected timer's tick after
the checkpoint (documented: exactly T_MC = 20), the failsafe's ticks after the companion's last word
(documented: SR_COMP_TMO = 100, acted on in the step out of tick 101) and whether the state stayed in E(1).

FC killed: the same pair; at the k-th checkpoint the FC gets SIGKILL. Per run: the companion's exit code
(2, as every companion error), its last stderr line (one line, no traceback) and how long it took to give
up (documented: 5 s without telemetry).
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pymavlink import mavutil

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINT, PROTECTED_TIMER, FAILSAFE = 1, 4, 5  # SR_EVENT codes (docs/protocol.md)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sr_mav.cli", *args], stdin=subprocess.DEVNULL,
                            cwd=tempfile.gettempdir(), **kw)


def wait_event(gcs, code: int, count: int, timeout_s: float) -> bool:
    seen, deadline = 0, time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = gcs.recv_match(type="NAMED_VALUE_INT", blocking=True, timeout=0.2)
        if m is not None and m.name == "SR_EVENT" and m.value == code:
            seen += 1
            if seen >= count:
                return True
    return False


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def kill_companion(run: int, speedup: float, tmp: Path) -> dict:
    comp_port, gcs_port = free_port(), free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, dialect="common")
    summary = tmp / f"fc-{run}.json"
    fc = child("sim", "--companion", f"udpout:127.0.0.1:{comp_port}", "--gcs", f"udpout:127.0.0.1:{gcs_port}",
               "--speedup", repr(speedup), "--summary-out", str(summary), stderr=subprocess.DEVNULL)
    comp = child("companion", "--connect", f"udpin:127.0.0.1:{comp_port}", stderr=subprocess.DEVNULL)
    k = 1 + run % 3
    try:
        if not wait_event(gcs, CHECKPOINT, k, 120):
            return {"run": run, "error": f"no checkpoint {k}"}
        comp.send_signal(signal.SIGKILL)
        comp.wait()
        ok = wait_event(gcs, FAILSAFE, 1, 30)
    finally:
        stop(comp)
        stop(fc)
        gcs.close()
    s = json.loads(summary.read_text())
    events = s["fc_events"]
    cp = [t for t, kind, _ in events if kind == "checkpoint"][-1]
    timer = [t for t, kind, _ in events if kind == "protected_timer" and t > cp]
    late_rb = [t for t, kind, _ in events if kind == "rollback" and t > cp]
    failsafe = [t for t, kind, _ in events if kind == "failsafe"]
    return {"run": run, "killed_after_checkpoint": k, "failsafe_seen": ok,
            "protected_timer_after_cp": timer[0] - cp if timer else None, "rollback_after_kill": bool(late_rb),
            "failsafe_after_cp": failsafe[0] - cp if failsafe else None, "left_safe_set": s["left_safe_set"],
            "protected_timer_rollbacks": s["protected_timer_rollbacks"]}


def kill_fc(run: int, speedup: float) -> dict:
    comp_port, gcs_port = free_port(), free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, dialect="common")
    fc = child("sim", "--companion", f"udpout:127.0.0.1:{comp_port}", "--gcs", f"udpout:127.0.0.1:{gcs_port}",
               "--speedup", repr(speedup), stderr=subprocess.DEVNULL)
    comp = child("companion", "--connect", f"udpin:127.0.0.1:{comp_port}", stderr=subprocess.PIPE, text=True)
    k = 1 + run % 3
    try:
        if not wait_event(gcs, CHECKPOINT, k, 120):
            return {"run": run, "error": f"no checkpoint {k}"}
        fc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        fc.wait()
        try:
            _, err = comp.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            return {"run": run, "error": "the companion did not give up within 30 s"}
        gave_up_s = time.monotonic() - t_kill
    finally:
        stop(comp)
        stop(fc)
        gcs.close()
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return {"run": run, "killed_after_checkpoint": k, "companion_rc": comp.returncode, "gave_up_s": gave_up_s,
            "last_line": lines[-1] if lines else "", "traceback": "Traceback" in err}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--speedup", type=float, default=2.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        companion = [kill_companion(i, a.speedup, Path(tmp)) for i in range(a.runs)]
        for row in companion:
            print(row, file=sys.stderr, flush=True)
    fc = [kill_fc(i, a.speedup) for i in range(a.runs)]
    for row in fc:
        print(row, file=sys.stderr, flush=True)
    result = {"speedup": a.speedup, "companion_killed": companion, "fc_killed": fc}
    if a.json:
        print(json.dumps(result))
        return
    timers = [r.get("protected_timer_after_cp") for r in companion]
    failsafes = sorted({str(r.get("failsafe_after_cp")) for r in companion})
    print(f"companion killed mid-MC, {len(companion)} runs: protected timer {sorted(set(map(str, timers)))} ticks "
          f"after the checkpoint; failsafe in {sum(bool(r.get('failsafe_seen')) for r in companion)}, "
          f"{failsafes} ticks after the checkpoint (the companion's last word); "
          f"left E(1) in {sum(bool(r.get('left_safe_set')) for r in companion)}; "
          f"errors {[r['error'] for r in companion if 'error' in r]}")
    rcs = sorted({r.get("companion_rc") for r in fc}, key=str)
    gave = [r["gave_up_s"] for r in fc if "gave_up_s" in r]
    tracebacks = sum(bool(r.get("traceback")) for r in fc)
    print(f"FC killed, {len(fc)} runs: companion exit codes {rcs}; gave up after "
          f"{min(gave, default=0):.2f}-{max(gave, default=0):.2f} s; tracebacks {tracebacks}; "
          f"last lines {sorted({r.get('last_line', '') for r in fc})}")


if __name__ == "__main__":
    main()
