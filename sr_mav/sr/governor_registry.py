"""The governors by name: what ``--governor`` accepts, and how each is built.

Entry points are ``"module:Class"`` strings imported when a governor is made, the way Gymnasium registers
environments: listing the names (the CLI's parser, ``--help``) imports neither numpy nor the governors.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from sr_mav.errors import UsageError


@dataclass(frozen=True)
class GovernorSpec:
    """How to build a registered governor: a class, or ``"module:Class"`` imported on first use."""

    entry_point: type | str
    takes_policy: bool = False
    """True if the governor loads a trained policy (``--policy``)."""

    def load(self) -> type:
        if not isinstance(self.entry_point, str):
            return self.entry_point
        module, _, attr = self.entry_point.partition(":")
        return getattr(importlib.import_module(module), attr)


_REGISTRY: dict[str, GovernorSpec] = {}


def register_governor(name: str, entry_point: type | str, takes_policy: bool = False) -> None:
    """Make a governor available by name to ``make_governor`` and every ``--governor`` option.

    A string entry point (``"package.module:Class"``) is imported only when the governor is made, the way
    Gymnasium registers environments: this module never imports the packages that build on it.
    """
    if name in _REGISTRY:
        raise ValueError(f"governor {name!r} is already registered")
    _REGISTRY[name] = GovernorSpec(entry_point, takes_policy)


register_governor("conservative", "sr_mav.sr.governors:ConservativeGovernor")
register_governor("baseline", "sr_mav.sr.governors:BaselineGovernor")
register_governor("analytic", "sr_mav.sr.governors:AnalyticGovernor")
register_governor("early-exit", "sr_mav.sr.governors:EarlyExitGovernor")
# The SAC policy's numpy actor lives with its training in sr_mav.rl.
register_governor("rl", "sr_mav.rl.policy:RLGovernor", takes_policy=True)
register_governor("rl-early-exit", "sr_mav.rl.policy:RLEarlyExitGovernor", takes_policy=True)


def governor_spec(name: str) -> GovernorSpec:
    """The registration of ``name`` (a :class:`UsageError` if none)."""
    if name not in _REGISTRY:
        raise UsageError(f"unknown governor {name!r} (choose from: {', '.join(_REGISTRY)})")
    return _REGISTRY[name]


def governor_names() -> tuple[str, ...]:
    """The registered governor names, in registration order."""
    return tuple(_REGISTRY)


def make_governor(name: str, policy: str | None = None):
    """A governor by its CLI name (``rl`` loads ``policy`` or the shipped one); an unknown name is a
    one-line :class:`UsageError`."""
    spec = _REGISTRY.get(name)
    if spec is None:
        raise UsageError(f"unknown governor {name!r} (choose from: {', '.join(_REGISTRY)})")
    if spec.takes_policy:
        return spec.load()(policy)
    if policy is not None:
        raise UsageError("--policy applies to the governors that fly a trained policy: "
                         + ", ".join(n for n, spec in _REGISTRY.items() if spec.takes_policy))
    return spec.load()()
