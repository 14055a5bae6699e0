#!/usr/bin/env python
"""Kanatani & Sugaya's experiment: EFNS against the KCR lower bound.

600×600 images, focal 1200 px; scene A two planar grids (the paper's Fig. 2), scene B a
spherical grid (Fig. 4), 120 points each; Gaussian noise σ px; N trials per σ.  For each
(scene, σ) the RMS over the trials of ‖P_U û‖ — the deviation of the unit 9-vector û (sign
aligned with ū) from the truth, projected on the 7-D tangent space of the rank-2 unit sphere at
ū — in the normalised coordinates x̄ = ((x − 300)/f0, (y − 300)/f0, 1), f0 = 600, for:

* ``efns``: :func:`gpsfm_colmap.estimators.efns.efns_fundamental_batch` (all trials batched);
* ``reference``: an independent optimiser of the same Gold-Standard cost — projective bundle
  adjustment over P2 = [M | e] (P1 = [I | 0]) and the homogeneous 3D points, Levenberg-Marquardt
  with the Schur complement, batched over trials, started from the 8-point estimate (not from
  EFNS).  It is checked against ``scipy.optimize.least_squares`` over the same parameters
  (:func:`gold_standard_refine`) on ``--scipy-check`` trials per row;
* ``eight_point``: least squares (centred, f0-scaled) + SVD rank correction;
* ``kcr``: sqrt(tr V_KCR), V_KCR = σ̄² (Σ_α P_U ξ̄_α ξ̄_αᵀ P_U / (ū, V0[ξ̄_α] ū))⁻₇ from the true F
  and points, σ̄ = σ/f0.

Usage: python scripts/benchmarks/efns_kcr.py [--trials N] [--csv OUT] [--plot OUT.png]
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from gpsfm_colmap.estimators.efns import EFNSOptions, efns_fundamental, efns_fundamental_batch
from gpsfm_colmap.estimators.reference import eight_point, gold_standard_refine
from gpsfm_colmap.log import logger

F0 = 600.0
FOCAL = 1200.0
SIZE = 600.0
SIGMAS = (0.1, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)
#: Normalisation of the error measure: pixel = H x̄ (origin at the image centre, scale f0).
H_NORM = np.array([[F0, 0, SIZE / 2], [0, F0, SIZE / 2], [0, 0, 1.0]])


# ---------------------------------------------------------------------------------------------
# scenes


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def make_scene(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True image points x1, x2 (120, 2) pixels and F (3, 3) (x2ᵀ F x1 = 0, unit norm).

    Camera 1 at the origin looking along +z; camera 2 orbits the scene centre (0, 0, D) by 20°
    about the vertical axis and is raised a little (the paper's setting, as far as its figures
    show it: the scene fills most of the 600×600 frame).
    """
    D = 5.0
    if name == "planes":  # two 6×10 planar grids meeting in a vertical ridge (Fig. 2)
        gx = np.r_[-np.linspace(1.0, 0.1, 6), np.linspace(0.1, 1.0, 6)]
        gy = np.linspace(-0.9, 0.9, 10)
        Xg, Yg = np.meshgrid(gx, gy)
        X = np.c_[Xg.ravel(), Yg.ravel(), D + 0.9 * np.abs(Xg.ravel())]
    elif name == "sphere":  # a 12×10 latitude-longitude grid on a sphere (Fig. 4)
        phi = np.deg2rad(np.linspace(-60, 60, 12))
        psi = np.deg2rad(np.linspace(-45, 45, 10))
        P, S = np.meshgrid(phi, psi)
        r = 1.1
        X = np.c_[
            r * np.sin(P.ravel()) * np.cos(S.ravel()),
            r * np.sin(S.ravel()),
            D + 0.5 - r * np.cos(P.ravel()) * np.cos(S.ravel()),
        ]
    else:
        raise ValueError(name)
    theta = np.deg2rad(20.0)
    c = np.array([0, 0, D])
    C2 = c + _rot_y(theta) @ (-c) + np.array([0, 0.2, 0])
    R = _rot_y(theta).T  # world -> camera 2
    t = -R @ C2
    K = np.array([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1.0]])
    p1 = X @ K.T
    p2 = (X @ R.T + t) @ K.T
    x1 = p1[:, :2] / p1[:, 2:]
    x2 = p2[:, :2] / p2[:, 2:]
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ _skew(t) @ R @ Kinv
    return x1, x2, F / np.linalg.norm(F)


