"""Reference implementations: baselines and checks that the pipeline does not use.

Tests and scripts compare the pipeline against these; nothing in ``gpsfm_colmap`` outside this
module calls them.

* Linear fundamental matrices (:func:`eight_point`, :func:`taubin_fundamental`): the classical
  estimates EFNS improves on (tests/test_efns.py, scripts/benchmarks/efns_kcr.py).
* The Gold-Standard estimate of F by ``scipy.optimize.least_squares``
  (:func:`gold_standard_refine`, with :func:`cameras_from_fundamental`): an independent check of
  EFNS's maximum-likelihood fixed point (tests/test_efns.py, scripts/benchmarks/efns_kcr.py).
* :func:`theorem1`: Theorem 1 of GPSfM on a dense n-view matrix (tests/test_nview.py).
* :func:`triangulate_from_database`: COLMAP's triangulator on a posed reconstruction
  (tests/test_metric_ba.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pycolmap

from .efns_common import EFNSOptions, ls_init, moments, normalisers, rank2, taubin_init
from .metric_ba import MetricBAOptions, open_triangulator

__all__ = [
    "eight_point",
    "taubin_fundamental",
    "cameras_from_fundamental",
    "gold_standard_refine",
    "Theorem1Report",
    "theorem1",
    "triangulate_from_database",
]


# ---------------------------------------------------------------------------------------------
# linear fundamental matrices (pixels)


def _linear_fundamental(x1: np.ndarray, x2: np.ndarray, f0: float, taubin: bool) -> np.ndarray:
    """Least squares or Taubin on centred, f0-scaled points + SVD rank correction (pixels)."""
    opts = EFNSOptions(f0=f0)
    x1 = np.asarray(x1, float)
    x2 = np.asarray(x2, float)
    H1, H2 = normalisers(x1, x2, opts)
    y1 = ((x1 - H1[:2, 2]) / f0)[None]
    y2 = ((x2 - H2[:2, 2]) / f0)[None]
    M, NT = moments(y1, y2, np.ones(y1.shape[:2]))
    u = taubin_init(M, NT) if taubin else ls_init(M)
    Fn = rank2(u.reshape(1, 3, 3))[0]
    F = np.linalg.inv(H2).T @ Fn @ np.linalg.inv(H1)
    return F / np.linalg.norm(F)


def eight_point(x1: np.ndarray, x2: np.ndarray, f0: float = 600.0) -> np.ndarray:
    """Least squares (normalised 8-point, centred + f0 scaled) + SVD rank correction.

    x1, x2 (N, 2) pixels -> F (3, 3), x2ᵀ F x1 = 0, rank 2, unit norm.
    """
    return _linear_fundamental(x1, x2, f0, taubin=False)


def taubin_fundamental(x1: np.ndarray, x2: np.ndarray, f0: float = 600.0) -> np.ndarray:
    """Taubin's method + SVD rank correction (pixels, as :func:`eight_point`)."""
    return _linear_fundamental(x1, x2, f0, taubin=True)


# ---------------------------------------------------------------------------------------------
# independent reference: Gold-Standard bundle adjustment with scipy (slow)


