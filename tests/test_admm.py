"""ADMM on the n-view fundamental matrix: exact rank 6 on noise-free input, lower on noisy input."""

from __future__ import annotations

import numpy as np
import pytest

from gpsfm_colmap.estimators import kernels
from gpsfm_colmap.estimators.admm import ADMMOptions, admm_rank6, project_rank6, triplet_consistency
from gpsfm_colmap.scene.nview import NViewMatrix, sigma_ratio


def chain_triplets(n: int) -> np.ndarray:
    """(n-2, 3) triplets (i, i+1, i+2) — adjacent ones share a pair."""
    return np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], 1)


def scene(n: int, seed: int, noise: float):
    rng = np.random.default_rng(seed)
    P = rng.standard_normal((n, 3, 4))
    triplets = np.concatenate([chain_triplets(n), [[0, 2, 4], [1, 3, 5]]])
    pairs = np.unique(np.sort(np.concatenate([triplets[:, [0, 1]], triplets[:, [0, 2]],
                                              triplets[:, [1, 2]]]), axis=1), axis=0)
    nv = NViewMatrix.from_cameras(P, pairs)
    # Measured blocks have arbitrary scales (and signs), as real F's do, plus noise.
    blocks = nv.blocks * rng.uniform(0.3, 3.0, len(pairs))[:, None, None]
    blocks = blocks + noise * np.linalg.norm(blocks, axis=(1, 2))[:, None, None] * \
        rng.standard_normal(blocks.shape)
    blocks /= np.linalg.norm(blocks, axis=(1, 2), keepdims=True)
    nv = NViewMatrix(n, pairs, blocks)
    return nv, triplets


def test_project_rank6_is_the_truncated_svd():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((20, 9, 9))
    A = A + A.transpose(0, 2, 1)
    B = project_rank6(A)
    U, s, Vt = np.linalg.svd(A)
    s[:, 6:] = 0
    assert np.allclose(B, (U * s[:, None, :]) @ Vt, atol=1e-12)
    assert np.allclose(B, B.transpose(0, 2, 1))


def test_admm_noise_free_reaches_rank6():
    nv, triplets = scene(8, 0, noise=0.0)
    edges = nv.triplet_edges(triplets)
    # Corollary 2: each triplet is rank 6 whatever its block scales, so the input already is;
    # the ADMM must keep it so while making the shared blocks agree.
    res = admm_rank6(nv.blocks, edges, ADMMOptions(tol=1e-13, tol_dual=1e-10))
    assert res.sigma_ratio.max() < 1e-10
    assert res.history["sigma_ratio"][-1] < 1e-10
    assert len(res.history["primal"]) == res.iterations
    # F stays symmetric with zero diagonal blocks and near the (unit) measurements up to scale.
    T = res.T
    assert np.allclose(T, T.transpose(0, 2, 1))
    assert np.abs(res.F - nv.blocks).max() < 1e-9          # the measurements are the optimum
    assert np.abs(T.reshape(-1, 3, 3, 3, 3)[:, [0, 1, 2], :, [0, 1, 2], :]).max() == 0


def test_admm_noisy_lowers_sigma_ratio_and_stops_early():
    nv, triplets = scene(9, 2, noise=1e-2)
    edges = nv.triplet_edges(triplets)
    before = sigma_ratio(nv.triplet_matrices(triplets)).mean()
    res = admm_rank6(nv.blocks, edges, ADMMOptions())
    assert res.sigma_ratio.mean() < 1e-6 * before
    hist = res.history
    assert hist["sigma_ratio"][-1] < hist["sigma_ratio"][0]
    assert hist["primal"][-1] < 1e-8
    # The documented early stop ends the loop once both residuals are below their tolerances.
    quick = admm_rank6(nv.blocks, edges, ADMMOptions(tol=1e-6, tol_dual=1e-6))
    assert quick.converged and quick.iterations < 200
    assert quick.history["primal"][-1] < 1e-6 and quick.history["dual"][-1] < 1e-6
    # The optimum stays close to the measurements (the data term).
    change = np.linalg.norm(res.F - nv.blocks) / np.linalg.norm(nv.blocks)
    assert change < 0.1


def test_admm_respects_max_iterations():
    nv, triplets = scene(6, 3, noise=1e-2)
    res = admm_rank6(nv.blocks, nv.triplet_edges(triplets), ADMMOptions(max_iterations=7))
    assert res.iterations == 7 and not res.converged


def test_triplet_consistency_separates_consistent_from_noisy():
    clean, tr = scene(6, 4, noise=0.0)
    noisy, _ = scene(6, 4, noise=3e-2)
    c_clean = triplet_consistency(clean.triplet_matrices(tr), 200, tol=1e-12)
    c_noisy = triplet_consistency(noisy.triplet_matrices(tr), 200, tol=1e-12)
    assert c_clean.max() < 1e-6
    assert c_noisy.min() > 1e-3


def test_triplet_consistency_returns_rank6_matrices():
    noisy, tr = scene(6, 4, noise=3e-2)
    T_hat = noisy.triplet_matrices(tr)
    c, B = triplet_consistency(T_hat, 300, tol=1e-12, return_matrices=True)
    assert np.allclose(c, triplet_consistency(T_hat, 300, tol=1e-12))
    assert B.shape == T_hat.shape and np.allclose(B, B.transpose(0, 2, 1))
    s = np.linalg.svd(B, compute_uv=False)
    assert (s[:, 6] / s[:, 5]).max() < 1e-8
    # Close to the measured matrices (the data term), rank 6 by construction.
    assert np.all(np.linalg.norm((B - T_hat).reshape(len(tr), -1), axis=1) < 0.5)


@pytest.mark.skipif(not kernels.available(), reason="numba not available")
def test_compiled_admm_is_the_numpy_route(monkeypatch):
    """The compiled projections (warm Jacobi sweeps instead of LAPACK) give the numpy route's
    ADMM: the same iterations and the same F to rounding, on both the n-view and the
    single-triplet ADMM."""
    nv, triplets = scene(12, 3, noise=1e-2)
    edges = nv.triplet_edges(triplets)
    T_hat = nv.triplet_matrices(triplets)
    compiled = admm_rank6(nv.blocks, edges, ADMMOptions(max_iterations=400))
    c_compiled, B_compiled = triplet_consistency(T_hat, 60, return_matrices=True)
    monkeypatch.setenv("GPSFM_NO_NUMBA", "1")
    assert not kernels.available()
    plain = admm_rank6(nv.blocks, edges, ADMMOptions(max_iterations=400))
    c_plain, B_plain = triplet_consistency(T_hat, 60, return_matrices=True)
    assert compiled.iterations == plain.iterations
    assert np.abs(compiled.F - plain.F).max() < 1e-12
    assert np.allclose(compiled.history["primal"], plain.history["primal"], rtol=1e-6,
                       atol=1e-14)
    assert np.allclose(c_compiled, c_plain, rtol=1e-9)
    assert np.abs(B_compiled - B_plain).max() < 1e-12
