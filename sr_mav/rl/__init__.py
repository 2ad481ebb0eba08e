"""The RL governor: the gymnasium env, SB3 SAC training, the exported actor, Monte-Carlo evaluation.

``SRMav-v0`` (``env``) is a thin adapter over the in-process mission of ``sr_mav.sr``, one decision per
SR cycle; ``train`` runs SAC on it; ``policy`` exports the actor to numpy and flies it as a governor
without torch (the shipped one is ``policies/sac_default.npz``); ``evaluate`` compares governors on
the same missions in parallel.

May import: ``sr_mav.sr``, ``sr_mav.control``, ``sr_mav.vehicle``, ``sr_mav.config``, ``sr_mav.errors``.
"""


def _register_envs() -> None:
    """``gym.make("SRMav-v0")`` after ``import sr_mav.rl`` (or ``gym.make("sr_mav.rl:SRMav-v0")``), as
    Gymnasium's own packages register. ``import sr_mav`` has registered them already (by an import hook that
    keeps gymnasium out of the processes that never use it); the same entries here are then a no-op, and keep
    this package's promise true on its own."""
    from gymnasium.envs import registration

    from sr_mav import _register_gym_env

    _register_gym_env(registration)


_register_envs()
