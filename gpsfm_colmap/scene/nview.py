"""The n-view fundamental matrix, stored sparsely as one 3×3 block per measured pair.

GPSfM (Kasten et al. 2019) arranges the pairwise fundamental matrices of n images in a symmetric
3n×3n matrix ``F`` whose (i, j) block is ``F_ij`` with ``x_iᵀ F_ij x_j = 0``, ``F_ji = F_ijᵀ`` and
zero diagonal blocks.  Theorem 1: ``F`` comes from cameras (is *consistent*) iff it has rank 6
with exactly three positive and three negative eigenvalues and every 3×3n block row has rank 3.

View graphs of hundreds of images never need the dense matrix: :class:`NViewMatrix` keeps the
blocks of the measured pairs ``(i, j)``, ``i < j`` only, and gathers the 9×9 matrices of triplets
(``triplet_matrices``) in one fancy-indexing call.  ``to_dense`` exists for tests and small
problems (``gpsfm_colmap.estimators.reference.theorem1`` checks Theorem 1 on a dense matrix).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UserError

#: Slot order of the three pairs of a sorted triplet (a, b, c): (a, b), (a, c), (b, c).
TRIPLET_SLOTS: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (1, 2))


@dataclass
class NViewMatrix:
    """Sparse symmetric n-view fundamental matrix.

    pairs:  (E, 2) int, ``i < j``, sorted lexicographically, unique.
    blocks: (E, 3, 3) ``F_ij`` with ``x_iᵀ F_ij x_j = 0`` (the lower block is its transpose).
    """

    n_views: int
    pairs: np.ndarray
    blocks: np.ndarray

    def __post_init__(self) -> None:
        self.pairs = np.asarray(self.pairs, dtype=np.int64).reshape(-1, 2)
        self.blocks = np.asarray(self.blocks, dtype=np.float64).reshape(-1, 3, 3)
        if len(self.pairs) != len(self.blocks):
            raise ValueError("pairs and blocks differ in length")
        if len(self.pairs) and (self.pairs[:, 0] >= self.pairs[:, 1]).any():
            raise ValueError("pairs must have i < j")
        order = np.lexsort((self.pairs[:, 1], self.pairs[:, 0]))
        self.pairs, self.blocks = self.pairs[order], self.blocks[order]
        self._key = self.pairs[:, 0] * self.n_views + self.pairs[:, 1]
        if len(self._key) > 1 and (np.diff(self._key) == 0).any():
            raise ValueError("duplicate pairs")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, F: dict[tuple[int, int], np.ndarray], n_views: int) -> "NViewMatrix":
        """From ``{(i, j): F_ij}``; a key with ``i > j`` is stored transposed as ``(j, i)``."""
        pairs, blocks = [], []
        for (i, j), Fij in F.items():
            Fij = np.asarray(Fij, dtype=np.float64)
            if Fij.shape != (3, 3):
                raise UserError(f"fundamental matrix of pair ({i}, {j}) is not 3×3")
            if i == j or not (0 <= i < n_views and 0 <= j < n_views):
                raise UserError(f"pair ({i}, {j}) is not a pair of distinct views < {n_views}")
            if i > j:
                i, j, Fij = j, i, Fij.T
            pairs.append((i, j))
            blocks.append(Fij)
        return cls(n_views, np.array(pairs, np.int64).reshape(-1, 2),
                   np.array(blocks).reshape(-1, 3, 3))

    @classmethod
    def from_dense(cls, F: np.ndarray, tol: float = 0.0) -> "NViewMatrix":
        """From a dense (3n, 3n) matrix; upper blocks with max |entry| > tol are kept."""
        n = F.shape[0] // 3
        Fb = F.reshape(n, 3, n, 3).transpose(0, 2, 1, 3)
        i, j = np.triu_indices(n, 1)
        keep = np.abs(Fb[i, j]).reshape(len(i), 9).max(axis=1) > tol
        return cls(n, np.stack([i[keep], j[keep]], 1), Fb[i[keep], j[keep]])

    @classmethod
    def from_cameras(cls, P: np.ndarray, pairs: np.ndarray | None = None) -> "NViewMatrix":
        """Consistent n-view matrix of cameras P (n, 3, 4) (all pairs when pairs is None)."""
        n = len(P)
        if pairs is None:
            pairs = np.stack(np.triu_indices(n, 1), 1)
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        return cls(n, pairs, fundamental_from_cameras(P[pairs[:, 0]], P[pairs[:, 1]]))

    # -- access -------------------------------------------------------------------------------
    def index(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Block index of pairs (i, j), i < j (arrays); -1 where the pair is not stored."""
        key = np.asarray(i, np.int64) * self.n_views + np.asarray(j, np.int64)
        if len(self._key) == 0:
            return np.full(key.shape, -1, np.int64)
        pos = np.minimum(np.searchsorted(self._key, key), len(self._key) - 1)
        return np.where(self._key[pos] == key, pos, -1)

    def triplet_edges(self, triplets: np.ndarray) -> np.ndarray:
        """(m, 3) block indices of the slots (a,b), (a,c), (b,c) of sorted triplets (m, 3)."""
        t = np.asarray(triplets, np.int64).reshape(-1, 3)
        return np.stack([self.index(t[:, a], t[:, b]) for a, b in TRIPLET_SLOTS], 1)

    def triplet_matrices(self, triplets: np.ndarray, blocks: np.ndarray | None = None
                         ) -> np.ndarray:
        """(m, 9, 9) symmetric 3-view matrices of sorted triplets (all three pairs stored)."""
        edges = self.triplet_edges(triplets)
        if (edges < 0).any():
            raise ValueError("a triplet uses a pair that is not stored")
        return assemble_triplets(self.blocks if blocks is None else blocks, edges)

    def to_dense(self) -> np.ndarray:
        """(3n, 3n) dense matrix; for tests and small problems only."""
        n = self.n_views
        Fb = np.zeros((n, n, 3, 3))
        Fb[self.pairs[:, 0], self.pairs[:, 1]] = self.blocks
        Fb[self.pairs[:, 1], self.pairs[:, 0]] = self.blocks.transpose(0, 2, 1)
        return Fb.transpose(0, 2, 1, 3).reshape(3 * n, 3 * n)

    def normalized(self, N: np.ndarray) -> "NViewMatrix":
        """Blocks ``N_i⁻ᵀ F_ij N_j⁻¹`` (image transforms N (n, 3, 3)), each scaled to unit norm."""
        Ninv = np.linalg.inv(N)
        B = Ninv[self.pairs[:, 0]].transpose(0, 2, 1) @ self.blocks @ Ninv[self.pairs[:, 1]]
        B /= np.linalg.norm(B, axis=(1, 2), keepdims=True)
        return NViewMatrix(self.n_views, self.pairs, B)


