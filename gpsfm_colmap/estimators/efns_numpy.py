"""The batched numpy route of EFNS (:func:`solve_numpy`; ``GPSFM_NO_NUMBA=1`` or no numba; the
reference the compiled route, :mod:`.efns_compiled`, is tested against).  Notation and the
algorithm: :mod:`.efns`.

Pairs are sorted by size and grouped into chunks of bounded padded size (masked padding,
<= ~30 % waste).  Within a chunk, ξ* and the J_k are stacked once per outer round into Z
(K, 5N, 9); one batched product Z u gives (u, ξ*) and (u, V0u), one batched GEMM Zᵀ diag(s) Z
gives X = M − L, and one batched ``eigh`` of (K, 9, 9) does the eigen-solves.  Pairs that have
converged leave the working set.  The Python overhead of an iteration is shared by all pairs of
the chunk (pays for small pairs: ~3-4x for 120 points; neutral for ~2000).
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor, as_completed

import numpy as np

from ..log import logger, progress
from .efns_common import (
    MIN_POINTS,
    EFNSInfo,
    EFNSOptions,
    correction_step,
    homog,
    ls_init,
    moments,
    normalisers,
    optimal_correction_n,
    rank2,
    taubin_init,
    xi_vectors,
)
from .linalg import SingleThreadedBLAS, normalize_rows

__all__ = ["solve_numpy"]

#: Relaxation of the EFNS update along the constraint normal n = N[u†]: u ← N[u' + β (u, n) n].
#: Linearising u' (≈ the eigenvector of Y orthogonal to u†(u)) about the solution u* shows
#: that u' has −2 times u's offset from the manifold det F = 0 along n (u† is quadratic in u)
#: and nearly none along the tangent space.  The midpoint step damps both to 1/2 per
#: iteration (~35 iterations for 1e-10); β = 2/3 cancels the normal offset exactly and keeps
#: the full tangential step, so EFNS converges in ~5-8 iterations to the same fixed point.
_NORMAL_RELAX = 2.0 / 3.0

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
        h1 = homog(X1 - T1)
        h2 = homog(X2 - T2)
        t1 = homog(T1, 0.0)
        t2 = homog(T2, 0.0)
        xi = xi_vectors(h2, h1) + xi_vectors(t2, h1) + xi_vectors(h2, t1)
        u_prev = u[act]
        ua, it, ok = _efns_inner(u_prev, _stack_Z(xi, h1, h2), W, opts)
        inner[act] += it
        inner_ok[act] &= ok
        outer[act] += 1
        ua *= np.sign(np.sum(ua * u_prev, axis=1, keepdims=True) + 1e-300)
        u[act] = ua
        moved = np.linalg.norm(ua - u_prev, axis=1)
        # new corrections x̃ for the new u (eq. 9), x̂ = x − x̃ (eq. 10)
        n1, n2 = correction_step(ua, X1, X2, T1, T2)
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
            and n >= MIN_POINTS
            and np.all(np.isfinite(x1))
            and np.all(np.isfinite(x2))
        )
        if ok:
            H1, H2 = normalisers(x1, x2, opts)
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


def solve_numpy(x1s, x2s, F_inits, opts: EFNSOptions):
    """The batched numpy route (the reference; ``GPSFM_NO_NUMBA=1`` or no numba): padded
    chunks, a thread per chunk.  Returns ``(Fs (K, 3, 3), infos, Fgiven, subsets, idx_valid)``
    as used by :func:`.efns.efns_fundamental_batch`."""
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
    # tiny (9, 9) stacks: BLAS's own threads only spin (see SingleThreadedBLAS), one thread
    # or several
    with SingleThreadedBLAS():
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


def _drop_thresholds(dist2: np.ndarray, w: np.ndarray, opts: EFNSOptions) -> np.ndarray:
    """(K, 1) squared outlier thresholds (normalised units) from the first fit.

    dist2: (K, N) squared correction distances; w: (K, N) weights (0 = padding).
    """
    hi = np.inf if opts.outlier_threshold_px is None else opts.outlier_threshold_px / opts.f0
    if not opts.outlier_sigmas:
        return np.full((len(dist2), 1), hi**2)
    # every pair of a chunk has >= MIN_POINTS real points, so no row is all NaN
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
    M, NT = moments(x1, x2, w)
    all_given = opts.init == "given" and all(Fgiven[k] is not None for k in ks)
    if opts.init == "ls":
        u0 = ls_init(M)
    elif all_given:
        u0 = np.zeros((Kc, 9))
    else:
        u0 = taubin_init(M, NT)
    if opts.init == "given":
        for j, k in enumerate(ks):
            if Fgiven[k] is not None:
                H1, H2 = norm[k][2], norm[k][3]
                Fn = H2.T @ Fgiven[k] @ H1
                u0[j] = Fn.ravel() / np.linalg.norm(Fn)
    return np.where(np.all(np.isfinite(u0), axis=1, keepdims=True), u0, ls_init(M))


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
        t1, t2 = optimal_correction_n(res["u"], x1, x2, res["xt1"], res["xt2"])
        dist2 = np.sum(t1 * t1 + t2 * t2, axis=-1)
        if thr2 is None:   # the thresholds come from the first fit and stay fixed
            thr2 = _drop_thresholds(dist2, w, opts)
        bad = (dist2 > thr2) & (w > 0)
        # never drop below the minimum number of points
        enough = (w > 0).sum(1) - bad.sum(1) >= MIN_POINTS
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
    t1, t2 = optimal_correction_n(Fn.reshape(-1, 9), x1, x2, res["xt1"] * w[..., None],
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
        s1, s2 = optimal_correction_n(ui, x1, x2)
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
    Fn = rank2(u.reshape(-1, 3, 3))
    cost, cost_init = _chunk_costs(Fn, res, x1, x2, w, ks, norm, Fgiven, opts)
    for j, k in enumerate(ks):
        info = infos[k]
        _fill_info(info, j, len(norm[k][0]), w, thr2, outer, inner, res, cost, opts)
        Fs[k] = _pixel_F(info, Fn[j], norm[k][2], norm[k][3], Fgiven[k], finite[j],
                         cost_init[j], opts)
        if not info.converged:
            logger.debug("EFNS pair %d: %s", k, info.status)


