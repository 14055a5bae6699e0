"""The projective core end to end: synthetic scenes with ground truth and the shared .mat files.

The two smallest Olsson files run by default; set GPSFM_OLSSON_ALL=1 to run all of them (the
speed/accuracy table itself is ``scripts/benchmarks/paper_table.py``).
"""

from __future__ import annotations

import csv
import os

import numpy as np
import pytest

from gpsfm_colmap.controllers.projective import (
    ProjectiveOptions,
    normalization_transforms,
    projective_reconstruction,
)
from gpsfm_colmap.errors import UserError
from gpsfm_colmap.evaluation.olsson import load_olsson
from gpsfm_colmap.scene.nview import fundamental_from_cameras
from conftest import shared_path
from synthetic import all_observations, project, ring_cameras, uniform_points

SMALL = ["Corridor", "House"]
ALL = ["Corridor", "House", "Dino_319", "Dino_4983", "Gustav_Vasa", "Jonas_Ahls",
       "Drinking_Fountain", "Nijo", "Park_Gate", "De_Guerre"]


def synthetic(n=8, n_points=150, noise=0.0, seed=0, missing=0.0):
    """Ring of pixel cameras, points, observations and pixel F's (x_iᵀ F_ij x_j = 0)."""
    rng = np.random.default_rng(seed)
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    P = ring_cameras(n, rng, span=np.pi, K=K)
    X = uniform_points(rng, n_points, half_width=1.5)
    v, t = all_observations(n, n_points)
    keep = rng.random(len(v)) >= missing
    v, t = v[keep], t[keep]
    xy = project(P, X, v, t) + noise * rng.standard_normal((len(v), 2))
    F, w = {}, {}
    for i in range(n):
        for j in range(i + 1, n):
            Pi, Pj = P[i], P[j]
            if noise:  # each pair sees its own slightly perturbed cameras: inconsistent F's
                Pi = Pi + 1e-4 * noise * np.abs(Pi).max() * rng.standard_normal((3, 4))
                Pj = Pj + 1e-4 * noise * np.abs(Pj).max() * rng.standard_normal((3, 4))
            Fij = fundamental_from_cameras(Pi, Pj)
            Fij = Fij / np.linalg.norm(Fij) * rng.choice([-1, 1]) * rng.uniform(0.5, 2)
            F[(i, j)], w[(i, j)] = Fij, float(rng.integers(50, 500))
    return F, w, v, t, xy, n, P, X


def reproj(res, v, t, xy):
    pr = np.einsum("kij,kj->ki", res.P[v], res.X[t])
    return np.linalg.norm(pr[:, :2] / pr[:, 2:] - xy, axis=1)


def test_noise_free_scene_is_exact():
    F, w, v, t, xy, n, _, _ = synthetic()
    res = projective_reconstruction(F, w, v, t, xy, n, image_sizes=np.tile([640, 480], (n, 1)))
    assert res.registered.all() and not res.unplaced
    assert res.track_ok.all()
    assert np.nanmax(res.obs_residual_px) < 1e-6
    assert reproj(res, v, t, xy).max() < 1e-6          # the returned P, X are pixel-frame
    assert res.triplet_sigma_ratio.max() < 1e-10
    assert res.admm_history["sigma_ratio"][-1] < 1e-10
    assert set(res.times) >= {"cover", "admm", "cameras", "triangulation", "ba", "total"}


def test_noisy_scene():
    F, w, v, t, xy, n, _, _ = synthetic(noise=0.5, seed=1, missing=0.3)
    pre = projective_reconstruction(F, w, v, t, xy, n, options=ProjectiveOptions(run_ba=False))
    res = projective_reconstruction(F, w, v, t, xy, n)
    assert res.registered.all()
    e = res.obs_residual_px
    assert np.isfinite(e).all()
    # Near the noise level (0.5 px per axis: mean norm ≈ 0.63 px, less after fitting).
    assert e.mean() < 0.63 and e.mean() < pre.mean_reprojection_error_px
    assert np.allclose(reproj(res, v, t, xy), e, atol=1e-6)
    assert res.ba_final_cost <= res.ba_initial_cost
    assert [round(st["loss_scale_px"], 6) for st in res.ba_stages] == [0.3, 0.01]
    assert all(st["final_cost"] <= st["initial_cost"] for st in res.ba_stages)


