"""``sr-mav train --sweep``: several SAC trainings (seeds x hyperparameters) on a backend, and the best
policy picked by one documented evaluation.

A sweep spec is TOML::

    [sweep]
    seeds = [0, 1]                # training seeds: A-B, N or a list
    select_seeds = "100-119"      # the missions that pick the best policy (never the training's own)

    [grid]                        # any training option, one list each: every combination x seeds is a run
    learning_rate = [3e-4, 1e-3]

    [options]                     # fixed training options of every run (they override the command line's)
    decisions = 2000

    [config.sr]                   # configuration overrides of every run (optional), as in --config

**Selection.** Each run's policy (its best evaluation's, else its final one) flies every select seed,
deterministic, with the run's own configuration. A run *qualifies* when it reached the goal on all of them
with no window above rho_m and no E(1) exit; the best is the qualifying run with the lowest mean mission
time (a tie goes to the earlier run). No qualifying run: no best, and the report says so.

Each run trains in a folder of its own on the worker (today's logs, checkpoints, evaluations, policies)
and sends it back packed (tar.gz) with its result, so a cluster needs no shared disk.
"""

from __future__ import annotations

import io
import itertools
import json
import math
import shutil
import tarfile
import tempfile
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from sr_mav.backends import Backend
from sr_mav.config import SRMavConfig, load_spec, show
from sr_mav.errors import ConfigError, UsageError
from sr_mav.rl.evaluate import aggregate, evaluate, seed_list
from sr_mav.rl.train import TrainOptions, train

NOT_SWEPT = ("out_dir", "resume", "progress", "seed")
"""Training options a spec does not set: the folder, resuming and the bar are the sweep's; seeds are [sweep]'s."""
MAX_RUNS = 1_000
"""Training runs (grid combinations x seeds) a sweep may have, counted before any is built."""
SWEEP_FILE = "sweep.json"


@dataclass(frozen=True)
class SweepRun:
    id: str  # "run-03": the folder under --out
    seed: int
    overrides: tuple[tuple[str, object], ...] = ()


@dataclass
class SweepSpec:
    runs: list[SweepRun]
    select_seeds: list[int]
    options: TrainOptions  # every run's options before its overrides and seed
    config: SRMavConfig

    @classmethod
    def load(cls, path: str | Path, base: TrainOptions, config: SRMavConfig) -> SweepSpec:
        """Read and check a spec (each mistake one :class:`UsageError` line); ``base`` and ``config`` are the
        command line's, which the spec's [options] and [config.*] override."""
        return cls.from_dict(load_spec(path, "sweep spec"), base, config, str(path))

    @classmethod
    def from_dict(cls, doc: dict, base: TrainOptions, config: SRMavConfig, where: str = "sweep") -> SweepSpec:
        unknown = set(doc) - {"sweep", "grid", "options", "config"}
        if unknown:
            raise UsageError(f"{where}: unknown table(s) {sorted(unknown)} "
                             "(use [sweep], [grid], [options], [config.*])")
        for table in ("sweep", "grid", "options", "config"):
            if not isinstance(doc.get(table, {}), dict):
                raise UsageError(f"{where}: {table} must be a table, got {show(doc[table])}")
        sweep = dict(doc.get("sweep", {}))
        if set(sweep) - {"seeds", "select_seeds"}:
            raise UsageError(f"{where}: unknown [sweep] key(s) {sorted(set(sweep) - {'seeds', 'select_seeds'})}")
        try:
            config = config.replace(**doc.get("config", {}))
        except ConfigError as exc:
            raise UsageError(f"{where}: [config]: {exc}") from None
        settable = [f.name for f in fields(TrainOptions) if f.name not in NOT_SWEPT]
        options, grid = dict(doc.get("options", {})), dict(doc.get("grid", {}))
        for table, keys in (("options", options), ("grid", grid)):
            if set(keys) - set(settable):
                raise UsageError(f"{where}: [{table}] cannot set {sorted(set(keys) - set(settable))} "
                                 f"(settable: {', '.join(settable)})")
        for key, values in grid.items():
            if not isinstance(values, list) or not values:
                raise UsageError(f"{where}: [grid] {key} must be a non-empty list, got {show(values)}")
        base = replace(base, **options, progress=False)
        seeds = seed_list(sweep.get("seeds", base.seed), f"{where}: [sweep] seeds")
        select = seed_list(sweep.get("select_seeds", "100-109"), f"{where}: [sweep] select_seeds")
        count = math.prod(len(values) for values in grid.values()) * len(seeds)
        if count > MAX_RUNS:
            raise UsageError(f"{where}: {count:,} training runs, more than the {MAX_RUNS:,} a sweep may have")
        keys = sorted(grid)
        combos = list(itertools.product(*(grid[k] for k in keys))) if keys else [()]
        runs = [SweepRun(f"run-{i:02d}", seed, tuple(zip(keys, combo)))
                for i, (combo, seed) in enumerate(itertools.product(combos, seeds))]
        spec = cls(runs, select, base, config)
        for run in runs:
            spec.options_of(run, "run").check(f"{where}: {run.id}")
        return spec

    def options_of(self, run: SweepRun, out_dir: str | Path) -> TrainOptions:
        return replace(self.options, **dict(run.overrides), seed=run.seed, out_dir=str(out_dir))


