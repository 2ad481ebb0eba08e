"""sr-mav: software rejuvenation for quadrotors, as a MAVLink SITL bridge.

The subpackages are the architecture, each depending only on those before it: ``vehicle`` (airframe,
dynamics, plant, sensors) <- ``control`` (LQR, observer, sets, design, flight software) <- ``sr`` (SR
state machine, supervisor, governors, FC core, in-process mission) <- ``mavlink`` / ``logs`` / ``rl``
<- ``cli``. ``sim/`` and ``companion/`` wrap the core in processes.
"""

__version__ = "0.1.0"


def _register_envs() -> None:
    try:
        from gymnasium.envs.registration import register, registry
    except ModuleNotFoundError:  # gymnasium is a dependency; tolerate a partial install
        return
    if "SRMav-v0" not in registry:
        register(id="SRMav-v0", entry_point="sr_mav.rl.env:SRMavEnv")


_register_envs()
