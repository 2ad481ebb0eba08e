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
from typing import Sequence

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


def _load(args: argparse.Namespace):
    from sr_mav.config import load_config

    config = load_config(args.config)
    if getattr(args, "noise", None) is not None:
        config = config.replace(noise={"sigma": args.noise})
    return config


def _cmd_design(args: argparse.Namespace) -> int:
    from sr_mav.design import build_design
    from sr_mav.design_report import design_report, format_design, to_jsonable

    report = design_report(build_design(_load(args)))
    if args.json:
        print(json.dumps(to_jsonable(report)))
    else:
        print(format_design(report))
    return 0


def _cmd_mission(args: argparse.Namespace) -> int:
    from sr_mav.design import build_design, min_mission_time_s
    from sr_mav.governors import make_governor
    from sr_mav.mission import run_mission

    config = _load(args)
    governor = make_governor(args.governor)
    summary, _ = run_mission(governor, args.seed, config)
    result = summary.to_dict()
    result["min_mission_time_s"] = min_mission_time_s(build_design(config))
    if args.json:
        print(json.dumps(result))
    else:
        print(format_summary(result))
    return 0


def format_summary(s: dict) -> str:
    """The mission summary as a two-column table."""
    rows = [
        ("governor", s["governor"]),
        ("seed", s["seed"]),
        ("noise sigma", f"{s['noise_sigma']:g} m"),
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
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def build_parser() -> argparse.ArgumentParser:
    from sr_mav.governors import GOVERNORS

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

    p = sub.add_parser("design", parents=[common], help="model, gains K and L, safe set P, SR timing and bounds",
                       description="Print the linear model, the LQR gain K, the observer gain L, the safe set P, "
                                   "the input bounds, the SR timing, and the bounds that follow: the best mission "
                                   "time any safe governor could reach, the longest safe T_MC and the observer "
                                   "time T_est.")
    p.set_defaults(func=_cmd_design)

    p = sub.add_parser("mission", parents=[common], help="fly the mission in one process (no sockets)",
                       description="Fly (1,1,1) -> (5,5,5) through the SR cycle in one process and print the "
                                   "mission summary. The same seed gives the same result.")
    p.add_argument("--governor", default="baseline", metavar="NAME",
                   help=f"setpoint governor: {', '.join(GOVERNORS)} (default: baseline)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the sensor noise (default: 0)")
    p.add_argument("--noise", type=_noise, default=None, metavar="SIGMA",
                   help="position measurement std in metres (attitude and gyro scale with it; default 0.005)")
    p.set_defaults(func=_cmd_mission)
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


if __name__ == "__main__":
    sys.exit(main())
