"""Corollary 1 (cameras from a consistent n-view matrix) and registration of triplets."""

from __future__ import annotations

import numpy as np
import pytest

from gpsfm_colmap.estimators.cameras import (
    cameras_from_nview,
    homography_between,
    register_triplets,
)
from gpsfm_colmap.estimators.triangulation import triangulate_tracks
from gpsfm_colmap.processors.triplet_cover import triplet_graph
from gpsfm_colmap.scene.nview import NViewMatrix
from synthetic import all_observations, project, ring_cameras, uniform_points


def pixel_scene(n: int, seed: int, n_points: int = 60):
    """Cameras K[R|t] on a ring looking at the origin (pixel units) and points around it."""
    rng = np.random.default_rng(seed)
    P = ring_cameras(n, rng)
    X = uniform_points(rng, n_points)
    return P, X


#: Image normalisation as the pipeline does it (centre, scale ~ 1/std): x_n = N x.
NORM = np.array([[1 / 300, 0, -320 / 300], [0, 1 / 300, -240 / 300], [0, 0, 1]])


def reprojection_px(P_n, X_true):
    """Max reprojection error (px) of points triangulated with normalised cameras P_n.

    Points are triangulated from the true projections in normalised coordinates (as the
    pipeline does), then reprojected with the pixel cameras N⁻¹ P_n.
    """
    Pt, Xt = X_true
    n, N = len(Pt), len(Xt)
    v, t = all_observations(n, N)
    xy = project(Pt, Xt, v, t)
    xy_n = xy @ NORM[:2, :2].T + NORM[:2, 2]
    X, ok = triangulate_tracks(P_n, v, t, xy_n, N)
    assert ok.all()
    P_px = np.linalg.inv(NORM) @ P_n
    return np.abs(project(P_px, X, v, t) - xy).max()


@pytest.mark.parametrize("n", [3, 6])
def test_corollary1_recovers_cameras(n):
    P, X = pixel_scene(n, n)
    nv = NViewMatrix.from_cameras(NORM @ P)
    Q, ok = cameras_from_nview(nv.to_dense())
    assert ok and Q.shape == (n, 3, 4)
    assert reprojection_px(Q, (P, X)) < 1e-8
    # The cameras reproduce every F_ij up to scale (the cameras come out unit-norm).
    G = NViewMatrix.from_cameras(Q)
    for a, b in zip(G.blocks, nv.blocks):
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        assert min(np.abs(a - b).max(), np.abs(a + b).max()) < 1e-9


def test_corollary1_batched_and_invalid():
    P, _ = pixel_scene(3, 0)
    F = NViewMatrix.from_cameras(NORM @ P).to_dense()
    bad = np.zeros((9, 9))
    bad[:3, 3:6] = bad[3:6, :3] = np.eye(3)            # rank 6 but inertia from one pair only
    Q, ok = cameras_from_nview(np.stack([F, bad]))
    assert Q.shape == (2, 3, 3, 4) and ok.tolist() == [True, False]


def test_homography_between():
    rng = np.random.default_rng(1)
    P = rng.standard_normal((2, 3, 4))
    H = rng.standard_normal((4, 4))
    Hest = homography_between(P @ np.linalg.inv(H), P * np.array([2.0, -0.5])[:, None, None])
    Hest /= Hest[0, 0] / H[0, 0]
    assert np.allclose(Hest, H, rtol=1e-8, atol=1e-10)


def test_register_triplets_in_one_frame():
    n = 7
    P, X = pixel_scene(n, 3)
    triplets = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 5], [4, 5, 6], [0, 2, 4]])
    rng = np.random.default_rng(4)
    P_trip = []
    for t in triplets:  # each triplet in its own projective frame (Corollary 1 + random H)
        Q, ok = cameras_from_nview(NViewMatrix.from_cameras(NORM @ P[t]).to_dense())
        assert ok
        P_trip.append(Q @ rng.standard_normal((4, 4)))
    A = triplet_graph(triplets, n)
    R, placed = register_triplets(triplets, np.array(P_trip), A, np.arange(len(triplets), 0, -1),
                                  n)
    assert placed.all() and np.isfinite(R).all()
    assert reprojection_px(R, (P, X)) < 1e-8