# ---------------------------------------------------------------------------------------------
# error measure and KCR bound (normalised coordinates)


def to_u(F: np.ndarray) -> np.ndarray:
    """Pixel F (..., 3, 3) -> unit u = vec(Hᵀ F H) (..., 9)."""
    Fn = H_NORM.T @ F @ H_NORM
    u = Fn.reshape(Fn.shape[:-2] + (9,))
    return u / np.linalg.norm(u, axis=-1, keepdims=True)


def cofactor(u: np.ndarray) -> np.ndarray:
    F = u.reshape(3, 3)
    return np.stack([np.cross(F[1], F[2]), np.cross(F[2], F[0]), np.cross(F[0], F[1])]).ravel()


def tangent_projector(u_bar: np.ndarray) -> np.ndarray:
    """P_U = I − ūūᵀ − ū†ū†ᵀ (ū† ⊥ ū since det F̄ = 0): (9, 9)."""
    ud = cofactor(u_bar)
    ud /= np.linalg.norm(ud)
    return np.eye(9) - np.outer(u_bar, u_bar) - np.outer(ud, ud)


def rms_error(u_hat: np.ndarray, u_bar: np.ndarray, P_U: np.ndarray) -> tuple[float, np.ndarray]:
    """RMS of ‖P_U û‖ over trials (û sign-aligned with ū). u_hat (T, 9)."""
    u_hat = u_hat * np.sign(u_hat @ u_bar)[:, None]
    e = np.linalg.norm(u_hat @ P_U, axis=1)
    return float(np.sqrt(np.mean(e**2))), e


def _kcr_moments(x1: np.ndarray, x2: np.ndarray, F: np.ndarray):
    """The first-order quantities at the truth: a1, a2 (N, 3), d = (ū, V0[ξ̄]ū) (N,),
    P_U ξ̄ (N, 9) and the rank-7 pseudo-inverse of M̄ = Σ P_U ξ̄ ξ̄ᵀ P_U / d (9, 9)."""
    u = to_u(F)
    P_U = tangent_projector(u)
    y1 = np.c_[(x1 - SIZE / 2) / F0, np.ones(len(x1))]
    y2 = np.c_[(x2 - SIZE / 2) / F0, np.ones(len(x2))]
    xi = (y2[:, :, None] * y1[:, None, :]).reshape(-1, 9)
    Fn = u.reshape(3, 3)
    a1 = y1 @ Fn.T
    a2 = y2 @ Fn
    d = np.sum(a1[:, :2] ** 2, 1) + np.sum(a2[:, :2] ** 2, 1)
    pxi = xi @ P_U
    Mbar = (pxi / d[:, None]).T @ pxi
    lam, V = np.linalg.eigh(Mbar)
    Mpinv = (V[:, -7:] / lam[-7:]) @ V[:, -7:].T  # rank-7 pseudo-inverse
    return a1, a2, d, pxi, Mpinv


def kcr_bound(x1: np.ndarray, x2: np.ndarray, F: np.ndarray, sigma_px: float) -> float:
    """sqrt(tr V_KCR) for true points x1, x2 (N, 2) px and the true F."""
    *_, Mpinv = _kcr_moments(x1, x2, F)
    Vkcr = (sigma_px / F0) ** 2 * Mpinv
    return float(np.sqrt(np.trace(Vkcr)))


