"""The options of ``sr-mav companion`` and ``sr-mav identify`` that say how to reach and fly an autopilot."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from sr_mav.cli.arg_types import address_arg, mocap_arg, point_arg, positive_arg, url_arg

if TYPE_CHECKING:
    from companion.options import CompanionOptions


def add_autopilot_options(parser: argparse.ArgumentParser) -> None:
    """``--connect``, ``--profile``, the timeouts, ``--land``, ``--origin``, ``--verbose``, ``--mocap``."""
    parser.add_argument("--connect", default="udpin:127.0.0.1:14540", metavar="URL", type=url_arg,
                        help="the autopilot, a pymavlink URL (default udpin:127.0.0.1:14540; udpin binds the port "
                             "exclusively: a port in use is an error)")
    parser.add_argument("--autopilot-address", type=address_arg, default=None, metavar="HOST:PORT",
                        help="a UDP --connect hears and answers only this source address (the autopilot's own socket); "
                             "datagrams from anywhere else are dropped and counted (foreign_address). Default: the "
                             "address of the first autopilot heartbeat taken")
    parser.add_argument("--profile", choices=("ardupilot", "px4"), default="ardupilot",
                        help="ardupilot: GUIDED mode; px4: stream setpoints, then OFFBOARD (default ardupilot)")
    parser.add_argument("--connect-timeout", type=positive_arg, default=30.0, metavar="S",
                        help="give up if no autopilot heartbeat comes within S seconds (default 30)")
    parser.add_argument("--ready-timeout", type=positive_arg, default=120.0, metavar="S",
                        help="give up if the autopilot is not ready to arm (position estimate, pre-arm checks) "
                             "within S seconds of its own clock (default 120; ArduCopter's EKF needs about 40)")
    parser.add_argument("--land", action="store_true",
                        help="at the goal, land and wait for the autopilot to disarm (default: hold at the goal)")
    parser.add_argument("--origin", type=point_arg, default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                        help="where the mission's (0,0,0) is in the autopilot's local frame, in mission coordinates "
                             "(x north, y east, altitude up, m; default 0,0,0: the autopilot's local origin, its home)")
    parser.add_argument("--verbose", action="store_true", help="print the autopilot's status texts")
    parser.add_argument("--mocap", type=mocap_arg, default=None, metavar="NOISE_M,LATENCY_MS",
                        help="PX4 SIH: send its ground truth back as VISION_POSITION_ESTIMATE with this noise (m, "
                             "per axis) and latency (ms of its clock), as an indoor motion-capture system feeds "
                             "PX4; boot PX4 with the EKF2 parameters of docs/autopilots.md (e.g. 0.005,20)")


def companion_options(args: argparse.Namespace, key: bytes | None, **extra) -> CompanionOptions:
    """The autopilot options both ``companion`` and ``identify`` take (``key``: the signing secret, or None)."""
    from companion.options import CompanionOptions

    return CompanionOptions(
        url=args.connect, profile=args.profile, connect_timeout_s=args.connect_timeout,
        ready_timeout_s=args.ready_timeout, verbose=args.verbose, land=args.land, origin=args.origin,
        key=key, autopilot_address=args.autopilot_address, mocap=args.mocap, **extra)
