"""``sr-mav train``: Soft Actor-Critic (stable-baselines3) on ``SRMav-v0``, or TD3, TQC (sb3-contrib) or PPO.

The paper's set-up: SAC with 2 x 256 actor and critics, 20,000 decisions (one per SR cycle), a
stochastic policy during training and a deterministic one for evaluation. Everything a run produces
goes to one folder: CSV (and TensorBoard if installed) logs, checkpoints with the replay buffer for
``--resume``, the evaluations, the exported actor ``policy.npz`` and ``report.json``.

Torch's intra-op threads are set (``threads``, default 1): a 2 x 256 network on batches of 256 gains
nothing from more, and torch's default (every core) stalls when the machine is loaded.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.errors import ConfigError, UsageError

ALGORITHMS = {"sac": "stable_baselines3:SAC", "td3": "stable_baselines3:TD3", "tqc": "sb3_contrib:TQC",
              "ppo": "stable_baselines3:PPO"}
"""The algorithms ``sr-mav train --algo`` trains, and where each lives."""
OFF_POLICY = ("sac", "td3", "tqc")


def algorithm_class(name: str):
    """The SB3 class of ``name``; sb3-contrib's missing is one line that says how to install it."""
    import importlib

    module, cls = ALGORITHMS[name].split(":")
    try:
        return getattr(importlib.import_module(module), cls)
    except ModuleNotFoundError:
        raise UsageError(f"--algo {name} needs {module.replace('_', '-')}: pip install 'sr-mav[train]'") from None