def _triangulate_dlt(P1: np.ndarray, P2: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation, unit homogeneous points: (N, 2)² -> (N, 4)."""
    A = np.stack(
        [
            x1[:, 0:1] * P1[2] - P1[0],
            x1[:, 1:2] * P1[2] - P1[1],
            x2[:, 0:1] * P2[2] - P2[0],
            x2[:, 1:2] * P2[2] - P2[1],
        ],
        axis=1,
    )  # (N, 4, 4)
    _, _, Vt = np.linalg.svd(A)
    return Vt[:, -1, :]


def cameras_from_fundamental(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canonical projective cameras P1 = [I | 0], P2 = [[e']ₓ F | e'] of F (x2ᵀ F x1 = 0)."""
    U, _, _ = np.linalg.svd(F)
    e2 = U[:, 2]  # Fᵀ e' = 0
    ex = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    return np.eye(3, 4), np.c_[ex @ F, e2]


def gold_standard_refine(
    F: np.ndarray, x1: np.ndarray, x2: np.ndarray, max_nfev: int = 200
) -> tuple[np.ndarray, float]:
    """Reference Gold-Standard estimate (Hartley & Zisserman alg. 11.3), independent of EFNS:
    ``scipy.optimize.least_squares`` (TRF, analytic sparse Jacobian) over P2 = [M | e] and the
    homogeneous 3D points, P1 = [I | 0], started from F and DLT-triangulated points.

    F (3, 3), x1, x2 (N, 2) pixels -> (F_refined (3, 3) unit norm, cost px²).  Slow (tens of
    ms for 100 points): for tests and scripts, not the pipeline.
    """
    from scipy.optimize import least_squares
    from scipy.sparse import csr_matrix

    x1 = np.asarray(x1, float)
    x2 = np.asarray(x2, float)
    n = len(x1)
    c1, c2 = x1.mean(0), x2.mean(0)
    s = float(np.sqrt(np.mean(np.sum((np.r_[x1 - c1, x2 - c2]) ** 2, axis=1))))
    H1 = np.array([[s, 0, c1[0]], [0, s, c1[1]], [0, 0, 1.0]])
    H2 = np.array([[s, 0, c2[0]], [0, s, c2[1]], [0, 0, 1.0]])
    y1, y2 = (x1 - c1) / s, (x2 - c2) / s
    Fn = H2.T @ np.asarray(F, float) @ H1
    P1, P2 = cameras_from_fundamental(Fn / np.linalg.norm(Fn))
    X = _triangulate_dlt(P1, P2, y1, y2)
    X *= np.sign(X[:, 3:4] + 1e-300)

    rows_x = np.repeat(np.arange(4 * n).reshape(n, 4), 4, axis=1)  # (n, 16)
    cols_x = 12 + np.tile(np.repeat(np.arange(4 * n).reshape(n, 1, 4), 4, axis=1).reshape(n, 16), 1)
    rows_p = np.repeat(np.arange(4 * n).reshape(n, 4)[:, 2:], 12, axis=1)  # (n, 24)
    cols_p = np.tile(np.arange(12), (n, 2))

    def unpack(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return p[:12].reshape(3, 4), p[12:].reshape(n, 4)

    def fun(p: np.ndarray) -> np.ndarray:
        Q2, Xh = unpack(p)
        a = Xh @ P1.T
        b = Xh @ Q2.T
        return np.c_[a[:, :2] / a[:, 2:] - y1, b[:, :2] / b[:, 2:] - y2].ravel()

    def jac(p: np.ndarray) -> csr_matrix:
        Q2, Xh = unpack(p)
        out = []
        for P in (P1, Q2):
            a = Xh @ P.T  # (n, 3)
            D = np.zeros((n, 2, 3))
            D[:, 0, 0] = D[:, 1, 1] = 1 / a[:, 2]
            D[:, :, 2] = -a[:, :2] / a[:, 2:] ** 2
            out.append(D)
        JX = np.concatenate([out[0] @ P1, out[1] @ Q2], axis=1)  # (n, 4, 4)
        JP = (out[1][:, :, :, None] * Xh[:, None, None, :]).reshape(n, 2, 12)  # (n, 2, 12)
        data = np.r_[JX.reshape(-1), JP.reshape(-1)]
        rr = np.r_[rows_x.reshape(-1), rows_p.reshape(-1)]
        cc = np.r_[cols_x.reshape(-1), cols_p.reshape(-1)]
        return csr_matrix((data, (rr, cc)), shape=(4 * n, 12 + 4 * n))

    p0 = np.r_[P2.ravel(), X.ravel()]
    res = least_squares(fun, p0, jac=jac, method="trf", tr_solver="lsmr", x_scale="jac",
                        ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=max_nfev)
    Q2, _ = unpack(res.x)
    M, e = Q2[:, :3], Q2[:, 3]
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    Fr = np.linalg.inv(H2).T @ (ex @ M) @ np.linalg.inv(H1)
    Fr /= np.linalg.norm(Fr)
    return Fr, float(np.sum(res.fun**2) * s * s)


# ---------------------------------------------------------------------------------------------
# Theorem 1 on a dense n-view matrix


@dataclass
class Theorem1Report:
    """Theorem 1 diagnostics of a dense n-view matrix (all ratios relative to σ1 or σ_k)."""

    symmetric: bool
    zero_diagonal: bool
    sigma_ratio: float          # σ7/σ6 (0 when rank ≤ 6 exactly)
    n_positive: int             # eigenvalues > tol·σ1
    n_negative: int             # eigenvalues < −tol·σ1
    block_row_ratio: float      # min over the 3×3n block rows of σ3/σ1 (rank 3 when > tol)
    consistent: bool


def theorem1(F: np.ndarray, tol: float = 1e-8) -> Theorem1Report:
    """Check Theorem 1 on a dense symmetric (3n, 3n) matrix (n ≥ 3).

    Rank 6 means σ7/σ6 < tol; the signature counts eigenvalues beyond ±tol·σ1; every block row
    has rank 3 when its σ3/σ1 > tol.
    """
    F = np.asarray(F, dtype=np.float64)
    n = F.shape[0] // 3
    scale = np.abs(F).max() or 1.0
    sym = bool(np.abs(F - F.T).max() <= 1e-12 * scale)
    Fb = F.reshape(n, 3, n, 3)
    diag = bool(max(np.abs(Fb[i, :, i, :]).max() for i in range(n)) <= 1e-12 * scale)
    lam = np.linalg.eigvalsh((F + F.T) / 2)
    s = np.sort(np.abs(lam))[::-1]
    ratio = float(s[6] / s[5]) if len(s) > 6 and s[5] > 0 else 0.0
    npos, nneg = int((lam > tol * s[0]).sum()), int((lam < -tol * s[0]).sum())
    rows = F.reshape(n, 3, 3 * n)
    sv = np.linalg.svd(rows, compute_uv=False)
    row_ratio = float((sv[:, 2] / sv[:, 0]).min())
    ok = sym and diag and ratio < tol and npos == 3 and nneg == 3 and row_ratio > tol
    return Theorem1Report(sym, diag, ratio, npos, nneg, row_ratio, ok)


# ---------------------------------------------------------------------------------------------
# COLMAP's triangulator on fixed poses


def triangulate_from_database(rec: pycolmap.Reconstruction, database_path: str,
                              options: MetricBAOptions | None = None) -> dict:
    """Triangulate the database's matches into ``rec`` with its poses fixed (in place).

    For every registered image ``IncrementalTriangulator.triangulate_image``, then
    ``complete_all_tracks`` and ``merge_all_tracks``.  ``database_path`` must be a temporary copy
    (see :func:`gpsfm_colmap.estimators.metric_ba.metric_refinement`).  Returns counts; raises
    ``ValueError`` when the database does not fit ``rec`` (names, keypoint counts).
    """
    o = options or MetricBAOptions()
    tri = open_triangulator(rec, database_path, o)
    if tri is None:
        raise ValueError("the database does not fit the reconstruction (see the log)")
    tr, topt = tri["triangulator"], tri["options"]
    t0 = time.perf_counter()
    out = dict(triangulated=int(sum(tr.triangulate_image(topt, i) for i in rec.reg_image_ids())))
    out["completed"] = int(tr.complete_all_tracks(topt))
    out["merged"] = int(tr.merge_all_tracks(topt))
    out["seconds"] = time.perf_counter() - t0
    return out


def incremental_projective_start(n: int, view: np.ndarray, track: np.ndarray, xy: np.ndarray,
                                 n_tracks: int) -> tuple[np.ndarray, np.ndarray]:
    """A rough projective start for a projective BA (the tests' and benchmarks' baseline, not
    the pipeline's, which starts from ADMM): 8-point F of images 0, 1, their canonical
    cameras, then a linear resection (DLT) of each further image from the points triangulated
    so far.  Observations ``view``, ``track`` (k,), ``xy`` (k, 2) normalised; returns
    P (n, 3, 4) and X (n_tracks, 4)."""
    from .triangulation import triangulate_tracks

    sets = [dict(zip(track[view == i], np.flatnonzero(view == i))) for i in range(n)]
    common = sorted(set(sets[0]) & set(sets[1]))
    a = xy[[sets[0][t] for t in common]]
    b = xy[[sets[1][t] for t in common]]
    A = np.einsum("ki,kj->kij", np.c_[b, np.ones(len(b))], np.c_[a, np.ones(len(a))]).reshape(-1, 9)
    F = np.linalg.svd(A)[2][-1].reshape(3, 3)  # x1ᵀ F x0 = 0
    e = np.linalg.svd(F.T)[2][-1]  # Fᵀe = 0
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    P = np.full((n, 3, 4), np.nan)
    P[0] = np.eye(3, 4)
    P[1] = np.c_[ex @ F, e]
    for i in range(2, n):
        have = np.isfinite(P[:, 0, 0])
        X, ok = triangulate_tracks(P, view, track, xy, n_tracks, obs_mask=have[view])
        sel = np.flatnonzero((view == i) & ok[track])
        Xi, u = X[track[sel]], xy[sel]
        A = np.zeros((2 * len(sel), 12))
        A[0::2, 0:4], A[0::2, 8:12] = Xi, -u[:, :1] * Xi
        A[1::2, 4:8], A[1::2, 8:12] = Xi, -u[:, 1:] * Xi
        P[i] = np.linalg.svd(A)[2][-1].reshape(3, 4)
    X, _ = triangulate_tracks(P, view, track, xy, n_tracks)
    return P, X
