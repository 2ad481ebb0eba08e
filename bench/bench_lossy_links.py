"""The loss table of issue 11 (point 4): `sr-mav fly` under --link-loss / --link-delay, realtime and lockstep.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_lossy_links.py [--seed 0] [--speedup 3] [--json]
    PYTHONPATH=$PWD .venv/bin/python bench/bench_lossy_links.py --concurrent 8   # 8 lockstep flies at once

Each row: finished?, safety_violations, protected-timer rollbacks, lost cycles, the real-time factor
(simulated mission seconds per wall second), and in lockstep whether the summary equals `sr-mav mission`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time

CASES = (("0 %", []), ("5 %", ["--link-loss", "0.05"]), ("20 %", ["--link-loss", "0.2"]),
         ("30 %", ["--link-loss", "0.3"]), ("20 % + 0-30 ms", ["--link-loss", "0.2", "--link-delay", "0:30"]))
KEYS = ("mission_time_s", "cycles", "max_pnorm_mc")


def sr_mav(*args: str) -> tuple[dict | None, str]:
    out = subprocess.run([sys.executable, "-m", "sr_mav.cli", *args, "--json"], capture_output=True, text=True,
                         cwd=tempfile.gettempdir())
    if out.returncode not in (0, 1) or not out.stdout.strip():
        return None, (out.stderr.strip().splitlines() or ["(no output)"])[-1]
    return json.loads(out.stdout), ""


def same(a: dict, b: dict) -> bool:
    return (a["cycles"] == b["cycles"] and abs(a["mission_time_s"] - b["mission_time_s"]) <= 0.01 + 1e-9
            and abs(a["max_pnorm_mc"] - b["max_pnorm_mc"]) <= 1e-3 * abs(b["max_pnorm_mc"]))


def audit_of(log: str) -> dict:
    """What `sr-mav report` finds in a flight's log: violations, the longest MC window, setpoint moves."""
    report, err = sr_mav("report", log)
    if report is None:
        return {"audit_error": err}
    audit = report["audit"]
    mc = [row["mc_ticks"] for row in audit["rows"] if row["mc_ticks"] is not None]
    return {"audit_violations": audit["violations"], "mc_ticks_max": max(mc, default=None),
            "mc_windows_over_t_mc": sum(1 for t in mc if t > 20),
            "setpoint_moves_without_cp": audit["violations"].get("setpoint_outside_cp", 0)}


def table(seed: int, speedup: float, clocks: tuple[str, ...], cases=CASES) -> list[dict]:
    mission, _ = sr_mav("mission", "--governor", "baseline", "--seed", str(seed))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for clock in clocks:
            for i, (name, flags) in enumerate(cases):
                log = f"{tmp}/{clock}-{i}.mcap"
                args = ["fly", "--seed", str(seed), "--clock", clock, "--log", log, *flags]
                if clock == "realtime":
                    args += ["--speedup", repr(speedup)]
                s, err = sr_mav(*args)
                row = {"clock": clock, "faults": name, "finished": bool(s and s["reached_goal"]), "error": err}
                if s:
                    comp, fc = s["companion"], s["fc"]["counters"]
                    row.update(safety_violations=s["safety_violations"], protected_timer_rollbacks=s[
                        "protected_timer_rollbacks"], lost_cycles=comp["lost_cycles"],
                        checkpoint_acks_lost=comp.get("checkpoint_acks_lost"),
                        late_checkpoints=fc.get("late_checkpoints"),
                        rtf=s["mission_time_s"] / s["wall_s"],
                        equals_mission=same(s, mission) if clock == "lockstep" else None, **audit_of(log))
                rows.append(row)
                print(row, file=sys.stderr, flush=True)
    return rows


def concurrent(n: int, seed: int) -> dict:
    solo, _ = sr_mav("fly", "--seed", str(seed), "--log", "none")
    cmd = [sys.executable, "-m", "sr_mav.cli", "fly", "--seed", str(seed), "--log", "none", "--json"]
    t0 = time.perf_counter()
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              cwd=tempfile.gettempdir()) for _ in range(n)]
    results = []
    for p in procs:
        out, err = p.communicate()
        results.append((p.returncode, json.loads(out) if p.returncode == 0 else err.strip()[-300:],
                        time.perf_counter() - t0))
    return {"solo_wall_s": solo["wall_s"], "runs": [
        {"rc": rc, "equal_to_solo": isinstance(s, dict) and all(s[k] == solo[k] for k in KEYS),
         "wall_s": s["wall_s"] if isinstance(s, dict) else None, "error": None if isinstance(s, dict) else s}
        for rc, s, _ in results]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speedup", type=float, default=3.0)
    ap.add_argument("--concurrent", type=int, default=0, metavar="N", help="N lockstep flies at once instead")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--clock", choices=("realtime", "lockstep", "both"), default="both")
    a = ap.parse_args()
    if a.concurrent:
        print(json.dumps(concurrent(a.concurrent, a.seed)))
        return
    rows = table(a.seed, a.speedup, ("realtime", "lockstep") if a.clock == "both" else (a.clock,))
    if a.json:
        print(json.dumps(rows))
        return
    print("| clock | loss / jitter | finished | safety_violations | protected-timer RBs | lost cycles | "
          "CP ACKs lost | late CPs | MC windows > T_MC | setpoint moves w/o CP | audit violations | "
          "real-time factor | = mission |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: | --- |")
    for r in rows:
        if "rtf" not in r:
            print(f"| {r['clock']} | {r['faults']} | no ({r['error']}) |" + " |" * 10)
            continue
        eq = "" if r["equals_mission"] is None else ("yes" if r["equals_mission"] else "no")
        print(f"| {r['clock']} | {r['faults']} | {'yes' if r['finished'] else 'no'} | {r['safety_violations']} | "
              f"{r['protected_timer_rollbacks']} | {r['lost_cycles']} | {r['checkpoint_acks_lost']} | "
              f"{r['late_checkpoints']} | {r.get('mc_windows_over_t_mc')} | {r.get('setpoint_moves_without_cp')} | "
              f"{r.get('audit_violations') or 'none'} | {r['rtf']:.1f} | {eq} |")

if __name__ == "__main__":
    main()
