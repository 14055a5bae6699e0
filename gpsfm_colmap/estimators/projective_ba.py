"""Projective bundle adjustment: sparse Levenberg–Marquardt with the Schur complement.

Minimises the robust reprojection cost (Ceres convention)

    f(P, X) = ½ Σ_o ρ(‖r_o‖²),   r_o = (P_i¹X_j / P_i³X_j,  P_i²X_j / P_i³X_j) − x_o,

over projective cameras P_i (3×4) and homogeneous points X_j (4,), with ρ the Huber function
ρ(s) = s for s ≤ δ², 2δ√s − δ² otherwise (δ = ``huber_delta``, in the caller's units; a scalar or
one value per image).  Note: the paper's own code (Ceres ``HuberLoss(0.1)``) applies 0.1 to
residuals in *pixels*; a caller working in normalised coordinates x_n = (x − c_i)/s_i reproduces it
with ``huber_delta = 0.1 / s`` (s: (n,) pixels per normalised unit of each image).
The robust loss is handled by IRLS: every Gauss–Newton model weights an
observation by ω_o = ρ'(s_o), a quadratic that majorises ρ at the current point.

Parametrisation and gauge
-------------------------
Cameras and points are homogeneous, so each is kept on its unit sphere: vec(P_i) ∈ S¹¹,
X_j ∈ S³, renormalised after every step (no X/w division: points at or near infinity are ordinary
points of S³).  Points are updated in their tangent space, X_j ← N[X_j + C_j ε_j], C_j (4×3) an
orthonormal basis of X_j⊥ (Householder), so each point block is 3×3 and regular.  Cameras are
updated in the ambient space, P_i ← N[P_i + δP_i] (12 unknowns): the residuals do not change with
a camera's scale (J_P vec(P_i) = 0), so that direction is fixed by a penalty c_i p_i p_iᵀ
(c_i = tr(U_i)/12) added to the camera's diagonal block — the tangent-space step up to the shape
of the damping, without projecting every camera block from 12 to 11 dimensions.
The 15-dof projective gauge (X → H⁻¹X, P → PH) is left free: it changes no residual, and the
Levenberg–Marquardt damping λ·diag(JᵀJ) makes the normal equations positive definite along it, so
steps have only a damped (tiny) gauge component.  Fixing one camera would remove only 11 of the 15
dof and leave the system singular anyway.

Linear algebra
--------------
Analytic Jacobians, built batched for all observations.  Points are eliminated (Schur
complement): their 3×3 blocks V_j are inverted in closed form, batched.  The camera–point block of
one observation is W_o = X_j ⊗ Q̂_o (12×3, Q̂_o 3×3), so the contribution of a pair of
observations (a, b) of one track to the reduced camera system is

    W_a V_j⁻¹ W_bᵀ = (Q̂_a V_j⁻¹ Q̂_bᵀ) ⊗ (X_j X_jᵀ)       (12×12 from a 3×3 and a 4×4)

which we sum per co-visible camera pair with one small GEMM (9 × p)(p × 16) (pairs pre-sorted once
by camera pair).  The reduced camera system (12 n unknowns) is solved densely (numpy LU) up to
``dense_camera_limit`` unknowns, by sparse LU above.  Per iteration on Park Gate (34 views,
9099 points, 65889 observations, 384k observation pairs): ~0.15 s on one (shared) core.

Depths: an observation with |w| = |P³X| ~ 0 (the point on the camera's principal plane) gets a
large but finite residual (w clamped to ±``min_depth``) and weight 0 in the normal equations, so
nothing becomes NaN, and the huge residual keeps points from drifting onto the plane.  A step may
still jump a point across it (its depth w changes sign), and the point is then stuck behind a
barrier of infinite residuals — or, from a poor start, it is freed from the wrong side.
``depth_flips`` says what to do: "allow" (default) takes such steps; "freeze" keeps the points
concerned fixed for that step and takes the rest; "reject" rejects the whole step.  Measured from
GPSfM's starting cameras on Park Gate (median errors 10-30 px): allow 41-53 iterations, cost
0.0173-0.0182 (0.310-0.324 px); freeze 73 iterations, cost 0.0207 (0.361 px); reject 85
iterations (0.330 px).  Points stuck behind a plane are repaired by the re-triangulation.

After convergence every track is re-triangulated linearly from the refined cameras (a track keeps
its bundle-adjusted point when that has the lower robust cost), and ``refine_iterations`` more
iterations follow (paper, Sec. 4.1).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from ..log import Ticker, logger
from .kernels import available as kernels_available
from .kernels import (
    camera_pair_blocks,
    get_num_threads,
    linearize_blocks,
    schur_back_substitute,
    schur_reduce,
)
from .linalg import BLASThreads, SingleThreadedBLAS, normalize_rows
from .triangulation import TriangulationOptions, triangulate_tracks

__all__ = ["ProjectiveBAOptions", "ProjectiveBAInfo", "projective_bundle_adjustment"]


@dataclass
class ProjectiveBAOptions:
    """Options of :func:`projective_bundle_adjustment` (paper values as defaults).

    ``loss``: "huber" or "trivial" (plain least squares).  ``huber_delta``: Huber threshold on the
    residual norm, in the caller's units: a float, or an (n_views,) array (one per image, e.g.
    0.1 px expressed in each image's normalised units, as the paper's Ceres code has it).
    ``function_tolerance`` 1e-4, ``max_iterations`` 100: the paper's Ceres settings.
    Convergence (Ceres' rules): relative cost decrease below ``function_tolerance``, max
    |gradient| below ``gradient_tolerance``, or step norm below ``parameter_tolerance`` ·
    (‖x‖ + ``parameter_tolerance``).  ``max_iterations`` counts accepted and rejected steps.
    """

    loss: str = "huber"
    huber_delta: float | np.ndarray = 0.1
    max_iterations: int = 100
    retriangulate: bool = True
    refine_iterations: int = 5
    #: The paper's 1e-4 (the paper table runs it); the mapper's Cauchy BA stops at 1e-3
    #: (MapperOptions.projective, docs/performance.md).
    function_tolerance: float = 1e-4
    gradient_tolerance: float = 1e-10
    parameter_tolerance: float = 1e-8
    initial_damping: float = 1e-4
    min_damping: float = 1e-12
    max_damping: float = 1e12
    min_diagonal: float = 1e-6
    #: Relative |P³X| / ‖P³‖ below which an observation counts as having zero depth.
    min_depth: float = 1e-10
    #: Steps that change the sign of a projective depth (see the module docstring): "allow"
    #: them, "freeze" the points concerned for that step, or "reject" the step.
    depth_flips: str = "allow"
    #: The reduced camera system (12 n unknowns) is solved densely (Cholesky) when 12 n is at
    #: most ``dense_camera_limit`` and at least ``sparse_density`` of its blocks are nonzero
    #: (or n < 50), else by sparse LU.  Measured (150 views, banded visibility, 5 iterations):
    #: dense 1.98 s, sparse 1.08 s; 400 views: 12.5 s vs 3.1 s.
    dense_camera_limit: int = 4000
    sparse_density: float = 0.3
    #: From this many views on, the reduced camera system is solved by conjugate gradients
    #: with a block-Jacobi preconditioner (Ceres' ITERATIVE_SCHUR idea) instead of a
    #: factorization: a dense Cholesky of 12 n unknowns grows as n³ and a sparse LU of an
    #: aerial survey's camera graph (each image overlaps ~30 others) fills in.  The step is
    #: then inexact (relative residual ``cg_tolerance``); Levenberg–Marquardt's gain ratio
    #: accepts or rejects it as any other.  0 never.
    cg_min_views: int = 150
    cg_tolerance: float = 1e-6
    cg_max_iterations: int = 500
    #: Run with OpenBLAS limited to one thread (restored afterwards), see linalg.SingleThreadedBLAS.
    single_threaded_blas: bool = True
    triangulation: TriangulationOptions = field(default_factory=TriangulationOptions)


@dataclass
class ProjectiveBAInfo:
    """Diagnostics of one :func:`projective_bundle_adjustment` run.

    Costs are ½ Σ ρ(‖r‖²) over the observations used.  ``residuals`` (n_obs, 2): projected −
    observed for every observation whose track has a point (NaN otherwise), masked-out ones
    included.  ``iterations`` counts LM iterations (accepted and rejected) of both phases.
    """

    iterations: int
    initial_cost: float
    final_cost: float
    cost_history: list[float]
    residuals: np.ndarray
    seconds: float
    converged: bool
    accepted_iterations: int = 0
    n_observations_used: int = 0
    n_tracks_used: int = 0
    n_retriangulated: int = 0
    termination: str = ""


# ----------------------------------------------------------------------------------------------
# Small batched helpers
# ----------------------------------------------------------------------------------------------


def tangent_bases(p: np.ndarray) -> np.ndarray:
    """Orthonormal bases of the complements of unit vectors ``p`` (k, d) → (k, d, d-1).

    Householder reflection H = I − 2vvᵀ/vᵀv with v = p + sign(p₀)e₀ maps p to ∓e₀, so columns
    1..d-1 of H are orthonormal and orthogonal to p.
    """
    k, d = p.shape
    v = p.copy()
    v[:, 0] += np.where(p[:, 0] >= 0, 1.0, -1.0)
    scale = 2.0 / np.einsum("ki,ki->k", v, v)
    return np.eye(d)[None, :, 1:] - (scale[:, None] * v)[:, :, None] * v[:, None, 1:]


def _inv_sym3(V: np.ndarray) -> np.ndarray:
    """Inverse of symmetric 3×3 matrices (k, 3, 3), closed form (cofactors).

    np.linalg.inv on a stack calls LAPACK once per 3×3 matrix, about 10× slower than this.
    """
    a, b, c = V[:, 0, 0], V[:, 0, 1], V[:, 0, 2]
    d, e, f = V[:, 1, 1], V[:, 1, 2], V[:, 2, 2]
    m00 = d * f - e * e
    m01 = c * e - b * f
    m02 = b * e - c * d
    m11 = a * f - c * c
    m12 = b * c - a * e
    m22 = a * d - b * b
    det = a * m00 + b * m01 + c * m02
    out = np.empty_like(V)
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = m00, m01, m02
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = m01, m11, m12
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = m02, m12, m22
    scale = np.abs(V).max(axis=(1, 2)) ** 3
    bad = ~(np.abs(det) > 1e-14 * scale)
    det = np.where(bad, 1.0, det)
    out /= det[:, None, None]
    if np.any(bad):
        out[bad] = np.linalg.pinv(V[bad])
    return out


def robust_loss(s: np.ndarray, delta: float | np.ndarray, loss: str
                ) -> tuple[np.ndarray, np.ndarray]:
    """ρ(s) and ρ'(s) of squared residual norms ``s`` (k,); ``delta`` scalar or (k,).

    "huber": s inside δ, 2δ√s − δ² outside; "cauchy": δ² log(1 + s/δ²) (Ceres' CauchyLoss,
    redescending: an outlier's weight falls as δ²/s); "trivial": s.
    """
    if loss == "trivial":
        return s, np.ones_like(s)
    if loss == "cauchy":
        d2 = delta * delta
        return d2 * np.log1p(s / d2), 1.0 / (1.0 + s / d2)
    if loss != "huber":
        raise ValueError(f"unknown loss {loss!r} (use 'huber', 'cauchy' or 'trivial')")
    d2 = delta * delta
    root = np.sqrt(s)
    inlier = s <= d2
    rho = np.where(inlier, s, 2.0 * delta * root - d2)
    drho = np.where(inlier, 1.0, delta / np.maximum(root, 1e-300))
    return rho, drho


# ----------------------------------------------------------------------------------------------
# Problem structure (fixed for one LM phase)
# ----------------------------------------------------------------------------------------------


@dataclass
class _Structure:
    n_views: int
    sel: np.ndarray  # (k,) indices of the used observations, sorted by (track, view)
    view: np.ndarray  # (k,)
    track: np.ndarray  # (k,) local track index in [0, m)
    xy: np.ndarray  # (k, 2)
    tracks: np.ndarray  # (m,) global index of each local track
    A_view: scipy.sparse.csr_matrix  # (n, k) indicator
    A_track: scipy.sparse.csr_matrix  # (m, k) indicator
    pair_a: np.ndarray  # (p,) observation a of each pair, sorted by view[a], then by track
    pair_b: np.ndarray  # (p,)
    pair_j: np.ndarray  # (p,) local track of the pair
    pair_key: np.ndarray  # (p,) camera pair of each pair, in [0, q)
    pair_cam_start: np.ndarray  # (n+1,) pair range of each camera (of a)
    key_cam_start: np.ndarray  # (n+1,) camera-pair (key) range of each camera i (keys (i, ·))
    key_i: np.ndarray  # (q,) camera i ≤ k of each camera pair
    key_k: np.ndarray  # (q,)
    delta: float | np.ndarray  # Huber δ, scalar or (k,)
    track_start: np.ndarray  # (m,) first observation of each track (observations sorted by track)
    view_order: np.ndarray  # (k,) observations in view order
    view_start: np.ndarray  # (n+1,) ranges of view_order per view
    #: (p,) pairs sorted by camera pair, for the numpy route only (sorted on first use)
    pair_key_order: np.ndarray | None = None


def observation_delta(huber_delta: float | np.ndarray, view: np.ndarray) -> float | np.ndarray:
    """Huber δ per observation: the scalar itself, or the per-image value of each (k,)."""
    d = np.asarray(huber_delta, dtype=float)
    return float(d) if d.ndim == 0 else d[view]


def _build_structure(
    n_views: int,
    X: np.ndarray,
    obs_view: np.ndarray,
    obs_track: np.ndarray,
    obs_xy: np.ndarray,
    obs_mask: np.ndarray | None,
    huber_delta: float | np.ndarray = 0.1,
) -> _Structure:
    use = np.all(np.isfinite(obs_xy), axis=1) & np.all(np.isfinite(X), axis=1)[obs_track]
    if obs_mask is not None:
        use &= obs_mask
    idx = np.flatnonzero(use)
    # Tracks with at least two distinct views.
    vt = np.unique(obs_track[idx].astype(np.int64) * n_views + obs_view[idx])
    n_distinct = np.bincount(vt // n_views, minlength=len(X))
    idx = idx[n_distinct[obs_track[idx]] >= 2]
    order = np.lexsort((obs_view[idx], obs_track[idx]))
    sel = idx[order]
    view = obs_view[sel].astype(np.intp)
    gtrack = obs_track[sel]
    tracks, track = np.unique(gtrack, return_inverse=True)
    k, m = len(sel), len(tracks)
    ones = np.ones(k)
    A_view = scipy.sparse.csr_matrix((ones, (view, np.arange(k))), shape=(n_views, k))
    A_track = scipy.sparse.csr_matrix((ones, (track, np.arange(k))), shape=(m, k))

    # Pairs (a, b), a ≤ b, within each track (sorted by view, so view_a ≤ view_b); for a
    # duplicate view (view_a == view_b, a ≠ b) both orders, so that every diagonal camera block
    # gets the whole Σ W_a V⁻¹ W_bᵀ.
    starts = np.flatnonzero(np.r_[True, track[1:] != track[:-1]]) if k else np.zeros(0, np.intp)
    lengths = np.diff(np.r_[starts, k])
    pa_list, pb_list = [], []
    for L in np.unique(lengths):
        s = starts[lengths == L]
        iu0, iu1 = np.triu_indices(L)
        pa_list.append((s[:, None] + iu0[None]).ravel())
        pb_list.append((s[:, None] + iu1[None]).ravel())
    pa = np.concatenate(pa_list) if pa_list else np.zeros(0, np.intp)
    pb = np.concatenate(pb_list) if pb_list else np.zeros(0, np.intp)
    dup = (pa != pb) & (view[pa] == view[pb])
    if np.any(dup):
        pa, pb = np.r_[pa, pb[dup]], np.r_[pb, pa[dup]]
    # Pairs sorted by the camera of a, then in track order (camera_pair_blocks: each camera
    # sums its own pairs, reading nearly in sequence); the camera pair (key) of each is an
    # index into the sorted distinct keys.
    order = np.lexsort((pa, view[pa]))
    pa, pb = pa[order], pb[order]
    key = view[pa].astype(np.int64) * n_views + view[pb]
    ukey, pair_key = np.unique(key, return_inverse=True)
    key_i = (ukey // n_views).astype(np.intp)  # sorted: the keys (i, ·) of camera i contiguous
    return _Structure(
        n_views=n_views,
        sel=sel,
        view=view,
        track=track,
        xy=np.asarray(obs_xy, float)[sel],
        tracks=tracks,
        A_view=A_view,
        A_track=A_track,
        pair_a=pa,
        pair_b=pb,
        pair_j=track[pa],
        pair_key=pair_key.astype(np.intp),
        pair_cam_start=np.searchsorted(view[pa], np.arange(n_views + 1)),
        key_cam_start=np.searchsorted(key_i, np.arange(n_views + 1)),
        key_i=key_i,
        key_k=(ukey % n_views).astype(np.intp),
        delta=observation_delta(huber_delta, view),
        track_start=starts,
        view_order=np.argsort(view, kind="stable"),
        view_start=np.searchsorted(np.sort(view), np.arange(n_views + 1)),
    )


# ----------------------------------------------------------------------------------------------
# Evaluation and linearisation
# ----------------------------------------------------------------------------------------------


def _project(P: np.ndarray, X: np.ndarray, view: np.ndarray, track: np.ndarray, min_depth: float):
    """Projections of observations: (uvw (k, 3), safe depth w (k,), valid (k,) bool)."""
    Pg = np.take(P, view, axis=0)  # (k, 3, 4)
    # (einsum for stacked matrix-vector products: ~2x faster than matmul with a trailing 1)
    uvw = np.einsum("kij,kj->ki", Pg, np.take(X, track, axis=0))
    w = uvw[:, 2]
    eps = min_depth * np.take(np.sqrt(np.einsum("ni,ni->n", P[:, 2], P[:, 2])), view)
    valid = np.abs(w) > eps
    w_safe = np.where(valid, w, np.where(w >= 0, 1.0, -1.0) * np.maximum(eps, 1e-300))
    return Pg, uvw, w_safe, valid


def _cost(P, X, st: _Structure, opts: ProjectiveBAOptions):
    """Robust cost ½Σρ, depth signs (k,), valid (k,) and the projection (for _linearize)."""
    proj = _project(P, X, st.view, st.track, opts.min_depth)
    _, uvw, w, valid = proj
    r = uvw[:, :2] / w[:, None] - st.xy
    rho, _ = robust_loss(np.einsum("ki,ki->k", r, r), st.delta, opts.loss)
    return 0.5 * float(rho.sum()), np.sign(w), valid, proj


@dataclass
class _Linearization:
    cost: float
    sign: np.ndarray  # (k,) depth signs
    valid: np.ndarray  # (k,)
    C: np.ndarray  # (m, 4, 3) point tangent bases
    p: np.ndarray  # (n, 12) vec(P_i), unit norm
    c: np.ndarray  # (n,) weight of the scale penalty c_i p_i p_iᵀ
    g_c: np.ndarray  # (n, 12) camera gradient (ambient vec(P))
    g_p: np.ndarray  # (m, 3) point gradient (tangent)
    U: np.ndarray  # (n, 12, 12) camera diagonal blocks of JᵀωJ
    V: np.ndarray  # (m, 3, 3) point blocks
    Qh: np.ndarray  # (k, 3, 3) W_o = X ⊗ Q̂_o
    QhT: np.ndarray  # (k, 3, 3) Q̂_oᵀ, contiguous
    XXt: np.ndarray  # (m, 16) X_j X_jᵀ per point


def _camera_diagonal_blocks(T: np.ndarray) -> np.ndarray:
    """U (n, 12, 12) from T (n, 4, 4, 4): the four distinct coefficients of E_o (below) times
    X Xᵀ, summed per camera, placed in the 3×3 pattern of E."""
    n = len(T)
    U = np.zeros((n, 3, 4, 3, 4))
    for a, b, t in ((0, 0, 0), (1, 1, 0), (0, 2, 1), (2, 0, 1), (1, 2, 2), (2, 1, 2), (2, 2, 3)):
        U[:, a, :, b, :] = T[:, t]
    return U.reshape(n, 12, 12)


def _linearize_numpy(P, X, C, st: _Structure, Pg, e, r, w, omega):
    """V, g_p, Q̂, T, g_c of _linearize in numpy (kernels.linearize_blocks compiled)."""
    n = st.n_views
    view, track = st.view, st.track
    m = len(X)
    Xg = np.take(X, track, axis=0)  # (k, 4)
    xh, yh = e[:, 0], e[:, 1]

    # Point Jacobian J_X (k, 2, 4) = (1/w)[P¹ − x̂P³; P² − ŷP³], tangent J_p = J_X C (k, 2, 3).
    JX = Pg[:, :2, :] - e[:, :, None] * Pg[:, 2:3, :]
    JX /= w[:, None, None]
    Jp = np.matmul(JX, np.take(C, track, axis=0))
    Jpw = Jp * omega[:, None, None]
    # Observations are sorted by track: per-point sums are contiguous segments.
    V = np.add.reduceat(np.matmul(Jpw.transpose(0, 2, 1), Jp).reshape(-1, 9), st.track_start,
                        axis=0)
    V = V.reshape(m, 3, 3)
    g_p = np.add.reduceat(np.einsum("krt,kr->kt", Jpw, r), st.track_start, axis=0)

    # Camera Jacobian w.r.t. vec(P) (row-major): row x = [X, 0, −x̂X]/w, row y = [0, X, −ŷX]/w.
    # W_o = J_Pᵀ ω J_p (12×3) = X ⊗ Q̂_o with Q̂ rows ω[jx; jy; −(x̂jx + ŷjy)]/w.
    Qh = np.empty((len(view), 3, 3))
    Qh[:, :2] = Jpw
    Qh[:, 2] = -(xh[:, None] * Jpw[:, 0] + yh[:, None] * Jpw[:, 1])
    Qh /= w[:, None, None]

    # Camera diagonal blocks U_i = Σ ω/w² E_o ⊗ XXᵀ, E = [[1,0,−x̂],[0,1,−ŷ],[−x̂,−ŷ,x̂²+ŷ²]]:
    # only four distinct entries, so accumulate 4 × (4×4) per camera, one GEMM per camera
    # over the observations in view order.
    cw = omega / (w * w)
    coef = np.stack([cw, -cw * xh, -cw * yh, cw * (xh * xh + yh * yh)], axis=1)  # (k, 4)
    XX = (Xg[:, :, None] * Xg[:, None, :]).reshape(-1, 16)
    coef_v = np.take(coef, st.view_order, axis=0)
    XX_v = np.take(XX, st.view_order, axis=0)
    T = np.zeros((n, 4, 16))
    vs = st.view_start
    for i in range(n):
        if vs[i + 1] > vs[i]:
            np.dot(coef_v[vs[i]:vs[i + 1]].T, XX_v[vs[i]:vs[i + 1]], out=T[i])

    # Camera gradient: Σ J_Pᵀ ω r = Σ X/w ⊗ ω[r_x, r_y, −(x̂ r_x + ŷ r_y)].
    gr = (omega / w)[:, None] * np.stack([r[:, 0], r[:, 1], -(xh * r[:, 0] + yh * r[:, 1])], axis=1)
    g_c = st.A_view @ (gr[:, :, None] * Xg[:, None, :]).reshape(-1, 12)
    return V, g_p, Qh, T, g_c


def _linearize(P: np.ndarray, X: np.ndarray, st: _Structure, opts: ProjectiveBAOptions,
               proj: tuple | None = None) -> _Linearization:
    """Cost, gradient and the blocks of JᵀωJ at (P (n,3,4), X (m,4)), IRLS weights ω = ρ'.

    ``proj``: _project's output at (P, X) when already computed."""
    n = st.n_views
    view, track = st.view, st.track
    Pg, uvw, w, valid = proj if proj is not None else _project(P, X, view, track, opts.min_depth)
    e = uvw[:, :2] / w[:, None]  # (k, 2) projections (x̂, ŷ)
    r = e - st.xy  # (k, 2)
    s = np.einsum("ki,ki->k", r, r)
    rho, omega = robust_loss(s, st.delta, opts.loss)
    omega = np.where(valid, omega, 0.0)
    cost = 0.5 * float(rho.sum())
    C = tangent_bases(X)  # (m, 4, 3)
    blocks = linearize_blocks(P, X, C, view, track, e, r, w, omega, st.track_start)
    if blocks is None:
        blocks = _linearize_numpy(P, X, C, st, Pg, e, r, w, omega)
    V, g_p, Qh, T, g_c = blocks
    U = _camera_diagonal_blocks(T.reshape(n, 4, 4, 4))
    # Scale penalty for the ambient camera parametrisation (see _solve): of the size of U_i.
    p = P.reshape(n, 12)
    c = np.maximum(np.trace(U, axis1=1, axis2=2) / 12.0, opts.min_diagonal)

    XXt = (X[:, :, None] * X[:, None, :]).reshape(-1, 16)
    QhT = np.ascontiguousarray(Qh.transpose(0, 2, 1))
    return _Linearization(cost, np.sign(w), valid, C, p, c, g_c, g_p, U, V, Qh, QhT, XXt)


def _solve(lin: _Linearization, P: np.ndarray, X: np.ndarray, st: _Structure, lam: float,
           opts: ProjectiveBAOptions):
    """Damped Gauss–Newton step (δP (n, 12), δ_p (m, 3), predicted decrease) or None.

    Cameras are updated in the ambient space of vec(P) (12 unknowns each); the residuals are
    invariant to each camera's scale (J_P p_i = 0), so the system is singular along p_i, and
    a penalty c_i p_i p_iᵀ on each diagonal block (with the LM damping) fixes that direction —
    the same step as in the 11-dim tangent space up to the damping's shape, with no 12→11
    projections to compute.  (The normalisation after the step removes the scale anyway.)
    """
    n = st.n_views
    Dc = np.clip(np.diagonal(lin.U, axis1=1, axis2=2), opts.min_diagonal, 1e32)  # (n, 12)
    Dp = np.clip(np.diagonal(lin.V, axis1=1, axis2=2), opts.min_diagonal, 1e32)  # (m, 3)
    Vl = lin.V.copy()
    Vl[:, [0, 1, 2], [0, 1, 2]] += lam * Dp
    Vinv = _inv_sym3(Vl)  # (m, 3, 3)

    track = st.track
    # rhs = −g_c + Σ_a W_a V⁻¹ g_p,  W_a z = X ⊗ (Q̂_a z).
    reduced = schur_reduce(lin.Qh, Vinv, lin.g_p, X, st.view, st.track_start, n)
    Xg = None
    if reduced is not None:
        Qt, h = reduced
    else:
        # (np.take and matmul on contiguous stacks: ~3x faster than fancy indexing and einsum.)
        Qt = np.matmul(lin.Qh, np.take(Vinv, track, axis=0))  # Q̂_a V⁻¹ (k, 3, 3)
        z = np.einsum("kab,kb->ka", Qt, np.take(lin.g_p, track, axis=0))  # (k, 3)
        Xg = np.take(X, track, axis=0)
        h = st.A_view @ (z[:, :, None] * Xg[:, None, :]).reshape(-1, 12)
    # Per camera pair (i, k): Σ_pairs M_ab ⊗ X_jX_jᵀ with M_ab = Q̂_a V⁻¹ Q̂_bᵀ (3×3).
    if not kernels_available() and st.pair_key_order is None:
        st.pair_key_order = np.argsort(st.pair_key, kind="stable")
    R12 = camera_pair_blocks(Qt, lin.QhT, lin.XXt, st.pair_a, st.pair_b, st.pair_j,
                             st.pair_key, len(st.key_i), st.pair_cam_start,
                             st.key_cam_start, st.pair_key_order)

    # Reduced camera system blocks: diagonal U_i + λD_i + c_i p_ipᵢᵀ − R_ii, off-diagonal −R_ik.
    diag = st.key_i == st.key_k
    off = ~diag
    Ud = lin.U + lin.c[:, None, None] * lin.p[:, :, None] * lin.p[:, None, :]
    Ud[:, np.arange(12), np.arange(12)] += lam * Dc
    Ud[st.key_i[diag]] -= R12[diag]  # one diagonal key per camera: unique indices

    rhs = (h - lin.g_c).ravel()
    try:
        density = (n + 2 * int(off.sum())) / float(n * n)  # nonzero blocks of S
        if 12 * n <= opts.dense_camera_limit and (density >= opts.sparse_density or n < 50):
            S = np.zeros((n, 12, n, 12))
            S[np.arange(n), :, np.arange(n), :] = Ud
            S[st.key_i[off], :, st.key_k[off], :] = -R12[off]
            S[st.key_k[off], :, st.key_i[off], :] = -R12[off].transpose(0, 2, 1)
            # Cholesky (scipy); numpy's LU if it fails.  (numpy and scipy bundle two OpenBLAS
            # builds whose thread pools, used alternately, spin against each other — 10-25x
            # slower on a loaded 2-core machine — unless single_threaded_blas is on.)
            S = S.reshape(12 * n, 12 * n)
            # (Above ~1000 unknowns the factorization is worth the BLAS threads.)
            try:
                with BLASThreads(get_num_threads(), enabled=12 * n >= 1000):
                    cf = scipy.linalg.cho_factor(S, check_finite=False)
                dc = scipy.linalg.cho_solve(cf, rhs, check_finite=False).reshape(n, 12)
            except np.linalg.LinAlgError:
                dc = np.linalg.solve(S, rhs).reshape(n, 12)
        else:
            # Many images: the camera graph is sparse; a sparse LU (scipy has no sparse
            # Cholesky), or from cg_min_views on, preconditioned conjugate gradients.
            bi = np.r_[np.arange(n), st.key_i[off], st.key_k[off]]
            bk = np.r_[np.arange(n), st.key_k[off], st.key_i[off]]
            blocks = np.concatenate([Ud, -R12[off], -R12[off].transpose(0, 2, 1)])
            ii = (12 * bi[:, None, None] + np.arange(12)[None, :, None]).repeat(12, axis=2)
            kk = (12 * bk[:, None, None] + np.arange(12)[None, None, :]).repeat(12, axis=1)
            S = scipy.sparse.csc_matrix((blocks.ravel(), (ii.ravel(), kk.ravel())),
                                        shape=(12 * n, 12 * n))
            if opts.cg_min_views and n >= opts.cg_min_views:
                dc = _block_jacobi_cg(S.tocsr(), rhs, Ud, opts).reshape(n, 12)
            else:
                dc = scipy.sparse.linalg.spsolve(S, rhs).reshape(n, 12)
    except (np.linalg.LinAlgError, ValueError, RuntimeError):
        return None
    if not np.all(np.isfinite(dc)):
        return None
    # δ_p = V⁻¹(−g_p − Σ_a W_aᵀ δP_i),  W_aᵀ δP = Q̂_aᵀ (ΔP_i X_j).
    dP = dc.reshape(n, 3, 4)
    dp = schur_back_substitute(lin.Qh, Vinv, lin.g_p, X, dP, st.view, st.track_start)
    if dp is None:
        Xg = np.take(X, track, axis=0) if Xg is None else Xg
        y = np.einsum("kab,kb->ka", np.take(dP, st.view, axis=0), Xg)  # (k, 3)
        wt = np.add.reduceat(np.einsum("kba,kb->ka", lin.Qh, y), st.track_start, axis=0)
        dp = np.einsum("mab,mb->ma", Vinv, -lin.g_p - wt)
    # Predicted decrease of the model: ½ δᵀ(Λδ − g), Λ the damping (+ scale penalty).
    pen = lin.c * np.einsum("ni,ni->n", lin.p, dc) ** 2
    pred = 0.5 * (float(np.sum(dc * (lam * Dc * dc - lin.g_c)) + pen.sum())
                  + float(np.sum(dp * (lam * Dp * dp - lin.g_p))))
    return dc, dp, dP, pred


def _block_jacobi_cg(S: scipy.sparse.csr_matrix, rhs: np.ndarray, diag_blocks: np.ndarray,
                     opts: ProjectiveBAOptions) -> np.ndarray:
    """Solve S x = rhs (S symmetric positive definite, 12 n × 12 n) by conjugate gradients,
    preconditioned by the inverses of its (n, 12, 12) diagonal blocks ``diag_blocks``."""
    n = len(diag_blocks)
    inv = np.linalg.inv(diag_blocks)  # (n, 12, 12): LAPACK per block, once per step
    M = scipy.sparse.linalg.LinearOperator(
        S.shape, matvec=lambda v: np.einsum("nij,nj->ni", inv, v.reshape(n, 12)).ravel(),
        dtype=float)
    x, info = scipy.sparse.linalg.cg(S, rhs, rtol=opts.cg_tolerance,
                                     maxiter=opts.cg_max_iterations, M=M)
    if info < 0:
        raise ValueError("conjugate gradients broke down")
    return x


def _retract(P: np.ndarray, X: np.ndarray, dP: np.ndarray, dp: np.ndarray, C: np.ndarray):
    n = len(P)
    P_new = normalize_rows((P + dP).reshape(n, 12)).reshape(n, 3, 4)
    X_new = normalize_rows(X + np.einsum("mit,mt->mi", C, dp))
    return P_new, X_new


def _levenberg_marquardt(P, Xl, st: _Structure, opts: ProjectiveBAOptions, max_iterations: int,
                         history: list[float]):
    if opts.depth_flips not in ("allow", "freeze", "reject"):
        raise ValueError("depth_flips must be 'allow', 'freeze' or 'reject', "
                         f"not {opts.depth_flips!r}")
    """LM on (P (n,3,4), Xl (m,4) local points).

    Returns P, Xl, iterations, accepted, converged, why.
    """
    if len(st.sel) == 0:
        return P, Xl, 0, 0, True, "no_observations"
    lin = _linearize(P, Xl, st, opts)
    history.append(lin.cost)
    lam, nu = opts.initial_damping, 2.0
    x_norm = np.sqrt(len(P) + len(Xl))
    it = accepted = 0
    why = "max_iterations"
    gmax = max(np.abs(lin.g_c).max(initial=0), np.abs(lin.g_p).max(initial=0))
    if lin.cost == 0.0 or gmax < opts.gradient_tolerance:
        return P, Xl, 0, 0, True, "gradient_tolerance"
    with Ticker("projective BA", total=max_iterations) as tick:
        while it < max_iterations:
            it += 1
            tick.update(cost=lin.cost)
            step = _solve(lin, P, Xl, st, lam, opts)
            if step is None:
                lam, nu = min(lam * nu, opts.max_damping), nu * 2
                if lam >= opts.max_damping:
                    why = "linear_solver_failure"
                    break
                continue
            dc, dp, dP, pred = step
            step_norm = np.sqrt(np.sum(dc * dc) + np.sum(dp * dp))
            if step_norm <= opts.parameter_tolerance * (x_norm + opts.parameter_tolerance):
                why = "parameter_tolerance"
                return P, Xl, it, accepted, True, why
            P_new, X_new = _retract(P, Xl, dP, dp, lin.C)
            cost_new, sign_new, _, proj_new = _cost(P_new, X_new, st, opts)
            flipped = lin.valid & (sign_new != lin.sign)
            flips = int(np.count_nonzero(flipped))
            if flips and opts.depth_flips == "freeze":
                # Keep the points whose depth would cross zero where they are; take the rest.
                frozen = np.zeros(len(Xl), dtype=bool)
                frozen[st.track[flipped]] = True
                dp = np.where(frozen[:, None], 0.0, dp)
                P_new, X_new = _retract(P, Xl, dP, dp, lin.C)
                cost_new, sign_new, _, proj_new = _cost(P_new, X_new, st, opts)
                flips = 0  # flips left now come from the cameras' moves: allowed
            logger.debug("LM %d: cost %.6g -> %.6g, gain %.3g, lambda %.3g, %d depth flips",
                         it, lin.cost, cost_new,
                         (lin.cost - cost_new) / pred if pred > 0 else np.nan, lam, flips)
            if opts.depth_flips == "allow":
                flips = 0
            gain = (lin.cost - cost_new) / pred if pred > 0 else -1.0
            if np.isfinite(cost_new) and cost_new < lin.cost and gain > 0 and flips == 0:
                accepted += 1
                decrease = lin.cost - cost_new
                P, Xl = P_new, X_new
                lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3), opts.min_damping)
                nu = 2.0
                old_cost = lin.cost
                lin = _linearize(P, Xl, st, opts, proj_new)
                history.append(lin.cost)
                if decrease <= opts.function_tolerance * old_cost:
                    return P, Xl, it, accepted, True, "function_tolerance"
                gmax = max(np.abs(lin.g_c).max(initial=0), np.abs(lin.g_p).max(initial=0))
                if gmax < opts.gradient_tolerance:
                    return P, Xl, it, accepted, True, "gradient_tolerance"
            else:
                lam, nu = min(lam * nu, opts.max_damping), nu * 2
                if lam >= opts.max_damping:
                    why = "damping_limit"
                    return P, Xl, it, accepted, True, why
    return P, Xl, it, accepted, False, why


