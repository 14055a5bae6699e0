"""Linear projective triangulation of tracks (gpsfm_colmap.estimators.triangulation)."""

from __future__ import annotations

import numpy as np
import pytest

from gpsfm_colmap.estimators.triangulation import (
    TriangulationOptions,
    segment_sum,
    triangulate_tracks,
)
from synthetic import normal_height, random_unit_intrinsics, ring_scene


def _scene(n=8, m=300, seed=0, vis=0.6, at_infinity=0):
    """P, X, view, track, xy: cameras on a half circle, points seen by at least 2 of them;
    the points at infinity are directions the cameras all see in front of them."""
    return ring_scene(n, m, np.random.default_rng(seed), span=np.pi,
                      K=random_unit_intrinsics(skew=0.01), height=normal_height, visibility=vis,
                      min_views=2, at_infinity=at_infinity, infinity_direction=(0.0, -1.0, 0.0))


def _same_point(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """|cos| between homogeneous rows (1 = same projective point)."""
    return (np.abs(np.einsum("ij,ij->i", A, B)) / np.linalg.norm(A, axis=1)
            / np.linalg.norm(B, axis=1))


def test_exact_on_noise_free_data():
    P, X, view, track, xy = _scene()
    Xt, ok = triangulate_tracks(P, view, track, xy, len(X))
    assert ok.all()
    np.testing.assert_allclose(np.linalg.norm(Xt, axis=1), 1.0, atol=1e-12)
    assert np.max(1 - _same_point(Xt, X)) < 1e-12
    # invariant to the (arbitrary) scale of each camera
    Xs, ok_s = triangulate_tracks(P * np.array([1e-3, 1e3, 1, 2, 5, 0.1, 7, 1])[:, None, None],
                                  view, track, xy, len(X))
    assert ok_s.all() and np.max(1 - _same_point(Xs, X)) < 1e-12


def test_points_at_infinity():
    P, X, view, track, xy = _scene(at_infinity=20)
    Xt, ok = triangulate_tracks(P, view, track, xy, len(X))
    assert ok.all()
    assert np.max(1 - _same_point(Xt, X)) < 1e-12
    assert np.max(np.abs(Xt[:20, 3])) < 1e-8


def test_sign_makes_depths_positive():
    P, X, view, track, xy = _scene()
    Xt, _ = triangulate_tracks(P, view, track, xy, len(X))
    w = np.einsum("ki,ki->k", P[view, 2], Xt[track])
    assert np.all(w > 0)  # cameras all face the points here


def test_noisy_reprojection_at_noise_level():
    P, X, view, track, xy = _scene(m=500, seed=3)
    sigma = 1e-3
    xy_noisy = xy + sigma * np.random.default_rng(1).normal(size=xy.shape)
    Xt, ok = triangulate_tracks(P, view, track, xy_noisy, len(X))
    uvw = np.einsum("kij,kj->ki", P[view], Xt[track])
    err = np.linalg.norm(uvw[:, :2] / uvw[:, 2:] - xy_noisy, axis=1)
    assert ok.all()
    assert np.sqrt(np.mean(err**2)) < 2 * sigma
    # max_reprojection_error flags tracks with gross errors
    bad = xy_noisy.copy()
    bad[track == 5] += 0.3
    _, ok2 = triangulate_tracks(P, view, track, bad, len(X),
                                TriangulationOptions(max_reprojection_error=0.05))
    assert not ok2[5] and ok2[np.arange(len(X)) != 5].mean() > 0.99


def test_mask_min_views_and_unobserved_tracks():
    P, X, view, track, xy = _scene(m=50)
    n_tracks = len(X) + 2  # two tracks with no observation at all
    mask = np.ones(len(view), bool)
    first = np.flatnonzero(track == 0)
    mask[first[1:]] = False  # track 0 keeps one observation
    Xt, ok = triangulate_tracks(P, view, track, xy, n_tracks, obs_mask=mask)
    assert not ok[0] and np.all(np.isfinite(Xt[0]))  # one equation pair: a point, but not ok
    assert np.all(np.isnan(Xt[-2:])) and not ok[-2:].any()
    assert ok[1:-2].all()
    # a masked-out gross outlier does not disturb its track
    xy2 = xy.copy()
    o = np.flatnonzero(track == 1)[0]
    xy2[o] += 5.0
    mask2 = np.ones(len(view), bool)
    mask2[o] = False
    Xm, okm = triangulate_tracks(P, view, track, xy2, len(X), obs_mask=mask2)
    assert okm[1] and 1 - _same_point(Xm[1:2], X[1:2])[0] < 1e-12
    # min_views
    _, ok3 = triangulate_tracks(P, view, track, xy, len(X), TriangulationOptions(min_views=3))
    counts = np.bincount(track, minlength=len(X))
    assert np.array_equal(ok3, counts >= 3)


def test_degenerate_common_centre_is_not_ok():
    rng = np.random.default_rng(0)
    c = np.array([0.0, 0.0, -5.0])
    P = []
    for _ in range(4):  # pure rotations about one centre: rays never intersect in one point
        R, _ = np.linalg.qr(np.eye(3) + 0.1 * rng.normal(size=(3, 3)))
        R *= np.sign(np.linalg.det(R))
        P.append(np.hstack([R, -R @ c[:, None]]))
    P = np.array(P)
    X = np.hstack([rng.normal(size=(10, 3)), np.ones((10, 1))])
    view, track = np.repeat(np.arange(4), 10), np.tile(np.arange(10), 4)
    uvw = np.einsum("kij,kj->ki", P[view], X[track])
    _, ok = triangulate_tracks(P, view, track, uvw[:, :2] / uvw[:, 2:], 10)
    assert not ok.any()


def test_segment_sum_matches_add_at():
    rng = np.random.default_rng(0)
    vals, idx = rng.normal(size=(100, 3, 2)), rng.integers(0, 7, 100)
    ref = np.zeros((7, 3, 2))
    np.add.at(ref, idx, vals)
    np.testing.assert_allclose(segment_sum(vals, idx, 7), ref, atol=1e-12)


@pytest.mark.parametrize("n_views", [2, 3])
def test_minimal_views(n_views):
    P, X, view, track, xy = _scene(n=n_views, m=30, vis=1.0)
    Xt, ok = triangulate_tracks(P, view, track, xy, len(X))
    assert ok.all() and np.max(1 - _same_point(Xt, X)) < 1e-10
