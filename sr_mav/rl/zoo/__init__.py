"""rl-zoo3 hyperparameter files for the SRMav envs, one module per algorithm (``--conf-file sr_mav.rl.zoo.sac``).

Each module's ``hyperparams`` maps every id of :data:`sr_mav.GYM_ENVS` to the settings ``sr-mav train`` uses
(:class:`sr_mav.rl.train.TrainOptions`, :func:`sr_mav.rl.train.build_model`), so a zoo run and ``sr-mav train
--algo NAME`` train the same thing. docs/rl.md has the verbatim commands.
"""

from __future__ import annotations

from sr_mav import GYM_ENVS
from sr_mav.rl.train import TrainOptions

DEFAULTS = TrainOptions()


def for_every_env(settings: dict) -> dict[str, dict]:
    """The same settings under each env id (rl-zoo3 looks a file's hyperparameters up by the env id)."""
    return {env_id: dict(settings) for env_id in GYM_ENVS}


def off_policy(**extra) -> dict:
    """SAC's, TD3's and TQC's settings: the paper's 2 x 256 networks and ``sr-mav train``'s defaults."""
    return {"n_timesteps": DEFAULTS.decisions, "policy": "MlpPolicy", "learning_rate": DEFAULTS.learning_rate,
            "buffer_size": DEFAULTS.buffer_size, "batch_size": DEFAULTS.batch_size, "gamma": DEFAULTS.gamma,
            "learning_starts": DEFAULTS.learning_starts, "train_freq": DEFAULTS.train_freq,
            "gradient_steps": DEFAULTS.gradient_steps, "policy_kwargs": "dict(net_arch=[256, 256])", **extra}
