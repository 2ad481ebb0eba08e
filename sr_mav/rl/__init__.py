"""The RL governor: the gymnasium env, SB3 SAC training, the exported actor, Monte-Carlo evaluation.

``SRMav-v0`` (``env``) is a thin adapter over the in-process mission of ``sr_mav.sr``, one decision per
SR cycle; ``train`` runs SAC on it; ``policy`` exports the actor to numpy and flies it as a governor
without torch (the shipped one is ``policies/sac_default.npz``); ``evaluate`` compares governors on
the same missions in parallel.

May import: ``sr_mav.sr``, ``sr_mav.control``, ``sr_mav.vehicle``, ``sr_mav.config``, ``sr_mav.errors``.
"""


def _register_envs() -> None:
    """``gym.make("SRMav-v0")`` after ``import sr_mav.rl`` (or ``gym.make("sr_mav.rl:SRMav-v0")``), as
    Gymnasium's own packages register. ``import sr_mav`` has registered it already (by an import hook that
    keeps gymnasium out of the processes that never use it); the same entry here is then a no-op, and keeps
    this package's promise true on its own."""
    from gymnasium.envs.registration import register, registry

    if "SRMav-v0" not in registry:
        register(id="SRMav-v0", entry_point="sr_mav.rl.env:SRMavEnv")


_register_envs()
