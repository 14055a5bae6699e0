"""The largest consistently self-calibrating block: the search on its own, and castle-P30, whose
whole projective frame has no consistent upgrade, right on the first attempt through it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pycolmap

from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper
from gpsfm_colmap.evaluation import compare_to_ground_truth
from gpsfm_colmap.processors.calibration_blocks import (
    CalibrationBlockOptions,
    covisibility,
    largest_consistent_block,
)
from conftest import sha256, shared_path


def test_covisibility_counts_shared_points_once():
    obs_view = np.array([0, 1, 2, 0, 1, 0, 0])
    obs_point = np.array([0, 0, 0, 1, 1, 2, 2])  # view 0 sees point 2 twice
    C = covisibility(obs_view, obs_point, 4)
    assert C.shape == (4, 4)
    assert C[0, 1] == C[1, 0] == 2 and C[0, 2] == 1 and C[1, 2] == 1
    assert not C[3].any() and not np.diag(C).any()


def _path_graph(n, width=4):
    """Views along a path; each shares points with its ``width`` nearest neighbours."""
    C = np.zeros((n, n))
    for i in range(n):
        for d in range(1, width + 1):
            if i + d < n:
                C[i, i + d] = C[i + d, i] = 100.0 / d
    return C


def test_search_finds_the_consistent_part():
    """Views 0..13 of a 30-view path calibrate consistently, any block with a later view does
    not: the search grows a seed block to exactly those 14 views."""
    C = _path_graph(30)
    good = set(range(14))
    calls = []

    def calibrate(views):
        calls.append(len(views))
        return SimpleNamespace(reliable=set(views.tolist()) <= good, views=views)

    block, sc = largest_consistent_block(C, np.arange(30), calibrate,
                                         CalibrationBlockOptions(block_size=6, growth=0.25))
    assert block.tolist() == sorted(good)
    assert sc.views.tolist() == block.tolist()   # the result of that block, in its order
    assert len(calls) < 30                        # seeds cover the views; not one per view


def test_search_stops_at_the_first_block_large_enough():
    """Two consistent parts; with ``enough`` the search ends at the first grown block that
    reaches it (the most co-visible seed's), without calibrating the rest."""
    C = _path_graph(30)
    C[:15, :15] *= 2.0                      # the first part is the more co-visible
    parts = [set(range(15)), set(range(15, 30))]
    calls = []

    def calibrate(views):
        calls.append(len(views))
        return SimpleNamespace(reliable=any(set(views.tolist()) <= p for p in parts))

    block, _ = largest_consistent_block(C, np.arange(30), calibrate, enough=10)
    assert block.tolist() == list(range(15))
    n_first = len(calls)
    calls.clear()
    block, _ = largest_consistent_block(C, np.arange(30), calibrate)
    assert len(block) == 15 and len(calls) > n_first   # without: the second part is tried too


def test_search_without_a_consistent_block():
    C = _path_graph(12)
    block, sc = largest_consistent_block(C, np.arange(12),
                                         lambda v: SimpleNamespace(reliable=False))
    assert block is None and sc is None
    # fewer views than a block: nothing to search
    block, _ = largest_consistent_block(C, np.arange(5), lambda v: SimpleNamespace(reliable=True))
    assert block is None


def test_search_stops_when_everything_is_consistent():
    C = _path_graph(20)
    calls = []

    def calibrate(views):
        calls.append(len(views))
        return SimpleNamespace(reliable=True)

    block, _ = largest_consistent_block(C, np.arange(3, 20), calibrate)
    assert block.tolist() == list(range(3, 20))
    assert calls[0] == 8 and calls[-1] == 17      # one seed, grown to all views


def test_castle_right_on_the_first_attempt():
    """castle-P30's whole projective frame has no consistent upgrade; its largest consistent
    block is upgraded and the rest placed by absolute pose: every image placed within 2° of the
    truth, verified, without a fixed focal-length guess or a rebuild from every triplet."""
    db = shared_path("strecha", "castle-P30", "database.db")
    gt = pycolmap.Reconstruction(str(shared_path("strecha", "castle-P30", "gt")))
    before = sha256(db)
    result = run_mapper(db, MapperOptions(num_threads=1))
    assert sha256(db) == before
    (m,) = result.models
    assert m.verified and not m.rebuilt_because
    assert m.self_calibration.reliable
    assert m.upgrade is not None and not any(
        c.method.startswith("fixed_focal") for c in m.upgrade.candidates)
    n_block = int(m.projective.registered.sum())
    assert 10 <= n_block < 30                      # a block, not the whole frame
    acc = compare_to_ground_truth(m.reconstruction, gt)
    assert acc["registered"] == 30
    assert acc["rot_max_deg"] < 2.0 and acc["focal_median_rel"] < 0.02
