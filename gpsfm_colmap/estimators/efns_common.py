"""What both EFNS routes (:mod:`.efns_numpy`, :mod:`.efns_compiled`) and the reference
estimates (:mod:`.reference`) share: the options and the per-pair report, the normalisation,
the optimal correction and Gold-Standard cost of a fixed F, the linear initialisations (least
squares, Taubin) and the rank-2 projection.  Batched numpy, in the conventions and notation of
:mod:`.efns` (its docstring); the public entry points are re-exported there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .linalg import normalize_rows

__all__ = [
    "EFNSOptions",
    "EFNSInfo",
    "MIN_POINTS",
    "homog",
    "xi_vectors",
    "rank2",
    "correction_step",
    "optimal_correction_n",
    "optimal_correction",
    "sampson_distance",
    "gold_standard_residuals",
    "gold_standard_cost",
    "moments",
    "ls_init",
    "taubin_init",
    "normalisers",
]

_E = np.diag([1.0, 1.0, 0.0])
MIN_POINTS = 8


@dataclass
class EFNSOptions:
    """Options of :func:`.efns.efns_fundamental` / :func:`.efns.efns_fundamental_batch`
    (paper values)."""

    #: Scale of the normalised coordinates (the paper's f0 = 600 px).
    f0: float = 600.0
    #: Translate each image's points to their mean before scaling by f0 (see :mod:`.efns`,
    #: Conventions).
    center: bool = True
    #: Initialisation: "taubin" (appendix B), "ls" (least squares, appendix A) or "given"
    #: (the ``F_init`` passed by the caller, e.g. COLMAP's; falls back to Taubin if missing).
    init: str = "taubin"
    #: True: strict ML (outer loop over the optimal corrections). False: Sampson/FNS-only
    #: solution (one outer round, EFNS on the raw points).
    ml: bool = True
    #: Maximum outer (correction) rounds; the paper: "<= 4 in practice".
    max_outer: int = 10
    #: EFNS update: "relaxed" (default; u ← N[u' + 2/3 (u, n) n], n = N[u†], same fixed point
    #: as the paper, ~5x fewer iterations; a pair falls back to the midpoint step as soon as
    #: ||u' − u|| stops decreasing) or "midpoint" (the paper's u ← N[u + u']).
    step: str = "relaxed"
    #: The relaxed step is used only once ||u' − u|| < relax_below (near the fixed point,
    #: where its linearisation holds); larger moves take the midpoint step, which keeps EFNS in
    #: the basin of its start on ill-conditioned (near-planar) pairs.
    relax_below: float = 1e-2
    #: Maximum EFNS iterations per outer round.
    max_inner: int = 100
    #: Convergence of the EFNS iteration: ||u' - u|| (unit 9-vectors, sign-aligned).
    tol: float = 1e-10
    #: Convergence of the outer loop: change of u between rounds (or its linear-rate estimate
    #: of the distance still to go) below this.
    tol_outer: float = 1e-10
    #: Drop correspondences whose optimally corrected distance sqrt(|x̃1|² + |x̃2|²) exceeds
    #: this (pixels) and re-estimate (at most ``max_drop_rounds`` times). None: keep all.
    outlier_threshold_px: float | None = None
    #: Per-pair adaptive threshold instead: this many times the pair's robust noise estimate
    #: σ̂ = 1.4826 · median distance of the first fit (MAD of a one-dimensional residual),
    #: never below ``outlier_min_px`` and never above ``outlier_threshold_px`` (when set).
    #: Matches that are wrong but lie inside the matcher's epipolar band (COLMAP: 4 px) are
    #: then dropped: on Strecha entry-P10 (repeated facade) 3 σ̂ halves the observations that
    #: no ground-truth camera explains (8.6 % → 3.9 % of the core tracks).  None or 0: off.
    outlier_sigmas: float | None = None
    outlier_min_px: float = 0.5
    max_drop_rounds: int = 3
    #: Fit each pair on at most this many correspondences (a fixed pseudo-random subset; None
    #: or 0: all).  With outlier dropping on, every correspondence is then tested against the
    #: fitted F (Sampson distance, the same threshold) for ``EFNSInfo.inlier_mask``.
    max_points: int | None = None
    #: Mark the result as not converged when its Gold-Standard cost is larger than that of
    #: ``F_init`` (only checked when an ``F_init`` is given).
    check_against_init: bool = True
    #: Upper bound on K * N_max (padded points) per batched chunk: ~1 kB of work arrays per
    #: point; 8192 keeps them in cache (measured faster than 2k, 32k or 64k on Strecha and KCR).
    max_chunk_points: int = 8192
    #: Re-run pairs that did not converge: with the paper's midpoint step from the same start,
    #: then (for ``init="given"``) from Taubin's start; the best converged answer is kept.
    retry_midpoint: bool = True
    #: Threads over the chunks (each chunk is independent; numpy releases the GIL in its
    #: batched products and eigen-solves): 1 = this thread, ≤ 0 = all cores.  BLAS is kept on
    #: one thread meanwhile (linalg.SingleThreadedBLAS).
    num_threads: int = 1

    def __post_init__(self) -> None:
        if self.init not in ("taubin", "ls", "given"):
            raise ValueError("EFNSOptions.init must be 'taubin', 'ls' or 'given', "
                             f"not {self.init!r}")
        if self.step not in ("relaxed", "midpoint"):
            raise ValueError(f"EFNSOptions.step must be 'relaxed' or 'midpoint', not {self.step!r}")
        if not self.f0 > 0:
            raise ValueError(f"EFNSOptions.f0 must be positive, not {self.f0}")


@dataclass
class EFNSInfo:
    """What happened for one pair."""

    outer_rounds: int = 0
    inner_iterations: int = 0
    converged: bool = False
    #: RMS over the used correspondences of the reprojection distance of the optimally
    #: corrected points, sqrt(cost / n_used) (px; one distance per correspondence, both
    #: images together).
    rms_px: float = float("nan")
    #: Gold-Standard cost of the returned F: sum of squared corrections (px²).
    cost_px2: float = float("nan")
    n_used: int = 0
    n_dropped: int = 0
    #: rms_px of F_init (only when F_init was given), for the caller's fall-back decision.
    rms_px_init: float | None = None
    #: "ok", "max_inner" (some EFNS round did not converge), "max_outer", "degenerate"
    #: (too few / non-finite points: the init F or zeros is returned), "non_finite",
    #: "worse_than_init".
    status: str = "ok"
    #: (N,) bool — correspondences used in the final estimate (False = dropped outlier); with
    #: ``max_points``: those within ``threshold_px`` of the final F.
    inlier_mask: np.ndarray | None = field(default=None, repr=False)
    #: The outlier threshold applied to this pair (px), None without outlier dropping.
    threshold_px: float | None = None


# ---------------------------------------------------------------------------------------------
# small batched helpers


def homog(x: np.ndarray, last: float = 1.0) -> np.ndarray:
    """(..., 2) -> (..., 3) with ``last`` as third coordinate."""
    out = np.empty(x.shape[:-1] + (3,))
    out[..., :2] = x
    out[..., 2] = last
    return out


def xi_vectors(xh2: np.ndarray, xh1: np.ndarray) -> np.ndarray:
    """ξ = x2 ⊗ x1: (K, N, 3), (K, N, 3) -> (K, N, 9)."""
    return (xh2[..., :, None] * xh1[..., None, :]).reshape(xh1.shape[:-1] + (9,))



def _L_matrix(A1: np.ndarray, A2: np.ndarray) -> np.ndarray:
    """Σ c V0[ξ] = E ⊗ A1 + A2 ⊗ E for (K, 3, 3) moments A1 = Σ c x1x1ᵀ, A2 = Σ c x2x2ᵀ."""
    K = A1.shape[0]
    L = np.zeros((K, 3, 3, 3, 3))
    # (E ⊗ A1)[3i+k, 3j+l] = E[i,j] A1[k,l];  (A2 ⊗ E)[3i+k, 3j+l] = A2[i,j] E[k,l]
    for i in range(2):
        L[:, i, :, i, :] += A1
        L[:, :, i, :, i] += A2
    return L.reshape(K, 9, 9)


def rank2(Fn: np.ndarray) -> np.ndarray:
    """Closest rank-2 matrices (Frobenius), unit norm: (K, 3, 3) -> (K, 3, 3)."""
    U, s, Vt = np.linalg.svd(Fn)
    s[:, 2] = 0.0
    F2 = (U * s[:, None, :]) @ Vt
    return F2 / np.linalg.norm(F2, axis=(1, 2), keepdims=True)


# ---------------------------------------------------------------------------------------------
# optimal correction (Gold-Standard cost for a fixed F)


def correction_step(
    u: np.ndarray, x1: np.ndarray, x2: np.ndarray, xt1: np.ndarray, xt2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One optimal-correction update (paper eq. 9) in normalised coordinates.

    u (K, 9); x1, x2 (K, N, 2) data; xt1, xt2 (K, N, 2) current corrections x̃ (x̂ = x − x̃).
    Returns the new corrections (K, N, 2) each.
    """
    F = u.reshape(-1, 3, 3)
    xh1 = homog(x1 - xt1)
    xh2 = homog(x2 - xt2)
    a1 = xh1 @ F.transpose(0, 2, 1)  # F x̂1   (K, N, 3)
    a2 = xh2 @ F  # Fᵀ x̂2  (K, N, 3)
    # (u, ξ*) = x̂2ᵀF x̂1 + x̃2ᵀ F x̂1 + x̂2ᵀ F x̃1  (first-order expansion of x2ᵀ F x1 at x̂)
    r = (
        np.einsum("kni,kni->kn", xh2, a1)
        + np.einsum("kni,kni->kn", xt2, a1[..., :2])
        + np.einsum("kni,kni->kn", xt1, a2[..., :2])
    )
    d = np.einsum("kni,kni->kn", a1[..., :2], a1[..., :2]) + np.einsum(
        "kni,kni->kn", a2[..., :2], a2[..., :2]
    )
    e = r / np.maximum(d, 1e-300)
    return e[..., None] * a2[..., :2], e[..., None] * a1[..., :2]


