"""The ``sr-mav`` command line: every sub-command's options, help text and argument checks.

The argument types turn a bad value into argparse's one-line error (``_Parser``), before any command
runs; each sub-command's ``func`` is its ``_cmd_*`` function in :mod:`sr_mav.cli.commands`.
"""

from __future__ import annotations

import argparse

from sr_mav.cli.applet_command import cmd_ardupilot_applet
from sr_mav.cli.arg_types import (
    count_arg,
    delay_arg,
    flight_id_arg,
    loss_arg,
    noise_arg,
    point_arg,
    port_arg,
    positive_arg,
    seed_arg,
    url_arg,
)
from sr_mav.cli.autopilot_args import add_autopilot_options
from sr_mav.cli.commands import (
    _cmd_campaign,
    _cmd_companion,
    _cmd_design,
    _cmd_eval,
    _cmd_export_tlog,
    _cmd_fly,
    _cmd_identify,
    _cmd_keygen,
    _cmd_mission,
    _cmd_replay,
    _cmd_report,
    _cmd_sim,
)
from sr_mav.cli.rl_commands import add_train_parser
from sr_mav.control.validation_config import ValidationConfig
from sr_mav.errors import UsageError


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error instead of usage + error."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{message} (see '{self.prog} --help')")


def _add_key_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--key", default=None, metavar="PATH",
                   help="sign the MAVLink 2 links with this key file ('sr-mav keygen PATH'; the format MAVProxy's "
                        "signing module takes) and follow only correctly signed commands (default: unsigned)")
    p.add_argument("--key-fd", type=int, default=None, metavar="FD", help=argparse.SUPPRESS)  # set by `fly`


