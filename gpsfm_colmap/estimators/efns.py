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
``efns_numpy._NORMAL_RELAX``).  The strict ML estimate is the fixed point of both loops.

Two routes, the same answers
----------------------------
*Compiled* (the default when numba imports; :func:`.efns_compiled.solve_compiled`, the passes
in :mod:`.kernels.efns`): every pair is fitted alone, start to finish, in one compiled pass.
*numpy* (:func:`.efns_numpy.solve_numpy`; ``GPSFM_NO_NUMBA=1`` or no numba; the reference):
padded chunks of pairs, batched.  Each module's docstring says how and why.

Both routes run the same algorithm with the same tests and tolerances, so they agree to
rounding: F to ~1e-11 (sign-aligned) and the same iteration counts, statuses and inlier masks
wherever the numpy route is itself reproducible (tests/test_efns.py); slow, ill-conditioned
fits (hundreds of iterations, near-planar scenes) follow the rounding of every sum, and there
the counts — on a noisy plane even whether EFNS settles within ``max_inner`` — may differ, as
they do in the numpy route for a 1e-13 px change of the input.

Modules
-------
This one holds the public entry points (:func:`efns_fundamental_batch`,
:func:`efns_fundamental`: the route, the retries of pairs that did not converge, the inlier
masks of subsampled pairs) and re-exports the public names of :mod:`.efns_common` (the
options, the report, the Gold-Standard cost); :mod:`.efns_numpy` and :mod:`.efns_compiled`
are the two routes.
"""

from __future__ import annotations

import numpy as np

from ..log import logger
from . import efns_compiled, efns_numpy, kernels
from .efns_common import (
    EFNSInfo,
    EFNSOptions,
    gold_standard_cost,
    gold_standard_residuals,
    optimal_correction,
    sampson_distance,
)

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
    solve = efns_compiled.solve_compiled if kernels.available() else efns_numpy.solve_numpy
    Fs, infos, Fgiven, subsets, idx_valid = solve(x1s, x2s, F_inits, opts)
    retry = [k for k in idx_valid if not infos[k].converged]
    if retry and opts.retry_midpoint:
        _retry_failures(retry, x1s, x2s, Fgiven, Fs, infos, opts)
    _full_inlier_masks(subsets, x1s, x2s, Fs, infos)
    return Fs, infos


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
