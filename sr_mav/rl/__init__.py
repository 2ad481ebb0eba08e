"""The RL governor: the gymnasium env, SB3 SAC training, the exported actor, Monte-Carlo evaluation.

``SRMav-v0`` (``env``) is a thin adapter over the in-process mission of ``sr_mav.sr``, one decision per
SR cycle; ``train`` runs SAC on it; ``policy`` exports the actor to numpy and flies it as a governor
without torch (the shipped one is ``policies/sac_default.npz``); ``evaluate`` compares governors on
the same missions in parallel.

May import: ``sr_mav.sr``, ``sr_mav.control``, ``sr_mav.vehicle``, ``sr_mav.config``, ``sr_mav.errors``.
"""
