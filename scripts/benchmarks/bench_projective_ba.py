#!/usr/bin/env python
"""Time the projective bundle adjustment against ``scipy.optimize.least_squares``.

Same problem, same robust cost (½ Σ ρ(‖r‖²), Huber on each observation's 2-D residual norm),
same parametrisation (cameras: vec(P) + δ, 12 unknowns each; points: the tangent chart of S³ at
the starting point, 3 unknowns each), same function tolerance.  scipy gets the cost through the
exact residual transform r̃ = √(ρ(s)/s) r (so ½‖r̃‖² = ½ρ(s)) and either our analytic sparse
Jacobian (``--scipy-jac analytic``, the default, fairest to scipy) or finite differences with
``jac_sparsity`` given (``--scipy-jac 2-point``).  Method 'trf', x_scale='jac'.  Run it with
OPENBLAS_NUM_THREADS=1 for a fair comparison on a shared machine (our BA limits OpenBLAS to one
thread itself; scipy's calls would otherwise fight over the cores).

Problems: a synthetic one of Park Gate's size (34 views, 9099 points, ~66k observations, noise,
1 % gross outliers, noisy start) and, when ``../shared`` is there, one of the paper's .mat files
(tracks normalised per image, a rough start from an 8-point pair and linear resection; Huber
0.1 px as in the paper's Ceres code).  Prints seconds of each, the ratio, and final costs.

Usage:  python scripts/benchmarks/bench_projective_ba.py [--dataset House]
            [--scipy-jac analytic|2-point] [--no-scipy] [--views 34 --points 9099]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy.io
import scipy.optimize
import scipy.sparse

from gpsfm_colmap.estimators import projective_ba as pba
from gpsfm_colmap.estimators.linalg import normalize_rows
from gpsfm_colmap.estimators.projective_ba import ProjectiveBAOptions, projective_bundle_adjustment
from gpsfm_colmap.estimators.reference import incremental_projective_start
from gpsfm_colmap.evaluation.synthetic import normal_height, random_unit_intrinsics, ring_scene
from _common import SHARED_DATA

# ----------------------------------------------------------------------------------------------
# Problems
# ----------------------------------------------------------------------------------------------


def synthetic_problem(n=34, m=9099, vis=0.21, sigma=1e-3, outliers=0.01, start=0.01, seed=0):
    """Cameras on an arc around unit-scale points, random projective frame, noisy start."""
    rng = np.random.default_rng(seed)
    P, X, view, track, xy = ring_scene(n, m, rng, span=0.8 * np.pi, K=random_unit_intrinsics(),
                                       height=normal_height, visibility=vis, min_views=3)
    xy = xy + sigma * rng.normal(size=(len(view), 2))
    out = rng.random(len(xy)) < outliers
    xy[out] += rng.uniform(-0.5, 0.5, size=(out.sum(), 2))
    H = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    P, X = P @ H, np.linalg.solve(H, X.T).T
    P /= np.linalg.norm(P.reshape(n, -1), axis=1)[:, None, None]
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    P0 = P + start * rng.normal(size=P.shape) / np.sqrt(12)
    X0 = X + start * rng.normal(size=X.shape) / 2
    return dict(name=f"synthetic {n}x{m}", P0=P0, X0=X0, view=view, track=track, xy=xy,
                delta=5 * sigma, scale=np.ones(n))


def olsson_problem(name: str):
    """An Olsson .mat: tracks normalised per image, rough incremental projective start."""
    M = scipy.io.loadmat(SHARED_DATA / "olsson" / f"{name}.mat")["M"]
    n = M.shape[0] // 2
    seen = (M[0::2] != 0) | (M[1::2] != 0)
    view, track = np.nonzero(seen)
    xy = np.stack([M[0::2][seen], M[1::2][seen]], axis=1).astype(float)
    cnt = np.bincount(view, minlength=n)
    xy -= (np.stack([np.bincount(view, w, n) for w in xy.T], 1) / cnt[:, None])[view]
    sd = np.sqrt(np.bincount(view, np.sum(xy**2, 1), n) / cnt / 2)
    xy /= sd[view, None]
    P, X = incremental_projective_start(n, view, track, xy, M.shape[1])
    return dict(name=name, P0=P, X0=X, view=view, track=track, xy=xy, delta=0.1 / sd, scale=sd)


# ----------------------------------------------------------------------------------------------
# scipy.optimize.least_squares on the same cost and parametrisation
# ----------------------------------------------------------------------------------------------


def scipy_bundle_adjustment(P0, X0, view, track, xy, delta, ftol, jac="analytic", max_nfev=None):
    """least_squares(method='trf', x_scale='jac'): cameras vec(P0) + δ, points in tangent charts.

    (The camera-scale directions are null directions of the Jacobian, as in our LM; trf's
    lsmr solves take the minimum-norm step there.)"""
    n = len(P0)
    P0 = normalize_rows(P0.reshape(n, 12)).reshape(n, 3, 4)
    finite = np.all(np.isfinite(X0), axis=1)
    keep = finite[track]
    view, track, xy = view[keep], track[keep], xy[keep]
    tracks, tl = np.unique(track, return_inverse=True)
    X0 = normalize_rows(X0[tracks])
    m, k = len(tracks), len(view)
    d = pba.observation_delta(delta, view)
    C = pba.tangent_bases(X0)  # (m, 4, 3)

    def unpack(theta):
        p = P0.reshape(n, 12) + theta[: 12 * n].reshape(n, 12)
        x = X0 + np.einsum("mai,mi->ma", C, theta[12 * n:].reshape(m, 3))
        return p, x

    def raw(theta):
        p, x = unpack(theta)
        P, X = p.reshape(n, 3, 4), x
        uvw = np.einsum("kij,kj->ki", P[view], X[tl])
        return uvw, P, X, p, x

    def transform(r):
        s = np.einsum("ki,ki->k", r, r)
        rho, _ = pba.robust_loss(s, d, "huber")
        phi = np.sqrt(np.where(s > 0, rho / np.maximum(s, 1e-300), 1.0))
        return s, phi

    def fun(theta):
        uvw, *_ = raw(theta)
        r = uvw[:, :2] / uvw[:, 2:] - xy
        _, phi = transform(r)
        return (phi[:, None] * r).ravel()

    rows = np.repeat(np.arange(2 * k), 15)
    cam_cols = 12 * view[:, None] + np.arange(12)
    pt_cols = 12 * n + 3 * tl[:, None] + np.arange(3)
    cols = np.tile(np.concatenate([cam_cols, pt_cols], axis=1)[:, None, :], (1, 2, 1)).ravel()
    shape = (2 * k, 12 * n + 3 * m)
    sparsity = scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=shape)

    def jac_fun(theta):
        uvw, P, X, p, x = raw(theta)
        w = uvw[:, 2]
        xh, yh = uvw[:, 0] / w, uvw[:, 1] / w
        r = np.stack([xh, yh], 1) - xy
        s, phi = transform(r)
        Xg = X[tl]
        JP = np.zeros((k, 2, 12))
        JP[:, 0, 0:4] = Xg / w[:, None]
        JP[:, 0, 8:12] = -xh[:, None] * Xg / w[:, None]
        JP[:, 1, 4:8] = Xg / w[:, None]
        JP[:, 1, 8:12] = -yh[:, None] * Xg / w[:, None]
        Pg = P[view]
        JX = (Pg[:, :2, :] - np.stack([xh, yh], 1)[:, :, None] * Pg[:, 2:3, :]) / w[:, None, None]
        Jp = np.matmul(JX, C[tl])
        J = np.concatenate([JP, Jp], axis=2)  # (k, 2, 15)
        # d r̃/dθ = φ J + 2 φ'(s) r (rᵀ J)
        root = np.sqrt(s)
        outl = s > d * d
        dphi = np.zeros(k)
        dd = np.broadcast_to(d, (k,))
        dphi[outl] = (-dd[outl] * root[outl] ** -3 + dd[outl] ** 2 / s[outl] ** 2) / (2 * phi[outl])
        rJ = np.einsum("kr,krc->kc", r, J)
        Jt = phi[:, None, None] * J + 2 * dphi[:, None, None] * r[:, :, None] * rJ[:, None, :]
        return scipy.sparse.csr_matrix((Jt.ravel(), (rows, cols)), shape=shape)

    kw = dict(method="trf", x_scale="jac", ftol=ftol, xtol=1e-8, gtol=1e-10, max_nfev=max_nfev)
    if jac == "analytic":
        kw["jac"] = jac_fun
    else:
        kw["jac"], kw["jac_sparsity"] = "2-point", sparsity
    t0 = time.perf_counter()
    res = scipy.optimize.least_squares(fun, np.zeros(shape[1]), **kw)
    seconds = time.perf_counter() - t0
    return res, seconds


# ----------------------------------------------------------------------------------------------


def run(problem: dict, scipy_jac: str, with_scipy: bool) -> None:
    P0, X0, view, track, xy = (problem[k] for k in ("P0", "X0", "view", "track", "xy"))
    print(f"== {problem['name']}: {len(P0)} views, {len(X0)} points, {len(view)} observations")
    opts = ProjectiveBAOptions(huber_delta=problem["delta"], retriangulate=False)
    t0 = time.perf_counter()
    P1, X1, info = projective_bundle_adjustment(P0, X0, view, track, xy, opts)
    ours = time.perf_counter() - t0
    r_px = np.linalg.norm(info.residuals, axis=1) * problem["scale"][view]
    print(f"ours : {ours:8.3f} s  cost {info.initial_cost:.6g} -> {info.final_cost:.6g}  "
          f"{info.iterations} iterations ({info.accepted_iterations} accepted, {info.termination})"
          f"  mean reprojection {np.nanmean(r_px):.4f} (px where known)")
    opts_full = ProjectiveBAOptions(huber_delta=problem["delta"])
    t0 = time.perf_counter()
    _, _, info_full = projective_bundle_adjustment(P0, X0, view, track, xy, opts_full)
    full = time.perf_counter() - t0
    r_px = np.linalg.norm(info_full.residuals, axis=1) * problem["scale"][view]
    print(f"ours + re-triangulation + refine: {full:.3f} s  cost {info_full.final_cost:.6g}  "
          f"{info_full.iterations} iterations  mean reprojection {np.nanmean(r_px):.4f}")
    if not with_scipy:
        return
    res, sec = scipy_bundle_adjustment(P0, X0, view, track, xy, problem["delta"],
                                       opts.function_tolerance, scipy_jac)
    print(f"scipy: {sec:8.3f} s  cost {res.cost:.6g}  "
          f"nfev {res.nfev} njev {res.njev} status {res.status}  (jac {scipy_jac})")
    print(f"ratio scipy / ours: {sec / ours:.1f}x   "
          f"final cost ours / scipy: {info.final_cost / res.cost:.6f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="House",
                    help="Olsson .mat stem in ../shared/data/olsson ('' to skip)")
    ap.add_argument("--scipy-jac", choices=["analytic", "2-point"], default="analytic")
    ap.add_argument("--no-scipy", action="store_true")
    ap.add_argument("--views", type=int, default=34)
    ap.add_argument("--points", type=int, default=9099)
    args = ap.parse_args(argv)
    # warm up BLAS / LAPACK (their first call costs ~1 s, once per process)
    small = synthetic_problem(n=5, m=50)
    projective_bundle_adjustment(small["P0"], small["X0"], small["view"], small["track"],
                                 small["xy"])
    run(synthetic_problem(n=args.views, m=args.points), args.scipy_jac, not args.no_scipy)
    if args.dataset:
        if (SHARED_DATA / "olsson" / f"{args.dataset}.mat").exists():
            run(olsson_problem(args.dataset), args.scipy_jac, not args.no_scipy)
        else:
            print(f"(skipping {args.dataset}: {SHARED_DATA / 'olsson'} not found)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