def build_model(options: TrainOptions, env):
    """A fresh model of ``options.algo`` on ``env``: the paper's 2 x 256 networks, ReLU, on the CPU."""
    import torch

    cls = algorithm_class(options.algo)
    common = {"learning_rate": options.learning_rate, "gamma": options.gamma, "seed": options.seed,
              "device": "cpu", "verbose": 0}
    if options.algo == "ppo":  # the actor must be exportable: ReLU like the others, its mean the action
        n_steps = min(2048, max(64, options.decisions // options.n_envs))  # a rollout no longer than the training
        return cls("MlpPolicy", env, n_steps=n_steps, batch_size=min(options.batch_size, n_steps * options.n_envs),
                   **common,
                   policy_kwargs={"net_arch": {"pi": [256, 256], "vf": [256, 256]}, "activation_fn": torch.nn.ReLU})
    return cls("MlpPolicy", env, buffer_size=options.buffer_size, batch_size=options.batch_size,
               learning_starts=options.learning_starts, train_freq=options.train_freq,
               gradient_steps=options.gradient_steps, policy_kwargs={"net_arch": [256, 256]}, **common)


@dataclass
class TrainOptions:
    """Training settings; the SAC defaults are SB3's, the network is the paper's 2 x 256."""

    decisions: int = 20_000
    seed: int = 0
    out_dir: str = "runs/sac"
    algo: str = "sac"
    """``sac``, ``td3``, ``tqc`` (sb3-contrib) or ``ppo``: :data:`ALGORITHMS`."""
    n_envs: int = 1
    """Envs stepped per decision of the algorithm (more than 1: each in a process of its own)."""
    threads: int = 1
    """Torch's intra-op threads (``torch.set_num_threads``)."""
    train_freq: int = 1
    """Off-policy: a gradient phase every this many steps of the vectorised env."""
    gradient_steps: int = 1
    """Off-policy: gradient steps per phase (-1: as many as env steps were collected)."""
    learning_rate: float = 3e-4
    buffer_size: int = 100_000
    batch_size: int = 256
    gamma: float = 0.99
    learning_starts: int = 500
    eval_every: int = 2_000
    eval_episodes: int = 3
    checkpoint_every: int = 5_000
    time_weight: float = 0.0
    noise: float | str | None = None
    """The position noise std (m); a comma list draws one per episode (``SRMavEnv``'s ``noise``)."""
    attack: str | None = None
    resume: str | None = None
    progress: bool = True

    def check(self, where: str = "train") -> None:
        """One :class:`UsageError` line for a value SAC or the env cannot take (a sweep spec's or the CLI's)."""
        if not isinstance(self.algo, str) or self.algo not in ALGORITHMS:
            raise UsageError(f"{where}: unknown algorithm {str(self.algo)[:40]!r} (choose from: "
                             f"{', '.join(ALGORITHMS)})")
        counts = {"decisions": 1, "buffer_size": 1, "batch_size": 1, "learning_starts": 0, "eval_every": 1,
                  "eval_episodes": 1, "checkpoint_every": 1, "seed": 0, "n_envs": 1, "threads": 1,
                  "train_freq": 1, "gradient_steps": -1}
        for name, least in counts.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < least:
                raise UsageError(f"{where}: {name} must be a whole number >= {least}, got {value!r}")
        numbers = {"learning_rate": (0.0, False), "gamma": (0.0, False), "time_weight": (0.0, True)}
        for name, (low, closed) in numbers.items():
            value = getattr(self, name)
            if (not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value)
                    or value < low or (value == low and not closed)):
                raise UsageError(f"{where}: {name} must be a finite number {'>=' if closed else '>'} {low:g}, "
                                 f"got {value!r}")
        if self.gamma > 1.0:
            raise UsageError(f"{where}: gamma must be at most 1, got {self.gamma!r}")
        if self.gradient_steps == 0:
            raise UsageError(f"{where}: gradient_steps must be -1 or at least 1, got 0")
        if self.resume is None and self.algo != "ppo" and self.decisions <= self.learning_starts:
            # SAC only fills its buffer for the first learning_starts decisions: the "best" policy would be untrained
            raise UsageError(f"{where}: {self.decisions} decisions train nothing: SAC's first gradient step comes "
                             f"after learning_starts = {self.learning_starts} decisions (train for more)")
        if self.noise is not None:
            from sr_mav.rl.env import noise_levels

            try:
                noise_levels(self.noise)
            except ConfigError as exc:
                raise UsageError(f"{where}: {exc}") from None
        if self.attack is not None:
            from sr_mav.sr.attacks import ATTACKS

            names = [n.strip() for n in str(self.attack).split(",")] if isinstance(self.attack, str) else [None]
            bad = [n for n in names if n != "none" and n not in ATTACKS]
            if bad:
                raise UsageError(f"{where}: unknown attack {bad[0]!r} (choose from: none, {', '.join(ATTACKS)})")


def _evaluate(model, env_kwargs: dict, episodes: int, seed0: int = 10_000) -> dict:
    """Deterministic missions on fixed seeds: mission time, reach, safety."""
    from sr_mav.rl.env import SRMavEnv

    env = SRMavEnv(**env_kwargs)
    times, reached, windows, left, violations, rewards = [], 0, 0, 0, 0, []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed0 + i)
        done, total, info = False, 0.0, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, info = env.step(action)
            total += r
            done = term or trunc
        rewards.append(total)
        reached += bool(info.get("reached_goal"))
        times.append(info.get("mission_time_s", float("nan")))
        above, exited = info.get("safety_violations", 0), int(info.get("left_safe_set", False))
        windows, left = windows + above, left + exited
        # docs/sr.md, Safety vocabulary: without an attack an MC window above rho_m, under one an exit from E(1)
        violations += exited if info.get("attack", "none") != "none" else above
    return {"mission_time_mean_s": float(np.mean(times)), "reached": reached, "episodes": episodes,
            "safety_violations": windows, "left_safe_set": left, "violations": violations,
            "return_mean": float(np.mean(rewards))}


