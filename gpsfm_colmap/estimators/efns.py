"""Maximum-likelihood fundamental matrices by EFNS (Kanatani & Sugaya, "Compact fundamental
matrix computation"), batched over the pairs of a view graph.

Conventions
-----------
* ``x1, x2``: ``(N, 2)`` pixel coordinates of corresponding points in image 1 and image 2.
* ``F``: ``(3, 3)`` with **x2ᵀ F x1 = 0** (COLMAP's convention for the pair (image1, image2)),
  rank exactly 2, unit Frobenius norm.
* Internally every image is normalised by ``H = [[f0, 0, cx], [0, f0, cy], [0, 0, 1]]``
  (pixel = H · x̄): the points are centred on their mean (``center=True``) and divided by f0, so
  ``x̄ = ((x - cx)/f0, (y - cy)/f0, 1)``.  A translation and one isotropic scale leave the
  maximum-likelihood (Gold-Standard) problem unchanged — its cost is just divided by f0² — but
  centring keeps the 9-vectors well conditioned for 3072×2048 images whose pixel coordinates
  are far from the origin.  F in pixels is recovered as ``H2⁻ᵀ F̄ H1⁻¹``.
* ``u = vec(F̄)`` row-major, ``ξ = x̄2 ⊗ x̄1`` so that ``(u, ξ) = x̄2ᵀ F̄ x̄1``.  The normalised
  covariance of ξ is ``V0[ξ] = Σ_k J_k J_kᵀ = E ⊗ x̄1x̄1ᵀ + x̄2x̄2ᵀ ⊗ E`` (E = diag(1, 1, 0)),
  J_k the columns of ∂ξ/∂(x2, y2, x1, y1).

Algorithm (paper's notation)
----------------------------
Outer loop ("compact" ML): x̂ = x, x̃ = 0; build ξ*_α = ξ(x̂_α) + first-order terms in x̃_α and
V0[ξ̂_α]; run EFNS; stop if u ≈ u0; else update the corrections x̃ (eq. 9), x̂ = x − x̃
(eq. 10).  EFNS inner loop: M = Σ ξ*ξ*ᵀ/(u, V0u), L = Σ (u, ξ*)² V0/(u, V0u)², X = M − L,
Y = P_u† X P_u†; v1, v2 = eigenvectors of Y for the two smallest |eigenvalues|;
û = (u, v1)v1 + (u, v2)v2; u' = N[P_u† û]; stop if u' ≈ ±u, else step (the paper's midpoint
u ← N[u + u'], or by default the normal-relaxed step with the same fixed point, see
``_NORMAL_RELAX``).  The strict ML estimate is the fixed point of both loops.

Two routes, the same answers
----------------------------
*Compiled* (default when numba imports; :func:`_solve_compiled`, kernels in
:mod:`.kernels`): every pair is fitted alone, start to finish (EFNS, corrections, outlier
dropping, rank 2, costs, F in pixels), in one compiled pass; blocks of pairs run on
``num_threads`` Python threads (the kernel releases the GIL; each pair writes its own rows, so
the thread count changes nothing).  Why: with the mapper's options (given start, 3 σ̂ dropping,
one refit) on 400-match pairs the numpy route below costs ~15-19 ms a pair on one core, and a
profile (200 pairs of 300-500 matches) puts ~55 % in ``_efns_inner`` — mostly the batched
(K, 9, 5N) @ (K, 5N, 9) products and (K, 5, N) temporaries, ~6 % in its 9×9 ``eigh`` — ~30 %
in ``_optimal_correction_n`` (740 correction steps: a chunk steps until its slowest pair has
settled) and 0.1-0.5 ms a pair in numpy calls on 3×3 arrays (``_normalised_inputs``,
``_pixel_F``).  The kernel needs no Z (X = M − L is summed from ξ* and the points), steps
each pair's corrections only until that pair settles, and solves the eigen-problem by Jacobi
rotations started from the previous iteration's eigenvectors: ~0.45-0.9 ms a pair (30-40x).
The first call compiles for ~40-70 s (then numba's on-disk cache: ~1 s a process).

Both routes run the same algorithm with the same tests and tolerances, so they agree to
rounding: F to ~1e-11 (sign-aligned) and the same iteration counts, statuses and inlier masks
wherever the numpy route is itself reproducible (tests/test_efns.py); slow, ill-conditioned
fits (hundreds of iterations, near-planar scenes) follow the rounding of every sum, and there
the counts — on a noisy plane even whether EFNS settles within ``max_inner`` — may differ, as
they do in the numpy route for a 1e-13 px change of the input.  Per pair instead of per chunk:
a Taubin start whose M is not positive definite falls back to least squares for that pair
alone (the numpy route: for its chunk).

*numpy* (:func:`_solve_numpy`; ``GPSFM_NO_NUMBA=1`` or no numba; the reference): pairs are
sorted by size and grouped into chunks of bounded padded size (masked padding, <= ~30 %
waste).  Within a chunk, ξ* and the J_k are stacked once per outer round into Z (K, 5N, 9); one
batched product Z u gives (u, ξ*) and (u, V0u), one batched GEMM Zᵀ diag(s) Z gives X = M − L,
and one batched ``eigh`` of (K, 9, 9) does the eigen-solves.  Pairs that have converged leave
the working set.  The Python overhead of an iteration is shared by all pairs of the chunk
(pays for small pairs: ~3-4x for 120 points; neutral for ~2000).
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field

import numpy as np

from ..log import logger, progress
from . import kernels
from .linalg import SingleThreadedBLAS, normalize_rows

__all__ = [
    "EFNSOptions",
    "EFNSInfo",
    "efns_fundamental",
    "efns_fundamental_batch",
    "gold_standard_cost",
    "gold_standard_residuals",
    "sampson_distance",
    "optimal_correction",
]

_E = np.diag([1.0, 1.0, 0.0])
_MIN_POINTS = 8
#: Relaxation of the EFNS update along the constraint normal n = N[u†]: u ← N[u' + β (u, n) n].
#: Linearising u' (≈ the eigenvector of Y orthogonal to u†(u)) about the solution u* shows
#: that u' has −2 times u's offset from the manifold det F = 0 along n (u† is quadratic in u)
#: and nearly none along the tangent space.  The midpoint step damps both to 1/2 per
#: iteration (~35 iterations for 1e-10); β = 2/3 cancels the normal offset exactly and keeps
#: the full tangential step, so EFNS converges in ~5-8 iterations to the same fixed point.
_NORMAL_RELAX = 2.0 / 3.0


@dataclass
class EFNSOptions:
    """Options of :func:`efns_fundamental` / :func:`efns_fundamental_batch` (paper values)."""

    #: Scale of the normalised coordinates (the paper's f0 = 600 px).
    f0: float = 600.0
    #: Translate each image's points to their mean before scaling by f0 (see module docs).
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


def _homog(x: np.ndarray, last: float = 1.0) -> np.ndarray:
    """(..., 2) -> (..., 3) with ``last`` as third coordinate."""
    out = np.empty(x.shape[:-1] + (3,))
    out[..., :2] = x
    out[..., 2] = last
    return out


def _xi(xh2: np.ndarray, xh1: np.ndarray) -> np.ndarray:
    """ξ = x2 ⊗ x1: (K, N, 3), (K, N, 3) -> (K, N, 9)."""
    return (xh2[..., :, None] * xh1[..., None, :]).reshape(xh1.shape[:-1] + (9,))


_I0, _I1, _I2 = [1, 2, 0], [2, 0, 1], [0, 1, 2]


def _cofactor(u: np.ndarray) -> np.ndarray:
    """Cofactor vector u† (gradient of det F w.r.t. vec F): (K, 9) -> (K, 9).

    Row i of the cofactor matrix is F_{i+1} × F_{i+2}; written with index arrays because
    ``np.cross`` costs ~30 µs per call in this hot loop.
    """
    F = u.reshape(-1, 3, 3)
    A = F[:, _I0]  # rows i+1
    B = F[:, _I1]  # rows i+2
    C = A[:, :, _I0] * B[:, :, _I1] - A[:, :, _I1] * B[:, :, _I0]
    return C.reshape(-1, 9)


def _L_matrix(A1: np.ndarray, A2: np.ndarray) -> np.ndarray:
    """Σ c V0[ξ] = E ⊗ A1 + A2 ⊗ E for (K, 3, 3) moments A1 = Σ c x1x1ᵀ, A2 = Σ c x2x2ᵀ."""
    K = A1.shape[0]
    L = np.zeros((K, 3, 3, 3, 3))
    # (E ⊗ A1)[3i+k, 3j+l] = E[i,j] A1[k,l];  (A2 ⊗ E)[3i+k, 3j+l] = A2[i,j] E[k,l]
    for i in range(2):
        L[:, i, :, i, :] += A1
        L[:, :, i, :, i] += A2
    return L.reshape(K, 9, 9)


def _rank2(Fn: np.ndarray) -> np.ndarray:
    """Closest rank-2 matrices (Frobenius), unit norm: (K, 3, 3) -> (K, 3, 3)."""
    U, s, Vt = np.linalg.svd(Fn)
    s[:, 2] = 0.0
    F2 = (U * s[:, None, :]) @ Vt
    return F2 / np.linalg.norm(F2, axis=(1, 2), keepdims=True)


# ---------------------------------------------------------------------------------------------
# optimal correction (Gold-Standard cost for a fixed F)


def _correction_step(
    u: np.ndarray, x1: np.ndarray, x2: np.ndarray, xt1: np.ndarray, xt2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One optimal-correction update (paper eq. 9) in normalised coordinates.

    u (K, 9); x1, x2 (K, N, 2) data; xt1, xt2 (K, N, 2) current corrections x̃ (x̂ = x − x̃).
    Returns the new corrections (K, N, 2) each.
    """
    F = u.reshape(-1, 3, 3)
    xh1 = _homog(x1 - xt1)
    xh2 = _homog(x2 - xt2)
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


