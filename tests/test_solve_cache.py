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
