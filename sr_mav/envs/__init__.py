"""Gymnasium environments over the SR core; ``import sr_mav`` registers ``SRMav-v0``."""

from sr_mav.envs.sr_env import SRMavEnv

__all__ = ["SRMavEnv"]
