"""The sparse n-view matrix and Theorem 1 (GPSfM) on n-view matrices from random cameras."""

from __future__ import annotations

import numpy as np
import pytest

from gpsfm_colmap.errors import UserError
from gpsfm_colmap.estimators.reference import theorem1
from gpsfm_colmap.scene.nview import NViewMatrix, fundamental_from_cameras, sigma_ratio


def random_cameras(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 4) generic projective cameras with finite centres."""
    return rng.standard_normal((n, 3, 4))


def test_fundamental_from_cameras_epipolar_constraint():
    rng = np.random.default_rng(0)
    P = random_cameras(2, rng)
    X = np.c_[rng.standard_normal((50, 3)), np.ones(50)]
    x0, x1 = X @ P[0].T, X @ P[1].T
    F01 = fundamental_from_cameras(P[0], P[1])
    r = np.einsum("ka,ab,kb->k", x0, F01, x1)
    scale = np.linalg.norm(x0, axis=1) * np.linalg.norm(x1, axis=1) * np.linalg.norm(F01)
    assert np.abs(r / scale).max() < 1e-12
    assert np.linalg.matrix_rank(F01, tol=1e-10 * np.linalg.norm(F01)) == 2


@pytest.mark.parametrize("n", [3, 5, 12])
def test_theorem1_holds_for_cameras(n):
    rng = np.random.default_rng(n)
    F = NViewMatrix.from_cameras(random_cameras(n, rng)).to_dense()
    rep = theorem1(F)
    assert rep.symmetric and rep.zero_diagonal
    assert rep.sigma_ratio < 1e-10
    assert (rep.n_positive, rep.n_negative) == (3, 3)
    assert rep.block_row_ratio > 1e-6
    assert rep.consistent


def test_theorem1_invariant_to_block_scales_of_a_triplet():
    # Corollary 2: any scaling of the three blocks of a consistent triplet stays consistent.
    rng = np.random.default_rng(3)
    nv = NViewMatrix.from_cameras(random_cameras(3, rng))
    nv.blocks *= np.array([2.5, -0.3, 7.0])[:, None, None]
    assert theorem1(nv.to_dense()).consistent


def test_theorem1_fails_on_perturbed_matrices():
    rng = np.random.default_rng(4)
    nv = NViewMatrix.from_cameras(random_cameras(6, rng))
    noisy = NViewMatrix(nv.n_views, nv.pairs, nv.blocks + 1e-3 * rng.standard_normal(
        nv.blocks.shape))
    rep = theorem1(noisy.to_dense())
    assert not rep.consistent and rep.sigma_ratio > 1e-6
    # Rescaling the blocks of more than a triplet breaks rank 6 (scales matter for n > 3).
    scaled = NViewMatrix(nv.n_views, nv.pairs, nv.blocks * rng.uniform(0.5, 2, len(nv.pairs))[
        :, None, None])
    assert not theorem1(scaled.to_dense()).consistent
    # A matrix that is not symmetric fails.
    F = nv.to_dense()
    F[0, 3] += 1.0
    assert not theorem1(F).symmetric


def test_sparse_dense_round_trip_and_triplets():
    rng = np.random.default_rng(5)
    P = random_cameras(7, rng)
    pairs = np.array([[0, 1], [0, 2], [1, 2], [2, 5], [1, 5], [3, 6]])
    nv = NViewMatrix.from_cameras(P, pairs)
    D = nv.to_dense()
    assert np.allclose(D, D.T)
    back = NViewMatrix.from_dense(D)
    assert np.array_equal(back.pairs, nv.pairs) and np.allclose(back.blocks, nv.blocks)
    T = nv.triplet_matrices(np.array([[0, 1, 2], [1, 2, 5]]))
    assert T.shape == (2, 9, 9)
    assert np.allclose(T[1][:3, 6:], nv.blocks[nv.index(np.array([1]), np.array([5]))[0]])
    assert np.allclose(T[1][6:, :3], T[1][:3, 6:].T)
    assert np.all(sigma_ratio(T) < 1e-10)
    assert nv.index(np.array([3, 0]), np.array([4, 1])).tolist() == [-1, 0]
    with pytest.raises(ValueError):
        nv.triplet_matrices(np.array([[0, 3, 6]]))


def test_from_dict_transposes_and_rejects_bad_keys():
    rng = np.random.default_rng(6)
    A = rng.standard_normal((3, 3))
    nv = NViewMatrix.from_dict({(2, 0): A}, 3)
    assert nv.pairs.tolist() == [[0, 2]] and np.allclose(nv.blocks[0], A.T)
    with pytest.raises(UserError):
        NViewMatrix.from_dict({(1, 1): A}, 3)
    with pytest.raises(UserError):
        NViewMatrix.from_dict({(0, 5): A}, 3)
    with pytest.raises(UserError):
        NViewMatrix.from_dict({(0, 1): np.eye(2)}, 3)


def test_normalized_blocks():
    rng = np.random.default_rng(7)
    P = random_cameras(3, rng)
    N = np.array([[[0.01, 0, -3], [0, 0.01, -2], [0, 0, 1]]] * 3)
    nv = NViewMatrix.from_cameras(P).normalized(N)
    # Normalised blocks are the blocks of the normalised cameras N_i P_i, up to scale.
    ref = NViewMatrix.from_cameras(N @ P)
    for a, b in zip(nv.blocks, ref.blocks):
        b = b / np.linalg.norm(b)
        assert min(np.abs(a - b).max(), np.abs(a + b).max()) < 1e-10
    assert np.allclose(np.linalg.norm(nv.blocks, axis=(1, 2)), 1)