def _residuals(P, X, obs_view, obs_track, obs_xy, min_depth) -> np.ndarray:
    """(n_obs, 2) projected − observed, NaN where the track has no point."""
    Xo = X[obs_track]
    finite = np.all(np.isfinite(Xo), axis=1)
    out = np.full((len(obs_view), 2), np.nan)
    if np.any(finite):
        _, uvw, w, _ = _project(P, Xo[finite], obs_view[finite], np.arange(finite.sum()), min_depth)
        out[finite] = uvw[:, :2] / w[:, None] - obs_xy[finite]
    return out


def _track_costs(P, X, obs_view, obs_track, obs_xy, use, n_tracks, opts) -> np.ndarray:
    """Robust cost per track (n_tracks,) over observations ``use`` (inf for non-finite X)."""
    res = _residuals(P, X, obs_view, obs_track, obs_xy, opts.min_depth)
    s = np.einsum("ki,ki->k", res, res)
    ok = use & np.isfinite(s)
    rho, _ = robust_loss(s[ok], observation_delta(opts.huber_delta, obs_view[ok]), opts.loss)
    c = np.bincount(obs_track[ok], weights=0.5 * rho, minlength=n_tracks).astype(float)
    bad = np.bincount(obs_track[use & ~np.isfinite(s)], minlength=n_tracks) > 0
    c[bad] = np.inf
    return c


