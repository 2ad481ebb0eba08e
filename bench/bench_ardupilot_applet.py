"""Full SR on the real ArduCopter with sr-mav's onboard applet (sr_fc.lua): missions, attacks, a killed companion.

Every run is a fresh ArduCopter SITL from boot (``../shared/ardupilot``, speed-up ``--speedup``) with the
applet written into its folder (``sr-mav ardupilot-applet``), and ``sr-mav companion --land --log``. The
figures come from the companion's log: the applet's ``SR_EVENT``s give every MC window on the autopilot's
clock (checkpoint to rollback or protected timer) and every attack's length; ``sr-mav report --json`` gives
the mission and the audit (on ArduCopter's SIM_STATE truth where the log has it).

    PYTHONPATH=. python bench/bench_ardupilot_applet.py missions [--governors baseline,analytic,rl] [--identified]
    PYTHONPATH=. python bench/bench_ardupilot_applet.py attacks [--attacks hijack,freeze,spoof] [--boots 10]
    PYTHONPATH=. python bench/bench_ardupilot_applet.py tmc [--t-mc 0.1,0.2,0.3,0.4] [--attacks hijack] [--boots 3]
    PYTHONPATH=. python bench/bench_ardupilot_applet.py kill [--boots 10]

``attacks`` flies each attack with SR (it lasts exactly the MC window) and the same attack left running
``--longer`` (5) times as long, outliving the rollback (``SRFC_ATK_LEN``), on a short mission. ``kill``
SIGKILLs the companion right after a checkpoint the applet took (seen on a second, ground-station link)
and measures when the applet's protected timer rolled back and when its failsafe fired. ``tmc`` flies the
first of ``--attacks`` at each T_MC of ``--t-mc``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "bench"))
from autopilots import arducopter  # noqa: E402 - tests/autopilots.py
from mcap.reader import make_reader  # noqa: E402

from sr_mav.autopilots.applet import AppletSettings, applet_parameters, write_applet  # noqa: E402
from sr_mav.config import load_config  # noqa: E402

SR_MAV = [sys.executable, "-m", "sr_mav.cli"]
SHORT_MISSION = "[mission]\nstart = [1.0, 1.0, 1.0]\ngoal = [2.0, 2.0, 2.0]\nmax_time_s = 120.0\n"
EVENTS = {1: "checkpoint", 2: "rollback", 3: "restored", 4: "protected_timer", 5: "failsafe", 6: "attack_start",
          7: "attack_end"}


def sr_events(log: Path) -> list[tuple[int, str]]:
    """The applet's SR_EVENTs the companion received: (time_boot_ms, kind), in arrival order."""
    out = []
    with open(log, "rb") as fh:
        for _, _channel, message in make_reader(fh).iter_messages(topics=["/mavlink/decoded/NAMED_VALUE_INT"]):
            record = json.loads(message.data)
            if record.get("_dir") == "rx" and record.get("name") == "SR_EVENT" and record.get("value") in EVENTS:
                out.append((int(record["time_boot_ms"]), EVENTS[record["value"]]))
    return out


def windows(events: list[tuple[int, str]]) -> dict:
    """MC windows (checkpoint to rollback / protected timer) and attack lengths, ms on the autopilot's clock."""
    lengths, ended_by, attacks, open_cp, open_attack = [], {"rollback": 0, "protected_timer": 0}, [], None, None
    for t, kind in events:
        if kind == "checkpoint":
            open_cp = t
        elif kind in ended_by and open_cp is not None:
            lengths.append(t - open_cp)
            ended_by[kind] += 1
            open_cp = None
        elif kind == "attack_start":
            open_attack = t
        elif kind == "attack_end" and open_attack is not None:
            attacks.append(t - open_attack)
            open_attack = None
    return {"n": len(lengths), "min_ms": min(lengths, default=None), "median_ms": statistics.median(lengths)
            if lengths else None, "max_ms": max(lengths, default=None), "ended_by": ended_by,
            "unclosed": open_cp is not None, "attack_ms": [min(attacks, default=None), max(attacks, default=None)]}


