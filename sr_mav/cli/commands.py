"""What each ``sr-mav`` sub-command does with its parsed arguments: one ``_cmd_*`` function per command.

Each imports the subsystems it needs inside its body, so ``sr-mav design`` does not pay for matplotlib or
pymavlink, and returns the process's exit code. The arguments are built in :mod:`sr_mav.cli.parser`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sr_mav.cli.autopilot_args import companion_options
from sr_mav.cli.summary_table import fly_next_steps, fly_start_line, format_companion_summary, format_summary
from sr_mav.errors import UsageError


def _load(args: argparse.Namespace):
    from sr_mav.config import load_config

    config = load_config(args.config)
    if getattr(args, "noise", None) is not None:
        config = config.replace(noise={"sigma": args.noise})
    if getattr(args, "sc_exit", None) is not None:
        config = config.replace(sr={"sc_exit": args.sc_exit})
    return config


def _cmd_design(args: argparse.Namespace) -> int:
    from sr_mav.control.design import build_design
    from sr_mav.control.design_report import design_report, format_design, to_jsonable

    design = build_design(_load(args))
    report = design_report(design)
    if args.out is not None:
        from sr_mav.control.design_file import reference_document, write_design

        source = {"config": args.config or "the embedded defaults"}
        path = write_design(args.out, reference_document(design, source), force=args.force)
        print(f"wrote {path}: this configuration's design, unvalidated; validate it on an autopilot with: "
              f"sr-mav identify --design {path} --out VALIDATED.json", file=sys.stderr)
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


def _signing_key(args: argparse.Namespace) -> bytes | None:
    """The signing secret of ``--key PATH`` or of the pipe ``sr-mav fly`` hands over (``--key-fd``), or None."""
    from sr_mav.mavlink.signing import load_key_fd, load_key_file

    if args.key is not None and args.key_fd is not None:
        raise UsageError("--key and --key-fd both give the key; use one")
    if args.key is not None:
        return load_key_file(args.key)
    return load_key_fd(args.key_fd) if args.key_fd is not None else None


def _cmd_keygen(args: argparse.Namespace) -> int:
    from sr_mav.mavlink.signing import write_key_file

    path = write_key_file(args.path)
    print(f"wrote a new signing key to {path} (mode 0600); use it with --key {path}, and in MAVProxy with "
          f"'module load signing' then 'signing key' followed by the file's one line")
    return 0


def _link_seed(args: argparse.Namespace) -> int:
    """``--link-seed``, else the flight's ``--seed`` (the companion has none: 0)."""
    return args.link_seed if args.link_seed is not None else getattr(args, "seed", 0)


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim.fc_process import run_fc
    from sr_mav.sr.attacks import ATTACKS

    if args.attack not in (None, "none", *ATTACKS):
        raise UsageError(f"unknown attack {args.attack!r} (choose from: none, {', '.join(ATTACKS)})")
    key = _signing_key(args)
    return run_fc(_load(args), args.seed, args.attack, _url(args.gcs), _url(args.companion), args.clock,
                  args.speedup, args.summary_out, args.duration, args.lockstep_timeout, args.verbose,
                  not args.no_sr, args.log, args.log_feed, key, args.link_loss, args.link_delay,
                  args.progress_out, link_seed=_link_seed(args), companion_fd=args.companion_fd,
                  flight_id=args.flight_id)


def _cmd_companion(args: argparse.Namespace) -> int:
    from companion.process import run_companion
    from sr_mav.sr.governors import make_governor

    governor = make_governor(args.governor, args.policy)  # fails before connecting
    options = companion_options(
        args, _signing_key(args), clock=args.clock, design_path=args.design, allow_unvalidated=args.allow_unvalidated,
        log_feed_fd=args.log_feed, log_path=args.log,
        link_loss=args.link_loss, link_delay=args.link_delay, link_seed=_link_seed(args), connect_fd=args.connect_fd,
        flight_id=args.flight_id, progress_out=args.progress_out)
    return run_companion(_load(args), governor, options, args.summary_out, args.json,
                         show=lambda summary: print(format_companion_summary(summary, args.log)))


def _cmd_identify(args: argparse.Namespace) -> int:
    from companion.identify import run_identify
    from sr_mav.control.identify import IdentifyConfig
    from sr_mav.control.validation import ValidationConfig

    ident = IdentifyConfig(step_m=args.step, hold_s=args.hold, hover_s=args.hold)
    validation = None if args.no_validate else ValidationConfig(cycles=args.validation_cycles)
    options = companion_options(args, _signing_key(args))
    return run_identify(_load(args), options, args.out, args.force, args.at, ident, args.json, validation,
                        args.design)


