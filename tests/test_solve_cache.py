"""The design's SDP memo on disk: the same bits as a fresh solve, a new entry for new inputs, damage healed."""

from __future__ import annotations

import numpy as np

from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.control.sets import invariant_ellipsoid


def program():
    d = build_design(SRMavConfig())
    return d.a - d.b @ d.k, np.array([0.5] * 6 + [0.6] * 6)


def test_a_cached_p_is_the_fresh_solve_and_new_inputs_are_a_new_entry(tmp_path, monkeypatch):
    a_cl, box = program()
    monkeypatch.setenv("SR_MAV_CACHE_DIR", str(tmp_path))
    fresh = invariant_ellipsoid.uncached(a_cl, box)
    first = invariant_ellipsoid(a_cl, box)
    entries = list(tmp_path.glob("invariant_ellipsoid-*.npy"))
    assert len(entries) == 1 and np.array_equal(first, fresh)
    assert np.array_equal(invariant_ellipsoid(a_cl, box), fresh)  # read back: the same bits
    invariant_ellipsoid(a_cl, box * 1.1)
    assert len(list(tmp_path.glob("invariant_ellipsoid-*.npy"))) == 2


def test_a_damaged_entry_is_solved_again_and_off_never_writes(tmp_path, monkeypatch):
    a_cl, box = program()
    monkeypatch.setenv("SR_MAV_CACHE_DIR", str(tmp_path))
    good = invariant_ellipsoid(a_cl, box)
    (entry,) = tmp_path.glob("invariant_ellipsoid-*.npy")
    entry.write_bytes(b"\x93NUMPY garbage")
    assert np.array_equal(invariant_ellipsoid(a_cl, box), good)
    assert np.array_equal(np.load(entry), good)  # rewritten
    monkeypatch.setenv("SR_MAV_CACHE_DIR", "off")
    assert np.array_equal(invariant_ellipsoid(a_cl, box * 1.2), invariant_ellipsoid.uncached(a_cl, box * 1.2))
    assert sorted(tmp_path.iterdir()) == [entry]  # nothing written with the memo off, no temporary left


def test_the_riccati_and_exponential_results_are_the_solvers_bits(tmp_path, monkeypatch):
    import scipy.linalg

    from sr_mav.control import lqr

    d = build_design(SRMavConfig())
    monkeypatch.setenv("SR_MAV_CACHE_DIR", str(tmp_path))
    for _ in range(2):  # solved and written, then read back
        assert np.array_equal(lqr._care(d.a, d.b, d.q, d.r), scipy.linalg.solve_continuous_are(d.a, d.b, d.q, d.r))
        assert np.array_equal(lqr._expm(d.a * 0.01), scipy.linalg.expm(d.a * 0.01))
    assert {p.name.split("-")[0] for p in tmp_path.iterdir()} == {"_care", "_expm"}


def test_with_a_warm_cache_a_design_is_built_without_cvxpy_or_scipy_linalg(tmp_path):
    """What the companion and the launcher start with (the FC's plant loads numba, which imports scipy.linalg)."""
    import os
    import subprocess
    import sys

    code = ("import sys; from sr_mav.control.design import build_design; build_design(); "
            "print('cvxpy' in sys.modules, 'scipy.linalg' in sys.modules)")
    env = {**os.environ, "SR_MAV_CACHE_DIR": str(tmp_path)}
    cold = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    warm = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert cold.stdout.split() == ["True", "True"] and warm.stdout.split() == ["False", "False"]