def train(options: TrainOptions, config: SRMavConfig | None = None) -> dict:
    """Train, evaluate, checkpoint and export; returns the final report."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from sr_mav.rl.env import SRMavEnv
    from sr_mav.rl.policy import export_actor

    options.check()
    torch.set_num_threads(options.threads)
    out = Path(options.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    config = config or SRMavConfig()
    env_kwargs = {"config": config, "noise": options.noise, "attack": options.attack,
                  "time_weight": options.time_weight}
    vec_cls, vec_kwargs = (SubprocVecEnv, {"start_method": "spawn"}) if options.n_envs > 1 else (DummyVecEnv, None)
    env = make_vec_env(SRMavEnv, n_envs=options.n_envs, seed=options.seed, env_kwargs=env_kwargs,
                       monitor_dir=str(out / "monitor"), vec_env_cls=vec_cls, vec_env_kwargs=vec_kwargs,
                       monitor_kwargs={"info_keywords": ("mission_time_s", "reached_goal")})
    formats = ["csv"]
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ModuleNotFoundError:
        pass
    if options.resume:
        try:
            model = algorithm_class(options.algo).load(options.resume, env=env)
        except (OSError, ValueError, KeyError) as exc:
            raise UsageError(f"cannot resume {options.algo} from {options.resume}: {exc}") from None
        buffer = Path(options.resume).with_suffix(".buffer.pkl")
        if buffer.exists() and options.algo in OFF_POLICY:
            model.load_replay_buffer(str(buffer))
    else:
        model = build_model(options, env)
    model.set_logger(configure(str(out), formats))
    inner = SRMavEnv(**env_kwargs)  # the figures the exported actor needs, as every env of the vector has them
    meta = {"obs_scale": inner.obs_scale.tolist(), "alpha_max": inner.alpha_max, "shield_margin": inner.shield_margin,
            "sc_exit": config.sr.sc_exit, "path_p": inner.path_p, "algo": options.algo,
            "trained_decisions": options.decisions, "seed": options.seed, "time_weight": options.time_weight}
    evaluations: list[dict] = []
    best = {"mission_time_mean_s": float("inf")}

    class Progress(BaseCallback):
        """tqdm bar with the last episodes' return and mission time; evaluations and checkpoints."""

        def _on_training_start(self) -> None:
            from tqdm import tqdm

            self.bar = tqdm(total=options.decisions, unit="decision", disable=not options.progress,
                            dynamic_ncols=True)
            self.returns, self.times = [], []
            self.t0 = time.perf_counter()
            self.done = 0
            self.start = self.num_timesteps  # a resumed model counts on from its own

        def _on_step(self) -> bool:
            before, self.done = self.done, self.num_timesteps - self.start
            self.bar.update(self.done - before)
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    self.returns.append(info["episode"]["r"])
                    self.times.append(info.get("mission_time_s", float("nan")))
                    self.bar.set_postfix(ret=f"{np.mean(self.returns[-10:]):.1f}",
                                         mission=f"{np.mean(self.times[-10:]):.1f}s")
                    self.logger.record("rollout/mission_time_s", float(np.mean(self.times[-10:])))
            if _crossed(before, self.done, options.eval_every) or before < options.decisions <= self.done:
                result = _evaluate(self.model, env_kwargs, options.eval_episodes) | {"decisions": self.done}
                evaluations.append(result)
                self.logger.record("eval/mission_time_s", result["mission_time_mean_s"])
                self.logger.record("eval/reached", result["reached"])
                safe = result["reached"] == result["episodes"] and result["violations"] == 0
                if safe and result["mission_time_mean_s"] < best["mission_time_mean_s"]:
                    best.update(result)
                    export_actor(self.model, meta | {"decisions": self.done}).save(out / "best_policy.npz")
                self.bar.write(file=sys.stderr, s=f"eval @ {self.done}: mission {result['mission_time_mean_s']:.2f} s, "
                               f"reached {result['reached']}/{result['episodes']}, "
                               f"MC windows above rho_m {result['safety_violations']}, left E(1) "
                               f"{result['left_safe_set']}, violations {result['violations']} (an attacked "
                               "episode's criterion is E(1))")
            if _crossed(before, self.done, options.checkpoint_every):
                path = out / "checkpoints" / f"{options.algo}_{self.done}.zip"
                self.model.save(path)
                if options.algo in OFF_POLICY:
                    self.model.save_replay_buffer(path.with_suffix(".buffer.pkl"))
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    t0 = time.perf_counter()
    callback = Progress()
    model.learn(total_timesteps=options.decisions, callback=callback, reset_num_timesteps=not options.resume,
                log_interval=10)
    wall = time.perf_counter() - t0
    env.close()
    model.save(out / "model.zip")
    if options.algo in OFF_POLICY:
        model.save_replay_buffer(out / "model.buffer.pkl")
    final = export_actor(model, meta | {"decisions": options.decisions})
    final.save(out / "policy.npz")
    report = {
        "options": asdict(options),
        "wall_s": wall,
        "decisions_per_s": options.decisions / wall,
        "episodes": len(callback.returns),
        "evaluations": evaluations,
        "best": best,
        "policy": str(out / "policy.npz"),
        "best_policy": str(out / "best_policy.npz") if (out / "best_policy.npz").exists() else None,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def _crossed(before: int, now: int, every: int) -> bool:
    """Whether a multiple of ``every`` lies in ``(before, now]`` (a vectorised env steps several at once)."""
    return now // every > before // every
