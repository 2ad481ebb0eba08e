"""The trained actor as plain numpy: export from SB3 SAC, load, and run as a :class:`Governor`.

The companion and the CLI fly the policy without SB3 or torch: a SAC actor evaluated deterministically
is ``tanh(W_mu relu(W_2 relu(W_1 obs + b_1) + b_2) + b_mu)``, computed here in float32 like torch.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np

from sr_mav.control.sets import max_step_p
from sr_mav.errors import UsageError
from sr_mav.sr.governors import Governor, GovernorInput, Shield, alpha_from_action

FORMAT = "sr-mav-actor/1"
SHIPPED = "sac_default.npz"


class NumpyActor:
    """A ReLU MLP with a tanh output: the deterministic SAC actor."""

    def __init__(self, weights: list[np.ndarray], biases: list[np.ndarray], meta: dict):
        self.weights = [np.ascontiguousarray(w, dtype=np.float32) for w in weights]
        self.biases = [np.ascontiguousarray(b, dtype=np.float32) for b in biases]
        self.meta = meta
        self.obs_dim = self.weights[0].shape[1]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        h = np.asarray(obs, dtype=np.float32)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = np.maximum(h @ w.T + b, np.float32(0.0))
        return np.tanh(h @ self.weights[-1].T + self.biases[-1])

    def save(self, path: str | Path) -> None:
        arrays = {f"w{i}": w for i, w in enumerate(self.weights)} | {f"b{i}": b for i, b in enumerate(self.biases)}
        np.savez_compressed(path, meta=np.array(json.dumps(self.meta)), **arrays)


def export_actor(model, meta: dict) -> NumpyActor:
    """The numpy copy of an SB3 SAC model's actor (``latent_pi`` Linear/ReLU stack, then ``mu``)."""
    import torch

    layers = [m for m in model.actor.latent_pi if isinstance(m, torch.nn.Linear)] + [model.actor.mu]
    weights = [layer.weight.detach().cpu().numpy() for layer in layers]
    biases = [layer.bias.detach().cpu().numpy() for layer in layers]
    return NumpyActor(weights, biases, {"format": FORMAT, **meta})


def load_actor(path: str | Path | None = None) -> NumpyActor:
    """Load an exported actor (the shipped one if ``path`` is None); bad files are a one-line error."""
    try:
        if path is None:
            source = resources.files("sr_mav.rl.policies").joinpath(SHIPPED)
            with resources.as_file(source) as real:
                return _read(real)
        return _read(Path(path))
    except UsageError:
        raise
    except FileNotFoundError:
        raise UsageError(f"policy file {path or SHIPPED} not found") from None
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's input
        raise UsageError(f"policy file {path or SHIPPED} is not an sr-mav policy "
                         f"({type(exc).__name__}: {exc})") from None


def _read(path: Path) -> NumpyActor:
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        if meta.get("format") != FORMAT:
            raise UsageError(f"policy file {path} has format {meta.get('format')!r}, expected {FORMAT!r}")
        n = sum(1 for k in data.files if k.startswith("w"))
        actor = NumpyActor([data[f"w{i}"] for i in range(n)], [data[f"b{i}"] for i in range(n)], meta)
    if actor.weights[-1].shape[0] != 1:
        raise UsageError(f"policy file {path} has {actor.weights[-1].shape[0]} actions, the governor needs 1")
    return actor


class RLGovernor(Governor):
    """The SAC policy as a governor: observation ``x_hat - x_sp`` scaled as in ``SRMav-v0``, action mapped
    to alpha, then the safety shield.

    :param path: an exported actor (``.npz``); the shipped policy if None
    """

    name = "rl"

    def __init__(self, path: str | Path | None = None):
        self.actor = load_actor(path)
        meta = self.actor.meta
        self.obs_scale = np.asarray(meta["obs_scale"], dtype=np.float64)
        if self.actor.obs_dim != self.obs_scale.size or self.obs_scale.size != 12:
            raise UsageError(f"policy {path or SHIPPED} was trained for {self.actor.obs_dim} observations; "
                             f"this sr-mav observes 12 (x_hat - x_sp)")
        self.shield = Shield(float(meta.get("shield_margin", 0.15)))

    def alpha(self, inp: GovernorInput) -> float:
        obs = inp.error / self.obs_scale
        action = float(self.actor(obs)[0])
        return self.shield(alpha_from_action(action, max_step_p(inp.rho_s, inp.rho_m)), inp)
