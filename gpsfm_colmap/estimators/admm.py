"""ADMM on the n-view fundamental matrix (GPSfM, Sec. 3.1, eqs. 7, 9, 10).

Problem (4):  min Σ_k ‖F_τ(k) − F̂_τ(k)‖²  s.t. F symmetric, F_ii = 0, rank F_τ(k) = 6, where
F_τ(k) is the 9×9 matrix of triplet k.  Splitting B_k = F_τ(k) with scaled multipliers Γ_k,
starting from B_k = F̂_τ(k), Γ_k = 0, each iteration is

    (7)  F_ij = 1/(N_ij (1+α)) Σ_{k ∋ ij} [B_k(i,j) + Γ_k(i,j) + α F̂_ij]
    (9)  B_k  = rank-6 projection of F_τ(k) − Γ_k
    (10) Γ_k  = Γ_k + B_k − F_τ(k)

with N_ij the number of triplets using pair ij.  α = 2/ρ is the inverse penalty weight.  Every
9×9 matrix is symmetric, so the projection keeps the six eigenpairs of largest |λ| — an exact
and cheaper alternative to the SVD — done here as ``A − Σ_{3 smallest |λ|} λ v vᵀ`` over all
triplets in one batched ``numpy.linalg.eigh``.

Early stop (documented criterion): after ``min_iterations``, stop as soon as the relative primal
residual  r = (Σ_k ‖B_k − F_τ(k)‖² / Σ_k ‖F_τ(k)‖²)^½  is below ``tol`` (1e-10: every triplet is
rank 6 to about that relative precision) and the relative dual residual
s = (Σ_ij N_ij ‖F_ij^t − F_ij^{t−1}‖² / Σ_ij N_ij ‖F_ij^t‖²)^½  below ``tol_dual`` (1e-8: F has
stopped moving); never more than ``max_iterations`` (paper: 1000).  The dual residual does not
fall much below ~α·1e-7 on noisy data — the slow drift towards F̂ with weight α — which is why
its tolerance is looser.  At the fixed point B_k = F_τ(k), so every triplet is
exactly rank 6 (σ7/σ6 → machine precision, the paper's Fig. 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..log import logger, progress
from ..scene.nview import TRIPLET_SLOTS, sigma_ratio
from . import kernels


@dataclass
class ADMMOptions:
    """Options of :func:`admm_rank6` (paper values as defaults)."""

    alpha: float = 1e-3          # weight of the data term relative to the penalty (α = 2/ρ)
    max_iterations: int = 1000   # the paper's fixed count; the loop usually stops earlier
    min_iterations: int = 20
    tol: float = 1e-10           # early stop: relative primal residual below it ...
    tol_dual: float = 1e-8       # ... and relative dual residual below this
    # Primal and dual residuals are recorded every iteration; the mean σ7/σ6 of F_τ(k) needs
    # one more batched eigvalsh, so it is recorded every ``history_every`` iterations (and at
    # the first and last); 1 gives the full per-iteration curve at ~1.5× the cost.
    history_every: int = 10


@dataclass
class ADMMResult:
    """Output of :func:`admm_rank6`.

    F:           (E, 3, 3) optimised blocks F_ij (same pair order as the input).
    T:           (m, 9, 9) triplet matrices F_τ(k) of the final F.
    B:           (m, 9, 9) final rank-6 projections B_k.
    sigma_ratio: (m,) σ7/σ6 of each final F_τ(k).
    history:     'iteration', 'primal', 'dual' (every iteration); 'sigma_iteration',
                 'sigma_ratio' (mean σ7/σ6 over triplets, every ``history_every``).
    """

    F: np.ndarray
    T: np.ndarray
    B: np.ndarray
    sigma_ratio: np.ndarray
    history: dict[str, list[float]] = field(default_factory=dict)
    iterations: int = 0
    converged: bool = False


#: The compiled route's eigenvectors start afresh every this many iterations (the warm starts'
#: rotations keep them orthonormal to rounding; this bounds its drift).
_COLD_EVERY = 50
#: A triplet of :func:`triplet_consistency` may leave the batch from this iteration on.
_TRIPLET_MIN_ITERATIONS = 10


def project_rank6(A: np.ndarray) -> np.ndarray:
    """(m, 9, 9) nearest rank-6 matrices (Frobenius) of symmetric (m, 9, 9) matrices."""
    w, V = np.linalg.eigh(A)
    small = np.argsort(np.abs(w), axis=1)[:, :3]                      # (m, 3)
    ws = np.take_along_axis(w, small, axis=1)                         # (m, 3)
    Vs = np.take_along_axis(V, small[:, None, :], axis=2)             # (m, 9, 3)
    return A - (Vs * ws[:, None, :]) @ Vs.transpose(0, 2, 1)


def _scatter_matrix(edges: np.ndarray, n_edges: int) -> sp.csr_matrix:
    """(E, 3m) 0/1 matrix summing triplet slots onto their pairs."""
    m = len(edges)
    return sp.csr_matrix((np.ones(3 * m), (edges.ravel(), np.arange(3 * m))),
                         shape=(n_edges, 3 * m))


def _gather_maps(edges: np.ndarray, n_edges: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat index maps of the 9×9 triplet matrices.

    Returns G (m, 81): positions in ``concat(F.ravel(), [0])`` (E·9 + 1 entries, the last one a
    zero for the diagonal blocks) of every entry of F_τ(k); and U (27,): positions in the 81
    entries of a 9×9 matrix of the upper slot blocks (a,b), (a,c), (b,c), each row-major.
    """
    m = len(edges)
    G = np.full((m, 9, 9), n_edges * 9, np.int64)
    r, c = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    U = []
    for s, (a, b) in enumerate(TRIPLET_SLOTS):
        base = edges[:, s, None, None] * 9
        G[:, 3 * a + r, 3 * b + c] = base + 3 * r + c
        G[:, 3 * b + c, 3 * a + r] = base + 3 * r + c          # transposed block
        U.append(((3 * a + r) * 9 + 3 * b + c).ravel())
    return G.reshape(m, 81), np.concatenate(U)


