"""sr-mav: software rejuvenation for quadrotors, as a MAVLink SITL bridge.

The subpackages are the architecture, each depending only on those before it: ``vehicle`` (airframe,
dynamics, plant, sensors) <- ``control`` (LQR, observer, sets, design, flight software) <- ``sr`` (SR
state machine, supervisor, governors, FC core, in-process mission) <- ``mavlink`` / ``logs`` / ``rl``
<- ``campaign`` <- ``cli``; ``backends`` (a process pool or Ray, for many missions or trainings) stands
apart, used by ``rl``, ``campaign`` and ``cli``. ``sim/`` and ``companion/`` wrap the core in processes.

``import sr_mav`` registers the gymnasium envs of :data:`GYM_ENVS` (``gym.make("SRMav-v0")``) without
importing gymnasium: at once if gymnasium is already imported, else as soon as it is.
"""

import sys as _sys

__version__ = "0.1.0"


GYM_ENVS: dict[str, dict] = {
    "SRMav-v0": {},
    "SRMavGoverned-v0": {"sc_exit": "governed"},
    "SRMavAttacked-v0": {"attack": "none,hijack,freeze,spoof"},
}
"""The env ids and the ``SRMavEnv`` kwargs each stands for: the paper's rule (the agent chooses the step), the
governed SC exit (it also times the exit, rewarded by mission time), and training under attack (one of no
attack, hijack, freeze and spoof drawn per episode). Any kwarg of ``SRMavEnv`` can be added or overridden in
``gym.make(id, **kwargs)``; docs/rl.md."""
_GYM_ENTRY = "sr_mav.rl.env:SRMavEnv"
_GYM_REGISTRATION = "gymnasium.envs.registration"


def _register_gym_env(registration) -> None:
    """Put :data:`GYM_ENVS` in gymnasium's registry by their string entry point: nothing of ``sr_mav.rl`` (nor
    torch) is imported until ``gym.make`` builds an env."""
    for env_id, kwargs in GYM_ENVS.items():
        if env_id not in registration.registry:
            registration.register(id=env_id, entry_point=_GYM_ENTRY, kwargs=dict(kwargs))


class _GymRegistrationHook:
    """A one-shot import hook: when ``gymnasium.envs.registration`` has been executed (by whoever imports
    gymnasium, before or after ``sr_mav``), register the envs and leave ``sys.meta_path``. Importing
    gymnasium costs about 0.3 s, which the processes of ``sr-mav fly`` (which all import ``sr_mav``) and the
    log tools do not pay."""

    def find_spec(self, name, path=None, target=None):
        if name != _GYM_REGISTRATION:
            return None
        _sys.meta_path.remove(self)
        for finder in _sys.meta_path:
            find = getattr(finder, "find_spec", None)
            spec = find(name, path, target) if find else None
            if spec is not None:
                break
        else:
            return None
        execute = spec.loader.exec_module

        def exec_module(module):
            execute(module)
            _register_gym_env(module)

        spec.loader.exec_module = exec_module  # this spec's own loader: the module keeps its usual __loader__
        return spec


def _install_gym_registration() -> None:
    """``import sr_mav`` registers the envs at once if gymnasium is imported, else when it is."""
    registration = _sys.modules.get(_GYM_REGISTRATION)
    if registration is not None and hasattr(registration, "register"):
        _register_gym_env(registration)
    elif not any(isinstance(f, _GymRegistrationHook) for f in _sys.meta_path):
        _sys.meta_path.insert(0, _GymRegistrationHook())


_install_gym_registration()
