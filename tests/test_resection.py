"""Projective resection and the projective stage's repair of cameras that disagree with their
tracks (estimators/resection.py, controllers/projective.py: _repair_cameras)."""

from __future__ import annotations

import numpy as np

from gpsfm_colmap.controllers.projective import (
    ProjectiveOptions,
    _repair_cameras,
    projective_reconstruction,
)
from gpsfm_colmap.estimators.resection import dlt_camera, projective_resection
from synthetic import all_observations, look_at, project, uniform_points


def _scene(rng, n_points=300, noise=0.0):
    P = rng.standard_normal((3, 4))
    X = uniform_points(rng, n_points)
    X[:, 2] += 4.0
    P[:, :3] = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    p = X @ P.T
    x = p[:, :2] / p[:, 2:] + noise * rng.standard_normal((n_points, 2))
    return P / np.linalg.norm(P), X, x


def _err(P, X, x):
    p = X @ P.T
    return np.linalg.norm(p[:, :2] / p[:, 2:] - x, axis=1)


def test_dlt_is_exact_without_noise():
    P, X, x = _scene(np.random.default_rng(0), 20)
    Q = dlt_camera(X, x)
    assert _err(Q, X, x).max() < 1e-9
    assert min(np.linalg.norm(Q - P), np.linalg.norm(Q + P)) < 1e-8


def test_resection_with_outliers():
    rng = np.random.default_rng(1)
    P, X, x = _scene(rng, 300, noise=1e-3)
    wrong = rng.random(300) < 0.4
    x[wrong] += rng.uniform(-0.5, 0.5, (wrong.sum(), 2))
    Q, inl = projective_resection(X, x, 5e-3)
    assert Q is not None
    big = np.linalg.norm(x - (X @ P.T)[:, :2] / (X @ P.T)[:, 2:], axis=1) > 5e-3
    assert (inl == ~big).mean() > 0.97
    assert np.median(_err(Q, X[~wrong], x[~wrong])) < 2e-3


def test_resection_refuses_unrelated_points():
    rng = np.random.default_rng(2)
    _, X, _ = _scene(rng, 100)
    Q, inl = projective_resection(X, rng.uniform(-1, 1, (100, 2)), 1e-3)
    assert Q is None and inl.sum() < 30


def _views(rng, n=8, n_points=200):
    """Cameras around points (normalised frame), every point in every view."""
    X = uniform_points(rng, n_points)
    P = []
    for k in range(n):
        a = 2 * np.pi * k / n
        C = 5 * np.array([np.sin(a), np.cos(a), 0.5])
        R = look_at(C)
        Pk = np.c_[R, -R @ C]
        P.append(Pk / np.linalg.norm(Pk))
    P = np.array(P)
    v, t = all_observations(n, n_points)
    xy, w = project(P, X, v, t, return_w=True)
    assert (w > 0).all()
    return P, X, v, t, xy


def _resid(P, X, v, t, xy):
    p = np.einsum("kij,kj->ki", P[v], X[t])
    return np.linalg.norm(p[:, :2] / p[:, 2:] - xy, axis=1)


def test_repair_replaces_a_wrong_camera_and_leaves_good_ones():
    rng = np.random.default_rng(3)
    P, X, v, t, xy = _views(rng)
    xy = xy + 1e-3 * rng.standard_normal(xy.shape)
    P_n = P.copy()
    P_n[2] = P[2] + 0.05 * rng.standard_normal((3, 4))         # hundreds of pixels off
    N = np.tile(np.diag([1e-3, 1e-3, 1.0]), (8, 1, 1))      # 1 normalised unit = 1000 px
    registered = np.ones(8, bool)
    resid_px = _resid(P_n, X, v, t, xy) * 1000
    unplaced: dict = {}
    opt = ProjectiveOptions(repair_max_error_px=3.0)
    repaired = _repair_cameras(P_n, registered, resid_px, N, v, t, xy, len(X), unplaced, opt)
    assert list(repaired) == [2] and repaired[2] > 10 and not unplaced
    assert registered.all()
    assert np.median(_resid(P_n, X, v, t, xy)[v == 2]) * 1000 < 3.0
    np.testing.assert_array_equal(P_n[[0, 1, 3, 4, 5, 6, 7]], P[[0, 1, 3, 4, 5, 6, 7]])
    # nothing to do on a good model: cameras untouched
    before = P_n.copy()
    assert _repair_cameras(P_n, registered, _resid(P_n, X, v, t, xy) * 1000, N, v, t, xy,
                           len(X), unplaced, opt) == {}
    np.testing.assert_array_equal(P_n, before)


def test_repair_leaves_out_a_camera_it_cannot_place():
    rng = np.random.default_rng(4)
    P, X, v, t, xy = _views(rng)
    xy = xy.copy()
    xy[v == 5] = rng.uniform(-1, 1, ((v == 5).sum(), 2))        # its observations say nothing
    N = np.tile(np.diag([1e-3, 1e-3, 1.0]), (8, 1, 1))
    registered = np.ones(8, bool)
    P_n = P.copy()
    unplaced: dict = {}
    repaired = _repair_cameras(P_n, registered, _resid(P_n, X, v, t, xy) * 1000, N, v, t, xy,
                               len(X), unplaced, ProjectiveOptions(repair_max_error_px=3.0))
    assert repaired == {} and not registered[5] and registered.sum() == 7
    assert "re-placing it" in unplaced[5] and np.isnan(P_n[5]).all()


def test_repair_does_not_touch_a_model_that_is_mostly_wrong():
    rng = np.random.default_rng(5)
    P, X, v, t, xy = _views(rng)
    P_n = P + 0.05 * rng.standard_normal(P.shape)
    N = np.tile(np.diag([1e-3, 1e-3, 1.0]), (8, 1, 1))
    registered = np.ones(8, bool)
    resid = _resid(P_n, X, v, t, xy) * 1000
    resid[v < 2] = 0.5                                         # two views look fine
    before = P_n.copy()
    assert _repair_cameras(P_n, registered, resid, N, v, t, xy, len(X), {},
                           ProjectiveOptions(repair_max_error_px=3.0)) == {}
    np.testing.assert_array_equal(P_n, before)


def test_repair_is_off_by_default_and_idle_on_a_good_reconstruction():
    from test_projective_core import synthetic

    assert ProjectiveOptions().repair_max_error_px is None
    F, w, v, t, xy, n, _, _ = synthetic(n=8, noise=0.5, seed=1)
    off = projective_reconstruction(F, w, v, t, xy, n)
    on = projective_reconstruction(F, w, v, t, xy, n,
                                   options=ProjectiveOptions(repair_max_error_px=3.0))
    assert off.repaired == {} and on.repaired == {} and on.registered.all()
    np.testing.assert_allclose(on.obs_residual_px, off.obs_residual_px, atol=1e-9)
