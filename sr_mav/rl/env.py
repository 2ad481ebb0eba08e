"""``SRMav-v0``: the paper's MDP, one step per SR cycle, over the same loop the FC and companion run.

* observation: ``x_hat - x_sp`` at the decision (the estimate the companion sees), each component
  divided by its extent on E(rho_m), so |obs_i| <= 1 while the estimate is inside E(rho_m);
* action: a in [-1, 1], mapped linearly onto ``alpha in [0, sqrt(rho_s) + sqrt(rho_m)]`` (the largest
  step any safe governor can take), then clipped by the safety shield (:class:`sr_mav.sr.governors.Shield`);
* reward (paper): ``-r_mpn - ||x_k - x_goal||_P^2``, r_mpn the largest ``||x - x_sp||_P^2`` on ground
  truth during the cycle, x_k the true state when the cycle ends; ``r_mpn = 10`` if the vehicle became
  unstable (``||x - x_sp||_P^2 > 10``), which terminates the episode; an optional ``time_weight`` adds
  ``-time_weight * cycle seconds``;
* termination: instability or the goal reached; truncation: ``max_cycles`` decisions or the mission
  time limit.

Under ``[sr] sc_exit = "governed"`` (docs/rl.md, the early-exit governor) the agent also times the next SC
exit: the observation adds the path left (``||x_goal - x_sp||_P`` over the whole path's), the action adds a
second component mapped onto the exit level ``c rho_s`` (:func:`~sr_mav.sr.governors.exit_level_from_action`),
the step is the first action's fraction of the range the rule admits (:func:`~sr_mav.sr.sc_exit.admitted_steps`:
-1 the shortest, +1 the largest), and the reward is the time:
``-cycle seconds - VIOLATION_WEIGHT * max(B / rho_m - 1, 0)`` (B the cycle's B point on ground truth: the MC
start the governor answers for, not an attacker's excursion after it) plus a potential-based credit for the path
covered (``seconds_per_path``), so the return is minus the mission time (up to the constant potential of the
start) while no window leaves E(rho_m) on ground truth.
"""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np

from sr_mav.config import SRMavConfig, load_config
from sr_mav.control.design import build_design
from sr_mav.control.sets import max_step_p, pnorm
from sr_mav.errors import ConfigError
from sr_mav.rl.render import RENDER_MODES, MissionRenderer
from sr_mav.sr.attacks import make_attack
from sr_mav.sr.governors import Shield, alpha_from_action, exit_level_from_action, step_from_action
from sr_mav.sr.mission import MissionLoop
from sr_mav.sr.sc_exit import SCExitRule, admitted_steps
from sr_mav.sr.wire import wire_round

#: Observation bound: a state still inside the termination level 10 is within sqrt(10 / rho_m) ~ 32.
OBS_LIMIT = 1000.0
#: ``governed``: seconds of reward lost per unit of ``B / rho_m - 1`` above rho_m (0.1 % above: 0.01 s).
VIOLATION_WEIGHT = 10.0
#: ``governed``: the discount the path potential is shaped with (SB3 SAC's default gamma, ``TrainOptions``).
GAMMA_SHAPING = 0.99


MAX_NOISE_LEVELS = 16


def noise_levels(noise: float | str | list | None) -> list[float]:
    """``noise`` as a list of sigmas (empty: the configuration's); a bad entry is one ConfigError line."""
    if noise is None:
        return []
    values = noise.split(",") if isinstance(noise, str) else noise if isinstance(noise, list) else [noise]
    if not values or len(values) > MAX_NOISE_LEVELS:
        raise ConfigError(f"noise: 1 to {MAX_NOISE_LEVELS} levels, got {len(values)}")
    out = []
    for value in values:
        try:
            sigma = float(value.strip() if isinstance(value, str) else value)
        except (TypeError, ValueError):
            raise ConfigError(f"noise: {str(value)[:40]!r} is not a number (metres)") from None
        if isinstance(value, bool) or not math.isfinite(sigma) or sigma < 0:
            raise ConfigError(f"noise: {str(value)[:40]!r} must be a finite sigma >= 0 (metres)")
        out.append(sigma)
    return out


def env_config(config: SRMavConfig | str | dict | None, noise: float | None = None,
               sc_exit: str | None = None) -> SRMavConfig:
    """The env's configuration from plain values (a bad one is a :class:`~sr_mav.errors.ConfigError` line)."""
    if config is None:
        config = SRMavConfig()
    elif isinstance(config, (str, Path)):
        config = load_config(config)
    elif isinstance(config, dict):
        config = SRMavConfig().replace(**config)
    elif not isinstance(config, SRMavConfig):
        raise ConfigError(f"config must be an SRMavConfig, a file path or a dict of sections, got "
                          f"{type(config).__name__}")
    if noise is not None:
        config = config.replace(noise={"sigma": noise})
    if sc_exit is not None:
        config = config.replace(sr={"sc_exit": sc_exit})
    return config


