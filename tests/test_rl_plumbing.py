"""SRMav as a benchmark an RL researcher uses verbatim: the env ids and their plain kwargs, the render modes,
every algorithm of ``sr-mav train --algo`` exported to the numpy governor, and rl-zoo3's own train and enjoy
commands as docs/rl.md gives them (real processes, the real rl-zoo3 from PyPI)."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sr_mav
from sr_mav.errors import ConfigError
from sr_mav.rl.env import SRMavEnv
from sr_mav.rl.policy import RLGovernor, load_actor
from sr_mav.rl.train import TrainOptions, train


@pytest.mark.parametrize("env_id", list(sr_mav.GYM_ENVS))
def test_every_registered_id_passes_gymnasiums_checker(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    inner = env.unwrapped
    assert obs.shape == ((13,) if env_id == "SRMavGoverned-v0" else (12,))
    assert inner.governed == (env_id == "SRMavGoverned-v0")
    assert inner.attack_names == (["none", "hijack", "freeze", "spoof"] if env_id == "SRMavAttacked-v0" else ["none"])
    frame = env.render()
    assert frame.shape == (320, 480, 3) and frame.dtype == np.uint8 and frame.std() > 0


def test_the_kwargs_are_plain_values_a_yaml_file_can_hold(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[sr]\nrho_m = 0.012\n")
    by_path = gym.make("SRMav-v0", config=str(path)).unwrapped
    by_dict = gym.make("SRMav-v0", config={"sr": {"rho_m": 0.012}}, noise=0.02, sc_exit="governed").unwrapped
    assert by_path.rho_m == by_dict.rho_m == 0.012
    assert by_dict.design.config.noise.sigma == 0.02 and by_dict.governed
    with pytest.raises(ConfigError, match="rho_m"):
        gym.make("SRMav-v0", config={"sr": {"rho_m": 2.0}})
    with pytest.raises(ConfigError, match="a file path or a dict"):
        gym.make("SRMav-v0", config=[1, 2])
    with pytest.raises(ValueError, match="render_mode 'window'"):
        SRMavEnv(render_mode="window")


def test_a_noise_list_draws_a_level_per_episode():
    env = gym.make("SRMavAttacked-v0", noise="0.005,0.01").unwrapped
    drawn = set()
    for seed in range(10):
        env.reset(seed=seed)
        drawn.add(env.loop.design.config.noise.sigma)
    assert drawn == {0.005, 0.01}
    assert sorted(d.config.noise.sigma for d in env.designs) == [0.005, 0.01]  # each level's sensors
    for bad in ("0.005,x", "-1", [float("nan")], ",".join(["0.01"] * 17)):
        with pytest.raises(ConfigError, match="noise"):
            SRMavEnv(noise=bad)
    from sr_mav.errors import UsageError

    with pytest.raises(UsageError, match="not a number"):
        TrainOptions(noise="0.01,abc").check()


def test_ansi_and_human_render_each_decision_once(capsys):
    env = gym.make("SRMav-v0", render_mode="ansi")
    env.reset(seed=0)
    assert env.render().startswith("cycle   0  t    1.70 s")
    env.step(np.array([0.5], dtype=np.float32))
    assert env.render().startswith("cycle   1 ") and "alpha" in env.render()
    human = gym.make("SRMav-v0", render_mode="human")
    human.reset(seed=0)
    human.step(np.array([0.5], dtype=np.float32))
    human.render()  # what rl-zoo3's enjoy calls after every step: the line is out already
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[1] for line in lines] == ["0", "1"]
    plain = gym.make("SRMav-v0")
    plain.reset(seed=0)
    assert plain.render() is None  # no render_mode: nothing drawn, nothing printed


@pytest.mark.parametrize("algo", ["sac", "td3", "tqc", "ppo"])
def test_every_algorithm_trains_and_exports_the_actor_it_flies(tmp_path, algo):
    """The numpy governor's actions are the model's own deterministic ones (float32, as torch computes them)."""
    from stable_baselines3.common.base_class import BaseAlgorithm

    from sr_mav.rl.train import algorithm_class

    out = tmp_path / algo
    report = train(TrainOptions(algo=algo, decisions=64, out_dir=str(out), learning_starts=16, batch_size=16,
                                eval_every=64, eval_episodes=1, checkpoint_every=64, progress=False))
    assert report["evaluations"][-1]["decisions"] == 64 and (out / f"checkpoints/{algo}_64.zip").exists()
    model: BaseAlgorithm = algorithm_class(algo).load(out / "model.zip", device="cpu")
    actor = load_actor(out / "policy.npz")
    assert actor.meta["algo"] == algo and actor.meta["output"] == ("clip" if algo == "ppo" else "tanh")
    env = SRMavEnv()
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        want, _ = model.predict(obs, deterministic=True)
        assert np.allclose(actor(obs), want, atol=1e-5), (actor(obs), want)
        obs, *_ = env.step(want)
    RLGovernor(out / "policy.npz")  # flies as --governor rl --policy


def test_train_options_refuse_what_the_algorithms_cannot_take():
    from sr_mav.errors import UsageError

    for bad, fragment in (({"algo": "a2c"}, "unknown algorithm 'a2c'"), ({"algo": ["sac"]}, "unknown algorithm"),
                          ({"n_envs": 0}, "n_envs"), ({"threads": 0}, "threads"), ({"gradient_steps": 0}, "-1"),
                          ({"train_freq": 1.5}, "train_freq")):
        with pytest.raises(UsageError, match=fragment):
            TrainOptions(**bad).check()
    TrainOptions(algo="ppo", decisions=100).check()  # on-policy: no learning_starts to wait for


ZOO_TRAIN = [sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", "SRMav-v0", "--gym-packages", "sr_mav",
             "--conf-file", "sr_mav.rl.zoo.sac"]
ZOO_ENJOY = [sys.executable, "-m", "rl_zoo3.enjoy", "--algo", "sac", "--env", "SRMav-v0", "--gym-packages", "sr_mav"]


def test_rl_zoo3_trains_and_enjoys_with_its_default_rendering(tmp_path):
    """docs/rl.md's commands with a short budget (``-n``); enjoy renders by default (``human``: one line per
    decision) and loads what train wrote."""
    pytest.importorskip("rl_zoo3")
    train_run = subprocess.run([*ZOO_TRAIN, "-n", "600", "-f", "logs", "--eval-freq", "-1", "--seed", "0"],
                               capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert train_run.returncode == 0, train_run.stderr[-3000:]
    assert (tmp_path / "logs/sac/SRMav-v0_1/SRMav-v0.zip").exists()
    enjoy = subprocess.run([*ZOO_ENJOY, "-f", "logs", "-n", "12"], capture_output=True, text=True, cwd=tmp_path,
                           timeout=300)
    assert enjoy.returncode == 0, enjoy.stderr[-3000:]
    cycles = [line.split()[1] for line in enjoy.stdout.splitlines() if line.startswith("cycle ")]
    assert cycles[:3] == ["0", "1", "2"] and len(cycles) == len(set(cycles)), enjoy.stdout[-2000:]


def test_the_interval_over_training_seeds_is_paired_on_missions():
    from sr_mav.rl.seed_stats import bootstrap_mean, seed_stats

    rng = np.random.default_rng(0)
    baseline = rng.uniform(130, 150, size=20)  # missions that differ a lot from each other
    runs = baseline[None, :] - 2.0 + rng.normal(0, 0.1, size=(5, 20))  # 5 training seeds, each 2 s faster
    s = seed_stats(runs, baseline)
    assert s.training_seeds == 5 and s.missions == 20
    assert s.low_s < s.mean_s < s.high_s and s.high_s - s.low_s > 5  # the missions' own spread
    assert -2.1 < s.vs_low_s < s.vs_baseline_s < s.vs_high_s < -1.9  # paired: only the 0.1-s noise is left
    assert bootstrap_mean(np.full((3, 4), 7.0)) == (7.0, 7.0, 7.0)
    assert seed_stats(runs, baseline) == s  # seeded: the same table twice
    with pytest.raises(ValueError):
        bootstrap_mean(np.array([[1.0, np.nan]]))


def test_eval_flies_every_training_seeds_policy_and_states_the_interval(tmp_path):
    from sr_mav.backends import Backend
    from sr_mav.rl.evaluate import evaluate, format_eval

    paths = []
    for seed in (0, 1):
        out = tmp_path / f"run-{seed}"
        train(TrainOptions(decisions=40, seed=seed, out_dir=str(out), learning_starts=20, batch_size=16,
                           eval_every=40, eval_episodes=1, progress=False))
        paths.append(str(out / "policy.npz"))
    result = evaluate(["baseline", "rl"], [0, 1], policies={"rl": paths}, backend=Backend(workers=1),
                      progress=False)
    rl_runs = [r for r in result["runs"] if r["label"] == "rl"]
    assert sorted((r["run"], r["mission_seed"]) for r in rl_runs) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    stats = result["over_training_seeds"]
    assert stats["baseline"]["training_seeds"] == 1 and stats["baseline"]["vs_baseline_s"] is None
    rl = stats["rl"]  # (the shield keeps even a barely trained policy on its way to the goal)
    times = [r["mission_time_s"] for r in rl_runs]
    assert rl["training_seeds"] == 2 and rl["missions"] == 2 and abs(rl["mean_s"] - np.mean(times)) < 1e-3
    assert rl["low_s"] <= rl["mean_s"] <= rl["high_s"] and rl["vs_baseline_s"] is not None
    text = format_eval(result)
    assert "95 % bootstrap interval" in text and "rl                     " in text
    assert "over 2 training seed(s) x 2 missions; vs baseline" in text


def test_train_seeds_then_eval_policies_from_the_command_line(tmp_path):
    from tests.sitl import run_sr_mav

    out = tmp_path / "seeds"
    trained = run_sr_mav("train", "--seeds", "0-1", "--decisions", "510", "--out", str(out), timeout=600)
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert f"--policies {out}/run-*/best_policy.npz" in trained.stdout
    policies = sorted(str(p) for p in out.glob("run-*/policy.npz"))
    assert len(policies) == 2
    flown = run_sr_mav("eval", "--governors", "baseline,rl", "--seeds", "0-1", "--policies", *policies, "--json",
                       "--workers", "2")
    assert flown.returncode == 0, flown.stderr[-3000:]
    import json

    result = json.loads(flown.stdout)
    assert result["policies"] == {"rl": policies} and result["over_training_seeds"]["rl"]["training_seeds"] == 2
    too_many = run_sr_mav("eval", "--governors", "rl", "--seeds", "0", "--policies", *(policies * 51))
    assert too_many.returncode == 2 and "at most 100" in too_many.stderr
    both = run_sr_mav("train", "--seeds", "0-1", "--sweep", "x.toml")
    assert both.returncode == 2 and "--seeds trains one run per seed" in both.stderr


def test_the_training_evaluation_judges_an_attacked_episode_by_e1():
    """Under hijack every MC window goes above rho_m (the attack's effect); the violation is leaving E(1)."""
    from sr_mav.rl.train import _evaluate

    class Fixed:  # a policy that always asks for the middle of the step range
        def predict(self, obs, deterministic=True):
            return np.zeros(1, dtype=np.float32), None

    result = _evaluate(Fixed(), {"attack": "hijack"}, episodes=1)
    assert result["reached"] == 1 and result["safety_violations"] > 10 and result["left_safe_set"] == 0
    assert result["violations"] == 0
    nominal = _evaluate(Fixed(), {"attack": "none"}, episodes=1)
    assert nominal["violations"] == nominal["safety_violations"] == 0


def test_a_policy_file_with_an_unknown_output_is_one_clear_error(tmp_path):
    """The exported actor's ``output`` (tanh or clip) comes from a file a user hands in: anything else is refused."""
    import json

    from sr_mav.errors import UsageError
    from sr_mav.rl.policy import FORMAT

    path = tmp_path / "crafted.npz"
    meta = {"format": FORMAT, "output": {"x": 1}}
    np.savez(path, meta=np.array(json.dumps(meta)), w0=np.zeros((1, 12), np.float32), b0=np.zeros(1, np.float32))
    with pytest.raises(UsageError, match="has output .* expected 'tanh' or 'clip'"):
        load_actor(path)