def build_parser() -> argparse.ArgumentParser:
    from sr_mav.sr.governor_registry import governor_names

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
                          help="with --governor rl or rl-early-exit: an exported policy (default: the shipped one)")
    seeded = _Parser(add_help=False)
    seeded.add_argument("--seed", type=seed_arg, default=0, help="seed of the sensor noise (default: 0)")
    faulted = _Parser(add_help=False)  # fault injection on the FC-companion link (sr_mav/mavlink/faults.py)
    faulted.add_argument("--link-loss", type=loss_arg, default=0.0, metavar="P",
                         help="drop each datagram sent on the FC-companion link with probability P in [0, 1), "
                              "each direction on its own (default 0)")
    faulted.add_argument("--link-delay", type=delay_arg, default=None, metavar="MS[:JITTER]",
                         help="delay each datagram sent on that link by MS plus a uniform 0-JITTER milliseconds")
    faulted.add_argument("--link-seed", type=seed_arg, default=None, metavar="N",
                         help="seed of the loss and jitter draws (default: --seed, or 0)")
    ruled = _Parser(add_help=False)  # both processes of a flight must agree on it (fly passes it on)
    ruled.add_argument("--sc-exit", choices=("paper", "governed"), default=None,
                       help="when SC may end: paper (||x_hat - x_sp||_P^2 <= rho_s after T_est) or governed (after "
                            "T_est, when the governor's step keeps the estimate in E((1 - margin) rho_m)); "
                            "overrides [sr] sc_exit (default: paper; docs/sr.md)")
    parallel = _Parser(add_help=False)  # where many missions or trainings run (sr_mav/backends)
    parallel.add_argument("--backend", choices=("local", "ray"), default="local",
                          help="local: a process pool on this machine; ray: Ray tasks on a local Ray instance, or "
                               "on the cluster at --address (needs pip install 'sr-mav[ray]'; default local)")
    parallel.add_argument("--address", default=None, metavar="ADDR",
                          help="with --backend ray: the cluster (HOST:PORT of 'ray start --head', or auto for the "
                               "one on this machine; default: a Ray instance started for this run)")
    parallel.add_argument("--workers", type=count_arg, default=None, metavar="N",
                          help="jobs at a time: missions, or a sweep's trainings (default: every core, or every CPU "
                               "of the Ray cluster)")
    flown = _Parser(add_help=False)
    flown.add_argument("--noise", type=noise_arg, default=None, metavar="SIGMA",
                       help="position measurement std in metres (attitude and gyro scale with it; default 0.005)")
    flown.add_argument("--attack", default=None, metavar="NAME",
                       help="attack during every MC window: none, hijack, freeze, spoof (default: none); under "
                            "attack the safety criterion is E(1), not rho_m (docs/sr.md, Safety vocabulary)")

    p = sub.add_parser("design", parents=[common], help="model, gains K and L, safe set P, SR timing and bounds",
                       description="Print the linear model, the LQR gain K, the observer gain L, the safe set P, "
                                   "the input bounds, the SR timing, and the bounds that follow: the best mission "
                                   "time any safe governor could reach, what T_MC is certified for (the state "
                                   "stays in E(1) against an attacker of a stated authority; the longest T_MC "
                                   "against full actuator authority) and the observer time T_est.")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="also write this design as a design file (unvalidated), for `sr-mav identify --design FILE` "
                        "to validate on an autopilot (never overwritten)")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    p.set_defaults(func=_cmd_design)

    p = sub.add_parser("mission", parents=[common, governed, seeded, flown, ruled],
                       help="fly the mission in one process (no sockets)",
                       description="Fly (1,1,1) -> (5,5,5) through the SR cycle in one process and print the "
                                   "mission summary. The same seed gives the same result.")
    p.set_defaults(func=_cmd_mission)

    from sr_mav.mavlink.endpoint import DEFAULT_COMPANION_URL, DEFAULT_GCS_URL

    p = sub.add_parser("sim", parents=[common, seeded, flown, faulted, ruled],
                       help="the simulated flight controller alone (MAVLink on UDP)",
                       description="Run the simulated flight controller: plant, sensors, observer, LQR and the SR "
                                   "software image, speaking MAVLink 2 like an ArduCopter in GUIDED. It sends to "
                                   "the GCS and the companion endpoints and answers whoever talks to it. "
                                   "Stop with Ctrl-C.")
    p.add_argument("--gcs", default=DEFAULT_GCS_URL, metavar="URL", type=url_arg,
                   help=f"ground-station link, a pymavlink URL or 'none' (default {DEFAULT_GCS_URL})")
    p.add_argument("--companion", default=DEFAULT_COMPANION_URL, metavar="URL", type=url_arg,
                   help=f"companion link, a pymavlink URL or 'none' (default {DEFAULT_COMPANION_URL})")
    p.add_argument("--companion-fd", type=int, default=None, metavar="FD", help=argparse.SUPPRESS)  # set by `fly`
    p.add_argument("--flight-id", type=flight_id_arg, default=None, help=argparse.SUPPRESS)  # set by `fly`
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime (wall clock, --speedup) or lockstep (a tick advances only once the companion "
                        "has answered the previous one; default realtime)")
    p.add_argument("--speedup", type=positive_arg, default=1.0, metavar="N", help="real time N times faster")
    p.add_argument("--duration", type=positive_arg, default=None, metavar="S", help="stop after S simulated seconds")
    p.add_argument("--lockstep-timeout", type=positive_arg, default=1.0, metavar="S",
                   help="lockstep: after S wall seconds without the companion, run on in real time (default 1)")
    p.add_argument("--no-sr", action="store_true",
                   help="behave like a stock autopilot: answer UNSUPPORTED to the SR checkpoint/rollback commands")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="record the flight to this MCAP file (never overwritten)")
    p.add_argument("--log-feed", type=int, default=None, metavar="FD", help=argparse.SUPPRESS)  # set by `fly`
    p.add_argument("--summary-out", default=None, metavar="PATH", help="write the FC's summary JSON here on exit")
    p.add_argument("--progress-out", default=None, metavar="PATH", help=argparse.SUPPRESS)  # set by `fly`
    p.add_argument("--verbose", action="store_true", help="log every SR event")
    _add_key_options(p)
    p.set_defaults(func=_cmd_sim)

    autopilot = _Parser(add_help=False)  # what companion and identify both take
    add_autopilot_options(autopilot)

    p = sub.add_parser("companion", parents=[common, governed, faulted, autopilot, ruled],
                       help="the companion computer alone (SR supervisor)",
                       description="Connect to an autopilot (sr-mav sim, ArduCopter, PX4), wait until it is ready, "
                                   "set GUIDED (or PX4 OFFBOARD), arm, take off, fly to the mission start and fly "
                                   "the SR mission with a governor, every wait on the autopilot's clock. A stock "
                                   "autopilot gets governor-only SR (no checkpoints). Mission coordinates are "
                                   "relative to the autopilot's local origin (--origin shifts them). "
                                   "See docs/autopilots.md.")
    p.add_argument("--design", default=None, metavar="FILE",
                   help="an SR design file from `sr-mav identify`: its P (and SR levels) fit the autopilot's own "
                        "closed loop; flown only with a governor its validation flights cover (default: the "
                        "reference LQR design)")
    p.add_argument("--allow-unvalidated", action="store_true",
                   help="fly a --design whose validation flights do not cover --governor (or that has none): "
                        "for experiments on the design itself")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                   help="the autopilot's clock; with lockstep the companion polls instead of sleeping between "
                        "ticks (faster, uses a core)")
    p.add_argument("--summary-out", default=None, metavar="PATH", help="write the summary JSON here")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="record the companion's view (its link's frames both ways, the SR commands it sends) to "
                        "this MCAP file (never overwritten); `sr-mav fly` records the FC's log instead")
    p.add_argument("--log-feed", type=int, default=None, metavar="FD", help=argparse.SUPPRESS)  # set by `fly`
    p.add_argument("--connect-fd", type=int, default=None, metavar="FD", help=argparse.SUPPRESS)  # set by `fly`
    p.add_argument("--flight-id", type=flight_id_arg, default=None, help=argparse.SUPPRESS)  # set by `fly`
    p.add_argument("--progress-out", default=None, metavar="PATH", help=argparse.SUPPRESS)  # set by `fly`
    _add_key_options(p)

    p.set_defaults(func=_cmd_companion)

    p = sub.add_parser("identify", parents=[common, autopilot],
                       help="fit an autopilot's closed loop from step responses; write an SR design file",
                       description="Take over the autopilot as `sr-mav companion` does, fly north, east, down and "
                                   "yaw steps around a hover point on its clock, fit a linear model of the tracking "
                                   "error (least squares with instrumental variables), derive P (the invariant-"
                                   "ellipsoid SDP in the safety box) and SR levels above the hover noise, validate "
                                   "them by flying the mission with baseline and analytic (narrowing the levels "
                                   "until every MC window stays within rho_m and every cycle within E(1), on the "
                                   "simulator's truth where the autopilot sends it), and write a design file for "
                                   "`sr-mav companion --design FILE`. See docs/identify.md.")
    p.add_argument("--out", required=True, metavar="FILE", help="the design file to write (never overwritten)")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    p.add_argument("--at", type=point_arg, default=None, metavar="X,Y,Z",
                   help="the hover point the steps are flown around, mission coordinates (default: the mission's "
                        "midpoint, (3,3,3))")
    p.add_argument("--step", type=positive_arg, default=1.0, metavar="M", help="position step amplitude (default 1 m)")
    p.add_argument("--hold", type=positive_arg, default=10.0, metavar="S",
                   help="how long each step is held, autopilot seconds (default 10; 17 holds)")
    p.add_argument("--validation-cycles", type=count_arg, default=ValidationConfig.cycles, metavar="N",
                   help="after the fit, fly the mission with the derived design until baseline and analytic have "
                        "each flown N SR cycles, and narrow rho_m and the step margin until every MC window stays "
                        f"within rho_m and every cycle within E(1) (default {ValidationConfig.cycles}; "
                        "docs/identify.md, Validation)")
    p.add_argument("--no-validate", action="store_true",
                   help="write the design without validation flights (sr-mav companion then flies it only with "
                        "--allow-unvalidated)")
    p.add_argument("--design", default=None, metavar="FILE",
                   help="validate this design file instead of identifying one: no step flight, the validation "
                        "flights with its P and levels (widened or refused as they need), written to --out "
                        "(`sr-mav design --out FILE` writes the reference design)")
    _add_key_options(p)
    p.set_defaults(func=_cmd_identify)

    p = sub.add_parser("keygen", help="write a new MAVLink 2 signing key file (mode 0600)",
                       description="Write a new signing key file: one line, 64 random hex digits, mode 0600; never "
                                   "printed, never overwritten. sr-mav sim/companion/fly take it with --key PATH; "
                                   "MAVProxy takes the same line with 'signing key LINE' (module signing).")
    p.add_argument("path", help="the key file to create")
    p.set_defaults(func=_cmd_keygen)

    p = sub.add_parser("ardupilot-applet", parents=[common],
                       help="write the onboard SR applet for ArduCopter (Lua) and the parameters that run it",
                       description="Write DIR/scripts/sr_fc.lua, the ArduPilot Lua applet that gives a stock "
                                   "ArduCopter the flight-controller half of SR (checkpoint, rollback, the "
                                   "protected timer, the companion failsafe), and DIR/sr_fc.parm (scripting on, "
                                   "its heap, the SR timing of --config). SITL: cd DIR && EXTRA_DEFAULTS=sr_fc.parm "
                                   "run-arducopter PORT -w. A real board: the script in APM/scripts/ on its SD card, "
                                   "the parameters from a ground station (docs/autopilots.md).")
    p.add_argument("directory", metavar="DIR", help="where to write scripts/sr_fc.lua and sr_fc.parm")
    p.add_argument("--attack", default="none", choices=("none", "hijack", "freeze", "spoof"),
                   help="for experiments only: the attack the applet injects during every MC window "
                        "(SRFC_ATTACK; default none)")
    p.add_argument("--hijack-pwm", type=positive_arg, default=None, metavar="US",
                   help="hijack authority: microseconds added to motor 1's output (SRFC_ATK_PWM; "
                        "default 50)")
    p.add_argument("--spoof-m", type=positive_arg, default=None, metavar="M",
                   help="spoof offset across the step, metres (SRFC_SPOOF_M; default 5)")
    p.add_argument("--attack-length", type=positive_arg, default=None, metavar="S",
                   help="how long each attack lasts, seconds (SRFC_ATK_LEN; default: exactly the MC window; "
                        "longer outlives the rollback: the same attack without SR)")
    p.set_defaults(func=cmd_ardupilot_applet)

    add_train_parser(sub, [common, seeded, flown, ruled, parallel])

    p = sub.add_parser("eval", parents=[common, flown, ruled, parallel], help="Monte-Carlo comparison of governors",
                       description="Fly every governor on the same seeds (in parallel on all cores) and compare "
                                   "mission time, cycles, B points and safety: MC windows above rho_m, missions "
                                   "above rho_m, missions that left E(1) (under --attack the criterion is E(1)); "
                                   "--plots writes the paper's figures.")
    p.add_argument("--governors", default="conservative,baseline,analytic,rl,early-exit,rl-early-exit",
                   metavar="LIST",
                   help="comma-separated governors, each NAME or NAME@RULE (paper, governed): the rule they fly "
                        "under; without one early-exit and rl-early-exit fly under governed, the others under "
                        "the configuration's rule (default conservative,baseline,analytic,rl,early-exit,"
                        "rl-early-exit: both rules side by side)")
    p.add_argument("--seeds", default="0-19", metavar="A-B", help="seed range, inclusive (default 0-19)")
    p.add_argument("--policy", default=None, metavar="NPZ", help="policy for the rl governor (default: shipped)")
    p.add_argument("--early-exit-policy", default=None, metavar="NPZ",
                   help="policy for the rl-early-exit governor (default: shipped)")
    p.add_argument("--policies", nargs="+", default=None, metavar="NPZ",
                   help="several rl policies (one per training seed, e.g. runs/X/run-*/best_policy.npz): each "
                        "flies every seed, and the table adds the mean over them with a 95 %% bootstrap interval, "
                        "paired against baseline (docs/rl.md)")
    p.add_argument("--early-exit-policies", nargs="+", default=None, metavar="NPZ",
                   help="the same for rl-early-exit")
    p.add_argument("--plots", default=None, metavar="DIR", help="write the paper's figures (PNG) here")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("campaign", parents=[parallel], help="a grid of missions, streamed to a results file, resumable",
                       description="Fly every mission of a campaign spec (TOML: governors x attacks x noise x [sr] "
                                   "timings x seeds, docs/campaign.md) on all cores or on Ray, append each result "
                                   "to DIR/results.jsonl as it finishes, and report per cell: mission time, the "
                                   "missions that violated the cell's criterion (without attack: a window above "
                                   "rho_m; under attack: left E(1)) with a 95 % Clopper-Pearson interval, MC "
                                   "windows above rho_m, B points and what an attack costs, with figures. The "
                                   "same spec gives the same results on either backend and any number of "
                                   "workers; --resume finishes a killed campaign without flying a mission twice.")
    p.add_argument("spec", help="the campaign spec (TOML)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="results folder (default campaigns/<spec file name>); results.jsonl there is never "
                        "overwritten")
    p.add_argument("--resume", action="store_true", help="finish the campaign whose results.jsonl is in --out")
    p.add_argument("--no-plots", action="store_true",
                   help="skip the figures (DIR/mission_times.png, max_pnorm_mc.png, violation_rate_t_mc.png)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.set_defaults(func=_cmd_campaign)

    p = sub.add_parser("report", parents=[common], help="summary, SR audit and figures from a flight log",
                       description="Recompute the mission summary (the keys of sr-mav fly) from an MCAP flight log "
                                   "alone, and audit every SR cycle: SC, MC and RB durations, T_est and the SC "
                                   "condition at each setpoint update, B points and MC maxima against rho_m (under "
                                   "attack: the state against E(1)), protected-timer firings and protocol "
                                   "violations. Works on a truncated log and says so.")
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
        "replay", help="stream a flight log's telemetry over UDP to a ground station, or a governor what-if",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Send a recorded flight's telemetry to a ground station, paced by the flight's clock: the FC's\n"
                    "GCS stream byte for byte if the log has one; in a companion's log the autopilot's frames it\n"
                    "received; otherwise every tick's telemetry rebuilt from the log's state rows at the GCS link's\n"
                    "rates. One line on stderr names the mode. --link NAME sends that link's recorded frames instead.\n"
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
    p.add_argument("--link", default=None, metavar="NAME",
                   help="send the frames recorded on link NAME byte for byte (gcs, companion; fc in a companion's log)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--governor", default=None, metavar="NAME",
                   help=f"what-if instead of replay: {', '.join(GOVERNORS)}")
    p.add_argument("--policy", default=None, metavar="NPZ", help="with --governor rl: the policy (default: shipped)")
    p.add_argument("--tol", type=float, default=1e-6, metavar="M",
                   help="what-if: setpoints farther apart than M metres differ (default 1e-6)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("fly", parents=[common, governed, seeded, flown, faulted, ruled],
                       help="the main job: FC and companion as two processes over UDP",
                       description="Start the flight controller and the companion as two processes on localhost "
                                   "UDP (free ports), fly the mission, print the summary and exit cleanly.")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="lockstep",
                   help="lockstep (deterministic, as fast as the link allows; default) or realtime")
    p.add_argument("--speedup", type=positive_arg, default=1.0, metavar="N", help="realtime: N times faster")
    p.add_argument("--gcs", default=None, metavar="URL", type=url_arg,
                   help="also stream to a ground station, e.g. udpout:127.0.0.1:14550 (default: none); the "
                        "companion hears only its FC's own socket, whatever the station sends to its port")
    p.add_argument("--port", type=port_arg, default=None,
                   help="UDP port of the companion link (default: a free one); a port in use is an error")
    p.add_argument("--timeout", type=positive_arg, default=None, metavar="S",
                   help="give up when the FC's simulated time, or the autopilot time the companion has heard, has "
                        "not advanced for S wall seconds, from the launch to the end of the shutdown (default 60): "
                        "a loaded machine is slow, not failed")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="MCAP log of the flight (default logs/<timestamp>-<governor>-<seed>.mcap; never overwritten; "
                        "'none' records nothing, for benchmarks)")
    p.add_argument("--verbose", action="store_true", help="show both processes' logs")
    keyed = p.add_mutually_exclusive_group()
    keyed.add_argument("--key", default=None, metavar="PATH",
                       help="sign both links with this key file instead of a fresh per-flight key (e.g. to command "
                            "the flight from a --gcs that has the key)")
    keyed.add_argument("--insecure", action="store_true",
                       help="fly with unsigned links (default: both links signed with a fresh per-flight key)")
    p.set_defaults(func=_cmd_fly)
    return parser