REALTIME_BEHIND = 0.95
"""``fly --clock realtime`` warns when its SR loop achieved less than this share of ``--speedup``."""


def realtime_warnings(result: dict, speedup: float) -> list[str]:
    """What a real-time flight could not keep: its speed-up, or the SR schedule (a checkpoint refused as
    decided too long ago: a cycle lost); empty when it kept both. Rollbacks the FC's protected timer took are
    no slip on their own (the summary counts them): the timer ends the window in the tick the late command
    would have, T_MC after the checkpoint, so the flight is the same; a busy machine makes a few even at 1x."""
    out = []
    factor = (result.get("timing") or {}).get("flight_loop_realtime_factor")
    late = result["fc"]["tick_lateness_ms"]
    if factor and factor < REALTIME_BEHIND * speedup:
        out.append(f"real time asked {speedup:g}x and achieved {factor:.1f}x: the schedule fell behind (FC tick "
                   f"lateness p99 {late['p99']:.1f} ms)")
    refused, protected = result["fc"]["counters"]["late_checkpoints"], result.get("protected_timer_rollbacks", 0)
    if refused:
        out.append(f"the SR schedule slipped at {speedup:g}x: {refused} checkpoint(s) refused as decided too long "
                   f"ago, {protected} rollback(s) left to the FC's protected timer; FC tick lateness p99 "
                   f"{late['p99']:.1f} ms. The flight is not what real time gives (a slow or lossy link does "
                   "this too)")
    if out:
        out.append(("a lower --speedup keeps real time; " if speedup > 1 else "the machine is too busy for real "
                    "time; ") + "--clock lockstep gives the exact flight as fast as the machine can")
    return out


def _cmd_fly(args: argparse.Namespace) -> int:
    from sr_mav.cli.launch import FlyOptions, fly, yield_to_children

    config = _load(args)
    if args.key is not None:
        from sr_mav.mavlink.signing_keys import load_key_file

        load_key_file(args.key)  # the children's checks, before anything starts
    options = FlyOptions(governor=args.governor, policy=args.policy, seed=args.seed, clock=args.clock,
                         speedup=args.speedup, attack=args.attack, noise=args.noise, config_path=args.config,
                         sc_exit=args.sc_exit,
                         gcs_url=args.gcs, companion_port=args.port, timeout_s=args.timeout, verbose=args.verbose,
                         log_path=args.log, signed=not args.insecure,
                         key_path=str(Path(args.key).resolve()) if args.key else None,
                         link_loss=args.link_loss, link_delay=args.link_delay, link_seed=_link_seed(args))
    figures: dict = {}

    def while_the_children_start() -> None:
        """The launcher's own checks and figures, in the children's start-up time (numpy and the design are
        imported here, not before the FC is spawned); a failing check stops the children, one line."""
        yield_to_children()
        from sr_mav.control.design import build_design, min_mission_time_s
        from sr_mav.sr.attacks import ATTACKS
        from sr_mav.sr.governors import make_governor
        from sr_mav.sr.sc_exit import check_governor_rule

        check_governor_rule(make_governor(args.governor, args.policy), config.sr)
        if args.attack not in (None, "none", *ATTACKS):
            raise UsageError(f"unknown attack {args.attack!r} (choose from: none, {', '.join(ATTACKS)})")
        figures["min_mission_time_s"] = min_mission_time_s(build_design(config))
        if not args.json:
            print(fly_start_line(args.governor, args.seed, args.clock, args.speedup, config.mission), flush=True)

    summary, extra = fly(options, config.mission.max_time_s, on_started=while_the_children_start)
    result = summary.to_dict()
    result.update(figures)
    result.update(extra)
    if args.clock == "realtime":
        for line in realtime_warnings(result, args.speedup):
            print(f"sr-mav: warning: {line}", file=sys.stderr)
    _print_summary(result, args.json)
    if not args.json:
        print(f"\n{fly_next_steps(result)}")
    return 0 if summary.reached_goal else 1


def _backend(args: argparse.Namespace):
    from sr_mav.backends import Backend

    return Backend(args.backend, args.workers, args.address)


MAX_POLICIES = 100
"""``eval --policies``: training seeds one evaluation may fly (each flies every mission seed)."""