def admm_rank6(F_hat: np.ndarray, edges: np.ndarray, options: ADMMOptions | None = None
               ) -> ADMMResult:
    """Run the GPSfM ADMM.

    F_hat: (E, 3, 3) measured blocks F̂_ij (normalised coordinates, unit norm).
    edges: (m, 3) indices into F_hat of the slots (a,b), (a,c), (b,c) of each sorted triplet.
    Pairs that no triplet uses are returned unchanged.
    """
    opt = options or ADMMOptions()
    F_hat = np.asarray(F_hat, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 3)
    E, m = len(F_hat), len(edges)
    S = _scatter_matrix(edges, E)
    N = np.asarray(S.sum(axis=1)).ravel()                             # (E,) N_ij
    used = N > 0
    denom = np.where(used, N * (1 + opt.alpha), 1.0)[:, None]
    data = opt.alpha * N[:, None] * F_hat.reshape(E, 9)               # α N_ij F̂_ij
    G, U = _gather_maps(edges, E)
    ext = np.zeros(E * 9 + 1)

    def gather(F: np.ndarray) -> np.ndarray:                          # (m, 9, 9) F_τ(k)
        ext[:-1] = F.ravel()
        return ext[G].reshape(m, 9, 9)

    F = F_hat.reshape(E, 9).copy()
    B = gather(F)                                                     # B⁰ = F̂_τ
    Gamma = np.zeros_like(B)
    hist: dict[str, list[float]] = {"iteration": [], "primal": [], "dual": [],
                                    "sigma_iteration": [], "sigma_ratio": []}
    converged = False
    it, primal, dual = 0, np.nan, np.nan
    wN = N[:, None]
    norm_w = wN[used]
    T = B
    # The compiled projection's eigenvectors, kept between iterations (warm starts).
    V = np.empty((m, 9, 9)) if m and kernels.available() else None
    B = np.array(B)  # (written in place by the compiled route)
    for it in progress(range(1, opt.max_iterations + 1), "ADMM", unit="iteration"):
        # (7) F-update: the mean of B + Γ over the triplets of each pair plus the data term
        # (B and Γ are symmetric, so the upper slot blocks carry everything).
        Z = (B + Gamma).reshape(m, 81)[:, U].reshape(3 * m, 9)
        F_new = (S @ Z + data) / denom
        F_new[~used] = F[~used]
        dF = (F_new - F)[used]
        dual = float(np.sqrt((norm_w * dF ** 2).sum()
                             / max((norm_w * F_new[used] ** 2).sum(), 1e-300)))
        F = F_new
        T = gather(F)
        # (9) rank-6 projection, (10) multiplier update.
        sums = None if V is None else kernels.rank6_step(
            T, Gamma, V, (it - 1) % _COLD_EVERY != 0, B)
        if sums is not None:
            r2, t2 = sums.sum(axis=0)
        else:
            B = project_rank6(T - Gamma)
            R = B - T
            Gamma += R
            r2, t2 = (R ** 2).sum(), (T ** 2).sum()
        primal = float(np.sqrt(r2 / max(t2, 1e-300)))
        hist["iteration"].append(float(it))
        hist["primal"].append(primal)
        hist["dual"].append(dual)
        if it % opt.history_every == 0 or it == 1:
            hist["sigma_iteration"].append(float(it))
            hist["sigma_ratio"].append(float(sigma_ratio(T).mean()))
        if it >= opt.min_iterations and primal < opt.tol and dual < opt.tol_dual:
            converged = True
            break
    F = F.reshape(E, 3, 3)
    T = gather(F.reshape(E, 9)) if m else np.zeros((0, 9, 9))
    ratio = sigma_ratio(T) if m else np.zeros(0)
    if m and (not hist["sigma_iteration"] or hist["sigma_iteration"][-1] != it):
        hist["sigma_iteration"].append(float(it))
        hist["sigma_ratio"].append(float(ratio.mean()))
    logger.debug("ADMM: %d iterations, mean σ7/σ6 %.2e, primal %.2e, dual %.2e", it,
                 ratio.mean() if m else 0.0, primal, dual)
    if m and not converged:  # (not a failure: what the projective BA is for)
        logger.info("ADMM stopped at its %d-iteration cap with the triplets' mean σ7/σ6 at "
                    "%.1e (not exactly rank 6); the cameras come from their rank-6 projection "
                    "and the projective BA refines them", it, float(ratio.mean()))
    return ADMMResult(F, T, B, ratio, hist, it, converged)


