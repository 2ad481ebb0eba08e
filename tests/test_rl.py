"""The RL pieces: env contract, shield, numpy actor vs SB3, policy files, eval."""

import json

import gymnasium as gym
import numpy as np
import pytest

import sr_mav.rl  # noqa: F401  (registers SRMav-v0)
from sr_mav.backends import Backend
from sr_mav.errors import UsageError
from sr_mav.rl.env import GAMMA_SHAPING, SRMavEnv
from sr_mav.rl.evaluate import evaluate, parse_seeds
from sr_mav.rl.policy import FORMAT, NumpyActor, RLGovernor, export_actor, load_actor
from sr_mav.sr.governors import AnalyticGovernor, Shield, governor_input


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A real SB3 SAC (2 x 256, as the paper) after a few learning steps."""
    from stable_baselines3 import SAC

    env = SRMavEnv(max_cycles=8)
    model = SAC("MlpPolicy", env, learning_starts=10, batch_size=16, policy_kwargs={"net_arch": [256, 256]},
                seed=0, device="cpu")
    model.learn(total_timesteps=40)
    path = tmp_path_factory.mktemp("policy") / "policy.npz"
    meta = {"obs_scale": env.obs_scale.tolist(), "alpha_max": env.alpha_max, "shield_margin": 0.15}
    export_actor(model, meta).save(path)
    return model, path


def test_env_passes_gymnasium_and_sb3_checkers():
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gym.make("SRMav-v0").unwrapped
    gym_check(env, skip_render_check=True)
    sb3_check(env)


def test_env_seeds_reproducibly_and_steps_one_sr_cycle():
    a, b = SRMavEnv(), SRMavEnv()
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    assert np.array_equal(oa, ob)
    ra = a.step(np.array([0.3], np.float32))
    rb = b.step(np.array([0.3], np.float32))
    assert np.array_equal(ra[0], rb[0]) and ra[1] == rb[1]
    info = ra[4]
    assert info["cycle_s"] >= 1.91 - 1e-9  # at least T_MC + T_RB + T_est
    assert ra[1] < 0 and info["r_mpn"] > 0


def test_env_reward_is_the_papers():
    env = SRMavEnv()
    env.reset(seed=1)
    obs, reward, term, trunc, info = env.step(np.array([0.0], np.float32))
    fc = env.loop.fc
    dist = fc.monitor.pnorm2(fc.truth, env.design.goal_state)
    assert reward == pytest.approx(-info["r_mpn"] - dist)


def test_full_episode_reaches_the_goal_with_a_shielded_max_action():
    env = SRMavEnv()
    env.reset(seed=2)
    done, info = False, {}
    while not done:
        _, _, term, trunc, info = env.step(np.array([1.0], np.float32))
        done = term or trunc
    assert info["reached_goal"] and info["safety_violations"] == 0 and not info["left_safe_set"]
    assert info["shield_interventions"] == info["cycles"]  # a max request is always clipped


def test_env_terminates_on_instability_with_r_mpn_10():
    env = SRMavEnv(shield=False)
    env.reset(seed=0)
    # the reference design never gets near the instability level, so lower it for this episode: the first
    # sample above it must end the episode with the paper's r_mpn = 10
    env.loop.fc.monitor.rho_terminate = 1e-6
    _, reward, term, trunc, info = env.step(np.array([1.0], np.float32))
    assert term and not trunc and info["status"] == "terminated" and info["r_mpn"] == 10.0
    assert reward <= -10.0


def test_shield_clips_to_the_analytic_bound_and_counts(design):
    shield = Shield(0.15)
    inp = governor_input(design.start_state, design.start_state, design.goal_state, design.p, design.config.sr)
    bound = AnalyticGovernor(0.15).alpha(inp)
    assert shield(1.0, inp) == pytest.approx(bound)
    assert shield(0.5 * bound, inp) == pytest.approx(0.5 * bound)
    assert shield.interventions == 1 and shield.decisions == 2


def test_numpy_actor_equals_sb3_deterministic_predict(tiny_model):
    model, path = tiny_model
    actor = load_actor(path)
    rng = np.random.default_rng(0)
    obs = rng.normal(0, 2, size=(500, 12)).astype(np.float32)
    sb3, _ = model.predict(obs, deterministic=True)
    ours = np.array([actor(o) for o in obs])
    assert np.abs(ours - sb3).max() < 1e-6


def test_rl_governor_flies_a_mission_without_sb3(tiny_model):
    from sr_mav.sr.mission import run_mission

    governor = RLGovernor(tiny_model[1])
    summary, _ = run_mission(governor, 0)
    assert summary.governor == "rl" and summary.reached_goal and summary.safety_violations == 0


def test_bad_policy_files_are_one_line_errors(tmp_path, tiny_model):
    with pytest.raises(UsageError, match="not found"):
        RLGovernor(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(UsageError, match="is not an sr-mav policy"):
        RLGovernor(tmp_path / "junk.npz")
    other = NumpyActor([np.zeros((8, 5)), np.zeros((1, 8))], [np.zeros(8), np.zeros(1)],
                       {"format": FORMAT, "obs_scale": [1.0] * 5})
    other.save(tmp_path / "five.npz")
    with pytest.raises(UsageError, match="trained for 5 observations"):
        RLGovernor(tmp_path / "five.npz")
    np.savez(tmp_path / "foreign.npz", meta=np.array(json.dumps({"format": "other/2"})))
    with pytest.raises(UsageError, match="has format 'other/2'"):
        RLGovernor(tmp_path / "foreign.npz")


def test_seed_ranges():
    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("5") == [5]
    for bad in ("3-1", "a-b", "-1", ""):
        with pytest.raises(UsageError):
            parse_seeds(bad)


def test_eval_aggregates_per_governor(tiny_model):
    result = evaluate(["baseline", "rl"], [0, 1], policy=str(tiny_model[1]), backend=Backend(workers=2), progress=False)
    assert set(result["governors"]) == {"baseline", "rl"} and len(result["runs"]) == 4
    for g in result["governors"].values():
        assert {"missions", "reached", "mission_time_mean_s", "mission_time_std_s", "cycles_mean", "b_point_mean",
                "max_pnorm_mc", "safety_violations", "left_safe_set", "shield_interventions"} <= set(g)
        assert g["missions"] == 2 and g["reached"] == 2


def test_shipped_policy_loads_and_flies_safely():
    from sr_mav.sr.mission import run_mission

    governor = RLGovernor()  # the policy inside the package, no training step
    assert governor.actor.meta["trained_decisions"] == 20000
    summary, _ = run_mission(governor, 0)
    assert summary.reached_goal and summary.safety_violations == 0 and not summary.left_safe_set


def test_train_writes_its_outputs_and_resumes(tmp_path):
    from sr_mav.rl.train import TrainOptions, train

    first = train(TrainOptions(decisions=40, out_dir=str(tmp_path / "a"), learning_starts=20, batch_size=16,
                               eval_every=40, eval_episodes=1, checkpoint_every=20, progress=False))
    out = tmp_path / "a"
    for name in ("model.zip", "model.buffer.pkl", "policy.npz", "report.json", "progress.csv",
                 "checkpoints/sac_20.zip", "checkpoints/sac_20.buffer.pkl"):
        assert (out / name).exists(), name
    assert first["evaluations"][-1]["decisions"] == 40
    RLGovernor(out / "policy.npz")  # the export loads as a governor
    second = train(TrainOptions(decisions=20, out_dir=str(tmp_path / "b"), resume=str(out / "model.zip"),
                                eval_every=20, eval_episodes=1, progress=False))
    assert second["evaluations"][-1]["decisions"] == 20 and (tmp_path / "b" / "policy.npz").exists()
    with pytest.raises(UsageError, match="cannot resume"):
        train(TrainOptions(decisions=5, out_dir=str(tmp_path / "c"), resume=str(tmp_path / "nope.zip"),
                           progress=False))


# --- the governed SC exit rule (sc_exit = "governed"): the second action and rl-early-exit ------------------
GOVERNED = {"sr": {"sc_exit": "governed"}}


def governed_env(**kwargs) -> SRMavEnv:
    """``SRMav-v0`` under the governed rule."""
    from sr_mav.config import SRMavConfig

    return SRMavEnv(SRMavConfig().replace(**GOVERNED), **kwargs)


def test_the_governed_env_has_two_actions_and_passes_the_checkers():
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = governed_env()
    assert env.action_space.shape == (2,) and env.observation_space.shape == (13,)
    gym_check(env, skip_render_check=True)
    sb3_check(env)


def test_the_governed_env_rewards_time_and_flies_the_early_exit_mission():
    """Largest step, level 8 rho_s: the early-exit governor at c = 8 (SC ends at T_est when the step fits)."""
    from sr_mav.config import SRMavConfig
    from sr_mav.sr.governors import EarlyExitGovernor
    from sr_mav.sr.mission import run_mission

    env = governed_env()
    obs, _ = env.reset(seed=4)
    assert obs[12] == pytest.approx(1.0)  # the whole path is left
    done, info, before = False, {}, env.path_p
    while not done:
        obs, reward, term, trunc, info = env.step(np.array([1.0, 1.0], np.float32))
        after = 0.0 if term else float(obs[12]) * env.path_p
        # the cycle's seconds, and the potential-based credit for the path it covered
        shaping = env.seconds_per_path * (before - GAMMA_SHAPING * after)
        assert reward == pytest.approx(-info["cycle_s"] + shaping, abs=1e-4)
        before, done = after, term or trunc
    assert info["reached_goal"] and info["safety_violations"] == 0
    mission = env.loop.summary(0.0)
    heuristic, _ = run_mission(EarlyExitGovernor(8.0), env.loop.seed, SRMavConfig().replace(**GOVERNED))
    assert mission.cycles == heuristic.cycles and mission.mission_time_s == heuristic.mission_time_s


def test_a_paper_policy_is_refused_by_rl_early_exit_and_the_other_way_round(tmp_path, tiny_model):
    from sr_mav.rl.policy import RLEarlyExitGovernor

    with pytest.raises(UsageError, match="needs 2.*trained under sc_exit"):
        RLEarlyExitGovernor(tiny_model[1])
    actor = NumpyActor([np.zeros((8, 13)), np.zeros((2, 8))], [np.zeros(8), np.zeros(2)],
                       {"format": FORMAT, "obs_scale": [1.0] * 12})
    actor.save(tmp_path / "governed.npz")
    with pytest.raises(UsageError, match="needs 1.*rl-early-exit"):
        RLGovernor(tmp_path / "governed.npz")
    assert RLEarlyExitGovernor(tmp_path / "governed.npz").times_exit


def test_the_shipped_early_exit_policy_flies_the_governed_rule_safely():
    from sr_mav.config import SRMavConfig
    from sr_mav.rl.policy import RLEarlyExitGovernor
    from sr_mav.sr.mission import run_mission

    governor = RLEarlyExitGovernor()
    assert governor.actor.meta["sc_exit"] == "governed"
    summary, _ = run_mission(governor, 0, SRMavConfig().replace(**GOVERNED))
    assert summary.reached_goal and summary.safety_violations == 0 and not summary.left_safe_set
    with pytest.raises(UsageError, match="needs \\[sr\\] sc_exit"):
        run_mission(governor, 0)


def test_eval_flies_both_rules_side_by_side():
    result = evaluate(["baseline", "baseline@governed", "early-exit"], [0], backend=Backend(workers=1), progress=False)
    g = result["governors"]
    assert [g[k]["sc_exit"] for k in ("baseline", "baseline@governed", "early-exit")] == ["paper", "governed",
                                                                                          "governed"]
    assert g["early-exit"]["mission_time_mean_s"] < 0.9 * g["baseline"]["mission_time_mean_s"]
    with pytest.raises(UsageError, match="governed only"):
        evaluate(["early-exit@paper"], [0], backend=Backend(workers=1), progress=False)
    with pytest.raises(UsageError, match="paper or governed"):
        evaluate(["baseline@fast"], [0], backend=Backend(workers=1), progress=False)


def test_a_list_of_attacks_is_drawn_per_episode_from_the_seeded_generator():
    env = SRMavEnv(attack="none,hijack")
    drawn = []
    for seed in range(8):
        env.reset(seed=seed)
        drawn.append(env.loop.fc.attack.name if env.loop.fc.attack else "none")
    assert set(drawn) == {"none", "hijack"}
    again = SRMavEnv(attack="none,hijack")
    again.reset(seed=5)
    assert (again.loop.fc.attack.name if again.loop.fc.attack else "none") == drawn[5]
    with pytest.raises(UsageError, match="unknown attack 'warp'"):
        SRMavEnv(attack="none,warp")


def test_a_training_shorter_than_learning_starts_is_refused_in_one_line():
    from sr_mav.rl.train import TrainOptions

    with pytest.raises(UsageError, match="300 decisions train nothing: .* learning_starts = 500"):
        TrainOptions(decisions=300).check()
    TrainOptions(decisions=501).check()
    TrainOptions(decisions=20, resume="model.zip").check()  # a resumed model has learnt already


def test_eval_names_its_units_and_under_attack_the_e1_criterion():
    from sr_mav.config import SRMavConfig
    from sr_mav.rl.evaluate import format_eval

    short = SRMavConfig().replace(mission={"goal": [1.3, 1.3, 1.3], "max_time_s": 30.0})
    plain = evaluate(["baseline"], [0], short, backend=Backend(workers=1), progress=False)
    hijack = evaluate(["baseline"], [0], short, attack="hijack", backend=Backend(workers=1), progress=False)
    assert (plain["criterion"], hijack["criterion"]) == ("rho_m", "E(1)")
    g = hijack["governors"]["baseline"]
    assert g["missions_above_rho_m"] == 1 and g["safety_violations"] >= 1 and g["left_safe_set"] == 0
    text = format_eval(hijack).splitlines()
    assert text[1].startswith("violation (attack hijack): a mission that left E(1); MC windows above rho_m are "
                              "the attack's expected effect")
    head, row = text[2], text[3].split()
    assert head.index("missions left E(1)") < head.index("MC windows above rho_m") < head.index("missions above")
    assert "viol." not in head and "left E1" not in head
    assert row[8:11] == ["0", str(g["safety_violations"]), "1"]  # left E(1), windows, missions above rho_m
    assert format_eval(plain).splitlines()[1].startswith("violation (no attack): an MC window above rho_m")