def report(log: Path) -> dict:
    r = subprocess.run([*SR_MAV, "report", str(log), "--json"], capture_output=True, text=True, cwd=ROOT)
    return json.loads(r.stdout) if r.returncode == 0 and r.stdout.strip() else {"error": r.stderr.strip()[-300:]}


def fly(workdir: Path, governor: str, settings: AppletSettings, speedup: int, config: Path | None = None,
        design: Path | None = None) -> dict:
    """One boot with the applet, one companion flight, its log's windows and report."""
    cfg = load_config(str(config) if config else None)
    workdir.mkdir(parents=True, exist_ok=True)
    write_applet(workdir, cfg, settings)
    log = workdir / "companion.mcap"
    args = (["--config", str(config)] if config else []) + (["--design", str(design)] if design else [])
    with arducopter(workdir, speedup=speedup, params=applet_parameters(cfg, settings)) as ap:
        t0 = time.monotonic()
        r = subprocess.run([*SR_MAV, "companion", "--connect", ap.url, "--profile", "ardupilot", "--governor",
                            governor, "--land", "--json", "--log", str(log), *args],
                           capture_output=True, text=True, cwd=ROOT)
        wall = time.monotonic() - t0
    summary = json.loads(r.stdout) if r.stdout.strip() else {"error": r.stderr.strip()[-300:]}
    row = {"governor": governor, "attack": settings.attack, "attack_length_s": settings.attack_length_s,
           "wall_s": round(wall, 1), "reached": summary.get("reached_goal"),
           "mission_time_s": summary.get("mission_time_s"), "cycles": summary.get("cycles"),
           "lost_cycles": summary.get("lost_cycles"),
           "sr_applet": summary.get("sr_applet"), "windows": windows(sr_events(log)) if log.exists() else None}
    rep = report(log) if log.exists() else {}
    for key in ("b_point_mean", "max_pnorm_mc", "max_pnorm", "safety_violations", "left_safe_set",
                "max_pnorm_mc_estimate", "max_pnorm_estimate", "time_outside_e1_s", "ground_truth"):
        if key in rep:
            row[key] = rep[key]
    return row


def identified_design(base: Path) -> Path:
    """``sr-mav identify`` on a fresh ArduCopter (the step plan of bench_real_autopilots.py), its design file."""
    from bench_real_autopilots import identify

    return identify("ardupilot", base, None, 1.0)[0]


def run_missions(args, base: Path) -> list[dict]:
    designs: list[tuple[str, Path | None]] = [("reference", None)]
    if args.design or args.identified:
        designs.append(("identified", args.design or identified_design(base)))
    rows = []
    for tag, design in designs:
        for governor in args.governors.split(","):
            row = fly(base / f"{tag}-{governor}", governor, AppletSettings(), args.speedup, design=design)
            row["design"] = tag
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def run_attacks(args, base: Path) -> list[dict]:
    config = base / "short.toml"
    config.write_text(SHORT_MISSION)
    t_mc = load_config(str(config)).sr.t_mc_s
    rows = []
    for attack in args.attacks.split(","):
        for length in (0.0, args.longer * t_mc):
            for boot in range(args.boots):
                settings = AppletSettings(attack=attack, attack_length_s=length)
                row = fly(base / f"{attack}-{length:g}-{boot}", "baseline", settings, args.speedup, config)
                row["boot"] = boot
                print(json.dumps(row), flush=True)
                rows.append(row)
    return rows


