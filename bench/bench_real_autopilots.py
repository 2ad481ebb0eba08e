"""The full mission on the real autopilots: ArduCopter SITL and PX4 SITL, reference design vs identified design.

For each autopilot: `sr-mav identify` once (a fresh autopilot, the step plan, the fit, the validation
flights, a design file), then for every governor, design and boot a fresh autopilot and `sr-mav companion
--land --log`; each companion log goes through `sr-mav report --json` (the governor-only audit, on SIM_STATE
truth where the autopilot sends it, else on the companion's estimate). A governor the design's validation
does not cover is refused by the companion in one line: its row says so. Both autopilots answer the SR
commands UNSUPPORTED: this is governor-only SR (docs/autopilots.md).

    PYTHONPATH=. python bench/bench_real_autopilots.py [--autopilots ardupilot,px4] [--governors baseline,analytic,rl]
        [--designs reference,identified] [--boots N] [--design FILE] [--px4-config docs/examples/px4_sih.toml]
        [--validate-design FILE|reference] [--json OUT]

``--validate-design`` validates a given design file (``reference``: ``sr-mav design --out``'s, the
configuration's own) with ``sr-mav identify --design`` instead of identifying one, and flies what it wrote.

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


PX4_PARAMS = "COM_RCL_EXCEPT=4 NAV_DLL_ACT=0 NAV_RCL_ACT=0"  # run-px4's default: no RC, no GCS
STIFF_GAINS = "MPC_XY_P=1.8 MPC_XY_VEL_P_ACC=2.4 MPC_XY_VEL_I_ACC=2.0"
MOCAP: list[str] = []
"""``--mocap`` for identify and the companion when PX4 flies on the mocap feed (set by ``--px4-mocap``)."""
PX4_BOOT = {"params": None}
EXTRA_COMPANION: list[str] = []
"""``--allow-unvalidated`` for the companion with a design file (set by the option of that name)."""


def _start(autopilot: str, workdir: Path):
    return arducopter(workdir) if autopilot == "ardupilot" else px4(workdir, params=PX4_BOOT["params"])


def _mocap(autopilot: str) -> list[str]:
    return MOCAP if autopilot == "px4" else []


def _config_args(config: Path | None) -> list[str]:
    return ["--config", str(config)] if config is not None else []


def identify(autopilot: str, workdir: Path, config: Path | None, step_m: float,
             extra: list[str]) -> tuple[Path, dict]:
    out = workdir / f"{autopilot}-design.json"
    with _start(autopilot, workdir / "identify") as ap:
        t0 = time.monotonic()
        r = subprocess.run([*SR_MAV, "identify", "--connect", ap.url, "--profile", autopilot, "--out", str(out),
                            "--land", "--json", "--step", str(step_m), *_config_args(config), *extra,
                            *_mocap(autopilot)],
                           capture_output=True, text=True, cwd=ROOT)
        wall = time.monotonic() - t0
    (workdir / f"{autopilot}-identify.log").write_text(r.stderr)
    if r.returncode != 0:
        raise SystemExit(f"identify on {autopilot} failed: {r.stderr.strip().splitlines()[-1]}")
    result = json.loads(r.stdout)
    result["wall_s"] = round(wall, 1)
    return out, result


def mission(autopilot: str, governor: str, design: Path | None, workdir: Path, config: Path | None,
            tag: str, boot: int = 0) -> dict:
    log = workdir / f"{autopilot}-{tag}-{governor}-{boot}.mcap"
    args = (["--design", str(design)] + EXTRA_COMPANION) if design is not None else []
    with _start(autopilot, workdir / f"{tag}-{governor}-{boot}") as ap:
        t0 = time.monotonic()
        r = subprocess.run([*SR_MAV, "companion", "--connect", ap.url, "--profile", autopilot, "--governor", governor,
                            "--land", "--json", "--log", str(log), *args, *_config_args(config), *_mocap(autopilot)],
                           capture_output=True, text=True, cwd=ROOT)
        wall = time.monotonic() - t0
    row = {"autopilot": autopilot, "design": tag, "governor": governor, "boot": boot, "exit": r.returncode,
           "wall_s": round(wall, 1)}
    if r.stdout.strip():
        s = json.loads(r.stdout)
        row.update(reached=s["reached_goal"], mission_time_s=s["mission_time_s"], cycles=s["cycles"])
    else:
        row["error"] = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "no output"
    rep = subprocess.run([*SR_MAV, "report", str(log), "--json"], capture_output=True, text=True, cwd=ROOT)
    if not log.exists():
        return row
    if rep.returncode == 0:
        report = json.loads(rep.stdout)
        summary = report.get("summary", report)
        for key in ("b_point_mean", "b_point_max", "max_pnorm", "max_pnorm_mc", "safety_violations",
                    "ground_truth", "left_safe_set", "max_pnorm_mc_estimate", "max_pnorm_estimate"):
            if key in summary:
                row[key] = summary[key]
        audit = report.get("audit", {})
        row["mc_above_rho_m_estimate"] = audit.get("mc_above_rho_m")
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
    ap.add_argument("--designs", default="reference,identified", help="which designs to fly (default both)")
    ap.add_argument("--boots", type=int, default=1, help="fresh boots per governor and design (default 1)")
    ap.add_argument("--design", type=Path, default=None, metavar="FILE",
                    help="fly this design file instead of identifying one (a single autopilot)")
    ap.add_argument("--validate-design", default=None, metavar="FILE|reference",
                    help="validate this design file (reference: the configuration's own) instead of identifying one")
    ap.add_argument("--identify-args", default="", help="more arguments for sr-mav identify (one string)")
    ap.add_argument("--px4-mocap", default=None, metavar="NOISE_M,LATENCY_MS",
                    help="PX4 on the mocap feed: booted with its EKF2 parameters, --mocap to identify and companion")
    ap.add_argument("--px4-stiff", action="store_true", help=f"PX4 booted with stiffer gains ({STIFF_GAINS})")
    ap.add_argument("--allow-unvalidated", action="store_true",
                    help="fly the design even where its validation does not cover the governor (to measure it)")
    ap.add_argument("--json", default=None, metavar="OUT")
    args = ap.parse_args()
    if args.allow_unvalidated:
        EXTRA_COMPANION.append("--allow-unvalidated")
    params = PX4_PARAMS
    if args.px4_mocap:
        from sr_mav.mavlink.mocap import MocapConfig, ekf2_params

        noise, latency = args.px4_mocap.split(",")
        cfg = MocapConfig(noise_m=float(noise), latency_ms=int(latency))
        params += " " + " ".join(f"{k}={v:g}" for k, v in ekf2_params(cfg).items())
        MOCAP[:] = ["--mocap", args.px4_mocap]
    if args.px4_stiff:
        params += " " + STIFF_GAINS
    PX4_BOOT["params"] = params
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
        designs = args.designs.split(",")
        design = args.design
        extra = args.identify_args.split()
        if args.validate_design is not None:
            given = Path(args.validate_design)
            if args.validate_design == "reference":
                given = workdir / f"{autopilot}-reference-design.json"
                subprocess.run([*SR_MAV, "design", "--out", str(given), *_config_args(config)], check=True,
                               capture_output=True, cwd=ROOT)
            extra += ["--design", str(given)]
        if "identified" in designs and design is None:
            design, result = identify(autopilot, workdir, config, args.px4_step if autopilot == "px4" else 1.0, extra)
            identified[autopilot] = result
            what = (f"validated {result['validated_from']}" if "validated_from" in result else
                    f"identified: {json.dumps(result['fit']['sim_fit_pct'])}, noise floor q90 "
                    f"{result['noise_floor']['q90']:.3g}")
            print(f"{autopilot}: {what} in {result['wall_s']} s, sr {result['sr']}, validation "
                  f"{json.dumps(result['validation'])}", file=sys.stderr)
        for governor in args.governors.split(","):
            reference_cfg = px4_reference if autopilot == "px4" else None
            for tag, d, cfg in (("reference", None, reference_cfg), ("identified", design, config)):
                if tag not in designs:
                    continue
                for boot in range(args.boots):
                    row = mission(autopilot, governor, d, workdir, cfg, tag, boot)
                    rows.append(row)
                    print(json.dumps(row), file=sys.stderr)
    keys = ("autopilot", "design", "governor", "boot", "reached", "mission_time_s", "cycles", "ground_truth",
            "max_pnorm_mc", "safety_violations", "mc_above_rho_m_estimate", "max_pnorm", "left_safe_set", "wall_s",
            "error")
    print("| " + " | ".join(keys) + " |")
    print("|" + " --- |" * len(keys))
    for row in rows:
        print("| " + " | ".join(_fmt(row.get(k)) for k in keys) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"identified": identified, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
