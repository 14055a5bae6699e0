"""View-graph cleaning: find verified pairs that are wrong but agree with their own matches.

On repeated structure (windows, arcades) a matcher verifies pairs whose matches are wrong but
consistent with an F of their own: the pair-level check (``processors/pair_filter.py``) cannot
see them.  The redundancy of the view graph can: three right pairs (i, j), (i, k), (j, k) come
from three cameras, so one *consistent* triplet geometry explains the inlier matches of all
three; a wrong pair cannot be explained together with two right pairs.

For every triplet of the view graph (3-cliques; at most ``max_triplets_per_pair`` per pair, the
ones with the strongest pairs):

1. the three measured F's (normalised coordinates, unit-norm blocks) are made consistent by the
   single-triplet ADMM of GPSfM (``estimators.admm.triplet_consistency``) and cameras are taken
   from the rank-6 result (Corollary 1: ``estimators.cameras.cameras_from_nview``);
2. these cameras are refined by a batched Levenberg-Marquardt (exact Jacobian;
   ``lm_iterations`` steps) on the Sampson distances (px) of up to ``matches_per_pair`` inlier
   matches of each of the three pairs, with a Cauchy loss of scale ``max_error_px`` (robust:
   two right pairs keep their fit, a wrong third one is given up).  The ADMM's Frobenius fit
   alone is not a usable test: F's that are ill-conditioned along their epipoles (planar
   scenes: Strecha entry-P10) are far from consistent in that norm while their matches are
   perfectly consistent;
3. per pair and triplet, the *explained fraction*: the share of its sampled matches within
   ``max_error_px`` (COLMAP's own RANSAC threshold, 4 px) of the consistent triplet's epipolar
   geometry.

Per pair, the score is the median of its explained fractions over its triplets, weighted IRLS-
style by the trust of the two other pairs of each triplet (trust = the other pairs' own scores
mapped linearly from 0 at 0.25 to 1 at 0.75): a pair is judged by the triplets whose other
pairs are themselves right (Zach et al., CVPR 2010: a pair is suspect when the cycles through it
are inconsistent while those of its neighbours are not).  A pair whose score is below
``min_explained_fraction`` (a majority, 0.5) in at least ``min_triplets`` triplets is suspect.

Suspect pairs are removed unless that disconnects the graph (an image would lose all its pairs,
or a component would split): a maximum spanning forest is taken with every unsuspected pair
before any suspect, and the suspects it needs are kept (``kept_for_connectivity``, logged).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import minimum_spanning_tree

from ..estimators.admm import triplet_consistency
from ..estimators.cameras import cameras_from_nview
from ..log import logger
from ..scene.nview import NViewMatrix, skew
from .triplet_cover import triangles

_SLOTS = ((0, 1), (0, 2), (1, 2))
_CHUNK = 1024  # triplets per batch (and per thread task)


@dataclass
class ViewGraphCleaningOptions:
    """Options of :func:`clean_view_graph`."""

    #: A match is explained by a triplet's consistent geometry within this Sampson distance
    #: (px); also the scale of the Cauchy loss.  COLMAP's two-view RANSAC max_error is 4 px.
    max_error_px: float = 4.0
    #: A pair is suspect when the (trust-weighted median) share of its matches that its
    #: triplets explain is below this: fewer than half.
    min_explained_fraction: float = 0.5
    #: Pairs in fewer triplets are not judged (always kept).
    min_triplets: int = 2
    #: Inlier matches of each pair used in the triplet fit (evenly subsampled).
    matches_per_pair: int = 32
    #: Triplets per pair at most (those whose weakest pair is strongest are used first).
    max_triplets_per_pair: int = 30
    #: Single-triplet ADMM iterations (the cameras' start).
    admm_iterations: int = 30
    #: Levenberg-Marquardt steps from there.  One step is the test as calibrated: a converged
    #: fit (10 steps) bends to the wrong pairs too (castle-P30: 5 suspects instead of 63, of
    #: which 62 are wrong by the ground truth), while one step also flags right pairs of nearly
    #: parallel views (828 of the 3059 of the 198-image survey; 10 steps: 23), which the mapper
    #: down-weights rather than removes.
    lm_iterations: int = 1
    #: IRLS rounds of the trust weighting (0: the plain median over the triplets).
    irls_iterations: int = 6
    #: Threads for the triplets (-1: all cores; the mapper sets its ``num_threads``).
    num_threads: int = 1
    #: Keep the suspects a spanning forest needs, so no image or component is cut off.
    keep_connected: bool = True


@dataclass
class SuspectPair:
    """A pair the cleaning judged wrong."""

    image_id1: int
    image_id2: int
    num_inliers: int
    score: float  #: trust-weighted median explained fraction over its triplets
    num_triplets: int
    reason: str


@dataclass
class ViewGraphCleaningResult:
    """Result of :func:`clean_view_graph`.

    kept: the input pairs that stay (order kept), including ``kept_for_connectivity``.
    suspects: the pairs removed.  kept_for_connectivity: suspects kept to stay connected.
    scores: (image_id1, image_id2) -> score of every judged pair.
    """

    kept: list
    suspects: list[SuspectPair]
    kept_for_connectivity: list[SuspectPair] = field(default_factory=list)
    scores: dict[tuple[int, int], float] = field(default_factory=dict)
    num_pairs: int = 0
    num_judged: int = 0
    num_triplets: int = 0
    seconds: float = 0.0
    image_names: dict[int, str] = field(default_factory=dict)  #: filled by the caller
    #: What the caller did with the suspects: "removed" or "down-weighted" (the mapper's
    #: default: kept for tracks and BA, down-weighted in the triplet cover and ADMM).
    action: str = "removed"

    @property
    def num_suspects(self) -> int:
        return len(self.suspects)


def _normalizations(keypoints: dict[int, np.ndarray], views: list[int],
                    image_sizes: dict[int, tuple[int, int]] | None) -> np.ndarray:
    """(n, 3, 3) N_i: keypoints of image i to zero mean, mean distance √2 (isotropic)."""
    N = np.zeros((len(views), 3, 3))
    for v, image_id in enumerate(views):
        k = np.asarray(keypoints.get(image_id, np.zeros((0, 2))), np.float64)[:, :2]
        k = k[np.isfinite(k).all(axis=1)]
        if len(k) >= 2:
            mu = k.mean(axis=0)
            rms = np.sqrt(((k - mu) ** 2).sum(axis=1).mean())
        else:
            w, h = (image_sizes or {}).get(image_id, (2.0, 2.0))
            mu, rms = np.array([w / 2.0, h / 2.0]), max(w, h) / 2.0
        s = np.sqrt(2.0) / max(rms, 1e-12)
        N[v] = [[s, 0.0, -s * mu[0]], [0.0, s, -s * mu[1]], [0.0, 0.0, 1.0]]
    return N


def _select_triplets(T: np.ndarray, edges: np.ndarray, weights: np.ndarray, n_edges: int,
                     cap: int) -> np.ndarray:
    """(m,) bool: triplets kept, strongest (weakest pair's inliers) first, ≤ cap per pair."""
    if cap <= 0 or len(T) == 0:
        return np.ones(len(T), bool)
    strength = weights[edges].min(axis=1)
    order = np.argsort(-strength, kind="stable")
    count = np.zeros(n_edges, np.int64)
    keep = np.zeros(len(T), bool)
    for t in order:
        e = edges[t]
        if (count[e] < cap).any():
            keep[t] = True
            count[e] += 1
    return keep


def _sampson(F: np.ndarray, Xa: np.ndarray, Xb: np.ndarray, grad: bool = False):
    """(m, K) signed Sampson distances of ``x_aᵀ F x_b = 0``; F (m, 3, 3), X (m, K, 3).

    ``grad``: also their derivatives by the entries of F, (m, K, 9) row-major (exact: the
    distance is ``x_aᵀ F x_b / ‖(F x_b)₁,₂, (Fᵀ x_a)₁,₂‖``); 0 where the distance is not
    finite."""
    Fxb = Xb @ np.swapaxes(F, 1, 2)          # (m, K, 3) lines in a
    Ftxa = Xa @ F                            # (m, K, 3) lines in b
    num = np.einsum("mki,mki->mk", Xa, Fxb)
    den = np.sqrt(Fxb[..., 0] ** 2 + Fxb[..., 1] ** 2 + Ftxa[..., 0] ** 2 + Ftxa[..., 1] ** 2)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        r = num / den
        ok = np.isfinite(r)
        if not grad:
            return np.where(ok, r, 1e6)
        # d num / dF_pq = xa_p xb_q;  d den / dF_pq = (l_p xb_q [p<2] + xa_p l'_q [q<2]) / den
        D = np.zeros(F.shape[:1] + num.shape[1:] + (3, 3))
        D[..., :2, :] = Fxb[..., :2, None] * Xb[..., None, :]
        D[..., :, :2] += Xa[..., :, None] * Ftxa[..., None, :2]
        G = (Xa[..., :, None] * Xb[..., None, :]) / den[..., None, None] \
            - (num / den ** 3)[..., None, None] * D
        G = np.where((ok & np.isfinite(G).all(axis=(2, 3)))[..., None, None], G, 0.0)
    return np.where(ok, r, 1e6), G.reshape(G.shape[:2] + (9,))


def _slot_fundamentals(theta: np.ndarray, derivatives: bool = False):
    """(3, m, 3, 3) F of the slots (a,b), (a,c), (b,c) for cameras [I|0], P_b, P_c = theta
    (m, 24: P_b, P_c row-major); NaN for a triplet whose cameras have a singular left 3×3.

    ``derivatives``: also (3, m, 24, 9) their derivatives by theta, exact (no differences): with
    ``V = A⁻ᵀ``, ``t = A⁻¹a`` and ``F_ij = V_i [t_i − t_j]× V_jᵀ``, ``dA⁻¹ = −A⁻¹ dA A⁻¹`` and
    ``dt = A⁻¹(da − dA t)``.
    """
    m = len(theta)
    A = np.zeros((m, 3, 3, 3))
    a = np.zeros((m, 3, 3))
    A[:, 0] = np.eye(3)
    P = theta.reshape(m, 2, 3, 4)
    A[:, 1:], a[:, 1:] = P[..., :3], P[..., 3]
    bad = ~(np.abs(np.linalg.det(A[:, 1:])) > 1e-300).all(axis=1)
    if bad.any():  # (a singular camera makes the batched inverse fail for all)
        A[bad] = np.eye(3)
    with np.errstate(all="ignore"):
        Ainv = np.linalg.inv(A)                                        # (m, 3 cams, 3, 3)
        t = np.einsum("mcij,mcj->mci", Ainv, a)
        F = np.zeros((3, m, 3, 3))
        dF = np.zeros((3, m, 24, 3, 3)) if derivatives else None
        offset = (None, 0, 12)                                         # camera a is fixed
        for s_, (i, j) in enumerate(_SLOTS):
            Vi, Wj = np.swapaxes(Ainv[:, i], 1, 2), Ainv[:, j]
            Su = skew(t[:, i] - t[:, j])
            F[s_] = Vi @ Su @ Wj
            if not derivatives:
                continue
            if offset[j] is not None:
                o, L = offset[j], Vi @ Su
                for r in range(3):
                    col = Ainv[:, j, :, r]                             # (m, 3) column r of A_j⁻¹
                    M1 = Vi @ skew(col) @ Wj
                    dF[s_, :, o + 4 * r + 3] = -M1
                    Lc = np.einsum("mij,mj->mi", L, col)
                    for c in range(3):
                        dF[s_, :, o + 4 * r + c] = (M1 * t[:, j, c, None, None]
                                                    - Lc[:, :, None] * Ainv[:, j, c, None, :])
            if offset[i] is not None:
                o, R = offset[i], Su @ Wj
                for r in range(3):
                    col = Ainv[:, i, :, r]
                    N1 = Vi @ skew(col) @ Wj
                    dF[s_, :, o + 4 * r + 3] = N1
                    Rc = np.einsum("mi,mij->mj", col, R)
                    for c in range(3):
                        dF[s_, :, o + 4 * r + c] = (-N1 * t[:, i, c, None, None]
                                                    - Ainv[:, i, c, :, None] * Rc[:, None, :])
    F[:, bad] = np.nan
    if not derivatives:
        return F
    dF[:, bad] = 0.0
    return F, dF.reshape(3, m, 24, 9)


def _residuals(theta: np.ndarray, Xa: list, Xb: list, px: np.ndarray) -> np.ndarray:
    """(m, 3K) Sampson distances (px) of the three pairs for cameras [I|0], P_b, P_c = theta."""
    F = _slot_fundamentals(theta)
    return np.concatenate([_sampson(F[s], Xa[s], Xb[s]) * px[:, s:s + 1] for s in range(3)],
                          axis=1)


def _residuals_and_jacobian(theta: np.ndarray, Xa: list, Xb: list, px: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """(m, 3K) residuals as :func:`_residuals` and their Jacobian (m, 3K, 24), exact: the
    Sampson distances' derivatives by the entries of F times F's by the camera parameters."""
    F, dF = _slot_fundamentals(theta, derivatives=True)               # (3, m, 24, 9)
    dF = np.where(np.isfinite(dF), dF, 0.0)
    r, J = [], []
    for s in range(3):
        r_s, G = _sampson(F[s], Xa[s], Xb[s], grad=True)              # (m, K), (m, K, 9)
        r.append(r_s * px[:, s:s + 1])
        J.append((G @ np.swapaxes(dF[s], 1, 2)) * px[:, s, None, None])
    return np.concatenate(r, axis=1), np.concatenate(J, axis=1)


def _solve_or_zero(M: np.ndarray, g: np.ndarray) -> np.ndarray:
    try:
        return -np.linalg.solve(M, g)
    except np.linalg.LinAlgError:
        return np.zeros_like(g)


def _refine(theta: np.ndarray, Xa: list, Xb: list, px: np.ndarray, sigma: float,
            iterations: int) -> np.ndarray:
    """Batched Levenberg-Marquardt (Cauchy loss of scale ``sigma``); (m, 3K) final residuals.
    Each triplet steps on its own (its own damping), so the result of a triplet does not depend
    on the others in the batch."""
    m, p = theta.shape

    def cost(res: np.ndarray) -> np.ndarray:
        return np.log1p((res / sigma) ** 2).sum(axis=1)

    if iterations <= 0:
        return _residuals(theta, Xa, Xb, px)
    r, J = _residuals_and_jacobian(theta, Xa, Xb, px)
    C = cost(r)
    lam = np.full(m, 1e-3)
    eye = np.eye(p)
    for it in range(iterations):
        w = 1.0 / (1.0 + (r / sigma) ** 2)
        Jw = J * w[..., None]
        A = np.swapaxes(Jw, 1, 2) @ J
        g = np.einsum("mkp,mk->mp", Jw, r)
        D = np.maximum(np.einsum("mpp->mp", A), 1e-12)
        M = A + lam[:, None, None] * (D[:, :, None] * eye)
        try:
            delta = -np.linalg.solve(M, g[..., None])[..., 0]
        except np.linalg.LinAlgError:  # one singular system: each on its own (no step there)
            delta = np.stack([_solve_or_zero(M[i], g[i]) for i in range(m)])
        delta = np.where(np.isfinite(delta), delta, 0.0)
        tn = theta + delta
        tn /= np.linalg.norm(tn, axis=1, keepdims=True) / np.sqrt(2.0)
        rn = _residuals(tn, Xa, Xb, px)
        Cn = cost(rn)
        better = Cn < C
        theta[better], r[better], C[better] = tn[better], rn[better], Cn[better]
        lam = np.clip(np.where(better, lam / 3.0, lam * 4.0), 1e-9, 1e9)
        if it + 1 < iterations and better.any():  # a new Jacobian where a step was taken
            J[better] = _residuals_and_jacobian(theta[better], [x[better] for x in Xa],
                                                [x[better] for x in Xb], px[better])[1]
    return r


def triplet_explained_fractions(F_px: NViewMatrix, N: np.ndarray, Xa_px: np.ndarray,
                                Xb_px: np.ndarray, triplets: np.ndarray,
                                options: ViewGraphCleaningOptions) -> np.ndarray:
    """(m, 3) explained fraction of each slot (a,b), (a,c), (b,c) of each triplet.

    F_px: the measured blocks (x_iᵀ F_ij x_j = 0, pixels); N: (n, 3, 3) normalisations;
    Xa_px, Xb_px: (E, K, 3) homogeneous sampled matches of each pair in its images i, j (px).
    NaN rows where no cameras could be taken from the triplet's consistent matrix.
    """
    m = len(triplets)
    if m == 0:
        return np.zeros((0, 3))
    F_n = F_px.normalized(N)
    edges = F_px.triplet_edges(triplets)
    T = F_n.triplet_matrices(triplets)
    K = Xa_px.shape[1]
    s = N[:, 0, 0]

    def explained(sl: slice) -> np.ndarray:
        """(k, 3) of the triplets in ``sl`` (each triplet on its own: the chunking and the
        threads do not change a result)."""
        tri, ed = triplets[sl], edges[sl]
        k = len(tri)
        _, B = triplet_consistency(T[sl], options.admm_iterations, return_matrices=True)
        P, ok = cameras_from_nview(B)                           # normalised frame (k, 3, 3, 4)
        H = np.zeros((k, 4, 4))
        H[:, :3] = P[:, 0]
        H[:, 3, 3] = 1.0
        ok &= np.abs(np.linalg.det(H)) > 1e-12
        H[~ok] = np.eye(4)
        P = P @ np.linalg.inv(H)[:, None]                       # P_a = [I | 0]
        theta = P[:, 1:].reshape(k, 24)
        theta /= np.maximum(np.linalg.norm(theta, axis=1, keepdims=True), 1e-300) / np.sqrt(2)
        Xa, Xb, px = [], [], np.zeros((k, 3))
        for j, (a, b) in enumerate(_SLOTS):
            va, vb = tri[:, a], tri[:, b]
            Xa.append(Xa_px[ed[:, j]] @ np.swapaxes(N[va], 1, 2))
            Xb.append(Xb_px[ed[:, j]] @ np.swapaxes(N[vb], 1, 2))
            px[:, j] = 2.0 / (s[va] + s[vb])                     # px per normalised unit
        r = _refine(theta, Xa, Xb, px, options.max_error_px, options.lm_iterations)
        frac = (np.abs(r).reshape(-1, 3, K) <= options.max_error_px).mean(axis=2)
        frac[~ok] = np.nan
        return frac

    # numpy's batched eigh, solve and matmul release the GIL: chunks on threads use the cores.
    chunks = [slice(c0, min(m, c0 + _CHUNK)) for c0 in range(0, m, _CHUNK)]
    threads = min(len(chunks), (os.cpu_count() or 1) if options.num_threads <= 0
                  else options.num_threads)
    if threads > 1:
        with ThreadPoolExecutor(threads, thread_name_prefix="cleaning") as pool:
            return np.concatenate(list(pool.map(explained, chunks)))
    return np.concatenate([explained(c) for c in chunks])


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    o = np.argsort(values)
    v, w = values[o], weights[o]
    c = np.cumsum(w)
    return float(v[np.searchsorted(c, 0.5 * c[-1])])


def pair_scores(edges: np.ndarray, frac: np.ndarray, n_edges: int, irls_iterations: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """(E,) trust-weighted median explained fraction (NaN: in no triplet) and (E,) triplets."""
    good = np.isfinite(frac).all(axis=1)
    edges, frac = edges[good], frac[good]
    ef = edges.ravel()
    order = np.argsort(ef, kind="stable")
    ef_s, ff_s = ef[order], frac.ravel()[order]
    bounds = np.searchsorted(ef_s, np.arange(n_edges + 1))
    count = np.diff(bounds)
    trust = np.ones(n_edges)
    score = np.full(n_edges, np.nan)
    for _ in range(max(irls_iterations, 0) + 1):
        W = np.stack([trust[edges[:, 1]] * trust[edges[:, 2]],
                      trust[edges[:, 0]] * trust[edges[:, 2]],
                      trust[edges[:, 0]] * trust[edges[:, 1]]], axis=1).ravel()[order]
        for e in np.flatnonzero(count):
            f, w = ff_s[bounds[e]:bounds[e + 1]], W[bounds[e]:bounds[e + 1]]
            if w.sum() < 1e-9:      # no trusted triplet: all count the same
                w = np.ones_like(w)
            score[e] = _weighted_median(f, w)
        new = np.where(np.isnan(score), 1.0, np.clip((score - 0.25) / 0.5, 0.0, 1.0))
        if np.allclose(new, trust):
            break
        trust = new
    return score, count


def _spanning_keep(n: int, pairs: np.ndarray, suspect: np.ndarray, weights: np.ndarray
                   ) -> np.ndarray:
    """(E,) bool: suspects a maximum spanning forest needs when every other pair comes first."""
    if not suspect.any():
        return np.zeros(len(pairs), bool)
    w = np.asarray(weights, np.float64)
    rank = np.argsort(np.argsort(-w, kind="stable"), kind="stable")  # 0 = strongest
    cost = 1.0 + rank + np.where(suspect, len(pairs) + 1.0, 0.0)    # unsuspected first
    G = sp.csr_matrix((cost, (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    T = minimum_spanning_tree(G).tocoo()
    key = pairs[:, 0] * n + pairs[:, 1]
    tkey = np.minimum(T.row, T.col) * n + np.maximum(T.row, T.col)
    return suspect & np.isin(key, tkey)


def clean_view_graph(pairs: list, keypoints: dict[int, np.ndarray],
                     image_sizes: dict[int, tuple[int, int]] | None = None,
                     options: ViewGraphCleaningOptions | None = None
                     ) -> ViewGraphCleaningResult:
    """Find the verified pairs that the triplets through them cannot explain.

    pairs: objects with ``image_id1``, ``image_id2``, ``F`` (3, 3) with x2ᵀ F x1 = 0 (COLMAP's
    convention), ``matches`` (K, 2) inlier keypoint indices (e.g. :class:`scene.image_pair.Pair`).
    keypoints: image_id -> (N, 2+) pixel coordinates.  image_sizes: image_id -> (width, height),
    used only for images with fewer than two keypoints.
    """
    opt = options or ViewGraphCleaningOptions()
    t0 = time.perf_counter()
    pairs = list(pairs)
    usable = [i for i, p in enumerate(pairs)
              if p.F is not None and np.all(np.isfinite(p.F)) and len(p.matches)
              and p.image_id1 != p.image_id2
              and p.image_id1 in keypoints and p.image_id2 in keypoints]
    views = sorted({p.image_id1 for p in (pairs[i] for i in usable)}
                   | {p.image_id2 for p in (pairs[i] for i in usable)})
    vidx = {v: i for i, v in enumerate(views)}
    n, E = len(views), len(usable)
    ij = np.zeros((E, 2), np.int64)
    blocks = np.zeros((E, 3, 3))
    K = max(int(opt.matches_per_pair), 8)
    Xa, Xb = np.ones((E, K, 3)), np.ones((E, K, 3))
    weights = np.zeros(E)
    for e, i in enumerate(usable):
        p = pairs[i]
        a, b = vidx[p.image_id1], vidx[p.image_id2]
        F = np.asarray(p.F, np.float64).T                        # x_1ᵀ Fᵀ x_2 = 0
        m = np.asarray(p.matches, np.int64)
        x1 = np.asarray(keypoints[p.image_id1], np.float64)[m[:, 0], :2]
        x2 = np.asarray(keypoints[p.image_id2], np.float64)[m[:, 1], :2]
        if a > b:
            a, b, F, x1, x2 = b, a, F.T, x2, x1
        ij[e], blocks[e] = (a, b), F / max(np.linalg.norm(F), 1e-300)
        sel = np.linspace(0, len(m) - 1, K).round().astype(np.int64)
        Xa[e, :, :2], Xb[e, :, :2] = x1[sel], x2[sel]
        weights[e] = len(m)
    # One block per image pair: a duplicate (both orders in the database) is judged once.
    key = ij[:, 0] * max(n, 1) + ij[:, 1]
    _, first = np.unique(key, return_index=True)
    uniq = np.sort(first)
    F_px = NViewMatrix(n, ij[uniq], blocks[uniq])
    perm = np.lexsort((ij[uniq, 1], ij[uniq, 0]))               # NViewMatrix sorts its pairs
    u_sorted = uniq[perm]
    T = triangles(n, F_px.pairs)
    edges = F_px.triplet_edges(T) if len(T) else np.zeros((0, 3), np.int64)
    sel = _select_triplets(T, edges, weights[u_sorted], len(u_sorted), opt.max_triplets_per_pair)
    T, edges = T[sel], edges[sel]
    N = _normalizations(keypoints, views, image_sizes)
    frac = triplet_explained_fractions(F_px, N, Xa[u_sorted], Xb[u_sorted], T, opt)
    score_u, count_u = pair_scores(edges, frac, len(u_sorted), opt.irls_iterations)
    # Back to every usable pair (duplicates share their block's score).
    pos = {int(k): j for j, k in enumerate(key[u_sorted])}
    score = np.array([score_u[pos[int(k)]] for k in key])
    count = np.array([count_u[pos[int(k)]] for k in key])
    judged = count >= max(opt.min_triplets, 1)
    suspect = judged & (score < opt.min_explained_fraction)
    needed = (_spanning_keep(n, ij, suspect, weights) if opt.keep_connected
              else np.zeros(E, bool))

    def describe(e: int) -> SuspectPair:
        p = pairs[usable[e]]
        reason = (f"its triplets' consistent geometry explains only {score[e]:.0%} of its "
                  f"matches within {opt.max_error_px:g} px (median over {count[e]} triplets, "
                  "weighted by the trust in their other pairs)")
        return SuspectPair(int(p.image_id1), int(p.image_id2), int(weights[e]), float(score[e]),
                           int(count[e]), reason)

    removed = {usable[e] for e in np.flatnonzero(suspect & ~needed)}
    suspects = [describe(e) for e in np.flatnonzero(suspect & ~needed)]
    kept_conn = [describe(e) for e in np.flatnonzero(needed)]
    for s in kept_conn:
        s.reason += "; kept: removing it would disconnect the view graph"
    suspects.sort(key=lambda s: (s.score, s.num_inliers))
    kept = [p for i, p in enumerate(pairs) if i not in removed]
    scores = {(int(pairs[usable[e]].image_id1), int(pairs[usable[e]].image_id2)): float(score[e])
              for e in np.flatnonzero(judged)}
    res = ViewGraphCleaningResult(kept, suspects, kept_conn, scores, len(pairs),
                                  int(judged.sum()), len(T), time.perf_counter() - t0)
    logger.info("view-graph cleaning: %d pairs, %d triplets, %d judged, %d suspect%s in %.1f s",
                len(pairs), len(T), res.num_judged, int(suspect.sum()),
                f" ({len(kept_conn)} kept so the view graph stays connected)" if kept_conn else "",
                res.seconds)
    return res
