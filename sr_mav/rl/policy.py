"""The trained actor as plain numpy: export from SB3 (SAC, TD3, TQC, PPO), load, and run as a :class:`Governor`.

The companion and the CLI fly the policy without SB3 or torch: a SAC actor evaluated deterministically
is ``tanh(W_mu relu(W_2 relu(W_1 obs + b_1) + b_2) + b_mu)``, computed here in float32 like torch (PPO's:
the same stack with its output clipped to [-1, 1] instead of squashed).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np

from sr_mav.control.sets import max_step_p
from sr_mav.errors import UsageError
from sr_mav.sr.governors import (
    Governor,
    GovernorInput,
    Shield,
    alpha_from_action,
    exit_level_from_action,
    step_from_action,
)
from sr_mav.sr.sc_exit import admitted_steps

FORMAT = "sr-mav-actor/1"
SHIPPED = "sac_default.npz"
SHIPPED_EARLY_EXIT = "sac_early_exit.npz"
"""The policy of ``--governor rl-early-exit`` (trained under ``sc_exit = "governed"``, docs/rl.md)."""


class NumpyActor:
    """A ReLU MLP with a tanh output: the deterministic SAC actor."""

    def __init__(self, weights: list[np.ndarray], biases: list[np.ndarray], meta: dict):
        self.weights = [np.ascontiguousarray(w, dtype=np.float32) for w in weights]
        self.biases = [np.ascontiguousarray(b, dtype=np.float32) for b in biases]
        self.meta = meta
        self.obs_dim = self.weights[0].shape[1]
        self.clip = meta.get("output", "tanh") == "clip"
        """PPO's actor: its mean clipped to [-1, 1] (SAC, TQC and TD3 squash with tanh)."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        h = np.asarray(obs, dtype=np.float32)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = np.maximum(h @ w.T + b, np.float32(0.0))
        out = h @ self.weights[-1].T + self.biases[-1]
        return np.clip(out, np.float32(-1.0), np.float32(1.0)) if self.clip else np.tanh(out)

    def save(self, path: str | Path) -> None:
        arrays = {f"w{i}": w for i, w in enumerate(self.weights)} | {f"b{i}": b for i, b in enumerate(self.biases)}
        np.savez_compressed(path, meta=np.array(json.dumps(self.meta)), **arrays)


def export_actor(model, meta: dict) -> NumpyActor:
    """The numpy copy of an SB3 model's deterministic actor: SAC's and TQC's ``latent_pi`` then ``mu`` (tanh
    squashed), TD3's ``mu`` stack (ending in tanh), PPO's ``policy_net`` then ``action_net`` (its mean, clipped
    to the action space: ``"output": "clip"``). The hidden layers are ReLU (:func:`sr_mav.rl.train.build_model`)."""
    import torch

    def linear(modules) -> list:
        return [m for m in modules if isinstance(m, torch.nn.Linear)]

    policy = model.policy
    output = "tanh"
    if hasattr(policy, "mlp_extractor"):  # PPO
        layers = linear(policy.mlp_extractor.policy_net) + [policy.action_net]
        output = "clip"
    elif hasattr(model.actor, "latent_pi"):  # SAC, TQC
        layers = linear(model.actor.latent_pi) + [model.actor.mu]
    else:  # TD3: mu is the whole Linear/ReLU/.../Tanh stack
        layers = linear(model.actor.mu)
    weights = [layer.weight.detach().cpu().numpy() for layer in layers]
    biases = [layer.bias.detach().cpu().numpy() for layer in layers]
    return NumpyActor(weights, biases, {"format": FORMAT, "output": output, **meta})


def load_actor(path: str | Path | None = None, shipped: str = SHIPPED, actions: int = 1) -> NumpyActor:
    """Load an exported actor (the shipped one if ``path`` is None); bad files are a one-line error."""
    try:
        if path is None:
            source = resources.files("sr_mav.rl.policies").joinpath(shipped)
            with resources.as_file(source) as real:
                return _read(real, actions)
        return _read(Path(path), actions)
    except UsageError:
        raise
    except FileNotFoundError:
        raise UsageError(f"policy file {path or shipped} not found") from None
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's input
        raise UsageError(f"policy file {path or shipped} is not an sr-mav policy "
                         f"({type(exc).__name__}: {exc})") from None


def _read(path: Path, actions: int) -> NumpyActor:
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        if meta.get("format") != FORMAT:
            raise UsageError(f"policy file {path} has format {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("output", "tanh") not in ("tanh", "clip"):
            raise UsageError(f"policy file {path} has output {str(meta.get('output'))[:40]!r}, expected 'tanh' or "
                             "'clip'")
        n = sum(1 for k in data.files if k.startswith("w"))
        actor = NumpyActor([data[f"w{i}"] for i in range(n)], [data[f"b{i}"] for i in range(n)], meta)
    if actor.weights[-1].shape[0] != actions:
        raise UsageError(f"policy file {path} has {actor.weights[-1].shape[0]} actions, the governor needs "
                         f"{actions}" + (" (a policy trained under sc_exit = \"governed\" is for --governor "
                                         "rl-early-exit)" if actions == 1 else " (trained under sc_exit = "
                                         "\"paper\"? that is --governor rl)"))
    return actor


class RLGovernor(Governor):
    """The SAC policy as a governor: observation ``x_hat - x_sp`` scaled as in ``SRMav-v0``, action mapped
    to alpha, then the safety shield.

    :param path: an exported actor (``.npz``); the shipped policy if None
    """

    name = "rl"
    shipped = SHIPPED
    observations = 12
    actions = 1

    def __init__(self, path: str | Path | None = None):
        self.actor = load_actor(path, self.shipped, self.actions)
        meta = self.actor.meta
        self.obs_scale = np.asarray(meta["obs_scale"], dtype=np.float64)
        if self.actor.obs_dim != self.observations or self.obs_scale.size != 12:
            raise UsageError(f"policy {path or self.shipped} was trained for {self.actor.obs_dim} observations; "
                             f"--governor {self.name} observes {self.observations}")
        margin = meta.get("shield_margin")
        self.shield = Shield(None if margin is None else float(margin), widen_to_design=True)
        self.path_p = float(meta.get("path_p", 1.0))

    def _action(self, inp: GovernorInput) -> np.ndarray:
        obs = inp.error / self.obs_scale
        if self.observations == 13:
            obs = np.append(obs, inp.remaining_p / self.path_p)
        return self.actor(obs)

    def alpha(self, inp: GovernorInput) -> float:
        action = float(self._action(inp)[0])
        return self.shield(alpha_from_action(action, max_step_p(inp.rho_s, inp.rho_m)), inp)


class RLEarlyExitGovernor(RLGovernor):
    """The SAC policy trained under ``sc_exit = "governed"``: the step (shielded, then bounded by the rule) and
    the next SC's exit level, from one forward pass (``SRMav-v0`` with the governed rule, docs/rl.md)."""

    name = "rl-early-exit"
    times_exit = True
    shipped = SHIPPED_EARLY_EXIT
    observations = 13
    actions = 2

    def decide(self, inp: GovernorInput) -> tuple[float, float | None]:
        """The step as a fraction of the range the rule admits (as in the env), and the exit level."""
        action = self._action(inp)
        alpha = step_from_action(float(action[0]), *admitted_steps(inp))
        return alpha, exit_level_from_action(float(action[1]), inp.rho_s)