def run_tmc(args, base: Path) -> list[dict]:
    """The worst of ``--boots`` hijacks per T_MC (the applet and the companion both at that T_MC): the
    measured way to pick a T_MC for ArduCopter's loop and the applet's attack authority (docs/sr.md)."""
    design = args.design or (identified_design(base) if args.identified else None)
    rows = []
    for t_mc in (float(v) for v in args.t_mc.split(",")):
        config = base / f"tmc-{t_mc:g}.toml"
        config.write_text(SHORT_MISSION + f"[sr]\nt_mc_s = {t_mc}\n")
        for boot in range(args.boots):
            row = fly(base / f"tmc-{t_mc:g}-{boot}", "baseline", AppletSettings(attack=args.attacks.split(",")[0]),
                      args.speedup, config, design)
            row.update(boot=boot, t_mc_s=t_mc, design=str(design) if design else "reference")
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def run_kill(args, base: Path) -> list[dict]:
    """The companion SIGKILLed right after a checkpoint: when did the applet roll back, when did it fail safe."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    cfg = load_config(None)
    rows = []
    for boot in range(args.boots):
        workdir = base / f"kill-{boot}"
        workdir.mkdir(parents=True, exist_ok=True)
        write_applet(workdir, cfg)
        with arducopter(workdir, speedup=args.speedup, params=applet_parameters(cfg), gcs_link=True) as ap:
            gcs = mavutil.mavlink_connection(ap.gcs_url, source_system=255, source_component=190, dialect="common")
            proc = subprocess.Popen([*SR_MAV, "companion", "--connect", ap.url, "--profile", "ardupilot"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
            row = {"boot": boot, "checkpoint_ms": None}
            deadline, last_hb, killed_at = time.monotonic() + 120, 0.0, None
            while time.monotonic() < deadline:
                if time.monotonic() - last_hb > 0.2:  # the applet sends its events only on links it has heard
                    gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
                    last_hb = time.monotonic()
                msg = gcs.recv_match(type="NAMED_VALUE_INT", blocking=True, timeout=0.1)
                if msg is None or msg.name != "SR_EVENT":
                    continue
                kind = EVENTS.get(msg.value)
                if kind == "checkpoint" and killed_at is None and msg.time_boot_ms > 60_000:
                    proc.send_signal(signal.SIGKILL)  # a few cycles in, right after a checkpoint
                    killed_at = time.monotonic()
                    row["checkpoint_ms"] = msg.time_boot_ms
                elif killed_at is not None and kind in ("rollback", "protected_timer", "failsafe"):
                    row[kind] = msg.time_boot_ms - row["checkpoint_ms"]
                    if kind == "failsafe":
                        break
            proc.wait()
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("part", choices=("missions", "attacks", "tmc", "kill"))
    parser.add_argument("--governors", default="baseline,analytic,rl")
    parser.add_argument("--identified", action="store_true",
                        help="missions: also with an identified design; tmc: with it instead of the reference")
    parser.add_argument("--design", type=Path, default=None,
                        help="missions, tmc: this design file (sr-mav identify's) as the identified design")
    parser.add_argument("--attacks", default="hijack,freeze,spoof")
    parser.add_argument("--boots", type=int, default=10)
    parser.add_argument("--longer", type=float, default=5.0, help="attacks: the long attack, in T_MC")
    parser.add_argument("--t-mc", default="0.1,0.2,0.3,0.4", help="tmc: the T_MC values (s)")
    parser.add_argument("--speedup", type=int, default=10)
    parser.add_argument("--json", metavar="OUT", help="write every row to this file")
    parser.add_argument("--keep", metavar="DIR", help="keep every run's folder (its companion log) under DIR")
    args = parser.parse_args()
    parts = {"missions": run_missions, "attacks": run_attacks, "tmc": run_tmc, "kill": run_kill}
    if args.keep:
        Path(args.keep).mkdir(parents=True, exist_ok=True)
        rows = parts[args.part](args, Path(args.keep))
    else:
        with tempfile.TemporaryDirectory(prefix="bench_applet_") as tmp:
            rows = parts[args.part](args, Path(tmp))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