def _cmd_eval(args: argparse.Namespace) -> int:
    from sr_mav.rl.evaluate import evaluate, format_eval, parse_seeds

    seeds = parse_seeds(args.seeds)
    governors = [g.strip() for g in args.governors.split(",") if g.strip()]
    policies = {name: paths for name, paths in (("rl", args.policies), ("rl-early-exit", args.early_exit_policies))
                if paths}
    for name, paths in policies.items():
        if len(paths) > MAX_POLICIES:
            raise UsageError(f"{len(paths)} policies for {name}: at most {MAX_POLICIES}")
    result = evaluate(governors, seeds, _load(args), args.attack, args.policy, _backend(args), progress=not args.json,
                      early_exit_policy=args.early_exit_policy, policies=policies)
    if args.plots:
        from sr_mav.logs.plot_eval import EVAL_FIGURE, plot_eval_times
        from sr_mav.logs.plots import paper_figures

        result["plots"] = paper_figures(args.plots, governors, seeds[0], _load(args), args.policy, args.attack)
        result["plots"].append(plot_eval_times(result, Path(args.plots) / EVAL_FIGURE))
    if args.json:
        print(json.dumps(result))
    else:
        print(format_eval(result))
        if args.plots:
            print("figures: " + ", ".join(result["plots"]))
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from sr_mav.campaign.spec import CampaignSpec

    spec = CampaignSpec.load(args.spec)  # a bad spec is refused before scipy and the runner are imported

    from sr_mav.campaign.report import cell_rows, format_rows
    from sr_mav.campaign.run import RESULTS, run_campaign

    out = Path(args.out) if args.out else Path("campaigns") / Path(args.spec).stem
    results = run_campaign(spec, out, _backend(args), args.resume, progress=not args.json)
    report = {"spec": str(args.spec), "results": str(out / RESULTS), "missions": len(results),
              "cells": cell_rows(spec, results)}
    if not args.no_plots:
        from sr_mav.campaign.plots import plot_campaign

        report["plots"] = plot_campaign(spec, results, report["cells"], out)
    (out / "report.json").write_text(json.dumps(report, indent=1), encoding="utf-8")  # derived: rewritten
    if args.json:
        print(json.dumps(report))
    else:
        print(format_rows(report["cells"]))
        print(f"{len(results)} missions: {report['results']}; per cell: {out / 'report.json'}")
        if report.get("plots"):
            print("figures: " + ", ".join(report["plots"]))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from sr_mav.logs.companion_report import log_role
    from sr_mav.logs.report import report_from_log
    from sr_mav.logs.report_output import FigureWorker, check_out_dir, format_audit, write_audit_csv

    if log_role(args.log) == "companion":  # the companion's own log: no FC records, no ground truth
        return _report_companion(args)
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
        _write_report_files(args, files, result, lambda out: painter.draw(out, summary, traces, log),
                            lambda path: write_audit_csv(path, audit, args.force))
    _print_report(args, summary, result, format_audit(audit), files is not None)
    return 0


def _report_companion(args: argparse.Namespace) -> int:
    """``sr-mav report`` on a companion log: the governor-only audit on its estimate."""
    from sr_mav.logs.companion_audit import AUDIT_COLUMNS
    from sr_mav.logs.companion_report import companion_report
    from sr_mav.logs.companion_report_output import OUTPUT_NAMES, format_companion_audit, write_companion_figures
    from sr_mav.logs.report_output import check_out_dir, write_audit_csv

    files = check_out_dir(args.out, args.force, OUTPUT_NAMES) if args.out else None  # refuse before reading
    summary, audit, state = companion_report(args.log)
    result = {**summary, "audit": audit}
    if files is not None:
        _write_report_files(args, files, result, lambda out: write_companion_figures(out, summary, audit, state),
                            lambda path: write_audit_csv(path, audit, args.force, AUDIT_COLUMNS))
    _print_report(args, summary, result, format_companion_audit(audit), files is not None)
    return 0


def _write_report_files(args: argparse.Namespace, files: list, result: dict, figures, write_csv) -> None:
    """``--out``: the figures, ``audit.csv`` (``files[-2]``) and ``summary.json`` (``files[-1]``), each
    never over an existing file without ``--force``."""
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        drawn = figures(out)
        write_csv(files[-2])
        result["files"] = [*drawn, str(files[-2]), str(files[-1])]
        with open(files[-1], "w" if args.force else "x", encoding="utf-8") as fh:
            json.dump(result, fh, indent=1)
    except FileExistsError as exc:  # appeared since the check
        raise UsageError(f"{exc.filename} exists; sr-mav report never overwrites (use --force)") from None
    except OSError as exc:
        raise UsageError(f"cannot write to {out}: {exc.strerror or exc}") from None


def _print_report(args: argparse.Namespace, summary: dict, result: dict, audit_text: str, wrote: bool) -> None:
    if args.json:
        print(json.dumps(result))
        return
    from sr_mav.logs.report_output import format_summary as format_log_summary

    print(f"{format_log_summary(summary)}\n\n{audit_text}")
    if summary["truncated"]:
        print("note: the log is truncated; the summary and the audit cover what was recorded before the cut")
    if wrote:
        print("wrote: " + ", ".join(result["files"]))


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
