"""rl-zoo3 hyperparameters of TQC on the SRMav envs: ``python -m rl_zoo3.train --algo tqc --gym-packages sr_mav
--env SRMav-v0 --conf-file sr_mav.rl.zoo.tqc`` (docs/rl.md)."""

from sr_mav.rl.zoo import for_every_env, off_policy

hyperparams = for_every_env(off_policy())
