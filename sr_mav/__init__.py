"""sr-mav: software rejuvenation for quadrotors, as a MAVLink SITL bridge.

The pure core (plant, control, SR state machine, governors) lives here; ``sim/`` and ``companion/``
wrap it in processes.
"""

__version__ = "0.1.0"


def _register_envs() -> None:
    try:
        from gymnasium.envs.registration import register, registry
    except ModuleNotFoundError:  # gymnasium is a dependency; tolerate a partial install
        return
    if "SRMav-v0" not in registry:
        register(id="SRMav-v0", entry_point="sr_mav.envs:SRMavEnv")


_register_envs()