def first_order_errors(
    x1: np.ndarray, x2: np.ndarray, F: np.ndarray, n1: np.ndarray, n2: np.ndarray
) -> np.ndarray:
    """‖δu‖ of the first-order (linearised) ML error for noise n1, n2 (T, N, 2) px: (T,).

    δu = −M̄⁻₇ Σ_α P_U ξ̄_α (ū, Δξ_α)/(ū, V0[ξ̄_α]ū); E‖δu‖² = tr V_KCR exactly, which makes
    ‖δu‖² a control variate for the Monte Carlo mean of ‖P_U û‖² (see ``efns_cv``).
    """
    a1, a2, d, pxi, Mpinv = _kcr_moments(x1, x2, F)
    c = (np.einsum("tnk,nk->tn", n2 / F0, a1[:, :2]) + np.einsum("tnk,nk->tn", n1 / F0, a2[:, :2]))
    du = -((c / d) @ pxi) @ Mpinv
    return np.linalg.norm(du, axis=1)


# ---------------------------------------------------------------------------------------------
# the independent reference: projective bundle adjustment, batched LM with Schur complement


def _householder_basis(X: np.ndarray) -> np.ndarray:
    """Orthonormal bases of X⊥ for unit X (..., 4) -> (..., 4, 3) (Householder reflection)."""
    s = np.where(X[..., 0] >= 0, 1.0, -1.0)
    v = X.copy()
    v[..., 0] += s
    Hh = np.eye(4) - 2 * v[..., :, None] * v[..., None, :] / np.sum(v * v, -1)[..., None, None]
    return Hh[..., :, 1:]