def projective_bundle_adjustment(
    P: np.ndarray,
    X: np.ndarray,
    obs_view: np.ndarray,
    obs_track: np.ndarray,
    obs_xy: np.ndarray,
    options: ProjectiveBAOptions | None = None,
    obs_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, ProjectiveBAInfo]:
    """Robust projective bundle adjustment of cameras and homogeneous points.

    Args:
        P: (n, 3, 4) projective cameras (any scale).
        X: (n_tracks, 4) homogeneous points (any scale); NaN rows (not triangulated) are left out
            (and may be filled by the re-triangulation).
        obs_view: (n_obs,) int image of each observation.
        obs_track: (n_obs,) int track of each observation.
        obs_xy: (n_obs, 2) observed image points, in the caller's (normalised) frame.
        options: :class:`ProjectiveBAOptions`.
        obs_mask: (n_obs,) bool, observations to use (default all).  Tracks with fewer than two
            distinct views among them are left out (their X is returned unchanged).

    Returns:
        P: (n, 3, 4) refined cameras, unit Frobenius norm.
        X: (n_tracks, 4) refined points, unit norm (NaN rows stay NaN unless re-triangulated).
        info: :class:`ProjectiveBAInfo`.
    """
    t0 = time.perf_counter()
    opts = options or ProjectiveBAOptions()
    with SingleThreadedBLAS(opts.single_threaded_blas):
        P, X, info = _bundle_adjust(P, X, obs_view, obs_track, obs_xy, opts, obs_mask)
    info.seconds = time.perf_counter() - t0
    return P, X, info