def optimal_correction_n(
    u: np.ndarray,
    x1: np.ndarray,
    x2: np.ndarray,
    xt1: np.ndarray | None = None,
    xt2: np.ndarray | None = None,
    max_iter: int = 30,
    tol: float = 1e-30,
) -> tuple[np.ndarray, np.ndarray]:
    """Iterate :func:`correction_step` to convergence (normalised coordinates)."""
    if xt1 is None:
        xt1 = np.zeros_like(x1)
        xt2 = np.zeros_like(x2)
    for _ in range(max_iter):
        n1, n2 = correction_step(u, x1, x2, xt1, xt2)
        delta = float(np.max(np.sum((n1 - xt1) ** 2 + (n2 - xt2) ** 2, axis=-1), initial=0.0))
        xt1, xt2 = n1, n2
        if not np.isfinite(delta) or delta <= tol:
            break
    return xt1, xt2


def optimal_correction(
    F: np.ndarray, x1: np.ndarray, x2: np.ndarray, max_iter: int = 30
) -> tuple[np.ndarray, np.ndarray]:
    """Optimally corrected points for a fixed F (pixels): the points x̂1, x̂2 with
    x̂2ᵀ F x̂1 = 0 closest to (x1, x2) in the sum of squared distances.

    Kanatani's iterated first-order correction (equivalent to Lindstrom's / COLMAP's
    ``FindOptimalImageObservations`` iteration for a general F; converges to the local
    optimum nearest the data, which is the global one for realistic noise — Hartley-Sturm's
    degree-6 polynomial is not needed).  Vectorised over points; works in pixels directly (the
    problem is translation invariant; we centre on the mean for conditioning).

    F (3, 3); x1, x2 (N, 2) -> x̂1, x̂2 (N, 2).
    """
    x1 = np.asarray(x1, float)
    x2 = np.asarray(x2, float)
    c1, c2 = x1.mean(0), x2.mean(0)
    s = max(float(np.abs(np.concatenate([x1 - c1, x2 - c2])).max(initial=0.0)), 1.0)
    H1 = np.array([[s, 0, c1[0]], [0, s, c1[1]], [0, 0, 1.0]])
    H2 = np.array([[s, 0, c2[0]], [0, s, c2[1]], [0, 0, 1.0]])
    Fn = H2.T @ np.asarray(F, float) @ H1
    u = (Fn / np.linalg.norm(Fn)).reshape(1, 9)
    y1 = ((x1 - c1) / s)[None]
    y2 = ((x2 - c2) / s)[None]
    t1, t2 = optimal_correction_n(u, y1, y2, max_iter=max_iter)
    return x1 - s * t1[0], x2 - s * t2[0]