def _project_jac(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """π(a) = a[:2]/a[2] and dπ/da for a (..., 3) -> (..., 2), (..., 2, 3)."""
    z = a[..., 2]
    p = a[..., :2] / z[..., None]
    D = np.zeros(a.shape[:-1] + (2, 3))
    D[..., 0, 0] = D[..., 1, 1] = 1 / z
    D[..., :, 2] = -p / z[..., None]
    return p, D


def _ba_residuals(P2: np.ndarray, X: np.ndarray, y1: np.ndarray, y2: np.ndarray) -> np.ndarray:
    a1 = X[..., :3]
    a2 = np.einsum("bij,bnj->bni", P2, X)
    return np.concatenate([a1[..., :2] / a1[..., 2:] - y1, a2[..., :2] / a2[..., 2:] - y2], -1)


def reference_bundle_adjustment(
    F_start: np.ndarray, y1: np.ndarray, y2: np.ndarray, max_iter: int = 100
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gold-Standard F by LM over (P2, X), batched over B independent problems.

    F_start (B, 3, 3) and y1, y2 (B, N, 2) in the same (normalised) coordinates.  Returns
    F (B, 3, 3) unit norm, cost (B,) (sum of squared residuals, same units), iterations (B,).
    """
    B, N, _ = y1.shape
    # canonical cameras and DLT triangulation
    U, _, _ = np.linalg.svd(F_start)
    e2 = U[:, :, 2]
    ex = np.zeros((B, 3, 3))
    ex[:, 0, 1], ex[:, 0, 2], ex[:, 1, 2] = -e2[:, 2], e2[:, 1], -e2[:, 0]
    ex = ex - ex.transpose(0, 2, 1)
    P2 = np.concatenate([ex @ F_start, e2[:, :, None]], axis=2)
    P1 = np.eye(3, 4)
    A = np.stack(
        [
            y1[..., 0:1] * P1[2] - P1[0] + 0 * y1[..., :1],
            y1[..., 1:2] * P1[2] - P1[1] + 0 * y1[..., :1],
            y2[..., 0:1] * P2[:, None, 2] - P2[:, None, 0],
            y2[..., 1:2] * P2[:, None, 2] - P2[:, None, 1],
        ],
        axis=2,
    )  # (B, N, 4, 4)
    X = np.linalg.svd(A)[2][..., -1, :]
    P2 /= np.linalg.norm(P2, axis=(1, 2), keepdims=True)
    r = _ba_residuals(P2, X, y1, y2)
    cost = np.sum(r**2, axis=(1, 2))
    lam = np.full(B, 1e-3)
    active = np.ones(B, bool)
    iters = np.zeros(B, int)
    for _ in range(max_iter):
        if not active.any():
            break
        a = np.flatnonzero(active)
        Pa, Xa, ya1, ya2, ra = P2[a], X[a], y1[a], y2[a], r[a]
        Bx = _householder_basis(Xa)  # (b, N, 4, 3)
        _, D1 = _project_jac(Xa[..., :3])
        a2 = np.einsum("bij,bnj->bni", Pa, Xa)
        _, D2 = _project_jac(a2)
        JX = np.concatenate([D1 @ np.eye(3, 4), D2 @ Pa[:, None]], axis=2) @ Bx  # (b, N, 4, 3)
        JP = (D2[..., :, :, None] * Xa[..., None, None, :]).reshape(len(a), N, 2, 12)
        r2 = ra[..., 2:]
        Uh = np.einsum("bnki,bnkj->bij", JP, JP)
        gP = np.einsum("bnki,bnk->bi", JP, r2)
        V = np.einsum("bnki,bnkj->bnij", JX, JX)
        gX = np.einsum("bnki,bnk->bni", JX, ra)
        W = np.einsum("bnki,bnkj->bnij", JP, JX[..., 2:, :])  # (b, N, 12, 3)
        dU = np.einsum("bii->bi", Uh)
        Ud = Uh + lam[a, None, None] * (
            dU[:, :, None] * np.eye(12) + 1e-12 * dU.sum(1)[:, None, None] * np.eye(12)
        )
        Vd = V + lam[a, None, None, None] * (np.einsum("bnii->bni", V)[..., None] * np.eye(3))
        Vinv = np.linalg.inv(Vd)
        WV = W @ Vinv  # (b, N, 12, 3)
        S = Ud - np.einsum("bnij,bnkj->bik", WV, W)
        rhs = -gP + np.einsum("bnij,bnj->bi", WV, gX)
        dP = np.linalg.solve(S, rhs[..., None])[..., 0]
        dX = np.einsum("bnij,bnj->bni", Vinv, -gX - np.einsum("bnji,bj->bni", W, dP))
        Pn = Pa + dP.reshape(-1, 3, 4)
        Pn /= np.linalg.norm(Pn, axis=(1, 2), keepdims=True)
        Xn = Xa + np.einsum("bnij,bnj->bni", Bx, dX)
        Xn /= np.linalg.norm(Xn, axis=-1, keepdims=True)
        rn = _ba_residuals(Pn, Xn, ya1, ya2)
        cn = np.sum(rn**2, axis=(1, 2))
        ok = np.isfinite(cn) & (cn <= cost[a])
        gain = (cost[a] - cn) / np.maximum(cost[a], 1e-300)
        iters[a] += 1
        acc = a[ok]
        P2[acc], X[acc], r[acc], cost[acc] = Pn[ok], Xn[ok], rn[ok], cn[ok]
        lam[acc] = np.maximum(lam[acc] / 3, 1e-12)
        lam[a[~ok]] *= 6
        stop = (ok & (gain < 1e-14)) | (lam[a] > 1e8)
        active[a[stop]] = False
    M, e = P2[:, :, :3], P2[:, :, 3]
    ex = np.zeros((B, 3, 3))
    ex[:, 0, 1], ex[:, 0, 2], ex[:, 1, 2] = -e[:, 2], e[:, 1], -e[:, 0]
    ex = ex - ex.transpose(0, 2, 1)
    F = ex @ M
    return F / np.linalg.norm(F, axis=(1, 2), keepdims=True), cost, iters


# ---------------------------------------------------------------------------------------------


def run_row(scene: str, sigma: float, noise: tuple[np.ndarray, np.ndarray], scipy_check: int,
            single_timing: int) -> dict:
    """One (scene, σ) row. noise: two (T, N, 2) standard-normal arrays (shared by all σ)."""
    x1, x2, F_true = make_scene(scene)
    trials = len(noise[0])
    u_bar = to_u(F_true)
    P_U = tangent_projector(u_bar)
    n1, n2 = sigma * noise[0], sigma * noise[1]
    y1 = x1[None] + n1
    y2 = x2[None] + n2

    t0 = time.perf_counter()
    F_efns, infos = efns_fundamental_batch(list(y1), list(y2), options=EFNSOptions(f0=F0))
    t_efns = time.perf_counter() - t0
    n_bad = sum(not i.converged for i in infos)
    cost_efns = np.array([i.cost_px2 for i in infos])

    F8 = np.stack([eight_point(a, b, f0=F0) for a, b in zip(y1, y2)])

    # reference in the normalised coordinates (pixel = H x̄)
    Hi = np.linalg.inv(H_NORM)
    z1 = (y1 - SIZE / 2) / F0
    z2 = (y2 - SIZE / 2) / F0
    t0 = time.perf_counter()
    Fr_n, cost_ref, _ = reference_bundle_adjustment(H_NORM.T @ F8 @ H_NORM, z1, z2)
    t_ref = time.perf_counter() - t0
    F_ref = Hi.T @ Fr_n @ Hi
    cost_ref = cost_ref * F0**2

    e_efns, ee = rms_error(to_u(F_efns), u_bar, P_U)
    e_ref, er = rms_error(to_u(F_ref), u_bar, P_U)
    e_8, _ = rms_error(to_u(F8), u_bar, P_U)
    kcr = kcr_bound(x1, x2, F_true, sigma)
    # Monte Carlo uncertainty of the plain RMS, and the control-variate estimate
    e_lin2 = first_order_errors(x1, x2, F_true, n1, n2) ** 2
    se = float(np.std(ee**2) / np.sqrt(trials) / (2 * e_efns))
    diff = ee**2 - e_lin2
    e_cv = float(np.sqrt(kcr**2 + np.mean(diff)))
    se_cv = float(np.std(diff) / np.sqrt(trials) / (2 * e_cv))

    # the reference vs EFNS cost per trial: (c_efns - c_ref) / c_ref (> 0: reference better)
    gain_ref = (cost_efns - cost_ref) / cost_ref
    # scipy.optimize.least_squares (P2 + 3D points) started from the EFNS F: its gain
    gains = []
    for k in range(min(scipy_check, trials)):
        _, c_sp = gold_standard_refine(F_efns[k], y1[k], y2[k])
        gains.append((cost_efns[k] - c_sp) / c_sp)
    single = []
    for k in range(min(single_timing, trials)):
        t0 = time.perf_counter()
        efns_fundamental(y1[k], y2[k], f0=F0)
        single.append(time.perf_counter() - t0)
    return {
        "scene": scene,
        "sigma": sigma,
        "efns": e_efns,
        "reference": e_ref,
        "eight_point": e_8,
        "kcr": kcr,
        "efns_ms": 1e3 * t_efns / trials,
        "reference_ms": 1e3 * t_ref / trials,
        "trials": trials,
        "efns_over_kcr": e_efns / kcr,
        "efns_se": se,
        "efns_cv": e_cv,
        "efns_cv_se": se_cv,
        "efns_cv_over_kcr": e_cv / kcr,
        "linear_rms_over_kcr": float(np.sqrt(np.mean(e_lin2))) / kcr,
        "efns_vs_reference": (e_efns - e_ref) / e_ref,
        "eight_point_over_kcr": e_8 / kcr,
        "efns_single_ms": 1e3 * float(np.median(single)) if single else float("nan"),
        "efns_not_converged": n_bad,
        "ref_max_gain_over_efns": float(np.max(gain_ref)),
        "trials_ref_differs": int(np.sum(np.abs(ee - er) > 1e-6)),
        "scipy_check_trials": len(gains),
        "scipy_max_gain_from_efns": float(np.max(gains)) if gains else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10000, help="trials per sigma (paper: 10000)")
    ap.add_argument("--csv", type=Path, help="write the table to this CSV file")
    ap.add_argument("--plot", type=Path, help="write the paper's plot to this PNG")
    ap.add_argument("--sigmas", type=float, nargs="+", default=list(SIGMAS))
    ap.add_argument("--scenes", nargs="+", default=["planes", "sphere"],
                    choices=["planes", "sphere"])
    ap.add_argument("--scipy-check", type=int, default=3,
                    help="trials per row refined by scipy least_squares from the EFNS F")
    ap.add_argument("--single-timing", type=int, default=50,
                    help="trials per row timed one pair at a time (efns_single_ms)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.trials < 1:
        print("error: --trials must be >= 1", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    # common random numbers: the same standard-normal draws for every scene and σ (smooth curves)
    noise = (rng.standard_normal((args.trials, 120, 2)), rng.standard_normal((args.trials, 120, 2)))
    rows = []
    cols = ["scene", "sigma", "efns", "reference", "eight_point", "kcr", "efns_ms", "reference_ms"]
    t_all = time.perf_counter()
    print(f"{'scene':7s} {'sigma':>5s} {'efns':>9s} {'ref':>9s} {'8pt':>9s} {'kcr':>9s} "
          f"{'efns/kcr':>8s} {'±se':>6s} {'cv/kcr':>7s} {'±se':>6s} {'e-r/r':>9s} "
          f"{'8pt/kcr':>7s} {'ms/pair':>7s} {'1pair ms':>8s} "
          f"{'ref ms':>6s} {'scipy gain':>10s}")
    for scene in args.scenes:
        for sigma in args.sigmas:
            row = run_row(scene, sigma, noise, args.scipy_check, args.single_timing)
            rows.append(row)
            print(f"{scene:7s} {sigma:5.2f} {row['efns']:9.3e} {row['reference']:9.3e} "
                  f"{row['eight_point']:9.3e} {row['kcr']:9.3e} {row['efns_over_kcr']:8.4f} "
                  f"{row['efns_se'] / row['kcr']:6.4f} {row['efns_cv_over_kcr']:7.4f} "
                  f"{row['efns_cv_se'] / row['kcr']:6.4f} "
                  f"{row['efns_vs_reference']:9.2e} {row['eight_point_over_kcr']:7.3f} "
                  f"{row['efns_ms']:7.3f} {row['efns_single_ms']:8.3f} {row['reference_ms']:6.2f} "
                  f"{row['scipy_max_gain_from_efns']:10.2e}", flush=True)
    print(f"total {time.perf_counter() - t_all:.1f} s")
    if args.csv:
        extra = [k for k in rows[0] if k not in cols]
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols + extra)
            w.writeheader()
            for row in rows:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    if args.plot:
        plot(rows, args.scenes, args.plot)
    return 0


def plot(rows: list[dict], scenes: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(scenes), figsize=(5.5 * len(scenes), 4.2), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        rs = [r for r in rows if r["scene"] == scene]
        s = [r["sigma"] for r in rs]
        for key, style, label in [
            ("eight_point", "s-", "8-point (LS + SVD)"),
            ("reference", "o-", "reference (projective BA)"),
            ("efns", "x--", "EFNS"),
            ("kcr", "k:", "KCR lower bound"),
        ]:
            ax.plot(s, [r[key] for r in rs], style, label=label, mfc="none")
        ax.set_xlabel("σ (px)")
        ax.set_ylabel("RMS ‖P_U û‖")
        ax.set_title(f"scene {'A: two planar grids' if scene == 'planes' else 'B: spherical grid'}")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    logger.info("wrote %s", path)


if __name__ == "__main__":
    sys.exit(main())