def triplet_consistency(F_hat_T: np.ndarray, iterations: int = 1000, alpha: float = 1e-3,
                        tol: float = 1e-6, return_matrices: bool = False
                        ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """(m,) c_k = ‖F̃_τ(k) − F̂_τ(k)‖_F of each triplet optimised on its own (single-triplet ADMM).

    F_hat_T: (m, 9, 9) measured triplet matrices (zero diagonal blocks).  Triplets are
    independent, so they run batched; a triplet leaves the batch once its relative primal and
    dual residuals are below ``tol`` (``c_k`` needs only a few significant digits).
    ``return_matrices``: also return the rank-6 projections B_k (m, 9, 9) of the final F̃_τ(k)
    (consistent 3-view matrices: cameras by Corollary 1).  With numba each triplet runs in
    one compiled pass (``kernels.triplet_admm``, the same iterations); this batched numpy loop
    is the fallback.
    """
    T_hat = np.asarray(F_hat_T, dtype=np.float64)
    m = len(T_hat)
    compiled = kernels.triplet_admm(T_hat, iterations, alpha, tol, _TRIPLET_MIN_ITERATIONS,
                                    _COLD_EVERY) if m else None
    if compiled is not None:
        return compiled if return_matrices else compiled[0]
    T = T_hat.copy()
    B = T_hat.copy()
    Gamma = np.zeros_like(T)
    active = np.arange(m)
    off = np.kron(1 - np.eye(3), np.ones((3, 3)))                     # zero diagonal blocks
    for it in range(1, iterations + 1):
        if len(active) == 0:
            break
        Ta, Ba, Ga, Ha = T[active], B[active], Gamma[active], T_hat[active]
        Z = Ba + Ga
        Tn = ((Z + Z.transpose(0, 2, 1)) / 2 + alpha * Ha) / (1 + alpha) * off
        Ba = project_rank6(Tn - Ga)
        R = Ba - Tn
        Ga = Ga + R
        r2, nrm = (R ** 2).sum(axis=(1, 2)), (Tn ** 2).sum(axis=(1, 2))
        primal = np.sqrt(r2 / nrm)
        dual = np.sqrt(((Tn - Ta) ** 2).sum(axis=(1, 2)) / nrm)
        T[active], B[active], Gamma[active] = Tn, Ba, Ga
        if it >= _TRIPLET_MIN_ITERATIONS:
            active = active[(primal >= tol) | (dual >= tol)]
    c = np.linalg.norm((T - T_hat).reshape(m, -1), axis=1)
    return (c, B) if return_matrices else c
