"""The paper authors' design matrices (their files Pv.mat and control.mat), to calibrate against."""

from __future__ import annotations

import dataclasses
import json
from importlib import resources

import numpy as np

from sr_mav.control.lqr import lqr_gain
from sr_mav.control.sets import invariant_ellipsoid
from sr_mav.vehicle.airframe import Airframe
from sr_mav.vehicle.state import STATE_NAMES, linearize_hover


def authors_design() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The authors' K, P and box, permuted into sr_mav's state order."""
    data = json.loads(resources.files(__name__).joinpath("authors_design.json").read_text(encoding="utf-8"))
    idx = [data["state_order"].index(name) for name in STATE_NAMES]
    k = np.array(data["K"])[:, idx]
    p = np.array(data["P"])[np.ix_(idx, idx)]
    box = np.array(data["box_b"])[idx]
    return k, p, box


def rel_error(ours: np.ndarray, theirs: np.ndarray) -> float:
    """Largest entry difference relative to the largest entry of the reference."""
    return float(np.abs(ours - theirs).max() / np.abs(theirs).max())


def compare_with_authors(airframe: Airframe, q_weight: float, r_weight: float) -> dict:
    """Re-derive K and P under the authors' assumptions (no drag, box constraints only) and compare."""
    k_ref, p_ref, box = authors_design()
    params = dataclasses.replace(airframe, drag_n_s_per_m=0.0).params_vector()
    a, b = linearize_hover(params)
    k = lqr_gain(a, b, q_weight * np.eye(12), r_weight * np.eye(4))
    p = invariant_ellipsoid(a - b @ k, box)
    return {"k_rel_error": rel_error(k, k_ref), "p_rel_error": rel_error(p, p_ref), "p": p}
