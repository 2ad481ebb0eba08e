#!/usr/bin/env python
"""Throughput of the RL environment and of SAC training on this machine.

* ``env``: SRMav-v0 stepped with random actions (no learning): decisions/s, control ticks/s, plant
  steps/s (1 ms RK4 steps) and the real-time factor (simulated seconds per wall second);
* ``train``: ``sr_mav.rl.train.train`` (SB3 SAC, 2 x 256, gradient step per decision) for
  ``--train-decisions`` decisions: wall time and decisions/s; 20,000 is the paper's scale.

* ``threads``: ``--threads-pairs N`` trains N interleaved pairs, torch on 1 thread (``sr-mav train``'s
  default) against torch's own default (every core: what training used before the option), on a quiet
  machine and then with a busy process per ``--load`` beside it.

Usage: ``python bench/bench_rl.py [--env-decisions 300] [--train-decisions 2000] [--threads-pairs 3] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np


def bench_env(decisions: int) -> dict:
    from sr_mav.rl.env import SRMavEnv

    env = SRMavEnv()
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    env.step(np.array([0.5], np.float32))  # warm-up (numba cache load)
    ticks0, steps, t0 = 0, 0, time.perf_counter()
    env.reset(seed=1)
    ticks0 = env.loop.fc.tick
    ticks = 0
    for _ in range(decisions):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, size=1).astype(np.float32))
        if term or trunc:
            ticks += env.loop.fc.tick - ticks0
            env.reset()
            ticks0 = env.loop.fc.tick
        steps += 1
    ticks += env.loop.fc.tick - ticks0
    wall = time.perf_counter() - t0
    per_tick = env.design.plant_steps_per_tick
    return {"decisions": steps, "wall_s": wall, "decisions_per_s": steps / wall, "ticks_per_s": ticks / wall,
            "plant_steps_per_s": ticks * per_tick / wall,
            "real_time_factor": ticks * env.design.ticks.dt_control_s / wall}


def bench_train(decisions: int, threads: int = 1) -> dict:
    from sr_mav.rl.train import TrainOptions, train

    with tempfile.TemporaryDirectory() as tmp:
        report = train(TrainOptions(decisions=decisions, out_dir=tmp, eval_every=max(decisions, 1),
                                    eval_episodes=1, checkpoint_every=10**9, progress=False, threads=threads))
    return {"decisions": decisions, "wall_s": report["wall_s"], "decisions_per_s": report["decisions_per_s"],
            "final_eval_mission_time_s": report["evaluations"][-1]["mission_time_mean_s"]}


def bench_threads(decisions: int, pairs: int, load: int) -> dict:
    """Decisions/s of 1 torch thread against every core, interleaved, quiet and beside ``load`` busy processes."""
    import subprocess
    import sys

    cores = os.cpu_count() or 1
    out: dict = {}
    for label, busy in (("quiet", 0), (f"{load} busy", load)):
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
        try:
            rows = {1: [], cores: []}
            for _ in range(pairs):
                for threads in (cores, 1):
                    rows[threads].append(bench_train(decisions, threads)["decisions_per_s"])
        finally:
            for hog in hogs:
                hog.kill()
                hog.wait()
        out[label] = {"threads_1": rows[1], f"threads_{cores}": rows[cores],
                      "ratio_median": float(np.median(rows[1]) / np.median(rows[cores]))}
    return out


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import stable_baselines3
    import torch

    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "stable_baselines3": stable_baselines3.__version__, "torch_threads": torch.get_num_threads()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-decisions", type=int, default=300)
    parser.add_argument("--train-decisions", type=int, default=2000)
    parser.add_argument("--threads-pairs", type=int, default=0, metavar="N")
    parser.add_argument("--load", type=int, default=1, metavar="N", help="busy processes beside the loaded pairs")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    result = {"machine": machine(), "env": bench_env(args.env_decisions), "train": bench_train(args.train_decisions)}
    if args.threads_pairs:
        result["threads"] = bench_threads(args.train_decisions, args.threads_pairs, args.load)
    if args.json:
        print(json.dumps(result))
        return
    m, e, t = result["machine"], result["env"], result["train"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, python {m['python']}, torch {m['torch']} "
          f"({m['torch_threads']} threads), SB3 {m['stable_baselines3']}")
    print(f"env   : {e['decisions']} decisions in {e['wall_s']:.2f} s = {e['decisions_per_s']:.1f} decisions/s, "
          f"{e['plant_steps_per_s'] / 1e6:.3f} M plant steps/s, {e['real_time_factor']:.0f}x real time")
    print(f"train : {t['decisions']} decisions in {t['wall_s']:.1f} s = {t['decisions_per_s']:.1f} decisions/s "
          f"(final evaluation {t['final_eval_mission_time_s']:.2f} s)")
    for label, row in result.get("threads", {}).items():
        other = next(k for k in row if k.startswith("threads_") and k != "threads_1")
        print(f"threads, {label}: 1 thread {', '.join(f'{v:.1f}' for v in row['threads_1'])} decisions/s; "
              f"{other.split('_')[1]} threads {', '.join(f'{v:.1f}' for v in row[other])}; "
              f"median ratio {row['ratio_median']:.2f}")


if __name__ == "__main__":
    main()
