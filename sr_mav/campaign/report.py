"""A campaign's figures per cell: mission time, violations with a confidence bound, B points, attacks.

A violation is a breach of the criterion that applies (``docs/sr.md``, "Safety vocabulary"): in a cell
without attack, a mission with an MC window above rho_m; in an attacked cell, a mission that left E(1) (the
attacker is expected to push MC windows above rho_m, so those are its effect, counted but not violations).

Pure: from the results lines (``sr_mav.campaign.run``) and the spec, no processes, no files.
"""

from __future__ import annotations

import json

import numpy as np
from scipy.stats import beta

from sr_mav.campaign.spec import CampaignSpec

CONFIDENCE = 0.95
CRITERION_RHO_M, CRITERION_E1 = "rho_m", "E(1)"
"""A row's ``criterion``: no MC window above rho_m (no attack), never leave E(1) (under attack)."""
_CRITERION_TEXT = {CRITERION_RHO_M: "window above rho_m", CRITERION_E1: "left E(1)"}


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The exact (Clopper-Pearson) two-sided interval of a rate seen ``k`` times in ``n``: with 0 of n, the
    upper bound is what a campaign can claim about a violation never seen."""
    if n == 0:
        return 0.0, 1.0
    tail = (1.0 - confidence) / 2.0
    lo = 0.0 if k == 0 else float(beta.ppf(tail, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - tail, k + 1, n - k))
    return lo, hi


def cell_rows(spec: CampaignSpec, results: list[dict]) -> list[dict]:
    """One row per cell of ``spec``, in spec order, from the results found for it (a campaign not yet
    finished gives rows of fewer missions)."""
    by_cell: dict[str, list[dict]] = {}
    for r in results:
        by_cell.setdefault(r["cell"], []).append(r)
    rows = []
    for cell in spec.cells():
        runs = by_cell.get(cell.key, [])
        reached = [r["mission_time_s"] for r in runs if r["reached_goal"]]
        attacked = cell.attack != "none"
        above = sum(r["safety_violations"] > 0 for r in runs)
        left = sum(bool(r["left_safe_set"]) for r in runs)
        violated = left if attacked else above
        lo, hi = clopper_pearson(violated, len(runs))
        rows.append({
            "cell": json.loads(cell.key), "missions": len(runs), "reached": len(reached),
            "mission_time_mean_s": float(np.mean(reached)) if reached else None,
            "mission_time_std_s": float(np.std(reached)) if reached else None,
            "criterion": CRITERION_E1 if attacked else CRITERION_RHO_M,
            "missions_with_violation": violated,
            "violation_rate": violated / len(runs) if runs else None,
            "violation_rate_ci": [lo, hi],
            "missions_above_rho_m": above,
            "windows_above_rho_m": int(sum(r["safety_violations"] for r in runs)),
            "left_safe_set": left,
            "b_point_mean": float(np.mean([r["b_point_mean"] for r in runs])) if runs else None,
            "max_pnorm_mc": float(max((r["max_pnorm_mc"] for r in runs), default=0.0)),
        })
    _attack_effect(rows)
    return rows


def _attack_effect(rows: list[dict]) -> None:
    """Each attacked cell's mission time against the same cell without attack, where the grid has it."""
    def unattacked(row: dict) -> str:
        return json.dumps({**row["cell"], "attack": "none"}, sort_keys=True)

    plain = {unattacked(r): r for r in rows if r["cell"]["attack"] == "none"}
    for r in rows:
        base = plain.get(unattacked(r))
        t, t0 = r["mission_time_mean_s"], base and base["mission_time_mean_s"]
        r["attack_time_cost_s"] = (t - t0) if r["cell"]["attack"] != "none" and t is not None and t0 else None


def format_rows(rows: list[dict]) -> str:
    """The per-cell table, its units named: the violations counted in missions, against the criterion of
    the cell, the MC windows above rho_m counted in windows; a legend line under it."""
    head = (f"{'airframe':<9} {'governor':<22} {'attack':<7} {'noise':>6} {'sr':<18} {'missions':>8} "
            f"{'reached':>7} {'time (s)':>9}  {'violation':<18} {'missions violating':>18} {'rate 95% CI':>15}  "
            f"{'MC windows above rho_m':<22} {'B mean':>8} {'attack +s':>9}")
    lines = [head]
    for r in rows:
        c = r["cell"]
        sr = ",".join(f"{k}={v}" for k, v in c["sr"].items()) or "-"
        t = "-" if r["mission_time_mean_s"] is None else f"{r['mission_time_mean_s']:9.2f}"
        lo, hi = r["violation_rate_ci"]
        extra = "-" if r["attack_time_cost_s"] is None else f"{r['attack_time_cost_s']:+9.2f}"
        b = "-" if r["b_point_mean"] is None else f"{r['b_point_mean']:8.5f}"
        k_of_n = f"{r['missions_with_violation']}/{r['missions']}"
        windows = f"{r['windows_above_rho_m']}" + (" (attack's effect)" if r["criterion"] == CRITERION_E1 else "")
        lines.append(f"{c['airframe']:<9} {c['governor']:<22} {c['attack']:<7} {c['noise_sigma']:6g} {sr:<18} "
                     f"{r['missions']:8d} {r['reached']:7d} {t:>9}  {_CRITERION_TEXT[r['criterion']]:<18} "
                     f"{k_of_n:>18} {f'[{lo:.3f}, {hi:.3f}]':>15}  "
                     f"{windows:<22} {b:>8} {extra:>9}")
    lines.append(LEGEND)
    return "\n".join(lines)


LEGEND = ("violation: without attack, a mission with an MC window above rho_m; under attack, a mission that left "
          f"E(1) (docs/sr.md, Safety vocabulary); rate with its exact {CONFIDENCE:.0%} (Clopper-Pearson) interval.\n"
          "MC windows above rho_m are counted in windows; under attack they are the attack's expected effect, "
          "not violations.")