def selection_governor(config: SRMavConfig) -> str:
    """The governor a trained policy flies as: ``rl-early-exit`` when trained under the governed SC exit."""
    return "rl-early-exit" if config.sr.sc_exit == "governed" else "rl"


def train_run(spec: SweepSpec, run: SweepRun) -> dict:
    """One run, on whichever worker: train in a scratch folder, fly the select seeds, pack the folder."""
    import torch

    torch.set_num_threads(1)  # one CPU per run, as the backend schedules it
    with tempfile.TemporaryDirectory(prefix="sr-mav-sweep-") as scratch:
        folder = Path(scratch) / run.id
        report = train(spec.options_of(run, folder), spec.config)
        policy = report["best_policy"] or report["policy"]
        name = selection_governor(spec.config)
        flown = evaluate([name], spec.select_seeds, spec.config, policy=policy, early_exit_policy=policy,
                         backend=Backend(workers=1), progress=False)
        chosen = Path(policy).name
        report["policy"], report["best_policy"] = "policy.npz", report["best_policy"] and "best_policy.npz"
        report["options"]["out_dir"] = "."  # the folder's own paths: it is unpacked elsewhere
        (folder / "report.json").write_text(json.dumps(report, indent=2))
        packed = io.BytesIO()
        with tarfile.open(fileobj=packed, mode="w:gz") as tar:
            tar.add(folder, arcname=run.id)
    return {"id": run.id, "seed": run.seed, "overrides": dict(run.overrides), "train": report,
            "selection": aggregate(flown["runs"]) | {"governor": name, "policy": chosen}, "archive": packed.getvalue()}


def qualifies(selection: dict) -> bool:
    return (selection["reached"] == selection["missions"] and selection["safety_violations"] == 0
            and selection["left_safe_set"] == 0)


def pick_best(runs: list[dict]) -> dict | None:
    """The module docstring's rule, over runs in spec order."""
    good = [r for r in runs if qualifies(r["selection"])]
    return min(good, key=lambda r: r["selection"]["mission_time_mean_s"]) if good else None


def run_sweep(spec: SweepSpec, out_dir: str | Path, backend: Backend | None = None, progress: bool = True) -> dict:
    """Every run of ``spec`` on ``backend``; each run's folder under ``out_dir``, the best policy copied to
    ``out_dir/best_policy.npz``, the report in ``out_dir/sweep.json`` (returned)."""
    from tqdm import tqdm

    out = Path(out_dir)
    taken = [p for p in [out / SWEEP_FILE, *(out / r.id for r in spec.runs)] if p.exists()]
    if taken:
        raise UsageError(f"{taken[0]} exists: choose another --out (a sweep never overwrites one)")
    done: list[dict] = []
    with (backend or Backend()).open() as runner:
        out.mkdir(parents=True, exist_ok=True)
        with tqdm(total=len(spec.runs), unit="run", disable=not progress, dynamic_ncols=True, desc="sweep") as bar:
            for _, result in runner.run(train_run, spec, spec.runs):
                with tarfile.open(fileobj=io.BytesIO(result.pop("archive")), mode="r:gz") as tar:
                    tar.extractall(out, filter="data")
                done.append(result)
                best = pick_best(done)
                bar.set_postfix(best=best and f"{best['id']} {best['selection']['mission_time_mean_s']:.2f}s",
                                refresh=False)
                bar.update()
    order = {r.id: i for i, r in enumerate(spec.runs)}
    done.sort(key=lambda r: order[r["id"]])
    best = pick_best(done)
    if best:
        shutil.copyfile(out / best["id"] / best["selection"]["policy"], out / "best_policy.npz")
    report = {"runs": done, "best": best and best["id"],
              "best_policy": str(out / "best_policy.npz") if best else None,
              "select_seeds": [spec.select_seeds[0], spec.select_seeds[-1]],
              "selection_rule": "reached on every select seed, no window above rho_m, no E(1) exit; "
                                "then the lowest mean mission time",
              "options": asdict(spec.options) | {"out_dir": str(out)}}
    (out / SWEEP_FILE).write_text(json.dumps(report, indent=1), encoding="utf-8")
    return report


def format_sweep(report: dict) -> str:
    lines = [f"{'run':<7} {'seed':>4} {'overrides':<34} {'train (s)':>9} {'reached':>8} {'time (s)':>9} "
             f"{'MC windows above rho_m':>22} {'missions left E(1)':>18}  best"]
    for r in report["runs"]:
        s = r["selection"]
        over = ",".join(f"{k}={v}" for k, v in r["overrides"].items()) or "-"
        t = "-" if s["mission_time_mean_s"] is None else f"{s['mission_time_mean_s']:9.2f}"
        lines.append(f"{r['id']:<7} {r['seed']:>4} {over:<34} {r['train']['wall_s']:9.1f} "
                     f"{s['reached']:>4}/{s['missions']:<3} {t:>9} {s['safety_violations']:22d} "
                     f"{s['left_safe_set']:18d}  {'*' if r['id'] == report['best'] else ''}")
    lines.append(f"best: {report['best']} -> {report['best_policy']}" if report["best"]
                 else "no run qualified (every select seed reached, no window above rho_m, no E(1) exit)")
    return "\n".join(lines)