def _optimal_correction_n(
    u: np.ndarray,
    x1: np.ndarray,
    x2: np.ndarray,
    xt1: np.ndarray | None = None,
    xt2: np.ndarray | None = None,
    max_iter: int = 30,
    tol: float = 1e-30,
) -> tuple[np.ndarray, np.ndarray]:
    """Iterate :func:`_correction_step` to convergence (normalised coordinates)."""
    if xt1 is None:
        xt1 = np.zeros_like(x1)
        xt2 = np.zeros_like(x2)
    for _ in range(max_iter):
        n1, n2 = _correction_step(u, x1, x2, xt1, xt2)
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
    t1, t2 = _optimal_correction_n(u, y1, y2, max_iter=max_iter)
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


def _moments(x1: np.ndarray, x2: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M = Σ w ξξᵀ and N_T = Σ w V0[ξ] at the data: (K, 9, 9) each."""
    xh1, xh2 = _homog(x1), _homog(x2)
    xi = _xi(xh2, xh1)
    M = (xi * w[..., None]).transpose(0, 2, 1) @ xi
    A1 = (xh1 * w[..., None]).transpose(0, 2, 1) @ xh1
    A2 = (xh2 * w[..., None]).transpose(0, 2, 1) @ xh2
    return M, _L_matrix(A1, A2)


def _ls_init(M: np.ndarray) -> np.ndarray:
    """Least squares: eigenvector of M for the smallest eigenvalue. (K, 9, 9) -> (K, 9)."""
    _, V = np.linalg.eigh(M)
    return V[:, :, 0]


def _taubin_init(M: np.ndarray, NT: np.ndarray) -> np.ndarray:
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
        return _ls_init(M)
    Linv = np.linalg.solve(Lc, np.broadcast_to(np.eye(9), Lc.shape))
    A = Linv @ NT @ Linv.transpose(0, 2, 1)
    A = 0.5 * (A + A.transpose(0, 2, 1))
    _, Z = np.linalg.eigh(A)
    u = (Linv.transpose(0, 2, 1) @ Z[:, :, -1:])[:, :, 0]
    return normalize_rows(u)


# ---------------------------------------------------------------------------------------------
# EFNS on one padded chunk (normalised coordinates)


def _stack_Z(xi: np.ndarray, xh1: np.ndarray, xh2: np.ndarray) -> np.ndarray:
    """Z = [ξ*; J0; J1; J2; J3] (K, 5N, 9): ξ* and the four columns J_k of ∂ξ/∂(x1, y1, x2, y2)
    at x̂, so that V0[ξ̂] = Σ_k J_k J_kᵀ, (u, ξ*) and (u, V0 u) = Σ_k (J_k, u)² all come from one
    product Z u, and X = M − L = Zᵀ diag(w/d, −c, −c, −c, −c) Z is one GEMM."""
    K, N, _ = xi.shape
    Z = np.zeros((K, 5, N, 9))
    Z[:, 0] = xi
    Z[:, 1, :, 0:3] = xh1  # kron(e0, x̂1): ∂ξ/∂x2
    Z[:, 2, :, 3:6] = xh1  # kron(e1, x̂1): ∂ξ/∂y2
    Z[:, 3, :, 0::3] = xh2  # kron(x̂2, e0): ∂ξ/∂x1
    Z[:, 4, :, 1::3] = xh2  # kron(x̂2, e1): ∂ξ/∂y1
    return Z.reshape(K, 5 * N, 9)


def _efns_inner(
    u: np.ndarray, Z: np.ndarray, w: np.ndarray, opts: EFNSOptions
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EFNS iterations for fixed ξ*, V0 (fixed x̂, x̃).

    u (K, 9) start; Z (K, 5N, 9) from :func:`_stack_Z`; w (K, N) weights.
    Returns u (K, 9), iterations per pair (K,), converged (K,).
    """
    K, N = w.shape
    u = u.copy()
    iters = np.zeros(K, int)
    conv = np.zeros(K, bool)
    midpoint = np.full(K, opts.step == "midpoint")
    prev = np.full(K, np.inf)
    act = np.arange(K)  # indices of the working set
    Zt = Z.transpose(0, 2, 1).copy()  # (K, 9, 5N)
    sub = (Z, Zt, w)
    eye = np.eye(9)
    s = np.empty((K, 5, N))
    for _ in range(opts.max_inner):
        if act.size == 0:
            break
        Zs, Zts, W = sub
        k = act.size
        ua = u[act]
        Zu = (Zs @ ua[:, :, None]).reshape(k, 5, N)
        r = Zu[:, 0]  # (u, ξ*)
        d = np.maximum(np.einsum("kjn,kjn->kn", Zu[:, 1:], Zu[:, 1:]), 1e-300)  # (u, V0 u)
        sk = s[:k]
        np.divide(W, d, out=sk[:, 0])  # w / (u, V0 u)
        sk[:, 1:] = (-sk[:, 0] * r * r / d)[:, None]  # −w (u, ξ*)² / (u, V0 u)²
        X = (Zts * sk.reshape(k, 1, 5 * N)) @ Zs  # M − L  (k, 9, 9)
        ud = normalize_rows(_cofactor(ua))
        P = eye - ud[:, :, None] * ud[:, None, :]
        lam, V = np.linalg.eigh(P @ X @ P)  # eigh reads one triangle: no need to symmetrise
        order = np.argsort(np.abs(lam), axis=1)
        rows = np.arange(k)
        v1 = V[rows, :, order[:, 0]]  # (k, 9)
        v2 = V[rows, :, order[:, 1]]
        uh = (
            np.einsum("ki,ki->k", ua, v1)[:, None] * v1
            + np.einsum("ki,ki->k", ua, v2)[:, None] * v2
        )
        up = normalize_rows(uh - np.einsum("ki,ki->k", uh, ud)[:, None] * ud)  # N[P_u† û]
        up = np.where(np.einsum("ki,ki->k", up, ua)[:, None] < 0, -up, up)
        iters[act] += 1
        diff = up - ua
        dd = np.sqrt(np.einsum("ki,ki->k", diff, diff))
        finite = np.isfinite(dd)
        done = (dd < opts.tol) | ~finite
        # step: the paper's midpoint N[u + u'] or the normal-relaxed step (see EFNSOptions.step)
        midpoint[act] |= dd >= prev[act]  # stopped decreasing: midpoint from now on
        mid = midpoint[act] | (dd > opts.relax_below)  # far from the fixed point: midpoint
        prev[act] = dd
        beta = np.where(mid, 0.0, _NORMAL_RELAX * np.einsum("ki,ki->k", ua, ud))
        nxt = normalize_rows(up + beta[:, None] * ud + mid[:, None] * ua)
        u[act] = np.where(done[:, None], up, nxt)
        conv[act[done]] = finite[done]
        if done.any():
            keep = ~done
            act = act[keep]
            if act.size:
                sub = tuple(a[keep] for a in sub)
    return u, iters, conv


def _efns_chunk(
    x1: np.ndarray, x2: np.ndarray, w: np.ndarray, u0: np.ndarray, opts: EFNSOptions,
    xt0: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Full ML (outer loop) on one chunk. x1, x2 (K, N, 2) normalised, w (K, N), u0 (K, 9).

    ``xt0``: optional start corrections (x̃1, x̃2), each (K, N, 2), e.g. those of a previous fit
    (the outer loop then starts next to its fixed point); zeros otherwise.
    """
    K = u0.shape[0]
    u = normalize_rows(u0)
    if xt0 is None:
        xt1 = np.zeros_like(x1)
        xt2 = np.zeros_like(x2)
    else:
        xt1 = xt0[0] * w[..., None]
        xt2 = xt0[1] * w[..., None]
    outer = np.zeros(K, int)
    inner = np.zeros(K, int)
    inner_ok = np.ones(K, bool)
    outer_ok = np.zeros(K, bool)
    act = np.arange(K)
    prev_move = np.full(K, np.nan)
    n_rounds = opts.max_outer if opts.ml else 1
    for _ in range(n_rounds):
        if act.size == 0:
            break
        X1, X2, T1, T2, W = x1[act], x2[act], xt1[act], xt2[act], w[act]
        h1 = _homog(X1 - T1)
        h2 = _homog(X2 - T2)
        t1 = _homog(T1, 0.0)
        t2 = _homog(T2, 0.0)
        xi = _xi(h2, h1) + _xi(t2, h1) + _xi(h2, t1)
        u_prev = u[act]
        ua, it, ok = _efns_inner(u_prev, _stack_Z(xi, h1, h2), W, opts)
        inner[act] += it
        inner_ok[act] &= ok
        outer[act] += 1
        ua *= np.sign(np.sum(ua * u_prev, axis=1, keepdims=True) + 1e-300)
        u[act] = ua
        moved = np.linalg.norm(ua - u_prev, axis=1)
        # new corrections x̃ for the new u (eq. 9), x̂ = x − x̃ (eq. 10)
        n1, n2 = _correction_step(ua, X1, X2, T1, T2)
        xt1[act] = n1 * W[..., None]
        xt2[act] = n2 * W[..., None]
        # stop when u stopped moving, or when the linear-convergence estimate of the distance
        # still to go, ρ·move/(1 − ρ) with ρ = move / previous move, is below tol_outer (saves
        # the confirming round: the outer loop contracts by ~1e-3..1e-5 per round)
        with np.errstate(invalid="ignore", divide="ignore"):
            rho = moved / prev_move[act]  # NaN in the first round (prev_move = NaN)
            to_go = np.where(rho < 0.5, moved * rho / (1 - rho), np.inf)
        prev_move[act] = moved
        done = (moved < opts.tol_outer) | (to_go < opts.tol_outer) | ~ok
        outer_ok[act[done & ok]] = True
        act = act[~done]
    if not opts.ml:
        outer_ok[:] = True
    return {"u": u, "outer": outer, "inner": inner, "ok": inner_ok & outer_ok,
            "inner_ok": inner_ok, "xt1": xt1, "xt2": xt2}


# ---------------------------------------------------------------------------------------------
# public API


def _normalisers(
    x1: np.ndarray, x2: np.ndarray, opts: EFNSOptions
) -> tuple[np.ndarray, np.ndarray]:
    """H1, H2 (3, 3) with pixel = H · x̄."""
    f0 = float(opts.f0)
    c1 = x1.mean(0) if opts.center and len(x1) else np.zeros(2)
    c2 = x2.mean(0) if opts.center and len(x2) else np.zeros(2)
    H1 = np.array([[f0, 0, c1[0]], [0, f0, c1[1]], [0, 0, 1.0]])
    H2 = np.array([[f0, 0, c2[0]], [0, f0, c2[1]], [0, 0, 1.0]])
    return H1, H2


def _chunks(sizes: np.ndarray, max_points: int) -> list[np.ndarray]:
    """Group pair indices (sorted by size, largest first) into chunks with <= ~30 % padding
    and K * N_max <= max_points."""
    order = np.argsort(-sizes, kind="stable")
    chunks: list[np.ndarray] = []
    start = 0
    while start < len(order):
        nmax = max(int(sizes[order[start]]), 1)
        end = start + 1
        while (
            end < len(order)
            and sizes[order[end]] >= 0.7 * nmax
            and (end - start + 1) * nmax <= max_points
        ):
            end += 1
        chunks.append(order[start:end])
        start = end
    return chunks


def _normalised_inputs(x1s, x2s, F_inits, opts: EFNSOptions, Fs: np.ndarray,
                       infos: list[EFNSInfo]):
    """Validate and normalise every pair (sets ``Fs[k]`` to the unit given F, degenerate
    pairs' status in ``infos``).

    Returns ``(norm, Fgiven, subsets)``: ``norm[k]`` is ``(y1 (N, 2), y2 (N, 2), H1 (3, 3),
    H2 (3, 3))`` with ``pixel = H · ȳ`` or None for a degenerate pair; ``Fgiven[k]`` the usable
    (3, 3) F_init or None; ``subsets[k]`` (max_points,) the fitted correspondences of a pair with
    more than ``max_points`` (a fixed pseudo-random subset, seeded by the pair's index).
    """
    subsets: dict[int, np.ndarray] = {}   # pair -> the fitted correspondences (max_points)
    norm: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None] = []
    Fgiven: list[np.ndarray | None] = []
    for k in range(len(x1s)):
        x1 = np.asarray(x1s[k], float).reshape(-1, 2)
        x2 = np.asarray(x2s[k], float).reshape(-1, 2)
        Fi = None if F_inits[k] is None else np.asarray(F_inits[k], float).reshape(3, 3)
        if Fi is not None and (not np.all(np.isfinite(Fi)) or np.linalg.norm(Fi) == 0):
            Fi = None
        Fgiven.append(Fi)
        if Fi is not None:
            Fs[k] = Fi / np.linalg.norm(Fi)
        if opts.max_points and len(x1) > opts.max_points and len(x2) == len(x1):
            sub = np.sort(np.random.default_rng(k).choice(len(x1), opts.max_points,
                                                           replace=False))
            subsets[k] = sub
            x1, x2 = x1[sub], x2[sub]
        n = len(x1)
        infos[k].inlier_mask = np.ones(n, bool)
        ok = (
            len(x2) == n
            and n >= _MIN_POINTS
            and np.all(np.isfinite(x1))
            and np.all(np.isfinite(x2))
        )
        if ok:
            H1, H2 = _normalisers(x1, x2, opts)
            y1 = (x1 - H1[:2, 2]) / opts.f0
            y2 = (x2 - H2[:2, 2]) / opts.f0
            ok = np.ptp(y1, axis=0).min() > 1e-12 and np.ptp(y2, axis=0).min() > 1e-12
        if not ok:
            infos[k].status = "degenerate"
            infos[k].n_used = n
            norm.append(None)
            continue
        norm.append((y1, y2, H1, H2))
    return norm, Fgiven, subsets


def _retry_improves(old: EFNSInfo, new: EFNSInfo, F_new: np.ndarray,
                    F_given: np.ndarray | None) -> np.ndarray | None:
    """The retry's (3, 3) ``F_new`` (sign-aligned to ``F_given``) when ``new`` beats ``old``,
    else None; ``new`` is updated (init cost, worse_than_init, the iterations of both runs)."""
    if F_given is not None and new.rms_px_init is None:
        new.rms_px_init = old.rms_px_init
    c_init = None if new.rms_px_init is None else new.rms_px_init**2 * new.n_used
    if c_init is not None and new.cost_px2 > c_init * (1 + 1e-9):
        new.converged, new.status = False, "worse_than_init"
    better = (new.converged and (not old.converged or new.cost_px2 < old.cost_px2)) or (
        not old.converged and new.cost_px2 < old.cost_px2
    )
    if not (better and np.all(np.isfinite(F_new))):
        return None
    new.outer_rounds += old.outer_rounds
    new.inner_iterations += old.inner_iterations
    F = F_new
    if F_given is not None and np.sum(F * F_given) < 0:
        F = -F
    return F


def _retry_failures(retry: list, x1s, x2s, Fgiven, Fs: np.ndarray, infos: list[EFNSInfo],
                    opts: EFNSOptions) -> None:
    """Second chances for the pairs ``retry`` that did not converge (``Fs``, ``infos`` updated
    in place): the paper's midpoint step from the same start, and (when the start was a given
    F) Taubin's start; the lowest-cost converged answer wins."""
    tries = [] if opts.step == "midpoint" else [{"step": "midpoint"}]
    if opts.init == "given":
        tries.append({"init": "taubin", "check_against_init": False})
    for change in tries:
        ropts = EFNSOptions(**{**opts.__dict__, **change, "retry_midpoint": False})
        F2, inf2 = efns_fundamental_batch(
            [x1s[k] for k in retry], [x2s[k] for k in retry],
            F_inits=[Fgiven[k] for k in retry], options=ropts,
        )
        for j, k in enumerate(retry):
            F = _retry_improves(infos[k], inf2[j], F2[j], Fgiven[k])
            if F is not None:
                Fs[k], infos[k] = F, inf2[j]
        retry = [k for k in retry if not infos[k].converged]
        if not retry:
            break
    logger.debug("EFNS: %d pairs still not converged after the retries", len(retry))


def _full_inlier_masks(subsets: dict[int, np.ndarray], x1s, x2s, Fs: np.ndarray,
                       infos: list[EFNSInfo]) -> None:
    """Inlier masks (N,) over all correspondences of the subsampled pairs (in place): the
    subset's mask, or with outlier dropping every correspondence within ``threshold_px``
    (Sampson distance) of the fitted F."""
    for k, sub in subsets.items():
        info = infos[k]
        if info.inlier_mask is None or info.inlier_mask.shape[0] != len(sub):
            continue   # already over all (a retry) or degenerate
        n_all = len(x1s[k])
        if info.threshold_px is None:
            full = np.zeros(n_all, bool)
            full[sub] = info.inlier_mask
        else:
            d = sampson_distance(Fs[k], np.asarray(x1s[k], float).reshape(-1, 2),
                                 np.asarray(x2s[k], float).reshape(-1, 2))
            full = d <= info.threshold_px
        info.inlier_mask = full
        info.n_dropped = int(n_all - full.sum())


def efns_fundamental_batch(
    x1s: list[np.ndarray],
    x2s: list[np.ndarray],
    *,
    F_inits: list[np.ndarray | None] | np.ndarray | None = None,
    options: EFNSOptions | None = None,
) -> tuple[np.ndarray, list[EFNSInfo]]:
    """ML fundamental matrices of many pairs at once.

    x1s, x2s: K arrays (N_k, 2) pixel coordinates; F_inits: None, or K entries (3, 3) or None
    (x2ᵀ F x1 = 0, e.g. COLMAP's stored F; used as init when ``options.init == "given"`` and as
    the fall-back returned for degenerate input).  Returns F (K, 3, 3), rank 2, unit Frobenius
    norm, and one :class:`EFNSInfo` per pair.  Never returns NaN: degenerate pairs get the
    init F (or zeros when there is none) with ``converged=False``.
    """
    opts = options or EFNSOptions()
    K = len(x1s)
    if len(x2s) != K:
        raise ValueError("x1s and x2s must have the same length")
    if F_inits is None:
        F_inits = [None] * K
    if len(F_inits) != K:
        raise ValueError("F_inits must have one entry per pair")
    solve = _solve_compiled if kernels.available() else _solve_numpy
    Fs, infos, Fgiven, subsets, idx_valid = solve(x1s, x2s, F_inits, opts)
    retry = [k for k in idx_valid if not infos[k].converged]
    if retry and opts.retry_midpoint:
        _retry_failures(retry, x1s, x2s, Fgiven, Fs, infos, opts)
    _full_inlier_masks(subsets, x1s, x2s, Fs, infos)
    return Fs, infos


def _solve_numpy(x1s, x2s, F_inits, opts: EFNSOptions):
    """The batched numpy route (the reference; ``GPSFM_NO_NUMBA=1`` or no numba): padded
    chunks, a thread per chunk.  Returns ``(Fs (K, 3, 3), infos, Fgiven, subsets, idx_valid)``
    as used by :func:`efns_fundamental_batch`."""
    K = len(x1s)
    Fs = np.zeros((K, 3, 3))
    infos = [EFNSInfo() for _ in range(K)]
    norm, Fgiven, subsets = _normalised_inputs(x1s, x2s, F_inits, opts, Fs, infos)

    valid = np.array([nm is not None for nm in norm], bool)
    sizes = np.array([len(nm[0]) if nm is not None else 0 for nm in norm])
    idx_valid = np.flatnonzero(valid)
    chunks = [idx_valid[ch] for ch in _chunks(sizes[idx_valid], opts.max_chunk_points)]
    threads = min(len(chunks), (os.cpu_count() or 1) if opts.num_threads <= 0
                  else opts.num_threads)
    with SingleThreadedBLAS(threads > 1):
        if threads > 1:  # chunks write disjoint rows of Fs / infos
            with ThreadPoolExecutor(threads, thread_name_prefix="efns") as pool:
                jobs = [pool.submit(_solve_chunk, ks, norm, Fgiven, Fs, infos, opts)
                        for ks in chunks]
                for job in progress(as_completed(jobs), desc="EFNS", total=len(jobs),
                                    unit="chunk"):
                    job.result()
        else:
            for ks in progress(chunks, desc="EFNS", total=len(chunks), unit="chunk"):
                _solve_chunk(ks, norm, Fgiven, Fs, infos, opts)
    return Fs, infos, Fgiven, subsets, idx_valid


#: Points per call of the compiled kernel (one progress step; the pairs of a call are spread
#: over the threads).
_COMPILED_BLOCK_POINTS = 1 << 17


def _taubin_rows(M: np.ndarray, NT: np.ndarray) -> np.ndarray:
    """:func:`_taubin_init` of (K, 9, 9) stacks, batched, except that a pair whose M is not
    positive definite gets its own least-squares start (the numpy route gives its whole chunk
    the LS start then): (K, 9)."""
    tr = np.trace(M, axis1=1, axis2=2)
    Mr = M + (1e-13 * np.maximum(tr, 1e-300))[:, None, None] * np.eye(9)
    try:
        np.linalg.cholesky(Mr)
    except np.linalg.LinAlgError:
        return np.concatenate([_taubin_init(M[i:i + 1], NT[i:i + 1]) for i in range(len(M))])
    return _taubin_init(M, NT)


def _compiled_starts(opts: EFNSOptions, prep: dict, given: np.ndarray, args: tuple
                     ) -> np.ndarray:
    """(K, 9) starts u0 of the compiled route (as :func:`_initial_u`, per pair): the given F
    where ``given``, else least squares or Taubin; least squares where not finite.  ``args``
    re-runs :func:`kernels.efns_prepare` for the moments if they are needed only now."""
    valid = prep["valid"]
    u0 = np.zeros((len(valid), 9))
    u0[given] = prep["ug"][given]
    other = valid & ~given
    if other.any():
        M, NT = prep["M"][other], prep["NT"][other]
        u0[other] = _ls_init(M) if opts.init == "ls" else _taubin_rows(M, NT)
    bad = valid & ~np.all(np.isfinite(u0), axis=1)
    if bad.any():
        if prep["M"] is None:
            prep["M"] = kernels.efns_prepare(*args, need_moments=True)["M"]
        u0[bad] = _ls_init(prep["M"][bad])
    return u0


def _compiled_finish(r: dict, opts: EFNSOptions, G: np.ndarray, has_g: np.ndarray,
                     F_unit: np.ndarray) -> np.ndarray:
    """The kernel's F (K, 3, 3) as :func:`_pixel_F` leaves it, vectorised: sign-aligned to the
    given F (else largest entry positive), the unit given F (``F_unit``, zeros without one)
    where not finite.  Sets ``r["status"]`` (K,) object, ``r["converged"]`` (K,) bool."""
    F = r["F"].copy()
    status = np.full(len(F), "ok", dtype=object)
    status[~r["ok"]] = "max_outer"
    status[~r["inner_ok"]] = "max_inner"
    conv = r["ok"].copy()
    fin = r["finite"] & np.all(np.isfinite(F), axis=(1, 2)) & np.isfinite(r["cost"])
    bad = r["valid"] & ~fin
    status[bad], conv[bad] = "non_finite", False
    F[bad] = F_unit[bad]
    gv = r["valid"] & fin & has_g
    c_init = r["cost_init"]
    with np.errstate(invalid="ignore"):
        flip = gv & (np.einsum("kij,kij->k", F, np.where(has_g[:, None, None], G, 0.0)) < 0)
        F[flip] = -F[flip]
        worse = r["cost"] > c_init * (1 + 1e-9) + 1e-12
    if opts.check_against_init:
        wt = gv & np.isfinite(c_init) & worse
        status[wt], conv[wt] = "worse_than_init", False
    ng = r["valid"] & fin & ~has_g
    if ng.any():
        Fr = F[ng].reshape(-1, 9)
        Fr *= np.sign(Fr[np.arange(len(Fr)), np.argmax(np.abs(Fr), axis=1)])[:, None]
        F[ng] = Fr.reshape(-1, 3, 3)
    r["status"], r["converged"] = status, conv
    return F


def _solve_compiled(x1s, x2s, F_inits, opts: EFNSOptions):
    """The compiled route (:func:`kernels.efns_solve`): every pair fitted on its own in one
    compiled pass (no chunks, no padding), the Python around it vectorised over the pairs.
    Same answers as :func:`_solve_numpy` to rounding; returns the same tuple."""
    K = len(x1s)
    Fs = np.zeros((K, 3, 3))
    X1 = [np.asarray(a, float).reshape(-1, 2) for a in x1s]
    X2 = [np.asarray(a, float).reshape(-1, 2) for a in x2s]
    # the given F: used when finite and non-zero (as _normalised_inputs)
    G = np.full((K, 3, 3), np.nan)
    for k, Fi in enumerate(F_inits):
        if Fi is not None:
            G[k] = np.asarray(Fi, float).reshape(3, 3)
    with np.errstate(invalid="ignore", over="ignore"):
        gnorm = np.sqrt(np.einsum("kij,kij->k", G, G))
        usable = np.all(np.isfinite(G), axis=(1, 2)) & (gnorm > 0)
    Fs[usable] = G[usable] / gnorm[usable, None, None]
    Fgiven = [G[k] if usable[k] else None for k in range(K)]
    subsets: dict[int, np.ndarray] = {}
    if opts.max_points:
        for k in range(K):
            if len(X1[k]) > opts.max_points and len(X2[k]) == len(X1[k]):
                sub = np.sort(np.random.default_rng(k).choice(len(X1[k]), opts.max_points,
                                                               replace=False))
                subsets[k] = sub
                X1[k], X2[k] = X1[k][sub], X2[k][sub]
    n1 = np.array([len(a) for a in X1], np.int64)
    n2 = np.array([len(a) for a in X2], np.int64)
    ck = np.flatnonzero((n1 == n2) & (n1 >= _MIN_POINTS))   # candidates; the rest degenerate
    start = np.zeros(len(ck) + 1, np.int64)
    np.cumsum(n1[ck], out=start[1:])
    x1 = np.concatenate([X1[k] for k in ck]) if len(ck) else np.zeros((0, 2))
    x2 = np.concatenate([X2[k] for k in ck]) if len(ck) else np.zeros((0, 2))
    has_g = usable[ck]
    given = has_g & (opts.init == "given")
    args = (x1, x2, start, G[ck], has_g, opts.f0, opts.center)
    prep = kernels.efns_prepare(*args, need_moments=not given.all())
    u0 = _compiled_starts(opts, prep, given & prep["valid"], args)

    dropping = opts.outlier_threshold_px is not None or bool(opts.outlier_sigmas)
    hi = np.inf if opts.outlier_threshold_px is None else opts.outlier_threshold_px / opts.f0
    kw = dict(f0=opts.f0, ml=opts.ml, max_outer=opts.max_outer,
              midpoint=opts.step == "midpoint", relax_below=opts.relax_below,
              max_inner=opts.max_inner, tol=opts.tol, tol_outer=opts.tol_outer,
              dropping=dropping, max_drop_rounds=opts.max_drop_rounds,
              sigmas=float(opts.outlier_sigmas or 0.0), min_thr=opts.outlier_min_px / opts.f0,
              hi_thr=hi)
    threads = (os.cpu_count() or 1) if opts.num_threads <= 0 else opts.num_threads
    threads = max(1, min(threads, len(ck)))
    # blocks of pairs: a progress step each, and a unit of work for the threads (the kernel
    # releases the GIL; every pair writes its own rows, so the thread count changes nothing)
    size = min(_COMPILED_BLOCK_POINTS, max(1, int(start[-1]) // (4 * threads)))
    bounds = [0]
    for j in range(1, len(ck) + 1):
        if start[j] - start[bounds[-1]] >= size or j == len(ck):
            bounds.append(j)
    r = kernels.efns_outputs(len(ck), len(x1))

    def block(b: int) -> None:
        kernels.efns_solve(prep["y1"], prep["y2"], start, prep["valid"], u0, prep["ug"], has_g,
                           prep["centers"], out=r, rows=(bounds[b], bounds[b + 1]), **kw)

    n_blocks = len(bounds) - 1
    if threads > 1:
        with ThreadPoolExecutor(threads, thread_name_prefix="efns") as pool:
            jobs = [pool.submit(block, b) for b in range(n_blocks)]
            for job in progress(as_completed(jobs), desc="EFNS", total=n_blocks, unit="block"):
                job.result()
    else:
        for b in progress(range(n_blocks), desc="EFNS", total=n_blocks, unit="block"):
            block(b)
    r = kernels.efns_fields(r)
    infos = [EFNSInfo() for _ in range(K)]
    idx_valid = ck[prep["valid"]]
    degenerate = np.ones(K, bool)
    degenerate[idx_valid] = False
    for k in np.flatnonzero(degenerate).tolist():
        infos[k].inlier_mask = np.ones(n1[k], bool)
        infos[k].status = "degenerate"
        infos[k].n_used = int(n1[k])
    if not len(idx_valid):
        return Fs, infos, Fgiven, subsets, idx_valid
    r["valid"] = prep["valid"]
    F = _compiled_finish(r, opts, G[ck], has_g, Fs[ck])
    masks = np.split(r["keep"], start[1:-1])
    n_used = r["n_used"]
    rms = np.sqrt(r["cost"] / np.maximum(n_used, 1))
    rms_init = np.sqrt(r["cost_init"] / np.maximum(n_used, 1))
    thr_px = (np.sqrt(r["thr2"]) * opts.f0).tolist()
    with_thr = dropping and opts.max_drop_rounds >= 1
    cols = zip(np.flatnonzero(prep["valid"]).tolist(), idx_valid.tolist())
    outer, inner, conv = r["outer"].tolist(), r["inner"].tolist(), r["converged"].tolist()
    cost, rms, rms_init = r["cost"].tolist(), rms.tolist(), rms_init.tolist()
    n_used, status = n_used.tolist(), r["status"].tolist()
    for j, k in cols:
        info = infos[k]
        info.inlier_mask = masks[j].copy()   # its own array, as the numpy route gives
        info.n_used = n_used[j]
        info.n_dropped = int(n1[k]) - n_used[j]
        info.outer_rounds, info.inner_iterations = outer[j], inner[j]
        info.converged, info.status = conv[j], status[j]
        info.cost_px2, info.rms_px = cost[j], rms[j]
        if with_thr:
            info.threshold_px = thr_px[j]
        if has_g[j] and status[j] != "non_finite":
            info.rms_px_init = rms_init[j]
        Fs[k] = F[j]
        if not conv[j]:
            logger.debug("EFNS pair %d: %s", k, status[j])
    return Fs, infos, Fgiven, subsets, idx_valid


def _drop_thresholds(dist2: np.ndarray, w: np.ndarray, opts: EFNSOptions) -> np.ndarray:
    """(K, 1) squared outlier thresholds (normalised units) from the first fit.

    dist2: (K, N) squared correction distances; w: (K, N) weights (0 = padding).
    """
    hi = np.inf if opts.outlier_threshold_px is None else opts.outlier_threshold_px / opts.f0
    if not opts.outlier_sigmas:
        return np.full((len(dist2), 1), hi**2)
    # every pair of a chunk has >= _MIN_POINTS real points, so no row is all NaN
    sigma = 1.4826 * np.nanmedian(np.where(w > 0, np.sqrt(dist2), np.nan), axis=1)
    thr = np.clip(opts.outlier_sigmas * np.where(np.isfinite(sigma), sigma, np.inf),
                  opts.outlier_min_px / opts.f0, hi)
    return (thr**2)[:, None]


def _pad_chunk(ks: np.ndarray, norm: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The normalised points of the pairs ``ks`` padded to (K, N_max, 2) arrays x̄1, x̄2 and
    their weights (K, N_max): 1 for a point, 0 for padding (at the origin)."""
    Kc = len(ks)
    nmax = max(len(norm[k][0]) for k in ks)
    x1 = np.zeros((Kc, nmax, 2))
    x2 = np.zeros((Kc, nmax, 2))
    w0 = np.zeros((Kc, nmax))
    for j, k in enumerate(ks):
        y1, y2 = norm[k][0], norm[k][1]
        x1[j, : len(y1)] = y1
        x2[j, : len(y2)] = y2
        w0[j, : len(y1)] = 1.0
    return x1, x2, w0


def _initial_u(ks: np.ndarray, norm: list, Fgiven: list, x1: np.ndarray, x2: np.ndarray,
               w: np.ndarray, opts: EFNSOptions) -> np.ndarray:
    """(K, 9) initial u = vec(F̄) in normalised coordinates: least squares, Taubin, or the given
    F (``opts.init``); least squares where the start is not finite."""
    Kc = len(ks)
    M, NT = _moments(x1, x2, w)
    all_given = opts.init == "given" and all(Fgiven[k] is not None for k in ks)
    if opts.init == "ls":
        u0 = _ls_init(M)
    elif all_given:
        u0 = np.zeros((Kc, 9))
    else:
        u0 = _taubin_init(M, NT)
    if opts.init == "given":
        for j, k in enumerate(ks):
            if Fgiven[k] is not None:
                H1, H2 = norm[k][2], norm[k][3]
                Fn = H2.T @ Fgiven[k] @ H1
                u0[j] = Fn.ravel() / np.linalg.norm(Fn)
    return np.where(np.all(np.isfinite(u0), axis=1, keepdims=True), u0, _ls_init(M))


def _refit(res: dict, outer: np.ndarray, inner: np.ndarray, rows: np.ndarray, x1, x2, w,
           o: EFNSOptions) -> None:
    """Re-run :func:`_efns_chunk` on the pairs ``rows`` from their last u and corrections x̃
    with weights ``w`` (K, N); ``res``, ``outer``, ``inner`` (K,) updated in place."""
    sub = _efns_chunk(x1[rows], x2[rows], w[rows], res["u"][rows], o,
                      xt0=(res["xt1"][rows], res["xt2"][rows]))
    for key in ("u", "ok", "inner_ok", "xt1", "xt2"):
        res[key][rows] = sub[key]
    outer[rows] += sub["outer"]
    inner[rows] += sub["inner"]


def _drop_outliers(res: dict, outer, inner, x1, x2, w: np.ndarray, screen: EFNSOptions,
                   opts: EFNSOptions):
    """Drop correspondences whose optimally corrected distance exceeds the pair's threshold and
    refit (at most ``max_drop_rounds`` times), then the ML fit when ``screen`` was the
    one-round fit.  Returns ``(w (K, N) with dropped points at 0, thr2 (K, 1) squared
    thresholds in normalised units, None when no round ran)``."""
    n_drop_rounds = 0
    thr2 = None
    while n_drop_rounds < opts.max_drop_rounds:
        t1, t2 = _optimal_correction_n(res["u"], x1, x2, res["xt1"], res["xt2"])
        dist2 = np.sum(t1 * t1 + t2 * t2, axis=-1)
        if thr2 is None:   # the thresholds come from the first fit and stay fixed
            thr2 = _drop_thresholds(dist2, w, opts)
        bad = (dist2 > thr2) & (w > 0)
        # never drop below the minimum number of points
        enough = (w > 0).sum(1) - bad.sum(1) >= _MIN_POINTS
        bad &= enough[:, None]
        if not bad.any():
            break
        w = np.where(bad, 0.0, w)
        n_drop_rounds += 1
        if n_drop_rounds < opts.max_drop_rounds or screen is opts:
            _refit(res, outer, inner, np.flatnonzero(bad.any(1)), x1, x2, w, screen)
    if screen is not opts:   # the ML fit on the kept correspondences
        _refit(res, outer, inner, np.arange(len(w)), x1, x2, w, opts)
    return w, thr2


def _chunk_costs(Fn: np.ndarray, res: dict, x1, x2, w, ks, norm, Fgiven, opts: EFNSOptions):
    """Gold-Standard costs (px²) of the rank-2 ``Fn`` (K, 3, 3) and of the given F (K,) (NaN
    where none) on the used correspondences (weights ``w`` (K, N))."""
    t1, t2 = _optimal_correction_n(Fn.reshape(-1, 9), x1, x2, res["xt1"] * w[..., None],
                                   res["xt2"] * w[..., None])
    cost = np.sum(w * np.sum(t1 * t1 + t2 * t2, axis=-1), axis=1) * opts.f0**2
    # Gold-Standard cost of the given F on the same points (batched), for the caller's fall-back
    has_init = np.array([Fgiven[k] is not None for k in ks])
    cost_init = np.full(len(ks), np.nan)
    if has_init.any():
        ui = Fn.reshape(-1, 9).copy()
        for j, k in enumerate(ks):
            if has_init[j]:
                Fi_n = norm[k][3].T @ Fgiven[k] @ norm[k][2]
                ui[j] = Fi_n.ravel() / np.linalg.norm(Fi_n)
        s1, s2 = _optimal_correction_n(ui, x1, x2)
        cost_init = np.sum(w * np.sum(s1 * s1 + s2 * s2, axis=-1), axis=1) * opts.f0**2
    return cost, cost_init


def _fill_info(info: EFNSInfo, j: int, n: int, w, thr2, outer, inner, res: dict, cost,
               opts: EFNSOptions) -> None:
    """Row ``j`` of the chunk into ``info``: inlier mask of its ``n`` points, threshold,
    counts, iterations, convergence status, cost and RMS."""
    info.inlier_mask = w[j, :n] > 0
    if thr2 is not None:
        info.threshold_px = float(np.sqrt(thr2[j, 0]) * opts.f0)
    info.n_used = int(info.inlier_mask.sum())
    info.n_dropped = n - info.n_used
    info.outer_rounds = int(outer[j])
    info.inner_iterations = int(inner[j])
    info.converged = bool(res["ok"][j])
    if not res["inner_ok"][j]:
        info.status = "max_inner"
    elif not res["ok"][j]:
        info.status = "max_outer"
    info.cost_px2 = float(cost[j])
    info.rms_px = float(np.sqrt(cost[j] / max(info.n_used, 1)))


def _pixel_F(info: EFNSInfo, Fn_j: np.ndarray, H1: np.ndarray, H2: np.ndarray,
             F_given: np.ndarray | None, finite: bool, c_init, opts: EFNSOptions) -> np.ndarray:
    """F = H2⁻ᵀ F̄ H1⁻¹ (3, 3) in pixels, unit norm, sign-aligned to the given F (else largest
    entry positive); the given F (or zeros) where not finite, ``info`` marked non_finite or
    worse_than_init."""
    F = np.linalg.inv(H2).T @ Fn_j @ np.linalg.inv(H1)
    F /= np.linalg.norm(F)
    if not (finite and np.all(np.isfinite(F)) and np.isfinite(info.cost_px2)):
        info.status, info.converged = "non_finite", False
        F = F_given / np.linalg.norm(F_given) if F_given is not None else np.zeros((3, 3))
    elif F_given is not None:
        Fi = F_given
        c_init = float(c_init)
        info.rms_px_init = float(np.sqrt(c_init / max(info.n_used, 1)))
        if np.sum(F * Fi) < 0:
            F = -F
        worse = info.cost_px2 > c_init * (1 + 1e-9) + 1e-12
        if opts.check_against_init and np.isfinite(c_init) and worse:
            info.status, info.converged = "worse_than_init", False
    else:
        F = F * np.sign(F.ravel()[np.argmax(np.abs(F))])
    return F


def _solve_chunk(
    ks: np.ndarray,
    norm: list,
    Fgiven: list[np.ndarray | None],
    Fs: np.ndarray,
    infos: list[EFNSInfo],
    opts: EFNSOptions,
) -> None:
    """Pad the pairs ``ks`` into (K, N) arrays, initialise, run EFNS, (drop outliers), finish."""
    x1, x2, w0 = _pad_chunk(ks, norm)
    # padding points sit at the origin with weight 0 (they never enter M, L or the corrections)
    w = w0.copy()
    u0 = _initial_u(ks, norm, Fgiven, x1, x2, w, opts)

    dropping = opts.outlier_threshold_px is not None or bool(opts.outlier_sigmas)
    # With outlier dropping the fits before the last only have to find the outliers: the
    # one-round (Sampson/FNS) solution does, at a third of the cost of the full ML loop.
    screen = dataclasses.replace(opts, ml=False) if dropping and opts.ml else opts
    res = _efns_chunk(x1, x2, w, u0, screen)
    outer, inner = res["outer"].copy(), res["inner"].copy()
    thr2 = None
    if dropping:
        w, thr2 = _drop_outliers(res, outer, inner, x1, x2, w, screen, opts)

    # --- finish: exact rank 2, back to pixels, Gold-Standard cost
    u = res["u"]
    finite = np.all(np.isfinite(u), axis=1)
    u = np.where(finite[:, None], u, u0)
    Fn = _rank2(u.reshape(-1, 3, 3))
    cost, cost_init = _chunk_costs(Fn, res, x1, x2, w, ks, norm, Fgiven, opts)
    for j, k in enumerate(ks):
        info = infos[k]
        _fill_info(info, j, len(norm[k][0]), w, thr2, outer, inner, res, cost, opts)
        Fs[k] = _pixel_F(info, Fn[j], norm[k][2], norm[k][3], Fgiven[k], finite[j],
                         cost_init[j], opts)
        if not info.converged:
            logger.debug("EFNS pair %d: %s", k, info.status)


def efns_fundamental(
    x1: np.ndarray,
    x2: np.ndarray,
    *,
    f0: float = 600.0,
    F_init: np.ndarray | None = None,
    options: EFNSOptions | None = None,
) -> tuple[np.ndarray, EFNSInfo]:
    """Maximum-likelihood (Gold-Standard) rank-2 fundamental matrix of one pair by EFNS.

    x1, x2 (N, 2) pixel coordinates; F_init (3, 3) optional (x2ᵀ F x1 = 0): used as the start
    when ``options.init == "given"`` (else Taubin / LS), and returned if the input is
    degenerate.  ``f0`` (the paper's 600 px) is used when ``options`` is None and overrides
    ``options.f0`` when set to another value.  Returns F (3, 3), x2ᵀ F x1 = 0, rank 2,
    ‖F‖ = 1, and an :class:`EFNSInfo`.
    """
    if options is None:
        opts = EFNSOptions(f0=float(f0))
    elif f0 != 600.0 and f0 != options.f0:  # an explicit f0 overrides the options' one
        opts = EFNSOptions(**{**options.__dict__, "f0": float(f0)})
    else:
        opts = options
    F, infos = efns_fundamental_batch([x1], [x2], F_inits=[F_init], options=opts)
    return F[0], infos[0]
