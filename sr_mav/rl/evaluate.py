"""``sr-mav eval``: Monte-Carlo comparison of governors on the same missions, in parallel on all cores (or on
Ray: ``sr_mav.backends``)."""

from __future__ import annotations

import re

import numpy as np

from sr_mav.backends import Backend, in_order
from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design, min_mission_time_s
from sr_mav.errors import UsageError
from sr_mav.sr.governors import make_governor
from sr_mav.sr.mission import run_mission
from sr_mav.sr.sc_exit import check_entry_rule, parse_entry

MAX_SEEDS = 100_000
"""Seeds one range or list may hold (``--seeds``, a campaign's or a sweep's ``seeds``), checked before it is built."""


def parse_seeds(text: str) -> list[int]:
    """``A-B`` (inclusive) or a single ``N``; an empty, malformed or too long range is a one-line error."""
    match = re.fullmatch(r"\s*(\d{1,30})\s*(?:-\s*(\d{1,30})\s*)?", text)
    if not match:
        raise UsageError(f"--seeds wants A-B or N with non-negative integers, got {text[:60]!r}")
    first = int(match.group(1))
    last = int(match.group(2)) if match.group(2) is not None else first
    if last < first:
        raise UsageError(f"--seeds {text} is an empty range (the last seed is below the first)")
    if last - first + 1 > MAX_SEEDS:
        raise UsageError(f"--seeds {text.strip()} holds {last - first + 1:,} seeds, more than the {MAX_SEEDS:,} "
                         f"allowed")
    return list(range(first, last + 1))


def seed_list(value, where: str) -> list[int]:
    """A spec's seeds (campaign, sweep): ``A-B`` or ``N`` as text, an integer, or a non-empty list of them."""
    if isinstance(value, str):
        try:
            return parse_seeds(value)
        except UsageError as exc:
            raise UsageError(f"{where}: {exc}") from None
    values = value if isinstance(value, list) else [value]
    if not values or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values):
        raise UsageError(f"{where} must be 'A-B', N or a non-empty list of integers >= 0, got {str(value)[:60]}")
    if len(values) > MAX_SEEDS:
        raise UsageError(f"{where} holds {len(values):,} seeds, more than the {MAX_SEEDS:,} allowed")
    return list(values)


def _one(_, task: tuple) -> dict:
    label, governor, policy, seed, config, attack, run = task
    summary, _ = run_mission(make_governor(governor, policy), seed, config, attack=attack)
    return summary.to_dict() | {"label": label, "sc_exit": config.sr.sc_exit, "mission_seed": seed, "run": run}


def over_training_seeds(runs: list[dict], labels: list[str]) -> dict[str, dict | None]:
    """Each governor's :class:`~sr_mav.rl.seed_stats.SeedStats` over its runs (training seeds; one for a
    closed-form governor) and the missions, paired against ``baseline`` when it was flown; None where a
    mission did not reach the goal (no time to average)."""
    from sr_mav.rl.seed_stats import seed_stats

    def matrix(label: str) -> np.ndarray | None:
        mine = [r for r in runs if r["label"] == label]
        if not all(r["reached_goal"] for r in mine):
            return None
        n_runs = max(r["run"] for r in mine) + 1
        seeds = sorted({r["mission_seed"] for r in mine})
        times = np.full((n_runs, len(seeds)), np.nan)
        for r in mine:
            times[r["run"], seeds.index(r["mission_seed"])] = r["mission_time_s"]
        return times

    base = matrix("baseline") if "baseline" in labels else None
    out = {}
    for label in labels:
        times = matrix(label)
        out[label] = None if times is None else seed_stats(
            times, None if base is None or label == "baseline" else base[0]).to_dict()
    return out


def aggregate(runs: list[dict]) -> dict:
    """The per-governor figures of ``sr-mav eval --json``: ``safety_violations`` counts MC windows above
    rho_m (summed over the missions), ``missions_above_rho_m`` the missions with at least one, and
    ``left_safe_set`` the missions that left E(1) (``docs/sr.md``, "Safety vocabulary")."""
    times = np.array([r["mission_time_s"] for r in runs if r["reached_goal"]])
    return {
        "missions": len(runs),
        "reached": sum(r["reached_goal"] for r in runs),
        "mission_time_mean_s": float(times.mean()) if times.size else None,
        "mission_time_std_s": float(times.std()) if times.size else None,
        "cycles_mean": float(np.mean([r["cycles"] for r in runs])),
        "b_point_mean": float(np.mean([r["b_point_mean"] for r in runs])),
        "max_pnorm_mc": float(max(r["max_pnorm_mc"] for r in runs)),
        "safety_violations": int(sum(r["safety_violations"] for r in runs)),
        "missions_above_rho_m": int(sum(r["safety_violations"] > 0 for r in runs)),
        "left_safe_set": int(sum(r["left_safe_set"] for r in runs)),
        "shield_interventions": int(sum(r.get("shield_interventions", 0) for r in runs)),
    }


