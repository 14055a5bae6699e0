"""Projective cameras from consistent n-view matrices (GPSfM Corollary 1, Sec. 3.2).

Corollary 1: for a consistent F, take its three positive and three negative eigenpairs,
F = XXᵀ − YYᵀ (columns scaled by √|λ|); U = (X − Y)/√2, V = (X + Y)/√2, so F = UVᵀ + VUᵀ.
After swapping U and V if needed, every 3×3 block V_i has rank 3 and U_i rank 2; T_i = V_i⁻¹U_i
is skew, T_i = [t_i]×, and P_i = [V_i⁻ᵀ | V_i⁻ᵀ t_i].  The cameras are unique up to a 4×4
homography.

Each triplet of the cover gives its three cameras in its own frame; the triplets are brought to
one frame by traversing the triplet graph best-first (highest stability first): a new triplet is
mapped by the homography H with P'_v H ∝ P_v over its views that already have a camera (the two
it shares with a placed neighbour, and the third if another triplet placed it).  A view takes
its camera from the first triplet that places it.
"""

from __future__ import annotations

import heapq

import numpy as np
import scipy.sparse as sp

from ..log import logger


def cameras_from_nview(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corollary 1, batched: cameras (m, k, 3, 4) of symmetric (m, 3k, 3k) n-view matrices.

    Also returns ``ok`` (m,) — False where the matrix does not have three positive and three
    negative eigenvalues of significant size or a V_i is singular.
    """
    F = np.asarray(F, dtype=np.float64)
    single = F.ndim == 2
    if single:
        F = F[None]
    m, n3, _ = F.shape
    k = n3 // 3
    w, Q = np.linalg.eigh(F)                                   # ascending
    Xc = Q[:, :, -3:] * np.sqrt(np.abs(w[:, None, -3:]))       # three largest (positive)
    Yc = Q[:, :, :3] * np.sqrt(np.abs(w[:, None, :3]))         # three smallest (negative)
    top = np.abs(w).max(axis=1)
    ok = (w[:, -3] > 1e-9 * top) & (w[:, 2] < -1e-9 * top)
    U = (Xc - Yc) / np.sqrt(2.0)
    V = (Xc + Yc) / np.sqrt(2.0)
    Ub = U.reshape(m, k, 3, 3)
    Vb = V.reshape(m, k, 3, 3)

    def singularity(M: np.ndarray) -> np.ndarray:              # (m,) mean σ3/σ1 of blocks
        s = np.linalg.svd(M, compute_uv=False)
        return (s[..., 2] / np.maximum(s[..., 0], 1e-300)).mean(axis=1)

    swap = singularity(Vb) < singularity(Ub)
    sw = swap[:, None, None, None]
    Ub, Vb = np.where(sw, Vb, Ub), np.where(sw, Ub, Vb)
    cond = np.linalg.cond(Vb)
    ok &= np.isfinite(cond).all(axis=1) & (cond < 1e12).all(axis=1)
    Vb = np.where(ok[:, None, None, None], Vb, np.eye(3))
    T = np.linalg.solve(Vb, Ub)                                # (m, k, 3, 3) ≈ [t]×
    t = 0.5 * np.stack([T[..., 2, 1] - T[..., 1, 2], T[..., 0, 2] - T[..., 2, 0],
                        T[..., 1, 0] - T[..., 0, 1]], axis=-1)
    A = np.linalg.inv(Vb).swapaxes(-1, -2)                     # V⁻ᵀ
    P = np.concatenate([A, (A @ t[..., None])], axis=-1)       # (m, k, 3, 4)
    P /= np.linalg.norm(P, axis=(-2, -1), keepdims=True)
    return (P[0], ok[0]) if single else (P, ok)


def homography_between(Pa_src: np.ndarray, Pa_dst: np.ndarray) -> np.ndarray:
    """(4, 4) H with ``Pa_src[v] @ H ∝ Pa_dst[v]`` for v over (k ≥ 2, 3, 4) camera pairs.

    Linear least squares over vec(H) and one scale per camera: (12k × (16 + k)) null vector.
    """
    k = len(Pa_src)
    M = np.zeros((12 * k, 16 + k))
    for v in range(k):
        # vec(P H) row-major = kron(P, I4) vec(H)
        M[12 * v:12 * v + 12, :16] = np.kron(Pa_src[v], np.eye(4))
        M[12 * v:12 * v + 12, 16 + v] = -Pa_dst[v].ravel()
    _, _, Vt = np.linalg.svd(M)
    return Vt[-1, :16].reshape(4, 4)


def register_triplets(triplets: np.ndarray, P_trip: np.ndarray, adjacency: sp.csr_matrix,
                      score: np.ndarray, n_views: int, valid: np.ndarray | None = None,
                      align_all_placed: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Bring per-triplet cameras into one projective frame.

    triplets:  (m, 3) sorted views;  P_trip: (m, 3, 3, 4) cameras of each triplet;
    adjacency: (m, m) triplet graph;  score: (m,) traversal priority (higher first);
    valid:     (m,) triplets whose cameras may be used.
    align_all_placed: align a new triplet on all its views that already have a camera (else
               on the two views it shares with the triplet it is reached from).
    Returns P (n_views, 3, 4) (NaN where not placed) and placed (m,) bool per triplet.
    """
    m = len(triplets)
    valid = np.ones(m, bool) if valid is None else np.asarray(valid, bool)
    P = np.full((n_views, 3, 4), np.nan)
    placed = np.zeros(m, bool)
    if not valid.any():
        return P, placed
    A = adjacency.tocsr()
    start = int(np.flatnonzero(valid)[np.argmax(score[valid])])
    frame = {start: P_trip[start]}
    placed[start] = True
    heap: list[tuple[float, int, int]] = []

    def push_neighbours(t: int) -> None:
        for u in A.indices[A.indptr[t]:A.indptr[t + 1]]:
            if valid[u] and not placed[u]:
                heapq.heappush(heap, (-float(score[u]), int(u), t))

    for a, v in enumerate(triplets[start]):
        P[v] = frame[start][a]
    push_neighbours(start)
    while heap:
        _, u, t = heapq.heappop(heap)
        if placed[u]:
            continue
        # Align on every view of u that already has a camera (the two shared with t, and the
        # third when another triplet placed it): three cameras condition H better than two.
        if align_all_placed:
            idx = [a for a, v in enumerate(triplets[u]) if np.isfinite(P[v, 0, 0])]
            H = homography_between(P_trip[u][idx], P[triplets[u][idx]])
        else:  # only the two views shared with t, in t's frame
            shared = np.intersect1d(triplets[u], triplets[t])
            iu = [int(np.flatnonzero(triplets[u] == v)[0]) for v in shared]
            it = [int(np.flatnonzero(triplets[t] == v)[0]) for v in shared]
            H = homography_between(P_trip[u][iu], frame[t][it])
        Pu = P_trip[u] @ H
        Pu /= np.linalg.norm(Pu, axis=(1, 2), keepdims=True)
        frame[u] = Pu
        placed[u] = True
        for a, v in enumerate(triplets[u]):
            if np.isnan(P[v, 0, 0]):
                P[v] = Pu[a]
        push_neighbours(u)
    logger.debug("registered %d/%d triplets", placed.sum(), m)
    return P, placed
