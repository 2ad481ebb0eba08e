"""``sr-mav``: one entry point, one sub-command per job.

A user mistake (bad value, unknown governor, a config that cannot fly) prints one line on stderr and
exits with code 2; ``--json`` prints exactly one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from sr_mav.errors import SRMavError, UsageError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error instead of usage + error."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{message} (see '{self.prog} --help')")


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {value}")
    return value


def _noise(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"noise must be a number of metres, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"noise must be a finite sigma >= 0 (metres), got {text}")
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def _load(args: argparse.Namespace):
    from sr_mav.config import load_config

    config = load_config(args.config)
    if getattr(args, "noise", None) is not None:
        config = config.replace(noise={"sigma": args.noise})
    return config


def _cmd_design(args: argparse.Namespace) -> int:
    from sr_mav.control.design import build_design
    from sr_mav.control.design_report import design_report, format_design, to_jsonable

    report = design_report(build_design(_load(args)))
    if args.json:
        print(json.dumps(to_jsonable(report)))
    else:
        print(format_design(report))
    return 0


def _cmd_mission(args: argparse.Namespace) -> int:
    from sr_mav.control.design import build_design, min_mission_time_s
    from sr_mav.sr.governors import make_governor
    from sr_mav.sr.mission import run_mission

    config = _load(args)
    governor = make_governor(args.governor, args.policy)
    summary, _ = run_mission(governor, args.seed, config, attack=args.attack)
    result = summary.to_dict()
    result["min_mission_time_s"] = min_mission_time_s(build_design(config))
    _print_summary(result, args.json)
    return 0


def _print_summary(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result))
    else:
        print(format_summary(result))


def _url(text: str) -> str | None:
    return None if text.lower() == "none" else text


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim.fc_process import run_fc
    from sr_mav.sr.attacks import ATTACKS

    if args.attack not in (None, "none", *ATTACKS):
        raise UsageError(f"unknown attack {args.attack!r} (choose from: none, {', '.join(ATTACKS)})")
    return run_fc(_load(args), args.seed, args.attack, _url(args.gcs), _url(args.companion), args.clock,
                  args.speedup, args.summary_out, args.duration, args.lockstep_timeout, args.verbose,
                  not args.no_sr, args.log, args.log_feed)


def _cmd_companion(args: argparse.Namespace) -> int:
    from companion.process import run_companion
    from sr_mav.sr.governors import make_governor

    governor = make_governor(args.governor, args.policy)  # fails before connecting
    return run_companion(_load(args), governor, args.connect, args.profile, args.summary_out, args.json,
                         args.connect_timeout, args.verbose, args.clock, args.log_feed, args.log)


def _cmd_fly(args: argparse.Namespace) -> int:
    from sr_mav.cli.launch import FlyOptions, fly
    from sr_mav.control.design import build_design, min_mission_time_s
    from sr_mav.sr.attacks import ATTACKS
    from sr_mav.sr.governors import make_governor

    config = _load(args)
    make_governor(args.governor, args.policy)  # fails before anything starts
    if args.attack not in (None, "none", *ATTACKS):
        raise UsageError(f"unknown attack {args.attack!r} (choose from: none, {', '.join(ATTACKS)})")
    options = FlyOptions(governor=args.governor, policy=args.policy, seed=args.seed, clock=args.clock,
                         speedup=args.speedup, attack=args.attack, noise=args.noise, config_path=args.config,
                         gcs_url=args.gcs, companion_port=args.port, timeout_s=args.timeout, verbose=args.verbose,
                         log_path=args.log)
    summary, extra = fly(options, config.mission.max_time_s)
    result = summary.to_dict()
    result["min_mission_time_s"] = min_mission_time_s(build_design(config))
    result.update(extra)
    _print_summary(result, args.json)
    return 0 if summary.reached_goal else 1


def format_summary(s: dict) -> str:
    """The mission summary as a two-column table."""
    rows = [
        ("governor", s["governor"]),
        ("seed", s["seed"]),
        ("noise sigma", f"{s['noise_sigma']:g} m"),
        ("attack", s.get("attack", "none")),
        ("reached goal", "yes" if s["reached_goal"] else "NO"),
        ("mission time", f"{s['mission_time_s']:.2f} s"),
        ("bound (any safe governor)", f"{s['min_mission_time_s']:.2f} s" if "min_mission_time_s" in s else "-"),
        ("SR cycles", s["cycles"]),
        ("mean alpha", f"{s['alpha_mean']:.4f}"),
        ("B points mean / max", f"{s['b_point_mean']:.5f} / {s['b_point_max']:.5f}"),
        ("max ||x-x_sp||_P^2 in MC", f"{s['max_pnorm_mc']:.5f}"),
        ("max ||x-x_sp||_P^2", f"{s['max_pnorm']:.5f}"),
        ("MC windows above rho_m", s["safety_violations"]),
        ("left E(1)", "YES" if s["left_safe_set"] else "no"),
        ("terminated", "YES" if s["terminated"] else "no"),
        ("final position error", f"{s['final_error_m']:.4f} m"),
        ("wall time", f"{s['wall_s']:.2f} s"),
    ]
    if s.get("protected_timer_rollbacks"):
        rows.insert(-1, ("protected-timer rollbacks", s["protected_timer_rollbacks"]))
    if s.get("max_pnorm_by_phase"):
        rows.insert(-3, ("max ||x-x_sp||_P^2 SC/MC/RB", " / ".join(f"{s['max_pnorm_by_phase'][k]:.4f}"
                                                                    for k in ("SC", "MC", "RB"))))
    if "clock" in s:
        rows.append(("clock", s["clock"]))
        lat = s["companion"]["reaction_latency_ms"]
        rows.append(("companion reaction p50/p99", f"{lat['p50']:.3f} / {lat['p99']:.3f} ms"))
        if s["clock"] == "realtime":
            late = s["fc"]["tick_lateness_ms"]
            rows.append(("FC tick lateness p50/p99", f"{late['p50']:.3f} / {late['p99']:.3f} ms"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _cmd_train(args: argparse.Namespace) -> int:
    import shutil

    from sr_mav.rl.train import TrainOptions, train

    options = TrainOptions(decisions=args.decisions, seed=args.seed, out_dir=args.out, noise=args.noise,
                           attack=args.attack, resume=args.resume, eval_every=args.eval_every,
                           time_weight=args.time_weight, progress=not args.json)
    report = train(options, _load(args))
    if args.export:
        source = report["best_policy"] or report["policy"]
        shutil.copyfile(source, args.export)
        report["exported"] = args.export
    if args.json:
        print(json.dumps(report))
    else:
        best = report["best"]
        print(f"trained {args.decisions} decisions in {report['wall_s']:.0f} s "
              f"({report['decisions_per_s']:.1f}/s); best evaluation "
              f"{best.get('mission_time_mean_s', float('nan')):.2f} s; policy {report['policy']}"
              + (f", exported to {args.export}" if args.export else ""))
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from sr_mav.rl.evaluate import evaluate, format_eval, parse_seeds

    seeds = parse_seeds(args.seeds)
    governors = [g.strip() for g in args.governors.split(",") if g.strip()]
    result = evaluate(governors, seeds, _load(args), args.attack, args.policy, args.workers, progress=not args.json)
    if args.plots:
        from sr_mav.logs.plots import paper_figures

        result["plots"] = paper_figures(args.plots, governors, seeds[0], _load(args), args.policy, args.attack)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_eval(result))
        if args.plots:
            print("figures: " + ", ".join(result["plots"]))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from sr_mav.logs.report import report_from_log
    from sr_mav.logs.report_output import FigureWorker, check_out_dir, format_audit, write_audit_csv

    files = check_out_dir(args.out, args.force) if args.out else None  # refuse before reading the log
    painter = FigureWorker() if files is not None else None  # imports matplotlib while we read
    try:
        summary, audit, traces, log = report_from_log(args.log, traces=args.out is not None)
    except BaseException:
        if painter is not None:
            painter.cancel()
        raise
    result = {**summary, "audit": audit}
    if files is not None:
        out = Path(args.out)
        try:
            out.mkdir(parents=True, exist_ok=True)
            figures = painter.draw(out, summary, traces, log)
            write_audit_csv(files[-2], audit, args.force)
            result["files"] = [*figures, str(files[-2]), str(files[-1])]
            with open(files[-1], "w" if args.force else "x", encoding="utf-8") as fh:
                json.dump(result, fh, indent=1)
        except FileExistsError as exc:  # appeared since the check
            raise UsageError(f"{exc.filename} exists; sr-mav report never overwrites (use --force)") from None
        except OSError as exc:
            raise UsageError(f"cannot write to {out}: {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps(result))
    else:
        rows = [(k, v) for k, v in summary.items()]
        width = max(len(k) for k, _ in rows)
        print("\n".join(f"{k:<{width}}  {v}" for k, v in rows))
        print()
        print(format_audit(audit))
        if summary["truncated"]:
            print("note: the log is truncated; the summary and the audit cover what was recorded before the cut")
        if files is not None:
            print("wrote: " + ", ".join(result["files"]))
    return 0


def _cmd_export_tlog(args: argparse.Namespace) -> int:
    from sr_mav.logs.tlog import export_tlog

    result = export_tlog(args.log, args.out)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {result['frames']} frames to {result['out']}"
              + (" (the log was truncated: everything before the cut is exported)" if result["truncated"] else ""))
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from sr_mav.logs import replay as rp
    from sr_mav.logs import what_if as wi
    from sr_mav.logs.log_reader import parse_seconds

    start, end = parse_seconds(args.start, "--start") or 0.0, parse_seconds(args.end, "--end")
    if args.governor is not None:
        if args.to is not None:
            raise UsageError("--governor runs the offline what-if and sends nothing; drop --to (replay separately)")
        result = wi.what_if(args.log, args.governor, args.policy, args.tol, start, end)
        print(json.dumps(result) if args.json else wi.format_what_if(result))
        return 0
    result = rp.replay(args.log, args.to or rp.DEFAULT_TO, rp.parse_speed(args.speed), start, end, args.link,
                       args.quiet)
    print(json.dumps(result) if args.json else rp.format_replay(result))
    return 130 if result["interrupted"] else 0


def build_parser() -> argparse.ArgumentParser:
    from sr_mav.sr.governors import governor_names

    GOVERNORS = governor_names()

    parser = _Parser(
        prog="sr-mav",
        description="MAVLink SITL bridge for quadrotor navigation under software rejuvenation (SR).",
        epilog="Run 'sr-mav COMMAND --help' for the options of a command.",
    )
    from sr_mav import __version__

    parser.add_argument("--version", action="version", version=f"sr-mav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    common = _Parser(add_help=False)
    common.add_argument("--config", metavar="PATH", help="TOML or JSON file overriding the reference configuration")
    common.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    # option groups shared by several commands, defined once
    governed = _Parser(add_help=False)
    governed.add_argument("--governor", default="baseline", metavar="NAME",
                          help=f"setpoint governor: {', '.join(GOVERNORS)} (default: baseline)")
    governed.add_argument("--policy", default=None, metavar="NPZ",
                          help="with --governor rl: an exported policy (default: the shipped one)")
    seeded = _Parser(add_help=False)
    seeded.add_argument("--seed", type=_seed, default=0, help="seed of the sensor noise (default: 0)")
    flown = _Parser(add_help=False)
    flown.add_argument("--noise", type=_noise, default=None, metavar="SIGMA",
                       help="position measurement std in metres (attitude and gyro scale with it; default 0.005)")
    flown.add_argument("--attack", default=None, metavar="NAME",
                       help="attack during every MC window: none, hijack, freeze, spoof (default: none)")

    p = sub.add_parser("design", parents=[common], help="model, gains K and L, safe set P, SR timing and bounds",
                       description="Print the linear model, the LQR gain K, the observer gain L, the safe set P, "
                                   "the input bounds, the SR timing, and the bounds that follow: the best mission "
                                   "time any safe governor could reach, the longest safe T_MC and the observer "
                                   "time T_est.")
    p.set_defaults(func=_cmd_design)

    p = sub.add_parser("mission", parents=[common, governed, seeded, flown],
                       help="fly the mission in one process (no sockets)",
                       description="Fly (1,1,1) -> (5,5,5) through the SR cycle in one process and print the "
                                   "mission summary. The same seed gives the same result.")
    p.set_defaults(func=_cmd_mission)

    from sr_mav.mavlink.protocol import DEFAULT_COMPANION_URL, DEFAULT_GCS_URL

    p = sub.add_parser("sim", parents=[common, seeded, flown],
                       help="the simulated flight controller alone (MAVLink on UDP)",
                       description="Run the simulated flight controller: plant, sensors, observer, LQR and the SR "
                                   "software image, speaking MAVLink 2 like an ArduCopter in GUIDED. It sends to "
                                   "the GCS and the companion endpoints and answers whoever talks to it. "
                                   "Stop with Ctrl-C.")
    p.add_argument("--gcs", default=DEFAULT_GCS_URL, metavar="URL",
                   help=f"ground-station link, a pymavlink URL or 'none' (default {DEFAULT_GCS_URL})")
    p.add_argument("--companion", default=DEFAULT_COMPANION_URL, metavar="URL",
                   help=f"companion link, a pymavlink URL or 'none' (default {DEFAULT_COMPANION_URL})")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime (wall clock, --speedup) or lockstep (a tick advances only once the companion "
                        "has answered the previous one; default realtime)")
    p.add_argument("--speedup", type=_positive, default=1.0, metavar="N", help="real time N times faster")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S simulated seconds")
    p.add_argument("--lockstep-timeout", type=_positive, default=1.0, metavar="S",
                   help="lockstep: after S wall seconds without the companion, run on in real time (default 1)")
    p.add_argument("--no-sr", action="store_true",
                   help="behave like a stock autopilot: answer UNSUPPORTED to the SR checkpoint/rollback commands")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="record the flight to this MCAP file (never overwritten)")
    p.add_argument("--log-feed", type=int, default=None, metavar="FD", help=argparse.SUPPRESS)  # set by `fly`
    p.add_argument("--summary-out", default=None, metavar="PATH", help="write the FC's summary JSON here on exit")
    p.add_argument("--verbose", action="store_true", help="log every SR event")
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("companion", parents=[common, governed], help="the companion computer alone (SR supervisor)",
                       description="Connect to an autopilot, set GUIDED (or PX4 OFFBOARD), arm, and fly the SR "
                                   "mission with a governor on the autopilot's clock.")
    p.add_argument("--connect", default="udpin:127.0.0.1:14540", metavar="URL",
                   help="the autopilot, a pymavlink URL (default udpin:127.0.0.1:14540)")
    p.add_argument("--profile", choices=("ardupilot", "px4"), default="ardupilot",
                   help="ardupilot: GUIDED mode; px4: stream setpoints, then OFFBOARD (default ardupilot)")
    p.add_argument("--connect-timeout", type=_positive, default=30.0, metavar="S",
                   help="give up if no autopilot heartbeat comes within S seconds (default 30)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                   help="the autopilot's clock; with lockstep the companion polls instead of sleeping between "
                        "ticks (faster, uses a core)")
    p.add_argument("--summary-out", default=None, metavar="PATH", help="write the summary JSON here")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="record the companion's view (its link's frames both ways, the SR commands it sends) to "
                        "this MCAP file (never overwritten); `sr-mav fly` records the FC's log instead")
    p.add_argument("--log-feed", type=int, default=None, metavar="FD", help=argparse.SUPPRESS)  # set by `fly`
    p.add_argument("--verbose", action="store_true", help="print the autopilot's status texts")
    p.set_defaults(func=_cmd_companion)

    p = sub.add_parser("train", parents=[common, seeded, flown], help="train the SAC governor (stable-baselines3)",
                       description="Train Soft Actor-Critic on SRMav-v0 (one decision per SR cycle) with 2 x 256 "
                                   "networks, as the paper. Logs (CSV, TensorBoard if installed), evaluations, "
                                   "checkpoints with replay buffer, policy.npz and report.json go to --out.")
    p.add_argument("--decisions", type=int, default=20_000, help="training decisions (SR cycles; default 20000)")
    p.add_argument("--out", default="runs/sac", metavar="DIR", help="output folder (default runs/sac)")
    p.add_argument("--eval-every", type=int, default=2_000, metavar="N", help="evaluate every N decisions")
    p.add_argument("--time-weight", type=float, default=0.0, metavar="W",
                   help="extra reward -W * cycle seconds (0 = the paper's reward)")
    p.add_argument("--resume", default=None, metavar="ZIP", help="continue from a checkpoint or model.zip")
    p.add_argument("--export", default=None, metavar="NPZ", help="copy the best (else final) policy here")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("eval", parents=[common, flown], help="Monte-Carlo comparison of governors",
                       description="Fly every governor on the same seeds (in parallel on all cores) and compare "
                                   "mission time, cycles, B points and safety; --plots writes the paper's figures.")
    p.add_argument("--governors", default="conservative,baseline,analytic,rl", metavar="LIST",
                   help="comma-separated governors (default conservative,baseline,analytic,rl)")
    p.add_argument("--seeds", default="0-19", metavar="A-B", help="seed range, inclusive (default 0-19)")
    p.add_argument("--policy", default=None, metavar="NPZ", help="policy for the rl governor (default: shipped)")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    p.add_argument("--plots", default=None, metavar="DIR", help="write the paper's figures (PNG) here")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("report", parents=[common], help="summary, SR audit and figures from a flight log",
                       description="Recompute the mission summary (the keys of sr-mav fly) from an MCAP flight log "
                                   "alone, and audit every SR cycle: SC, MC and RB durations, T_est and the SC "
                                   "condition at each setpoint update, B points and MC maxima against rho_m, "
                                   "protected-timer firings and protocol breaks. Works on a truncated log and "
                                   "says so.")
    p.add_argument("log", help="the MCAP flight log")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="also write the paper's figures (PNG), audit.csv and summary.json here (created if needed; "
                        "existing files are never overwritten)")
    p.add_argument("--force", action="store_true", help="with --out: overwrite the files of an earlier report")
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("export-tlog", parents=[common], help="an MCAP log's raw MAVLink frames as a .tlog",
                       description="Write the standard telemetry log (8-byte big-endian microsecond stamp before each "
                                   "raw frame) that MAVProxy, MAVExplorer and mavlogdump.py read; one record per "
                                   "raw frame of the log, both directions.")
    p.add_argument("log", help="the MCAP flight log")
    p.add_argument("out", help="the .tlog to write (never overwritten)")
    p.set_defaults(func=_cmd_export_tlog)

    p = sub.add_parser(
        "replay", help="stream a flight log's FC telemetry over UDP to a ground station, or a governor what-if",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Send the MAVLink frames the FC sent during a recorded flight (the gcs link if it had one,\n"
                    "else the companion link) to a ground station, byte for byte, paced by the flight's clock.\n"
                    "On a terminal: space pauses and resumes, s (or .) steps one frame while paused, q quits.\n"
                    "Streams from disk; a truncated log replays up to its cut. Ctrl-C stops with a summary.\n\n"
                    "With --governor NAME nothing is sent: at each recorded decision NAME is asked what it would\n"
                    "have commanded from the recorded estimate and setpoint, and its setpoints are compared with\n"
                    "the recorded ones. An open-loop what-if on the recorded estimates: the flight is not\n"
                    "re-simulated, so each decision starts from where the recorded flight was.",
        epilog="examples:\n"
               "  mavproxy.py --master udpin:0.0.0.0:14550        # or QGroundControl: it listens on 14550\n"
               "  sr-mav replay logs/X.mcap --to udpout:127.0.0.1:14550 --speed 4\n"
               "  sr-mav replay logs/X.mcap --start 30 --end 45 --speed 0.5\n"
               "  sr-mav replay logs/X.mcap --governor analytic    # what would analytic have done?")
    p.add_argument("log", help="the MCAP flight log")
    p.add_argument("--to", default=None, metavar="URL",
                   help="where to send, udpout:HOST:PORT or udpbcast:HOST:PORT (default udpout:127.0.0.1:14550)")
    p.add_argument("--speed", default="1", metavar="N", help="N times the flight's speed; 0 or max = as fast as "
                                                             "possible (default 1)")
    p.add_argument("--start", default=None, metavar="S", help="begin S seconds into the flight (default 0)")
    p.add_argument("--end", default=None, metavar="S", help="stop S seconds into the flight (default: the end)")
    p.add_argument("--link", default=None, metavar="NAME", help="the FC link to replay: gcs or companion")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--governor", default=None, metavar="NAME",
                   help=f"what-if instead of replay: {', '.join(GOVERNORS)}")
    p.add_argument("--policy", default=None, metavar="NPZ", help="with --governor rl: the policy (default: shipped)")
    p.add_argument("--tol", type=float, default=1e-6, metavar="M",
                   help="what-if: setpoints farther apart than M metres differ (default 1e-6)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("fly", parents=[common, governed, seeded, flown],
                       help="the main job: FC and companion as two processes over UDP",
                       description="Start the flight controller and the companion as two processes on localhost "
                                   "UDP (free ports), fly the mission, print the summary and exit cleanly.")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="lockstep",
                   help="lockstep (deterministic, as fast as the link allows; default) or realtime")
    p.add_argument("--speedup", type=_positive, default=1.0, metavar="N", help="realtime: N times faster")
    p.add_argument("--gcs", default=None, metavar="URL",
                   help="also stream to a ground station, e.g. udpout:127.0.0.1:14550 (default: none)")
    p.add_argument("--port", type=int, default=None, help="UDP port of the companion link (default: a free one)")
    p.add_argument("--timeout", type=_positive, default=None, metavar="S", help="wall-time limit of the flight")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="MCAP log of the flight (default logs/<timestamp>-<governor>-<seed>.mcap; never overwritten; "
                        "'none' records nothing, for benchmarks)")
    p.add_argument("--verbose", action="store_true", help="show both processes' logs")
    p.set_defaults(func=_cmd_fly)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        return args.func(args)
    except SRMavError as exc:
        print(f"sr-mav: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("sr-mav: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `sr-mav design | head`: the reader left, nothing to report
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0