def sampson_distance(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(K,) first-order geometric distance (pixels) of matches x1 (K, 2) ↔ x2 (K, 2) to
    ``x2ᵀ F x1 = 0``."""
    X1 = np.c_[x1, np.ones(len(x1))]
    X2 = np.c_[x2, np.ones(len(x2))]
    Fx1 = X1 @ F.T
    Ftx2 = X2 @ F
    num = np.abs(np.einsum("ij,ij->i", X2, Fx1))
    den = np.sqrt(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = num / den
    return np.where(np.isfinite(d), d, np.inf)


def gold_standard_residuals(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Per-correspondence squared distance (px²) to the optimally corrected pair: (N,)."""
    h1, h2 = optimal_correction(F, x1, x2)
    return np.sum((np.asarray(x1) - h1) ** 2 + (np.asarray(x2) - h2) ** 2, axis=1)


def gold_standard_cost(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> float:
    """Sum of squared reprojection distances (px²) of the optimally corrected points: the exact
    maximum-likelihood (Gold-Standard) cost of F for the correspondences x2ᵀ F x1 = 0.

    F (3, 3); x1, x2 (N, 2) pixels.
    """
    return float(np.sum(gold_standard_residuals(F, x1, x2)))


# ---------------------------------------------------------------------------------------------
# linear initialisations (batched, normalised coordinates)


def moments(x1: np.ndarray, x2: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M = Σ w ξξᵀ and N_T = Σ w V0[ξ] at the data: (K, 9, 9) each."""
    xh1, xh2 = homog(x1), homog(x2)
    xi = xi_vectors(xh2, xh1)
    M = (xi * w[..., None]).transpose(0, 2, 1) @ xi
    A1 = (xh1 * w[..., None]).transpose(0, 2, 1) @ xh1
    A2 = (xh2 * w[..., None]).transpose(0, 2, 1) @ xh2
    return M, _L_matrix(A1, A2)


def ls_init(M: np.ndarray) -> np.ndarray:
    """Least squares: eigenvector of M for the smallest eigenvalue. (K, 9, 9) -> (K, 9)."""
    _, V = np.linalg.eigh(M)
    return V[:, :, 0]


def taubin_init(M: np.ndarray, NT: np.ndarray) -> np.ndarray:
    """Taubin: minimise Σ(u,ξ)² / Σ(u,V0u), i.e. the largest μ of N_T u = μ M u.

    Solved through the Cholesky factor of M (+ a tiny ridge so that noise-free data, where M
    is singular, still works): A = L⁻¹ N_T L⁻ᵀ, u = L⁻ᵀ z for A's top eigenvector z.
    (scipy.linalg.eigh(N_T, M) does the same but is not batched.)  (K, 9, 9)² -> (K, 9).
    """
    tr = np.trace(M, axis1=1, axis2=2)
    Mr = M + (1e-13 * np.maximum(tr, 1e-300))[:, None, None] * np.eye(9)
    try:
        Lc = np.linalg.cholesky(Mr)
    except np.linalg.LinAlgError:  # not positive definite (near-degenerate data): LS instead
        return ls_init(M)
    Linv = np.linalg.solve(Lc, np.broadcast_to(np.eye(9), Lc.shape))
    A = Linv @ NT @ Linv.transpose(0, 2, 1)
    A = 0.5 * (A + A.transpose(0, 2, 1))
    _, Z = np.linalg.eigh(A)
    u = (Linv.transpose(0, 2, 1) @ Z[:, :, -1:])[:, :, 0]
    return normalize_rows(u)


def normalisers(
    x1: np.ndarray, x2: np.ndarray, opts: EFNSOptions
) -> tuple[np.ndarray, np.ndarray]:
    """H1, H2 (3, 3) with pixel = H · x̄."""
    f0 = float(opts.f0)
    c1 = x1.mean(0) if opts.center and len(x1) else np.zeros(2)
    c2 = x2.mean(0) if opts.center and len(x2) else np.zeros(2)
    H1 = np.array([[f0, 0, c1[0]], [0, f0, c1[1]], [0, 0, 1.0]])
    H2 = np.array([[f0, 0, c2[0]], [0, f0, c2[1]], [0, 0, 1.0]])
    return H1, H2