def test_unreachable_and_disconnected_views():
    F, w, v, t, xy, n, _, _ = synthetic(n=10, seed=2)
    # Views 0-6 keep all their pairs; 7-9 form a triangle of their own; view 9 also keeps a
    # single pair with view 0.  So 7, 8, 9 lie outside the largest triplet component.
    F = {k: f for k, f in F.items() if (k[0] < 7 and k[1] < 7) or (k[0] >= 7) or k == (0, 9)}
    res = projective_reconstruction(F, w, v, t, xy, n)
    assert res.registered[:7].all() and not res.registered[7:].any()
    assert set(res.unplaced) == {7, 8, 9}
    assert np.isnan(res.P[7:]).all()
    assert np.isnan(res.obs_residual_px[v >= 7]).all()
    assert np.nanmax(res.obs_residual_px[v < 7]) < 1e-6


def test_user_errors():
    F, w, v, t, xy, n, _, _ = synthetic(n=4, n_points=20)
    with pytest.raises(UserError):
        projective_reconstruction(F, w, v, t, xy, 2)
    with pytest.raises(UserError):
        projective_reconstruction(F, w, v[:-1], t, xy, n)
    with pytest.raises(UserError):
        projective_reconstruction({}, w, v, t, xy, n)
    with pytest.raises(UserError):
        projective_reconstruction(F, w, v + 10, t, xy, n)
    with pytest.raises(UserError):
        projective_reconstruction({k: np.zeros((3, 3)) for k in F}, w, v, t, xy, n)


def test_normalization_zero_mean_unit_variance():
    rng = np.random.default_rng(0)
    v = np.repeat([0, 1, 2], 200)
    xy = rng.normal([300, 200], [50, 40], (600, 2))
    N = normalization_transforms(v, xy, 3)
    xn = np.einsum("kij,kj->ki", N[v][:, :2, :2], xy) + N[v][:, :2, 2]
    for i in range(3):
        p = xn[v == i]
        assert np.allclose(p.mean(0), 0, atol=1e-12)
        assert np.isclose(p.var(0).mean(), 1.0)
    # Strongly anisotropic images: per-axis scaling.
    xy2 = rng.normal([300, 200], [100, 10], (600, 2))
    N2 = normalization_transforms(v, xy2, 3)
    p = (np.einsum("kij,kj->ki", N2[v][:, :2, :2], xy2) + N2[v][:, :2, 2])[v == 0]
    assert np.allclose(p.var(0), 1.0)


@pytest.mark.parametrize("name", ALL)
def test_olsson_files_run(name):
    if name not in SMALL and not os.environ.get("GPSFM_OLSSON_ALL"):
        pytest.skip("large Olsson file: set GPSFM_OLSSON_ALL=1 (scripts/benchmarks/paper_table.py "
                    "runs all)")
    path = shared_path("olsson", f"{name}.mat")
    d = load_olsson(path)
    res = projective_reconstruction(d["F_hat"], d["weights"], d["obs_view"], d["obs_track"],
                                    d["obs_xy"], d["n_views"])
    assert res.registered.all() and not res.unplaced
    assert res.track_ok.all() and np.isfinite(res.obs_residual_px).all()
    # Every triplet rank 6 to within 1e-5 (Park Gate has one ill-conditioned triplet, σ6/σ1 ≈
    # 0.05, that converges slowly: 2e-6 after 1000 iterations); typical ones reach ~1e-10.
    assert np.median(res.triplet_sigma_ratio) < 1e-8
    assert res.triplet_sigma_ratio.max() < 1e-5
    with open(shared_path("olsson", "paper_table1.csv"), newline="") as fh:
        paper = {r["dataset"]: r for r in csv.DictReader(fh)}[name.replace("_", " ")]
    # Within 5 % of the paper's GPSfM error (the table script reports the exact comparison).
    assert res.mean_reprojection_error_px < 1.05 * float(paper["gpsfm_err_px"])