def evaluate(governors: list[str], seeds: list[int], config: SRMavConfig | None = None, attack: str | None = None,
             policy: str | None = None, backend: Backend | None = None, progress: bool = True,
             early_exit_policy: str | None = None, policies: dict[str, list[str]] | None = None) -> dict:
    """Every entry of ``governors`` (``NAME`` or ``NAME@RULE``, :func:`parse_entry`) on the same seeds, on
    ``backend`` (default: a process pool on all cores); the runs come back in task order whatever runs them.

    :param policy: the ``rl`` governor's policy (default: shipped)
    :param early_exit_policy: the ``rl-early-exit`` governor's policy (default: shipped)
    :param policies: per trained governor (``rl``, ``rl-early-exit``), several policies (one per training
        seed) flown on the same missions instead of ``policy``; ``over_training_seeds`` then states the mean
        and its interval over them (:mod:`sr_mav.rl.seed_stats`)
    """
    config = config or SRMavConfig()
    if not governors:
        raise UsageError("--governors is empty")
    chosen = {"rl": [policy], "rl-early-exit": [early_exit_policy]} | (policies or {})
    entries = [parse_entry(g, config) for g in governors]
    for _, name, rule in entries:  # fail fast, before any worker starts
        for path in chosen.get(name, [None]):
            check_entry_rule(make_governor(name, path), rule)
    tasks = [(label, name, path, s, config.replace(sr={"sc_exit": rule}), attack, run)
             for label, name, rule in entries for run, path in enumerate(chosen.get(name, [None])) for s in seeds]
    runs = in_order(_progress((backend or Backend()).run(_one, None, tasks), len(tasks), progress), len(tasks))
    result = {
        "governors": {label: aggregate([r for r in runs if r["label"] == label]) | {"sc_exit": rule}
                      for label, _, rule in entries},
        "min_mission_time_s": min_mission_time_s(build_design(config)),
        "attack": attack or "none",
        "criterion": "E(1)" if attack else "rho_m",
        "noise_sigma": config.noise.sigma,
        "seeds": [seeds[0], seeds[-1]],
        "over_training_seeds": over_training_seeds(runs, [label for label, _, _ in entries]),
        "policies": {name: [str(p) for p in paths] for name, paths in (policies or {}).items()},
        "runs": runs,
    }
    return result


def _progress(iterator, total: int, enabled: bool):
    from tqdm import tqdm

    yield from tqdm(iterator, total=total, unit="mission", disable=not enabled, dynamic_ncols=True)


def criterion_line(attack: str) -> str:
    """What counts as a violation in this evaluation (``docs/sr.md``, "Safety vocabulary")."""
    if attack == "none":
        return "violation (no attack): an MC window above rho_m, counted in windows and in missions"
    return (f"violation (attack {attack}): a mission that left E(1); MC windows above rho_m are the attack's "
            f"expected effect, not violations")


def format_eval(result: dict) -> str:
    """The table of ``sr-mav eval``, its columns named with their units."""
    attack = result["attack"]
    first = f"{'missions left E(1)':>18}" if attack != "none" else f"{'missions above rho_m':>20}"
    head = (f"{'governor':<22} {'rule':<8} {'reached':>8} {'time mean (s)':>13} {'std (s)':>7} {'cycles':>6} "
            f"{'B mean':>8} {'max in MC':>9} {first} {'MC windows above rho_m':>22} "
            f"{'missions left E(1)' if attack == 'none' else 'missions above rho_m':>20} {'shield clips':>12}")
    lines = [f"seeds {result['seeds'][0]}-{result['seeds'][1]}, noise {result['noise_sigma']:g} m, "
             f"attack {attack}; bound for any safe governor {result['min_mission_time_s']:.2f} s",
             criterion_line(attack), head]
    base = result["governors"].get("baseline", {}).get("mission_time_mean_s")
    for name, g in result["governors"].items():
        t = g["mission_time_mean_s"]
        t_txt = f"{t:13.2f}" if t is not None else f"{'-':>13}"
        above = g.get("missions_above_rho_m", "-")
        first, last = (f"{g['left_safe_set']:>18}", f"{above:>20}") if attack != "none" else \
            (f"{above:>20}", f"{g['left_safe_set']:>20}")
        lines.append(f"{name:<22} {g.get('sc_exit', 'paper'):<8} {g['reached']:>4}/{g['missions']:<3} {t_txt} "
                     f"{g['mission_time_std_s'] or 0:7.2f} "
                     f"{g['cycles_mean']:6.1f} {g['b_point_mean']:8.5f} {g['max_pnorm_mc']:9.5f} "
                     f"{first} {g['safety_violations']:22d} {last} {g['shield_interventions']:12d}"
                     + (f"   {100 * (t - base) / base:+.1f} % vs baseline"
                        if base and t and name != "baseline" else ""))
    stats = result.get("over_training_seeds") or {}
    if any(v and v["training_seeds"] > 1 for v in stats.values()):
        lines += ["", "mission time over training seeds x missions, mean and 95 % bootstrap interval (training "
                  "seeds and missions resampled, paired on missions):"]
        for name, v in stats.items():
            if v is None:
                lines.append(f"  {name:<22} - (a mission did not reach the goal)")
                continue
            vs = ("" if v["vs_baseline_s"] is None else
                  f"; vs baseline {v['vs_baseline_s']:+.2f} s [{v['vs_low_s']:+.2f}, {v['vs_high_s']:+.2f}]")
            lines.append(f"  {name:<22} {v['mean_s']:.2f} s [{v['low_s']:.2f}, {v['high_s']:.2f}] over "
                         f"{v['training_seeds']} training seed(s) x {v['missions']} missions{vs}")
    return "\n".join(lines)
