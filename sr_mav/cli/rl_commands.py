"""``sr-mav train``: its options and the command (one training, or a sweep of them).

Its own module because the training knobs (algorithm, envs, threads, SB3's frequencies) are many; the
other commands are :mod:`sr_mav.cli.parser`'s and :mod:`sr_mav.cli.commands`'.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sr_mav.cli.arg_types import count_arg
from sr_mav.cli.commands import _backend, _load
from sr_mav.errors import UsageError


def add_train_parser(sub, parents: list[argparse.ArgumentParser]) -> None:
    """The ``train`` sub-command on ``sub`` (the parser's sub-parsers), with the shared option groups."""
    p = sub.add_parser("train", parents=parents,
                       help="train the SAC governor (stable-baselines3)",
                       description="Train Soft Actor-Critic on SRMav-v0 (one decision per SR cycle) with 2 x 256 "
                                   "networks, as the paper (or TD3, TQC, PPO: --algo). Logs (CSV, TensorBoard if "
                                   "installed), evaluations, checkpoints with replay buffer, policy.npz and "
                                   "report.json go to --out. "
                                   "--sc-exit governed trains the rl-early-exit policy; --attack may be a comma "
                                   "list (none,hijack,...), one drawn per episode. --sweep SPEC.toml trains several "
                                   "runs (seeds x hyperparameters, docs/campaign.md) on --backend and picks the best "
                                   "policy on missions it never trained on.")
    p.add_argument("--decisions", type=int, default=20_000, help="training decisions (SR cycles; default 20000)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default runs/ALGO; with --sweep runs/<spec file name>; with --seeds "
                        "runs/ALGO-seeds-A-B)")
    p.add_argument("--sweep", default=None, metavar="SPEC",
                   help="a sweep spec (TOML): every run's folder under --out, sweep.json, best_policy.npz")
    p.add_argument("--seeds", default=None, metavar="A-B",
                   help="train one run per seed (a sweep with no grid, on --backend), each in OUT/run-NN; "
                        "then sr-mav eval --policies OUT/run-*/best_policy.npz gives the mean over them with its "
                        "interval (docs/rl.md)")
    p.add_argument("--noise-levels", default=None, metavar="LIST",
                   help="train under several position noise levels, one drawn per episode (e.g. 0.005,0.01; "
                        "overrides --noise)")
    p.add_argument("--eval-every", type=int, default=2_000, metavar="N", help="evaluate every N decisions")
    p.add_argument("--time-weight", type=float, default=0.0, metavar="W",
                   help="extra reward -W * cycle seconds (0 = the paper's reward)")
    p.add_argument("--algo", choices=("sac", "td3", "tqc", "ppo"), default="sac",
                   help="the algorithm (default sac, the paper's; tqc needs sb3-contrib: pip install 'sr-mav[train]')")
    p.add_argument("--n-envs", type=count_arg, default=1, metavar="N",
                   help="envs stepped in parallel, each in a process of its own above 1 (default 1)")
    p.add_argument("--threads", type=count_arg, default=1, metavar="N",
                   help="torch's threads (default 1: as fast for 2 x 256 networks, and a loaded machine cannot "
                        "stall it)")
    p.add_argument("--train-freq", type=count_arg, default=1, metavar="N",
                   help="sac/td3/tqc: a gradient phase every N env steps (default 1)")
    p.add_argument("--gradient-steps", type=int, default=1, metavar="N",
                   help="sac/td3/tqc: gradient steps per phase, -1 for as many as env steps collected (default 1)")
    p.add_argument("--resume", default=None, metavar="ZIP", help="continue from a checkpoint or model.zip")
    p.add_argument("--export", default=None, metavar="NPZ", help="copy the best (else final) policy here")
    p.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    import shutil

    from sr_mav.rl.train import TrainOptions, train

    options = TrainOptions(decisions=args.decisions, seed=args.seed, out_dir=args.out or f"runs/{args.algo}",
                           noise=args.noise_levels or args.noise, attack=args.attack, resume=args.resume,
                           eval_every=args.eval_every, time_weight=args.time_weight, progress=not args.json,
                           algo=args.algo,
                           n_envs=args.n_envs, threads=args.threads, train_freq=args.train_freq,
                           gradient_steps=args.gradient_steps)
    if args.sweep or args.seeds:
        return _train_sweep(args, options)
    if args.backend != "local" or args.workers or args.address:
        raise UsageError("--backend, --address and --workers go with --sweep or --seeds (one training runs here)")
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


def _train_sweep(args: argparse.Namespace, options) -> int:
    import shutil

    from sr_mav.rl.sweep import SweepSpec, format_sweep, run_sweep

    if args.resume:
        raise UsageError("--resume continues one training; a sweep starts its runs afresh")
    if args.sweep and args.seeds:
        raise UsageError("--seeds trains one run per seed; a sweep spec has its own [sweep] seeds")
    if args.seeds:  # one run per training seed: a sweep with no grid
        spec = SweepSpec.from_dict({"sweep": {"seeds": args.seeds}}, options, _load(args), "--seeds")
        out = Path(args.out or f"runs/{args.algo}-seeds-{args.seeds}")
    else:
        spec = SweepSpec.load(args.sweep, options, _load(args))
        out = Path(args.out) if args.out else Path("runs") / Path(args.sweep).stem
    report = run_sweep(spec, out, _backend(args), progress=not args.json)
    if args.export and report["best_policy"]:
        shutil.copyfile(report["best_policy"], args.export)
        report["exported"] = args.export
    if args.json:
        print(json.dumps(report))
    else:
        print(format_sweep(report))
        if args.seeds:
            print(f"over the training seeds: sr-mav eval --governors baseline,analytic,rl --policies "
                  f"{out}/run-*/best_policy.npz")
    return 0