def _bundle_adjust(P, X, obs_view, obs_track, obs_xy, opts: ProjectiveBAOptions, obs_mask):
    t0 = time.perf_counter()
    P = np.asarray(P, dtype=float)
    n = len(P)
    P = normalize_rows(P.reshape(n, 12)).reshape(n, 3, 4)
    X = np.array(X, dtype=float, copy=True)
    n_tracks = len(X)
    norm = np.linalg.norm(X, axis=1)
    finite = np.isfinite(norm) & (norm > 0)
    X[~finite] = np.nan  # no point (NaN or all-zero row): left out
    X[finite] /= norm[finite, None]
    obs_view = np.asarray(obs_view, dtype=np.intp)
    obs_track = np.asarray(obs_track, dtype=np.intp)
    obs_xy = np.asarray(obs_xy, dtype=float)
    mask = None if obs_mask is None else np.asarray(obs_mask, dtype=bool)

    history: list[float] = []
    st = _build_structure(n, X, obs_view, obs_track, obs_xy, mask, opts.huber_delta)
    Xl = X[st.tracks]
    P, Xl, it, acc, converged, why = _levenberg_marquardt(P, Xl, st, opts, opts.max_iterations,
                                                          history)
    X[st.tracks] = Xl
    initial_cost = history[0] if history else 0.0
    logger.debug("projective BA: %d iterations (%d accepted), cost %.6g -> %.6g, %s",
                 it, acc, initial_cost, history[-1] if history else 0.0, why)
    n_retri = 0
    if opts.retriangulate:
        use = np.all(np.isfinite(obs_xy), axis=1)
        if mask is not None:
            use &= mask
        X_tri, ok = triangulate_tracks(P, obs_view, obs_track, obs_xy, n_tracks,
                                       opts.triangulation, use)
        X_tri[~ok] = np.nan
        c_old = _track_costs(P, X, obs_view, obs_track, obs_xy, use, n_tracks, opts)
        c_new = _track_costs(P, X_tri, obs_view, obs_track, obs_xy, use, n_tracks, opts)
        take = ok & ~(c_old <= c_new)
        n_retri = int(take.sum())
        X[take] = X_tri[take]
        # Nothing re-triangulated after a converged LM: the refinement would start where it
        # stopped.  Otherwise refine; the structure is rebuilt only if new tracks joined.
        if opts.refine_iterations > 0 and (n_retri > 0 or not converged):
            in_st = np.zeros(n_tracks, dtype=bool)
            in_st[st.tracks] = True
            if np.any(take & ~in_st):
                st = _build_structure(n, X, obs_view, obs_track, obs_xy, mask, opts.huber_delta)
            Xl = X[st.tracks]
            P, Xl, it2, acc2, _, _ = _levenberg_marquardt(P, Xl, st, opts,
                                                          opts.refine_iterations, history)
            X[st.tracks] = Xl
            it, acc = it + it2, acc + acc2
    residuals = _residuals(P, X, obs_view, obs_track, obs_xy, opts.min_depth)
    info = ProjectiveBAInfo(
        iterations=it,
        initial_cost=initial_cost,
        final_cost=history[-1] if history else 0.0,
        cost_history=history,
        residuals=residuals,
        seconds=time.perf_counter() - t0,
        converged=converged,
        accepted_iterations=acc,
        n_observations_used=len(st.sel),
        n_tracks_used=len(st.tracks),
        n_retriangulated=n_retri,
        termination=why,
    )
    return P, X, info
