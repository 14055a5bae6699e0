"""The compiled route of EFNS (:func:`solve_compiled`; the default when numba imports): the
Python around :func:`.kernels.efns_prepare` and :func:`.kernels.efns_solve` (the compiled
passes: :mod:`.kernels.efns`), vectorised over the pairs.  Notation and the algorithm:
:mod:`.efns`.

Every pair is fitted alone, start to finish (EFNS, corrections, outlier dropping, rank 2,
costs, F in pixels), in one compiled pass; blocks of pairs run on ``num_threads`` Python
threads (the kernel releases the GIL; each pair writes its own rows, so the thread count
changes nothing).  Why: with the mapper's options (given start, 3 σ̂ dropping, one refit) on
400-match pairs the numpy route (:mod:`.efns_numpy`) costs ~15-19 ms a pair on one core, and a
profile (200 pairs of 300-500 matches) puts ~55 % in its ``_efns_inner`` — mostly the batched
(K, 9, 5N) @ (K, 5N, 9) products and (K, 5, N) temporaries, ~6 % in its 9×9 ``eigh`` — ~30 %
in ``optimal_correction_n`` (740 correction steps: a chunk steps until its slowest pair has
settled) and 0.1-0.5 ms a pair in numpy calls on 3×3 arrays (``_normalised_inputs``,
``_pixel_F``).  The kernel needs no Z (X = M − L is summed from ξ* and the points), steps
each pair's corrections only until that pair settles, and solves the eigen-problem by Jacobi
rotations started from the previous iteration's eigenvectors: ~0.45-0.9 ms a pair (30-40x).
The first call compiles for ~40-70 s (then numba's on-disk cache: ~1 s a process).

Per pair instead of per chunk: a Taubin start whose M is not positive definite falls back to
least squares for that pair alone (the numpy route: for its chunk).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor, as_completed

import numpy as np

from ..log import logger, progress
from . import kernels
from .efns_common import MIN_POINTS, EFNSInfo, EFNSOptions, ls_init, taubin_init

__all__ = ["solve_compiled"]

#: Points per call of the compiled kernel (one progress step; the pairs of a call are spread
#: over the threads).
_COMPILED_BLOCK_POINTS = 1 << 17


def _taubin_rows(M: np.ndarray, NT: np.ndarray) -> np.ndarray:
    """:func:`taubin_init` of (K, 9, 9) stacks, batched, except that a pair whose M is not
    positive definite gets its own least-squares start (the numpy route gives its whole chunk
    the LS start then): (K, 9)."""
    tr = np.trace(M, axis1=1, axis2=2)
    Mr = M + (1e-13 * np.maximum(tr, 1e-300))[:, None, None] * np.eye(9)
    try:
        np.linalg.cholesky(Mr)
    except np.linalg.LinAlgError:
        return np.concatenate([taubin_init(M[i:i + 1], NT[i:i + 1]) for i in range(len(M))])
    return taubin_init(M, NT)


def _compiled_starts(opts: EFNSOptions, prep: dict, given: np.ndarray, args: tuple
                     ) -> np.ndarray:
    """(K, 9) starts u0 of the compiled route (as efns_numpy's ``_initial_u``, per pair): the
    given F where ``given``, else least squares or Taubin; least squares where not finite.
    ``args`` re-runs :func:`.kernels.efns_prepare` for the moments if they are needed only
    now."""
    valid = prep["valid"]
    u0 = np.zeros((len(valid), 9))
    u0[given] = prep["ug"][given]
    other = valid & ~given
    if other.any():
        M, NT = prep["M"][other], prep["NT"][other]
        u0[other] = ls_init(M) if opts.init == "ls" else _taubin_rows(M, NT)
    bad = valid & ~np.all(np.isfinite(u0), axis=1)
    if bad.any():
        if prep["M"] is None:
            prep["M"] = kernels.efns_prepare(*args, need_moments=True)["M"]
        u0[bad] = ls_init(prep["M"][bad])
    return u0


def _compiled_finish(r: dict, opts: EFNSOptions, G: np.ndarray, has_g: np.ndarray,
                     F_unit: np.ndarray) -> np.ndarray:
    """The kernel's F (K, 3, 3) as efns_numpy's ``_pixel_F`` leaves it, vectorised:
    sign-aligned to the given F (else largest entry positive), the unit given F (``F_unit``,
    zeros without one) where not finite.  Sets ``r["status"]`` (K,) object,
    ``r["converged"]`` (K,) bool."""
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


def _given_F(F_inits, K: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The given F's: G (K, 3, 3) (NaN where none), usable (K,) where finite and non-zero (as
    efns_numpy._normalised_inputs), and Fs (K, 3, 3) the unit usable ones (zeros elsewhere)."""
    Fs = np.zeros((K, 3, 3))
    G = np.full((K, 3, 3), np.nan)
    for k, Fi in enumerate(F_inits):
        if Fi is not None:
            G[k] = np.asarray(Fi, float).reshape(3, 3)
    with np.errstate(invalid="ignore", over="ignore"):
        gnorm = np.sqrt(np.einsum("kij,kij->k", G, G))
        usable = np.all(np.isfinite(G), axis=(1, 2)) & (gnorm > 0)
    Fs[usable] = G[usable] / gnorm[usable, None, None]
    return G, usable, Fs


def _subsample(X1: list, X2: list, opts: EFNSOptions) -> dict[int, np.ndarray]:
    """Pairs with more than ``opts.max_points`` correspondences cut to a fixed pseudo-random
    subset of them (X1, X2 in place; seeded by the pair's index, as the numpy route): pair ->
    the fitted correspondences."""
    subsets: dict[int, np.ndarray] = {}
    if opts.max_points:
        for k in range(len(X1)):
            if len(X1[k]) > opts.max_points and len(X2[k]) == len(X1[k]):
                sub = np.sort(np.random.default_rng(k).choice(len(X1[k]), opts.max_points,
                                                               replace=False))
                subsets[k] = sub
                X1[k], X2[k] = X1[k][sub], X2[k][sub]
    return subsets


def _dropping(opts: EFNSOptions) -> bool:
    return opts.outlier_threshold_px is not None or bool(opts.outlier_sigmas)


def _run_blocks(prep: dict, u0: np.ndarray, start: np.ndarray, has_g: np.ndarray,
                opts: EFNSOptions) -> dict:
    """:func:`.kernels.efns_solve` on every pair of ``prep`` (:func:`.kernels.efns_prepare`),
    in blocks of pairs on ``opts.num_threads`` threads; returns :func:`.kernels.efns_fields`."""
    hi = np.inf if opts.outlier_threshold_px is None else opts.outlier_threshold_px / opts.f0
    kw = dict(f0=opts.f0, ml=opts.ml, max_outer=opts.max_outer,
              midpoint=opts.step == "midpoint", relax_below=opts.relax_below,
              max_inner=opts.max_inner, tol=opts.tol, tol_outer=opts.tol_outer,
              dropping=_dropping(opts), max_drop_rounds=opts.max_drop_rounds,
              sigmas=float(opts.outlier_sigmas or 0.0), min_thr=opts.outlier_min_px / opts.f0,
              hi_thr=hi)
    n_pairs = len(start) - 1
    threads = (os.cpu_count() or 1) if opts.num_threads <= 0 else opts.num_threads
    threads = max(1, min(threads, n_pairs))
    # blocks of pairs: a progress step each, and a unit of work for the threads (the kernel
    # releases the GIL; every pair writes its own rows, so the thread count changes nothing)
    size = min(_COMPILED_BLOCK_POINTS, max(1, int(start[-1]) // (4 * threads)))
    bounds = [0]
    for j in range(1, n_pairs + 1):
        if start[j] - start[bounds[-1]] >= size or j == n_pairs:
            bounds.append(j)
    r = kernels.efns_outputs(n_pairs, len(prep["y1"]))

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
    return kernels.efns_fields(r)


def _fill_infos(infos: list[EFNSInfo], Fs: np.ndarray, r: dict, F: np.ndarray,
                idx_valid: np.ndarray, n1: np.ndarray, start: np.ndarray, has_g: np.ndarray,
                opts: EFNSOptions) -> None:
    """The valid pairs' results (``r``: :func:`_run_blocks`, F: :func:`_compiled_finish`) into
    their ``infos`` and rows of ``Fs`` (pair ``idx_valid[i]`` is the i-th valid candidate)."""
    masks = np.split(r["keep"], start[1:-1])
    n_used = r["n_used"]
    rms = np.sqrt(r["cost"] / np.maximum(n_used, 1))
    rms_init = np.sqrt(r["cost_init"] / np.maximum(n_used, 1))
    thr_px = (np.sqrt(r["thr2"]) * opts.f0).tolist()
    with_thr = _dropping(opts) and opts.max_drop_rounds >= 1
    cols = zip(np.flatnonzero(r["valid"]).tolist(), idx_valid.tolist())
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


def solve_compiled(x1s, x2s, F_inits, opts: EFNSOptions):
    """The compiled route (:func:`.kernels.efns_solve`): every pair fitted on its own in one
    compiled pass (no chunks, no padding), the Python around it vectorised over the pairs.
    Same answers as :func:`.efns_numpy.solve_numpy` to rounding; returns the same tuple."""
    K = len(x1s)
    X1 = [np.asarray(a, float).reshape(-1, 2) for a in x1s]
    X2 = [np.asarray(a, float).reshape(-1, 2) for a in x2s]
    G, usable, Fs = _given_F(F_inits, K)
    Fgiven = [G[k] if usable[k] else None for k in range(K)]
    subsets = _subsample(X1, X2, opts)
    n1 = np.array([len(a) for a in X1], np.int64)
    n2 = np.array([len(a) for a in X2], np.int64)
    ck = np.flatnonzero((n1 == n2) & (n1 >= MIN_POINTS))   # candidates; the rest degenerate
    start = np.zeros(len(ck) + 1, np.int64)
    np.cumsum(n1[ck], out=start[1:])
    x1 = np.concatenate([X1[k] for k in ck]) if len(ck) else np.zeros((0, 2))
    x2 = np.concatenate([X2[k] for k in ck]) if len(ck) else np.zeros((0, 2))
    has_g = usable[ck]
    given = has_g & (opts.init == "given")
    args = (x1, x2, start, G[ck], has_g, opts.f0, opts.center)
    prep = kernels.efns_prepare(*args, need_moments=not given.all())
    u0 = _compiled_starts(opts, prep, given & prep["valid"], args)
    r = _run_blocks(prep, u0, start, has_g, opts)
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
    _fill_infos(infos, Fs, r, F, idx_valid, n1, start, has_g, opts)
    return Fs, infos, Fgiven, subsets, idx_valid
