"""rl-zoo3 hyperparameters of PPO on the SRMav envs: ``python -m rl_zoo3.train --algo ppo --gym-packages sr_mav
--env SRMav-v0 --conf-file sr_mav.rl.zoo.ppo`` (docs/rl.md). ReLU networks of 2 x 256, as ``sr-mav train --algo
ppo`` builds them (its actor exports to the numpy governor)."""

from sr_mav.rl.zoo import DEFAULTS, for_every_env

hyperparams = for_every_env({
    "n_timesteps": DEFAULTS.decisions, "policy": "MlpPolicy", "learning_rate": DEFAULTS.learning_rate,
    "gamma": DEFAULTS.gamma, "n_steps": 2048, "batch_size": DEFAULTS.batch_size,
    "policy_kwargs": "dict(net_arch=dict(pi=[256, 256], vf=[256, 256]), activation_fn=nn.ReLU)",
})