def assemble_triplets(blocks: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(m, 9, 9) matrices from pair blocks (E, 3, 3) and slot edges (m, 3); zero diagonal."""
    m = len(edges)
    T = np.zeros((m, 3, 3, 3, 3))
    for s, (a, b) in enumerate(TRIPLET_SLOTS):
        Fab = blocks[edges[:, s]]
        T[:, a, b] = Fab
        T[:, b, a] = Fab.transpose(0, 2, 1)
    return T.transpose(0, 1, 3, 2, 4).reshape(m, 9, 9)


def skew(t: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices [t]× of vectors (..., 3)."""
    t = np.asarray(t, dtype=np.float64)
    S = np.zeros(t.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -t[..., 2], t[..., 1], -t[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = t[..., 2], -t[..., 1], t[..., 0]
    return S


def fundamental_from_cameras(Pi: np.ndarray, Pj: np.ndarray) -> np.ndarray:
    """(..., 3, 3) ``F_ij = A_i⁻ᵀ [t_i − t_j]× A_j⁻¹`` for cameras ``P = [A | a]``, ``t = A⁻¹a``.

    ``x_iᵀ F_ij x_j = 0``, and these blocks carry the scales that make the n-view matrix
    consistent (``F = UVᵀ + VUᵀ`` with ``V_i = A_i⁻ᵀ``, ``U_i = V_i [t_i]×``).  Needs invertible
    left 3×3 parts (cameras whose centres are finite).
    """
    Ai, Aj = Pi[..., :3], Pj[..., :3]
    ti = np.linalg.solve(Ai, Pi[..., 3:])[..., 0]
    tj = np.linalg.solve(Aj, Pj[..., 3:])[..., 0]
    Ai_inv_T = np.linalg.inv(Ai).swapaxes(-1, -2)
    return Ai_inv_T @ skew(ti - tj) @ np.linalg.inv(Aj)


def sigma_ratio(T: np.ndarray) -> np.ndarray:
    """(m,) σ7/σ6 of symmetric (m, 9, 9) matrices (singular values = |eigenvalues|)."""
    s = np.sort(np.abs(np.linalg.eigvalsh(T)), axis=-1)
    return s[:, 2] / np.maximum(s[:, 3], np.finfo(float).tiny)