def observation_scale(p: np.ndarray, rho_m: float) -> np.ndarray:
    """Per-component divisor of ``x_hat - x_sp``: its extent ``sqrt(rho_m (P^-1)_ii)`` on E(rho_m)."""
    return np.sqrt(rho_m * np.diag(np.linalg.inv(p)))


class SRMavEnv(gym.Env):
    """One episode = one mission (1,1,1) -> (5,5,5); one step = one SR cycle.

    Every argument is a plain value, so ``gym.make(id, **kwargs)``, an rl-zoo3 ``env_kwargs`` or a YAML file
    can set it.

    :param config: configuration: an :class:`SRMavConfig`, the path of a TOML or JSON file, or a dict of
        sections as a file holds them (``{"sr": {"rho_m": 0.02}}``); the reference by default
    :param attack: attack during MC windows (``hijack``, ``freeze``, ``spoof``) or None; a comma-separated list
        (``none,hijack,freeze,spoof``) draws one per episode, uniformly, from the env's seeded generator
    :param noise: position noise std (m), overriding the config; a list (or comma-separated text) of them draws
        one per episode, like ``attack``
    :param sc_exit: ``paper`` or ``governed`` (the agent also times the SC exit), overriding the config
    :param max_cycles: truncation limit in decisions
    :param shield: clip unsafe steps (on by default; off only to study the raw policy)
    :param shield_margin: the shield keeps the estimate in E((1 - margin) rho_m)
    :param time_weight: extra reward ``-time_weight * cycle seconds`` (0 = the paper's reward)
    :param render_mode: None, ``rgb_array`` (the mission so far as an image: :mod:`sr_mav.rl.render`),
        ``ansi`` (one line of text per decision) or ``human`` (that line printed at every step)
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4}

    def __init__(self, config: SRMavConfig | str | dict | None = None, attack: str | None = None,
                 noise: float | str | list | None = None, sc_exit: str | None = None, max_cycles: int = 150,
                 shield: bool = True, shield_margin: float | None = None, time_weight: float = 0.0,
                 render_mode: str | None = None):
        levels = noise_levels(noise)
        config = env_config(config, levels[0] if levels else None, sc_exit)
        self.designs = [build_design(config)] + [build_design(config.replace(noise={"sigma": sigma}))
                                                 for sigma in levels[1:]]
        """Per noise level (one drawn per episode when there are several), its design (the sensors' noise is the
        design's configuration's); the first is :attr:`design`."""
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode {render_mode!r}: choose from None, {', '.join(RENDER_MODES)}")
        self.render_mode = render_mode
        self.renderer: MissionRenderer | None = None
        self.design = self.designs[0]
        sr = config.sr
        self.attack_names = [name.strip() for name in (attack or "none").split(",")]
        for name in self.attack_names:
            make_attack(name, self.design)  # validate the names now
        self.max_cycles = int(max_cycles)
        self.time_weight = float(time_weight)
        self.alpha_max = max_step_p(sr.rho_s, sr.rho_m)
        self.obs_scale = observation_scale(self.design.p, sr.rho_m)
        self.rho_terminate = sr.rho_terminate
        self.rho_s, self.rho_m = sr.rho_s, sr.rho_m
        self.governed = sr.sc_exit == "governed"
        """The agent also times the SC exit (a second action) and is rewarded by time."""
        self.path_p = pnorm(self.design.goal_state - self.design.start_state, self.design.p)
        t = self.design.ticks
        self.seconds_per_path = ((t.n_est + t.n_mc + t.n_rb) * t.dt_control_s
                                 / (math.sqrt(SCExitRule.from_design(self.design).step_level) - math.sqrt(sr.rho_s)))
        """``governed`` shaping: the potential is ``-seconds_per_path * ||x_goal - x_sp||_P``, the shortest cycle
        per step of the analytic bound from E(rho_s) (33 s per unit): the agent is credited for path at once,
        and potential-based shaping leaves the optimal policy unchanged (Ng et al., 1999)."""
        self.shield_margin = sr.step_margin if shield_margin is None else float(shield_margin)
        self.shield = Shield(self.shield_margin) if shield else None
        n_obs, n_act = (13, 2) if self.governed else (12, 1)
        self.observation_space = gym.spaces.Box(-OBS_LIMIT, OBS_LIMIT, shape=(n_obs,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        self.loop: MissionLoop | None = None
        self._cycles = 0
        self._last_tick = 0

    def _observation(self) -> np.ndarray:
        error = wire_round(self.loop.fc.estimate) - self.loop.sup.setpoint
        obs = error / self.obs_scale
        if self.governed:
            obs = np.append(obs, pnorm(self.loop.sup.goal - self.loop.sup.setpoint, self.design.p) / self.path_p)
        return np.clip(obs, -OBS_LIMIT, OBS_LIMIT).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mission_seed = int(self.np_random.integers(0, 2**31 - 1))
        name = self.attack_names[int(self.np_random.integers(len(self.attack_names)))] if len(
            self.attack_names) > 1 else self.attack_names[0]
        design = self.designs[int(self.np_random.integers(len(self.designs)))] if len(self.designs) > 1 else self.design
        self.attack_name = name
        attack = make_attack(name, design)
        self.loop = MissionLoop(design, mission_seed, attack, "rl-early-exit" if self.governed else "rl",
                                times_exit=self.governed)
        self._cycles = 0
        if self.shield is not None:
            self.shield.interventions = self.shield.decisions = 0
        status = self.loop.advance()
        self._last_tick = self.loop.fc.tick
        if status != "decision":  # cannot happen with a sane config: the first CP comes after T_est
            raise RuntimeError(f"mission ended before its first decision ({status})")
        if self.render_mode is not None:
            self.renderer = MissionRenderer(self.design, name)
            self.renderer.record(self.loop, None, "decision")
            if self.render_mode == "human":
                self.render()
        return self._observation(), {"mission_seed": mission_seed}

    def step(self, action):
        loop = self.loop
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        before = loop.pending.remaining_p if self.governed else 0.0  # ||x_goal - x_sp||_P before the step
        if self.governed:  # the step as a fraction of the range the rule admits (the rule is the shield)
            requested = alpha = step_from_action(action[0], *admitted_steps(loop.pending))
            level = exit_level_from_action(action[1], self.rho_s)
        else:
            requested = alpha_from_action(action[0], self.alpha_max)
            alpha = self.shield(requested, loop.pending) if self.shield is not None else requested
            level = None
        loop.decide(alpha, level)
        status = loop.advance()
        self._cycles += 1
        fc = loop.fc
        r_mpn = self.rho_terminate if status == "terminated" else loop.cycle_max_pnorm
        dist = fc.monitor.pnorm2(fc.truth, self.design.goal_state)
        cycle_s = (fc.tick - self._last_tick) * self.design.ticks.dt_control_s
        self._last_tick = fc.tick
        if self.governed:  # the time, the violations, and the potential-based credit for the path covered
            remaining = 0.0 if status == "done" else pnorm(loop.sup.goal - loop.sup.setpoint, self.design.p)
            shaping = self.seconds_per_path * (before - GAMMA_SHAPING * remaining)
            # the MC start on ground truth (the B point) is the governor's; the rest of an attacked window is not
            start = self.rho_terminate if status == "terminated" else fc.monitor.b_points[-1]
            reward = -cycle_s - VIOLATION_WEIGHT * max(start / self.rho_m - 1.0, 0.0) + shaping
        else:
            reward = -r_mpn - dist - self.time_weight * cycle_s
        terminated = status in ("done", "terminated")
        truncated = not terminated and (status == "timeout" or self._cycles >= self.max_cycles)
        info = {"alpha": alpha, "alpha_requested": requested, "exit_level": level, "shielded": alpha < requested,
                "r_mpn": r_mpn, "cycle_s": cycle_s, "status": status}
        if terminated or truncated:
            summary = loop.summary(0.0)
            info.update(attack=self.attack_name, reached_goal=summary.reached_goal,
                        mission_time_s=summary.mission_time_s,
                        cycles=summary.cycles, safety_violations=summary.safety_violations,
                        left_safe_set=summary.left_safe_set,
                        shield_interventions=self.shield.interventions if self.shield else 0)
        obs = self._observation() if math.isfinite(reward) else np.zeros(self.observation_space.shape, np.float32)
        if self.renderer is not None:
            self.renderer.record(loop, alpha, status)
            if self.render_mode == "human":
                self.render()
        return obs, float(reward), terminated, truncated, info

    def render(self):
        """``rgb_array``: the image of the mission so far; ``ansi``: its last line; ``human``: that line printed
        (headless: a SITL tool is run over SSH as often as at a desk). None before the first ``reset``."""
        if self.renderer is None:
            return None
        if self.render_mode == "rgb_array":
            return self.renderer.image()
        line = self.renderer.line()
        if self.render_mode == "human":
            if self.renderer.shown < len(self.renderer.t_s):  # each decision once (step() has shown it already)
                self.renderer.shown = len(self.renderer.t_s)
                print(line, flush=True)
            return None
        return line

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
