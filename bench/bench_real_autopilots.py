"""The full mission on the real autopilots: ArduCopter SITL and PX4 SITL, reference design vs identified design.

For each autopilot: `sr-mav identify` once (a fresh autopilot, the step plan, a design file), then for every
governor and both designs a fresh autopilot from boot and `sr-mav companion --land --log`; each companion log
goes through `sr-mav report --json` (the governor-only audit on the companion's estimate). Both autopilots
answer the SR commands UNSUPPORTED: this is governor-only SR (docs/autopilots.md).

    PYTHONPATH=. python bench/bench_real_autopilots.py [--autopilots ardupilot,px4] [--governors baseline,analytic,rl]
        [--px4-config docs/examples/px4_sih.toml] [--max-time S] [--json OUT]

ArduCopter runs at speed-up 10, PX4 at speed factor 3 (its README: stable there). The wall time of a run is
from the companion's start (the autopilot's boot and EKF wait included) to its exit.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from autopilots import arducopter, find_ardupilot, find_px4, px4  # noqa: E402 - tests/autopilots.py

SR_MAV = [sys.executable, "-m", "sr_mav.cli"]


def _start(autopilot: str, workdir: Path):
    return arducopter(workdir) if autopilot == "ardupilot" else px4(workdir)


def _config_args(config: Path | None) -> list[str]:
    return ["--config", str(config)] if config is not None else []


def identify(autopilot: str, workdir: Path, config: Path | None, step_m: float) -> tuple[Path, dict]:
    out = workdir / f"{autopilot}-design.json"
    with _start(autopilot, workdir / "identify") as ap:
        t0 = time.monotonic()
        r = subprocess.run([*SR_MAV, "identify", "--connect", ap.url, "--profile", autopilot, "--out", str(out),
                            "--land", "--json", "--step", str(step_m), *_config_args(config)],
                           capture_output=True, text=True, cwd=ROOT)
        wall = time.monotonic() - t0
    if r.returncode != 0:
        raise SystemExit(f"identify on {autopilot} failed: {r.stderr.strip().splitlines()[-1]}")
    result = json.loads(r.stdout)
    result["wall_s"] = round(wall, 1)
    return out, result


def mission(autopilot: str, governor: str, design: Path | None, workdir: Path, config: Path | None,
            tag: str) -> dict:
    log = workdir / f"{autopilot}-{tag}-{governor}.mcap"
    args = ["--design", str(design)] if design is not None else []
    with _start(autopilot, workdir / f"{tag}-{governor}") as ap:
        t0 = time.monotonic()
        r = subprocess.run([*SR_MAV, "companion", "--connect", ap.url, "--profile", autopilot, "--governor", governor,
                            "--land", "--json", "--log", str(log), *args, *_config_args(config)],
                           capture_output=True, text=True, cwd=ROOT)
        wall = time.monotonic() - t0
    row = {"autopilot": autopilot, "design": tag, "governor": governor, "exit": r.returncode, "wall_s": round(wall, 1)}
    if r.stdout.strip():
        s = json.loads(r.stdout)
        row.update(reached=s["reached_goal"], mission_time_s=s["mission_time_s"], cycles=s["cycles"])
    else:
        row["error"] = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "no output"
    rep = subprocess.run([*SR_MAV, "report", str(log), "--json"], capture_output=True, text=True, cwd=ROOT)
    if rep.returncode == 0:
        report = json.loads(rep.stdout)
        summary = report.get("summary", report)
        for key in ("b_point_mean", "b_point_max", "max_pnorm", "max_pnorm_mc", "safety_violations"):
            if key in summary:
                row[key] = summary[key]
    else:
        row["report_error"] = rep.stderr.strip().splitlines()[-1] if rep.stderr.strip() else "failed"
    return row


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilots", default="ardupilot,px4")
    ap.add_argument("--governors", default="baseline,analytic,rl")
    ap.add_argument("--px4-config", default=str(ROOT / "docs/examples/px4_sih.toml"),
                    help="the configuration of the identified PX4 runs (its wider safety box); '' for none")
    ap.add_argument("--px4-step", type=float, default=2.0, help="identify's step on PX4 (m)")
    ap.add_argument("--reference-max-time", type=float, default=120.0, metavar="S",
                    help="PX4 with the reference design: the mission's time limit (autopilot s; its SC condition "
                         "never holds there, so the paper's 600 s would only take longer to say so)")
    ap.add_argument("--json", default=None, metavar="OUT")
    args = ap.parse_args()
    workdir = Path(tempfile.mkdtemp(prefix="bench-real-"))
    print(f"logs and design files in {workdir}", file=sys.stderr)
    px4_reference = workdir / "px4-reference.toml"
    px4_reference.write_text(f"[mission]\nmax_time_s = {args.reference_max_time}\n")
    rows, identified = [], {}
    for autopilot in args.autopilots.split(","):
        if (find_ardupilot() if autopilot == "ardupilot" else find_px4()) is None:
            print(f"{autopilot}: binary absent, skipped", file=sys.stderr)
            continue
        config = Path(args.px4_config) if autopilot == "px4" and args.px4_config else None
        design, result = identify(autopilot, workdir, config, args.px4_step if autopilot == "px4" else 1.0)
        identified[autopilot] = result
        print(f"{autopilot}: identified {json.dumps(result['fit']['sim_fit_pct'])}, noise floor q90 "
              f"{result['noise_floor']['q90']:.3g}, sr {result['sr']}", file=sys.stderr)
        for governor in args.governors.split(","):
            reference_cfg = px4_reference if autopilot == "px4" else None
            for tag, d, cfg in (("reference", None, reference_cfg), ("identified", design, config)):
                row = mission(autopilot, governor, d, workdir, cfg, tag)
                rows.append(row)
                print(json.dumps(row), file=sys.stderr)
    keys = ("autopilot", "design", "governor", "reached", "mission_time_s", "cycles", "b_point_mean", "max_pnorm",
            "safety_violations", "wall_s")
    print("| " + " | ".join(keys) + " |")
    print("|" + " --- |" * len(keys))
    for row in rows:
        print("| " + " | ".join(_fmt(row.get(k)) for k in keys) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"identified": identified, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
