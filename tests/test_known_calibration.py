"""The metric upgrade of a projective reconstruction with known intrinsics
(estimators.known_calibration), on synthetic cameras seen through a random projective frame."""

from __future__ import annotations

import numpy as np
import pytest

from gpsfm_colmap.estimators.known_calibration import upgrade_with_calibration


def _scene(n: int = 16, m: int = 300, seed: int = 0):
    """Cameras on a ring around points near the origin, K with an off-centre principal point;
    returns (P (n, 3, 4) projective, X (m, 4) projective, K (n, 3, 3), R (n, 3, 3) truth,
    centres (n, 3) truth, obs (image index, point index))."""
    rng = np.random.default_rng(seed)
    Xw = rng.normal(size=(m, 3))
    K = np.array([[900.0, 0, 610], [0, 900.0, 440], [0, 0, 1]])
    R, C = [], []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        c = np.array([8 * np.cos(a), 8 * np.sin(a), 2 + rng.normal()])
        z = -c / np.linalg.norm(c)
        x = np.cross([0, 0, 1.0], z)
        x /= np.linalg.norm(x)
        R.append(np.stack([x, np.cross(z, x), z]))
        C.append(c)
    R, C = np.array(R), np.array(C)
    t = -np.einsum("nij,nj->ni", R, C)
    P = K @ np.concatenate([R, t[:, :, None]], axis=2)
    H = rng.normal(size=(4, 4))
    obs = (np.repeat(np.arange(n), m), np.tile(np.arange(m), n))
    return (P @ H, np.linalg.solve(H, np.c_[Xw, np.ones(m)].T).T, np.repeat(K[None], n, 0),
            R, C, obs)


def _relative_rotation_errors(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """(k, k) angles (degrees) between the relative rotations of two sets of cameras."""
    A = np.einsum("aij,bkj->abik", Ra, Ra)
    B = np.einsum("aij,bkj->abik", Rb, Rb)
    c = (np.einsum("abij,abij->ab", A, B) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_known_calibration_recovers_the_metric_cameras():
    P, X, K, R, C, obs = _scene()
    up = upgrade_with_calibration(P, X, K, obs_image_index=obs[0], obs_point_index=obs[1])
    assert up.consistent.all()
    assert up.view_error.max() < 1e-6
    assert _relative_rotation_errors(up.R, R).max() < 1e-5
    # cheirality: the points lie in front of the cameras after the upgrade
    depth = np.einsum("nj,mj->nm", up.R[:, 2], up.X) + up.t[:, None, 2]
    assert (depth > 0).all()
    assert up.info["cheirality_fraction"] == 1.0
    # the similarity gauge: the centroid at the origin, the median camera distance 1
    centres = -np.einsum("nji,nj->ni", up.R, up.t)
    assert np.allclose(centres.mean(axis=0), 0, atol=1e-8)
    assert np.median(np.linalg.norm(centres, axis=1)) == pytest.approx(1.0)
    # the shape of the truth: distances between centres up to one scale
    D = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    Dt = np.linalg.norm(C[:, None] - C[None], axis=2)
    s = np.median(Dt[Dt > 0] / D[D > 0])
    assert np.allclose(D * s, Dt, rtol=1e-5, atol=1e-6)


def test_views_that_disagree_with_the_calibration_are_named_not_used():
    """Three projective cameras perturbed (no metric interpretation with the known K): they
    are flagged, and the others still come out right."""
    P, X, K, R, _, obs = _scene(seed=1)
    rng = np.random.default_rng(5)
    bad = [2, 7, 11]
    P[bad] += 0.3 * np.abs(P).mean() * rng.normal(size=(3, 3, 4))
    up = upgrade_with_calibration(P, X, K, obs_image_index=obs[0], obs_point_index=obs[1])
    assert np.array_equal(np.flatnonzero(~up.consistent), bad)
    good = up.consistent
    assert _relative_rotation_errors(up.R[good], R[good]).max() < 1e-4


def test_a_wrong_calibration_is_not_taken_for_a_right_one():
    """The focal length 30 % off: no plane at infinity makes the cameras agree with it; only
    the reference image and its nearest neighbours (which a wrong focal length bends least)
    come out within the bound — fewer than the 30 % block the mapper needs to use it."""
    P, X, K, _, _, obs = _scene(seed=2)
    K_wrong = K.copy()
    K_wrong[:, 0, 0] *= 1.3
    K_wrong[:, 1, 1] *= 1.3
    up = upgrade_with_calibration(P, X, K_wrong, obs_image_index=obs[0],
                                  obs_point_index=obs[1])
    assert up.consistent.sum() < 0.3 * len(P)


def test_known_calibration_checks_its_inputs():
    P, X, K, *_ = _scene(n=4, m=20)
    with pytest.raises(ValueError):
        upgrade_with_calibration(P, X, K[:3])
    with pytest.raises(ValueError):
        upgrade_with_calibration(P[:1], X, K[:1])
