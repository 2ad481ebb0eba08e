"""rl-zoo3 hyperparameters of SAC on the SRMav envs: ``python -m rl_zoo3.train --algo sac --gym-packages sr_mav
--env SRMav-v0 --conf-file sr_mav.rl.zoo.sac`` (docs/rl.md)."""

from sr_mav.rl.zoo import for_every_env, off_policy

hyperparams = for_every_env(off_policy())
