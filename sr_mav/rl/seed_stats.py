"""Mission times across training seeds: the mean and its bootstrap confidence interval, paired on missions.

An RL result is a distribution over training seeds, not one run: ``sr-mav eval --policies`` flies every
trained policy on the same missions, and this module states the figure a paper reports (Agarwal et al.,
"Deep RL at the edge of the statistical precipice", 2021: report intervals, resample runs).

* **Score.** The mean mission time over every (training seed, mission) pair; a closed-form governor has one
  "training seed" (itself).
* **Interval.** 95 % percentile bootstrap, two-level: each resample draws training seeds with replacement
  and missions with replacement (the same missions for every governor: the comparison stays paired), and
  takes the mean. 10,000 resamples from a seeded generator, so a table is reproducible.
* **Against the baseline.** The same statistic on ``t(governor, seed, mission) - t(baseline, mission)``.

A mission that did not reach the goal has no time: a governor with one is reported without an interval
(the table says how many reached).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RESAMPLES = 10_000
CONFIDENCE = 0.95


@dataclass(frozen=True)
class SeedStats:
    """One governor's figure over training seeds and missions."""

    mean_s: float
    low_s: float
    high_s: float
    training_seeds: int
    missions: int
    vs_baseline_s: float | None = None
    vs_low_s: float | None = None
    vs_high_s: float | None = None

    def to_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def bootstrap_mean(times: np.ndarray, resamples: int = RESAMPLES, seed: int = 0) -> tuple[float, float, float]:
    """Mean of a (training seeds x missions) array and its two-level percentile interval."""
    times = np.asarray(times, dtype=float)
    if times.ndim != 2 or times.size == 0 or not np.isfinite(times).all():
        raise ValueError("times must be a non-empty finite (training seeds x missions) array")
    rng = np.random.default_rng(seed)
    n_runs, n_missions = times.shape
    runs = rng.integers(0, n_runs, size=(resamples, n_runs))
    missions = rng.integers(0, n_missions, size=(resamples, n_missions))
    # mean over the drawn runs of each run's mean over the drawn missions, per resample
    per_run = np.stack([times[:, m].mean(axis=1) for m in missions])  # (resamples, n_runs)
    means = np.take_along_axis(per_run, runs, axis=1).mean(axis=1)
    tail = (1.0 - CONFIDENCE) / 2
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return float(times.mean()), float(low), float(high)


def seed_stats(times: np.ndarray, baseline: np.ndarray | None = None, seed: int = 0) -> SeedStats:
    """:class:`SeedStats` of ``times`` (training seeds x missions), paired against ``baseline`` (missions)."""
    times = np.asarray(times, dtype=float)
    mean, low, high = bootstrap_mean(times, seed=seed)
    stats = SeedStats(mean, low, high, times.shape[0], times.shape[1])
    if baseline is None:
        return stats
    diff = times - np.asarray(baseline, dtype=float)[None, :]
    d, d_low, d_high = bootstrap_mean(diff, seed=seed)
    return SeedStats(mean, low, high, times.shape[0], times.shape[1], d, d_low, d_high)
