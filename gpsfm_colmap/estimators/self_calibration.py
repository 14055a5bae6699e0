"""Self-calibration: upgrade a projective reconstruction to a metric one.

Given projective cameras ``P_i`` (pixel coordinates, ``x ~ P_i X``) and points ``X`` in an
arbitrary projective frame, find the 4×4 homography ``H`` such that ``P_i H = λ_i K_i [R_i | t_i]``
with every ``K_i`` of the form ``[[f, 0, u0], [0, f, v0], [0, 0, 1]]`` (zero skew, unit aspect
ratio, principal point ``(u0, v0)`` given), focal lengths shared within a camera group.

The method is the absolute dual quadric ``Q∞* = H diag(1, 1, 1, 0) Hᵀ`` whose images are the dual
images of the absolute conic ``ω*_i = P_i Q∞* P_iᵀ ∝ K_i K_iᵀ`` (Hartley & Zisserman ch. 19;
Pollefeys et al., "Self-calibration and metric reconstruction in spite of varying and unknown
internal camera parameters", IJCV 1999 and the linear variant of Pollefeys, Van Gool et al. 2002):

1. every camera is pre-normalised by a guess ``K0_i = [[f0, 0, u0], [0, f0, v0], [0, 0, 1]]``
   (``f0 = max(w, h)``), so that the sought ``K0⁻¹ K_i`` is ``diag(g, g, 1)`` with ``g`` of order 1;
2. start values: the linear estimate of ``Q∞*`` (10 unknowns, 4 linear constraints per image:
   ``ω12 = ω13 = ω23 = 0``, ``ω11 = ω22``, plus down-weighted ``ω11 ≈ ω33``) made rank 3 / PSD,
   and, for a grid of focal lengths of a reference camera, the linear least-squares plane at
   infinity given that focal;
3. non-linear refinement (``scipy.optimize.least_squares``) of the plane at infinity (3), the
   reference camera's calibration and one focal per camera group, minimising the deviation of every
   ``K_i`` (RQ of ``P_i H``) from the constraints, plus a weak log-prior on the focal where the
   database has a real prior; the best candidate (lowest cost among those with the best cheirality)
   wins;
4. cheirality: cameras are sign-normalised (``det M_i > 0``) and the world reflected if most points
   are behind most cameras; the gauge is fixed by putting the camera centroid at the origin and the
   median camera distance from it at 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..log import logger

__all__ = [
    "SelfCalibrationOptions",
    "SelfCalibrationResult",
    "self_calibrate",
    "decompose_cameras",
    "rq3",
    "canonical_frame",
    "reference_permutation",
    "cheirality_fraction",
    "metric_frame",
]


@dataclass
class SelfCalibrationOptions:
    """Options of :func:`self_calibrate`."""

    #: Weight of the residual ``log(f_c / f_prior_c)`` for camera groups with a real focal prior
    #: (the constraint residuals are relative errors of K entries, so 0.1 means a 10 % focal
    #: deviation costs as much as a 1 % skew in one image).
    prior_weight: float = 0.1
    #: Weights of the per-image constraint residuals (relative to the image's focal length).
    skew_weight: float = 1.0
    aspect_weight: float = 1.0
    principal_point_weight: float = 1.0
    #: Weight of ``log(f_i / f_group)`` that ties images of one camera group together.
    shared_focal_weight: float = 1.0
    #: Weight of the soft ``ω11 ≈ ω33`` / ``ω22 ≈ ω33`` rows in the linear ADQ estimate
    #: (Pollefeys' 1/9 relative to the hard rows).
    linear_soft_weight: float = 1.0 / 9.0
    #: Focal grid for start values, as multiples of max(width, height) of the reference camera.
    focal_grid_min: float = 0.2
    focal_grid_max: float = 5.0
    focal_grid_size: int = 25
    #: How many of the best start values are refined non-linearly.
    num_refined_candidates: int = 4
    #: ``scipy.optimize.least_squares`` settings.
    max_nfev: int = 80
    loss: str = "linear"
    ftol: float = 1e-12
    xtol: float = 1e-12
    gtol: float = 1e-12
    #: Candidates whose cheirality fraction is this much below the best are discarded.
    cheirality_slack: float = 0.05
    #: Points with ``|T| <= at_infinity_tol * ||X||`` after the upgrade are returned as NaN.
    at_infinity_tol: float = 1e-10
    #: ``info["ok"]`` is False (and a warning logged) when the RMS of the constraint residuals
    #: (relative skew / aspect / principal point / focal deviations) exceeds this, or when fewer
    #: than ``min_cheirality`` of the observations are in front: the projective input then has
    #: no consistent metric interpretation (typically a broken projective reconstruction).
    max_residual_rms: float = 0.05
    min_cheirality: float = 0.9
    #: When no consistent upgrade is found: also offer the unrefined upgrades for these fixed
    #: focal lengths (multiples of max(width, height), most plausible first; fields of view of
    #: about 80° to 25°) as alternatives — after the one for a real focal prior, if any.
    fallback_focals: tuple[float, ...] = (1.2, 0.85, 1.7, 0.6, 2.4)


@dataclass
class SelfCalibrationResult:
    """Metric upgrade of a projective reconstruction.

    ``H`` (4, 4): metric cameras ``P_i H``, metric points ``H⁻¹ X``.
    ``K`` (n, 3, 3), ``R`` (n, 3, 3) proper rotations (world→camera, COLMAP's cam_from_world),
    ``t`` (n, 3): ``P_i H ∝ K_i [R_i | t_i]``.
    ``X`` (m, 3) metric points, NaN rows where the input was NaN or maps to infinity.
    ``focal`` (n_cameras,): refined focal length per camera group (pixels).
    ``method``, ``reliable``, ``alternatives``: see the fields; ``info``: diagnostics (cost,
    residuals, candidates tried, cheirality fractions, ...).
    """

    H: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    focal: np.ndarray
    #: How the upgrade was found: "linear_adq", "focal_grid:<f>px", "fixed_focal:<f>px", ...
    method: str = ""
    #: The calibration constraints fit and the points lie in front of the cameras; when False
    #: the caller ranks ``alternatives`` on the images.
    reliable: bool = True
    #: Other upgrades, best first, when this one is not reliable (each with reliable=False).
    alternatives: list["SelfCalibrationResult"] = field(default_factory=list)
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# small batched linear-algebra helpers


def rq3(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched RQ decomposition ``M = K R`` of ``(n, 3, 3)`` matrices.

    ``K`` upper triangular with a positive diagonal, ``R`` orthogonal (``det R = sign det M``).
    scipy.linalg.rq is not batched, so this uses one batched ``np.linalg.qr`` of the flipped
    transpose: with J the exchange matrix, ``(J M)ᵀ = Q̃ R̃`` gives ``M = (J R̃ᵀ J)(J Q̃ᵀ)``.
    """
    M = np.asarray(M, dtype=float)
    J = np.eye(3)[::-1]
    Qt, Rt = np.linalg.qr(np.swapaxes(J @ M, -1, -2))
    K = J @ np.swapaxes(Rt, -1, -2) @ J
    R = J @ np.swapaxes(Qt, -1, -2)
    D = np.sign(np.diagonal(K, axis1=-2, axis2=-1))
    D[D == 0] = 1.0
    K = K * D[..., None, :]  # K D
    R = D[..., :, None] * R  # D R
    return K, R


def decompose_cameras(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decompose metric cameras ``P_i ∝ K_i [R_i | t_i]``.

    ``P`` (n, 3, 4) → ``K`` (n, 3, 3) with ``K[2, 2] = 1`` and a positive diagonal, ``R`` (n, 3, 3)
    proper rotations, ``t`` (n, 3).  The sign of each ``P_i`` is chosen so that ``det M_i > 0``;
    points are in front of camera i iff the third coordinate of ``[R_i | t_i] X`` is positive.
    """
    P = np.asarray(P, dtype=float)
    s = np.sign(np.linalg.det(P[:, :, :3]))
    s[s == 0] = 1.0
    P = P * s[:, None, None]
    Kraw, R = rq3(P[:, :, :3])
    t = np.linalg.solve(Kraw, P[:, :, 3:4])[..., 0]
    K = Kraw / Kraw[:, 2:3, 2:3]
    return K, R, t


def _null_vectors(P: np.ndarray) -> np.ndarray:
    """Camera centres (right null vectors) of ``(n, 3, 4)`` cameras, ``(n, 4)`` unit vectors."""
    _, _, Vt = np.linalg.svd(P)
    return Vt[:, -1, :]


def _sym_basis() -> np.ndarray:
    """The 10 symmetric 4×4 basis matrices, ``(10, 4, 4)``."""
    E = []
    for a in range(4):
        for b in range(a, 4):
            e = np.zeros((4, 4))
            e[a, b] = e[b, a] = 1.0
            E.append(e)
    return np.array(E)


# ---------------------------------------------------------------------------------------------
# linear estimates


def _linear_adq(Pn: np.ndarray, soft_weight: float, n_reweight: int = 2) -> np.ndarray:
    """Linear estimate of the absolute dual quadric from pre-normalised cameras.

    ``Pn`` (n, 3, 4) with ``K ≈ diag(g, g, 1)``.  Hard rows ``ω12, ω13, ω23, ω11 − ω22`` and soft
    rows ``ω11 − ω33, ω22 − ω33`` (weight ``soft_weight``), each image's rows divided by its
    ``ω33`` of the previous pass (Pollefeys et al. 2002).  Returns ``Q`` (4, 4) symmetric, not yet
    rank-3, signed so that most ``ω33`` are positive.
    """
    E = _sym_basis()
    C = np.einsum("iak,ukl,ibl->iabu", Pn, E, Pn)  # (n, 3, 3, 10): ω_i[a, b] coefficients
    rows = np.stack(
        [
            C[:, 0, 1],
            C[:, 0, 2],
            C[:, 1, 2],
            C[:, 0, 0] - C[:, 1, 1],
            soft_weight * (C[:, 0, 0] - C[:, 2, 2]),
            soft_weight * (C[:, 1, 1] - C[:, 2, 2]),
        ],
        axis=1,
    )  # (n, 6, 10)
    nu = np.ones(len(Pn))
    q = None
    for _ in range(n_reweight + 1):
        A = (rows / nu[:, None, None]).reshape(-1, 10)
        _, _, Vt = np.linalg.svd(A, full_matrices=False)
        q = Vt[-1]
        w33 = C[:, 2, 2] @ q
        med = np.median(np.abs(w33))
        if not np.isfinite(med) or med == 0:
            break
        nu = np.maximum(np.abs(w33), 1e-3 * med)
        nu = nu / np.median(nu)
    # sign: ω*_i = P_i Q P_iᵀ is PSD for the true Q, so its ω33 are positive
    if np.median(C[:, 2, 2] @ q) < 0:
        q = -q
    return np.einsum("u,ukl->kl", q, E)


def _plane_from_adq(Q: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Plane at infinity ``p`` and reference focal from a linear ``Q`` in the canonical frame.

    In the canonical frame (``P_0 = [I | 0]``) ``Q = [[ω0, −ω0 p], [−pᵀω0, pᵀω0 p]]``.  ``Q`` is
    first made rank 3 and PSD: its 3 largest eigenvalues are kept (clamped to positive).
    """
    lam, V = np.linalg.eigh(Q)
    lam3 = np.maximum(lam[1:], 1e-9 * max(lam[-1], 1e-300))
    V3 = V[:, 1:]
    Qr = (V3 * lam3) @ V3.T
    w0 = Qr[:3, :3]
    try:
        p = -np.linalg.solve(w0, Qr[:3, 3])
    except np.linalg.LinAlgError:
        return None
    if w0[2, 2] <= 0:
        return None
    g2 = 0.5 * (w0[0, 0] + w0[1, 1]) / w0[2, 2]
    if not np.isfinite(g2) or g2 <= 0 or not np.all(np.isfinite(p)):
        return None
    return p, float(np.sqrt(g2))


def _plane_given_focal(Pc: np.ndarray, g: float) -> np.ndarray | None:
    """Least-squares plane at infinity given the reference camera's focal ``g`` (normalised).

    ``Pc`` (n, 3, 4) canonical cameras (``Pc[0] = [I | 0]``), ``ω0 = diag(g², g², 1)``.  With
    ``P_i = [A_i | a_i]``, ``q = ω0 p`` and ``r = pᵀ ω0 p`` (treated as free), ``ω_i = A ω0 Aᵀ −
    A q aᵀ − a qᵀ Aᵀ + r a aᵀ`` is linear in ``(q, r)``; the 4 hard constraints of every other image
    give a linear least-squares problem.  Returns ``p`` (3,).
    """
    A, a = Pc[1:, :, :3], Pc[1:, :, 3]
    w0 = np.diag([g * g, g * g, 1.0])
    W = A @ w0 @ np.swapaxes(A, 1, 2)  # (n-1, 3, 3)
    # d ω[u, v] / d q_k = -(A[u, k] a[v] + a[u] A[v, k])
    Cq = -(A[:, :, None, :] * a[:, None, :, None] + a[:, :, None, None] * A[:, None, :, :])
    Cr = a[:, :, None] * a[:, None, :]
    # the 4 hard constraints c(ω) = [ω01, ω02, ω12, ω00 − ω11]
    def c(S):  # (n-1, 3, 3[, k]) -> (n-1, 4[, k])
        return np.stack([S[:, 0, 1], S[:, 0, 2], S[:, 1, 2], S[:, 0, 0] - S[:, 1, 1]], axis=1)

    M = np.concatenate([c(Cq), c(Cr)[..., None]], axis=2)  # (n-1, 4, 4)
    b = -c(W)
    nu = np.ones(len(A))
    sol = None
    for _ in range(2):
        sol, *_ = np.linalg.lstsq((M / nu[:, None, None]).reshape(-1, 4),
                                  (b / nu[:, None]).ravel(), rcond=None)
        q, r = sol[:3], sol[3]
        w33 = W[:, 2, 2] + (Cq[:, 2, 2] @ q) + r * Cr[:, 2, 2]
        med = np.median(np.abs(w33))
        if not np.isfinite(med) or med == 0:
            break
        nu = np.maximum(np.abs(w33), 1e-3 * med)
    if sol is None or not np.all(np.isfinite(sol)):
        return None
    return np.linalg.solve(w0, sol[:3])


# ---------------------------------------------------------------------------------------------
# non-linear refinement


class _Problem:
    """The non-linear self-calibration cost over ``θ = [p (3), α, s, u, v, log g (n_free)]``.

    Reference calibration ``K_ref = [[g e^α, g s, g u], [0, g e^-α, g v], [0, 0, 1]]`` with ``g``
    the reference group's focal; upgrade ``H = [[K_ref, 0], [−pᵀ K_ref, 1]]`` in the canonical
    frame; metric ``M_i = (A_i − a_i pᵀ) K_ref`` whose RQ gives ``K_i``.  Residuals per image:
    skew, aspect and principal point relative to the focal, and ``log f_i − log g_{c(i)}`` for
    images of groups with a focal parameter; per group with a prior: ``log g_c − log prior_c``.

    Only the reference group and groups of ≥ 2 images carry a focal parameter: a single-image
    group's focal is that image's ``f_i`` (its tie residual would be identically 0), which keeps
    the problem small for per-image cameras.
    """

    def __init__(self, Pc, cam, n_cam, log_prior, opt: SelfCalibrationOptions):
        self.A = Pc[:, :, :3]
        self.a = Pc[:, :, 3]
        self.cam = cam
        self.n_cam = n_cam
        self.c0 = cam[0]
        self.log_prior = log_prior
        self.opt = opt
        count = np.bincount(cam, minlength=n_cam)
        free = (count >= 2) | (np.arange(n_cam) == self.c0)
        #: group → index of its focal in θ[7:] (-1: none)
        self.param_of = np.full(n_cam, -1)
        self.param_of[free] = np.arange(free.sum())
        self.n_free = int(free.sum())
        self.tied = self.param_of[cam] >= 0  # images tied to a group focal parameter
        # the one image of each single-image group (for its prior)
        self.single_image = np.full(n_cam, -1)
        single = (count == 1) & ~free
        self.single_image[cam[np.isin(cam, np.flatnonzero(single))]] = np.flatnonzero(
            np.isin(cam, np.flatnonzero(single)))
        self.prior_groups = np.flatnonzero(np.isfinite(log_prior) & (count > 0))

    @property
    def n_params(self) -> int:
        return 7 + self.n_free

    def K_ref(self, theta):
        """(..., 3, 3) reference calibration of θ (..., n_params)."""
        theta = np.asarray(theta, dtype=float)
        alpha, s, u, v = np.moveaxis(theta[..., 3:7], -1, 0)
        g = np.exp(theta[..., 7 + self.param_of[self.c0]])
        K = np.zeros(theta.shape[:-1] + (3, 3))
        K[..., 0, 0] = g * np.exp(alpha)
        K[..., 0, 1] = g * s
        K[..., 0, 2] = g * u
        K[..., 1, 1] = g * np.exp(-alpha)
        K[..., 1, 2] = g * v
        K[..., 2, 2] = 1.0
        return K

    def H(self, theta):
        Kr = self.K_ref(theta)
        p = theta[:3]
        H = np.zeros((4, 4))
        H[:3, :3] = Kr
        H[3, :3] = -p @ Kr
        H[3, 3] = 1.0
        return H

    def K_all(self, theta):
        """(..., n, 3, 3) calibration of every image for θ (..., n_params)."""
        theta = np.asarray(theta, dtype=float)
        Kr = self.K_ref(theta)[..., None, :, :]
        M = (self.A - self.a[:, :, None] * theta[..., None, None, :3]) @ Kr
        K, _ = rq3(M)
        return K / K[..., 2:3, 2:3]

    def group_log_focal(self, theta, logf=None):
        """``(..., n_cam)`` log focal per group (normalised units) for θ (..., n_params), NaN
        for groups without images."""
        theta = np.asarray(theta, dtype=float)
        if logf is None:
            K = self.K_all(theta)
            logf = np.log(np.abs(0.5 * (K[..., 0, 0] + K[..., 1, 1])))
        out = np.full(theta.shape[:-1] + (self.n_cam,), np.nan)
        free = self.param_of >= 0
        out[..., free] = theta[..., 7 + self.param_of[free]]
        single = self.single_image >= 0
        out[..., single] = logf[..., self.single_image[single]]
        return out

    def residuals(self, theta):
        """(..., r) residuals of θ (..., n_params): one θ, or a batch of them in one pass
        (:meth:`jacobian`)."""
        o = self.opt
        theta = np.asarray(theta, dtype=float)
        K = self.K_all(theta)
        fx, fy = K[..., 0, 0], K[..., 1, 1]
        f = 0.5 * (fx + fy)
        with np.errstate(divide="ignore", invalid="ignore"):
            logf = np.log(np.abs(f))
        logg = self.group_log_focal(theta, logf)
        pg = self.prior_groups
        r = [
            o.skew_weight * K[..., 0, 1] / f,
            o.aspect_weight * (fx - fy) / f,
            o.principal_point_weight * K[..., 0, 2] / f,
            o.principal_point_weight * K[..., 1, 2] / f,
            # ties the images of a group to its focal
            o.shared_focal_weight * (logf[..., self.tied] - logg[..., self.cam[self.tied]]),
            o.prior_weight * (logg[..., pg] - self.log_prior[pg]),
        ]
        out = np.concatenate(r, axis=-1)
        return np.where(np.isfinite(out), out, 1e3)

    def jacobian(self, theta):
        """(r, n_params) forward-difference Jacobian at θ, as ``least_squares(jac="2-point")``
        computes it (scipy's step √eps·sign(θ)·max(1, |θ|), divided by the step as
        represented), but with every perturbed θ in one batched :meth:`residuals` call: scipy
        calls the residuals once per parameter, and that Python overhead was 8.9 s of a
        broken 32-image cluster's 42.7 s (47,798 calls).  Equal to scipy's bit for bit
        (tests/test_self_calibration.py)."""
        theta = np.asarray(theta, dtype=float)
        h = np.sqrt(np.finfo(float).eps) * np.where(theta >= 0, 1.0, -1.0) * np.maximum(
            1.0, np.abs(theta))
        rows = np.repeat(theta[None], theta.size + 1, axis=0)
        idx = np.arange(theta.size)
        rows[idx + 1, idx] = theta + h
        f = self.residuals(rows)                    # row 0: θ itself
        dx = (theta + h) - theta
        return ((f[1:] - f[0]) / dx[:, None]).T

    def initial_theta(self, p, g_ref):
        """Start vector from a plane ``p`` and the reference focal: group focals from the data."""
        theta = np.zeros(self.n_params)
        theta[:3] = p
        theta[7 + self.param_of[self.c0]] = np.log(g_ref)
        K = self.K_all(theta)
        f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            logf = np.log(np.abs(f))
        for c in np.flatnonzero(self.param_of >= 0):
            if c == self.c0:
                continue
            sel = (self.cam == c) & np.isfinite(logf)
            theta[7 + self.param_of[c]] = np.median(logf[sel]) if sel.any() else 0.0
        return theta


def _focal_text(focal: np.ndarray) -> str:
    """The focal lengths for the log: one per database camera, or a summary of many."""
    f = np.asarray(focal, dtype=float)
    f = f[np.isfinite(f)]
    if f.size == 1:
        return f"focal length {f[0]:.1f} px (one camera)"
    if f.size <= 8:
        return f"focal length per camera ({f.size} cameras): " + ", ".join(
            f"{v:.1f}" for v in f) + " px"
    return (f"focal lengths of {f.size} cameras: median {np.median(f):.1f} px, "
            f"{f.min():.1f} to {f.max():.1f} px")


def start_text(name: str) -> str:
    """The start value a refinement began from, in words (``linear_adq``, ``focal_grid:Npx``)."""
    if name.startswith("focal_grid:"):
        return "a focal-length guess of " + name.split(":", 1)[1].replace("px", " px")
    if name.startswith("fixed_focal:"):
        return "a fixed focal length of " + name.split(":", 1)[1].replace("px", " px")
    if name.startswith("linear"):
        return "the linear estimate of the absolute dual quadric"
    return name


def cheirality_fraction(Pm: np.ndarray, Xm: np.ndarray, obs: tuple | None) -> float:
    """Fraction of (camera, point) pairs with positive depth, ``Pm`` (n, 3, 4) metric, ``Xm``
    (m, 4) metric homogeneous; over the observations when ``obs`` is given, else over all pairs."""
    s = np.sign(np.linalg.det(Pm[:, :, :3]))
    s[s == 0] = 1.0
    ok = np.all(np.isfinite(Xm), axis=1) & (np.abs(Xm[:, 3]) > 0)
    if obs is None:
        d = (Pm[:, 2, :] * s[:, None]) @ Xm[ok].T  # (n, m_ok)
        d = d * np.sign(Xm[ok, 3])[None, :]
        return float(np.mean(d > 0)) if d.size else 1.0
    ii, jj = obs
    keep = ok[jj]
    ii, jj = ii[keep], jj[keep]
    if ii.size == 0:
        return 1.0
    d = np.einsum("ok,ok->o", Pm[ii, 2, :] * s[ii, None], Xm[jj]) * np.sign(Xm[jj, 3])
    return float(np.mean(d > 0))


def _check_inputs(P, X, principal_points, image_sizes, camera_index, focal_prior):
    """Validated inputs of :func:`self_calibrate` as float / int arrays.

    Returns ``(P (n, 3, 4), X (m, 4), sizes (n, 2), pp (n, 2), cam (n,), n_cam, prior
    (n_cam,))``: principal points default to the image centres, ``cam`` to one camera per image,
    ``prior`` to NaN (no prior).  Raises ``ValueError`` on wrong shapes.
    """
    P = np.asarray(P, dtype=float)
    X = np.asarray(X, dtype=float)
    n = P.shape[0]
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise ValueError(f"P must be (n, 3, 4), got {P.shape}")
    if X.ndim != 2 or X.shape[1] != 4:
        raise ValueError(f"X must be (m, 4), got {X.shape}")
    if n < 2:
        raise ValueError("self-calibration needs at least 2 cameras")
    sizes = np.asarray(image_sizes, dtype=float).reshape(n, 2)
    pp = (sizes / 2.0) if principal_points is None else np.asarray(principal_points, float)
    pp = pp.reshape(n, 2)
    cam = np.arange(n) if camera_index is None else np.asarray(camera_index, dtype=int).ravel()
    if cam.shape != (n,) or cam.min() < 0:
        raise ValueError("camera_index must be (n,) non-negative ints")
    n_cam = int(cam.max()) + 1
    prior = np.full(n_cam, np.nan) if focal_prior is None else np.asarray(focal_prior, float)
    prior = prior.ravel()
    if prior.shape != (n_cam,):
        raise ValueError(f"focal_prior must be ({n_cam},), got {prior.shape}")
    if n < 3:
        logger.warning("self-calibration from %d images is unreliable (needs >= 3)", n)
    return P, X, sizes, pp, cam, n_cam, prior


def reference_permutation(n: int, obs_image_index, obs_point_index):
    """The reference image (canonical frame ``P_ref = [I | 0]``): the most observed one.

    Returns ``(ref, perm (n,), inv_perm (n,), obs)``: ``perm`` puts ``ref`` first (``P[perm]``),
    ``inv_perm`` undoes it, ``obs`` is ``(image index in the permuted order (n_obs,), point index
    (n_obs,))`` or None without observations.
    """
    ref = 0
    obs = None
    if obs_image_index is not None and obs_point_index is not None:
        obs_i = np.asarray(obs_image_index, int)
        obs = (obs_i, np.asarray(obs_point_index, int))
        if obs_i.size:
            ref = int(np.argmax(np.bincount(obs_i, minlength=n)))
    perm = np.r_[ref, np.delete(np.arange(n), ref)]
    inv_perm = np.argsort(perm)
    if obs is not None:
        obs = (inv_perm[obs[0]], obs[1])
    return ref, perm, inv_perm, obs


def _prenormalise(P, sizes, pp, cam, n_cam, prior):
    """Step 1: pre-normalise by ``K0_i = [[f0, 0, u0], [0, f0, v0], [0, 0, 1]]``, f0 = max(w, h).

    Returns ``(Pn (n, 3, 4) = K0_i⁻¹ P_i of unit Frobenius norm, f0 (n,), f0_cam (n_cam,) the f0
    of each group's first image, log_prior (n_cam,) = log(prior / f0_cam), NaN without prior)``.
    """
    n = P.shape[0]
    f0 = sizes.max(axis=1)
    K0 = np.zeros((n, 3, 3))
    K0[:, 0, 0] = K0[:, 1, 1] = f0
    K0[:, :2, 2] = pp
    K0[:, 2, 2] = 1.0
    Pn = np.linalg.solve(K0, P)
    Pn /= np.linalg.norm(Pn, axis=(1, 2), keepdims=True)
    # focal priors in units of the group's f0 (f0 of its first image)
    f0_cam = np.array([f0[cam == c][0] if np.any(cam == c) else np.nan for c in range(n_cam)])
    with np.errstate(invalid="ignore", divide="ignore"):
        log_prior = np.log(prior / f0_cam)
    return Pn, f0, f0_cam, log_prior


def canonical_frame(Pn: np.ndarray, X: np.ndarray):
    """The canonical frame ``A = [Pn_0; C_0ᵀ]`` so that ``Pn_0 A⁻¹ = [I | 0]``.

    Returns ``(Pc (n, 3, 4) = Pn A⁻¹ of unit norm, Pc_0 = [I | 0] exactly, Xc (m, 4) = X Aᵀ,
    Ainv (4, 4))``.
    """
    C0 = _null_vectors(Pn[:1])[0]
    Afr = np.vstack([Pn[0], C0])
    Ainv = np.linalg.inv(Afr)
    Pc = Pn @ Ainv
    Pc /= np.linalg.norm(Pc, axis=(1, 2), keepdims=True)
    Pc[0] = np.hstack([np.eye(3), np.zeros((3, 1))])  # exact by construction up to rounding
    Xc = X @ Afr.T  # points in the canonical frame
    return Pc, Xc, Ainv


def _start_values(prob: _Problem, Pc, f0, log_prior, opt: SelfCalibrationOptions):
    """Step 2: start values ``θ`` and which of them to refine.

    The linear absolute dual quadric ``Q∞*`` made rank 3 and, for a grid of reference focal
    lengths ``g`` (multiples of ``f0``, plus the prior's), the plane at infinity given ``g``.
    Returns ``(starts [(name, θ (n_params,))], start_costs (n_starts,), chosen)``: ``chosen``
    indexes the linear starts and the ``num_refined_candidates`` cheapest grid starts.
    """
    cam = prob.cam
    starts: list[tuple[str, np.ndarray]] = []
    Q = _linear_adq(Pc, opt.linear_soft_weight)
    res = _plane_from_adq(Q)
    if res is not None:
        starts.append(("linear_adq", prob.initial_theta(*res)))
    grid = np.geomspace(opt.focal_grid_min, opt.focal_grid_max, opt.focal_grid_size)
    if np.isfinite(log_prior[cam[0]]):
        grid = np.append(grid, np.exp(log_prior[cam[0]]))
    for g in grid:
        p = _plane_given_focal(Pc, g)
        if p is not None:
            starts.append((f"focal_grid:{g * f0[0]:.0f}px", prob.initial_theta(p, g)))
    if not starts:
        raise RuntimeError("self-calibration: no start value could be computed")
    start_costs = np.array([0.5 * np.sum(prob.residuals(th) ** 2) for _, th in starts])
    order = np.argsort(start_costs)
    # always refine the linear ADQ starts, plus the best grid starts
    chosen = [i for i in order if starts[i][0].startswith("linear")]
    chosen += [i for i in order if i not in chosen][: opt.num_refined_candidates]
    return starts, start_costs, chosen


def _refine_candidates(prob: _Problem, starts, start_costs, chosen, Pc, Xc, obs,
                       opt: SelfCalibrationOptions) -> list[dict]:
    """Step 3: refine each chosen start (``least_squares``) and measure its cheirality.

    ``Pc`` (n, 3, 4), ``Xc`` (m, 4) in the canonical frame.  Returns one dict per successful
    refinement: name, theta (n_params,), cost, nfev, cheirality (fraction in front, a reflection
    being free), start_cost.  Raises ``RuntimeError`` when every refinement failed.
    """
    candidates = []
    for i in chosen:
        name, th0 = starts[i]
        try:
            sol = least_squares(prob.residuals, th0, jac=prob.jacobian, method="trf",
                                loss=opt.loss,
                                max_nfev=opt.max_nfev, ftol=opt.ftol, xtol=opt.xtol,
                                gtol=opt.gtol, x_scale="jac")
        except (ValueError, np.linalg.LinAlgError) as e:  # pragma: no cover - defensive
            logger.debug("self-calibration start %s failed: %s", name, e)
            continue
        Hc = prob.H(sol.x)
        Pm = Pc @ Hc
        Xm = np.linalg.solve(Hc, Xc.T).T
        frac = cheirality_fraction(Pm, Xm, obs)
        frac = max(frac, 1.0 - frac)  # a reflection is free
        candidates.append(dict(name=name, theta=sol.x, cost=float(sol.cost), nfev=int(sol.nfev),
                               cheirality=frac, start_cost=float(start_costs[i])))
    if not candidates:
        raise RuntimeError("self-calibration: every refinement failed")
    return candidates


def _best_candidate(candidates: list[dict], opt: SelfCalibrationOptions) -> dict:
    """The lowest-cost candidate among those within ``cheirality_slack`` of the best cheirality."""
    best_frac = max(c["cheirality"] for c in candidates)
    ok = [c for c in candidates if c["cheirality"] >= best_frac - opt.cheirality_slack]
    return min(ok, key=lambda c: c["cost"])


def _upgrade(theta: np.ndarray, prob: _Problem, Ainv: np.ndarray, P: np.ndarray, X: np.ndarray,
             obs, opt: SelfCalibrationOptions):
    """Step 4: ``H`` in the input (pixel) frame with cheirality and the similarity gauge fixed
    (:func:`metric_frame`); ``Ainv`` (4, 4) the canonical frame."""
    return metric_frame(Ainv @ prob.H(theta), P, X, obs, opt.at_infinity_tol)


def metric_frame(H: np.ndarray, P: np.ndarray, X: np.ndarray, obs, at_infinity_tol: float):
    """A metric upgrade ``H`` (4, 4) of cameras ``P`` (n, 3, 4) and points ``X`` (m, 4) with
    cheirality and the similarity gauge fixed: mirrored when most observed points
    (``obs``: image index, point index; None: all pairs) lie behind their cameras, the camera
    centroid moved to the origin and the median camera distance from it scaled to 1.
    Returns ``(H (4, 4), K (n, 3, 3), R (n, 3, 3), t (n, 3), Xm (m, 3) metric points (NaN
    at infinity: ``|T| <= at_infinity_tol * ||X||``), cheirality fraction, reflected?, d the
    median camera distance that became 1)``.
    """
    H = H / np.linalg.norm(H)
    Pm = P @ H
    Xh = np.linalg.solve(H, X.T).T
    frac = cheirality_fraction(Pm, Xh, obs)
    reflected = frac < 0.5
    if reflected:
        H = H @ np.diag([-1.0, -1.0, -1.0, 1.0])
        Pm = P @ H
        Xh = np.linalg.solve(H, X.T).T
        frac = cheirality_fraction(Pm, Xh, obs)
    K, R, t = decompose_cameras(Pm)
    centres = -np.einsum("nji,nj->ni", R, t)
    c_bar = centres.mean(axis=0)
    d = float(np.median(np.linalg.norm(centres - c_bar, axis=1)))
    if not np.isfinite(d) or d <= 0:
        d = 1.0
    S = np.eye(4)
    S[:3, :3] *= d
    S[:3, 3] = c_bar
    H = H @ S
    Pm = P @ H
    K, R, t = decompose_cameras(Pm)
    Xh = np.linalg.solve(H, X.T).T
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.linalg.norm(Xh, axis=1)
        at_inf = ~(np.abs(Xh[:, 3]) > at_infinity_tol * scale)
        Xm = Xh[:, :3] / Xh[:, 3:4]
    Xm[at_inf | ~np.all(np.isfinite(Xh), axis=1)] = np.nan
    return H, K, R, t, Xm, frac, reflected, d


def _diagnostics(best: dict, candidates: list[dict], K, pp, r, frac, reflected, d) -> dict:
    """``info`` of the result: the winner, every candidate (without θ), cheirality, the RMS of
    skew / aspect / principal point (``K`` (n, 3, 3), ``pp`` (n, 2)) and of the residuals
    ``r``, the gauge scale ``d``."""
    fK = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    return dict(
        method=best["name"],
        cost=best["cost"],
        nfev=best["nfev"],
        candidates=[{k: v for k, v in c.items() if k != "theta"} for c in candidates],
        cheirality_fraction=frac,
        reflected=bool(reflected),
        rms_skew=float(np.sqrt(np.mean((K[:, 0, 1] / fK) ** 2))),
        rms_aspect=float(np.sqrt(np.mean(((K[:, 0, 0] - K[:, 1, 1]) / fK) ** 2))),
        rms_principal_point_px=float(np.sqrt(np.mean(np.sum((K[:, :2, 2] - pp) ** 2, axis=1)))),
        residual_rms=float(np.sqrt(np.mean(r ** 2))),
        scale_median_camera_distance=d,
    )


def _judge(info: dict, focal: np.ndarray, frac: float, reflected: bool, name: str, ref: int,
           opt: SelfCalibrationOptions) -> None:
    """Log the upgrade (``focal`` (n_cam,) px, cheirality fraction ``frac``, start ``name``) and
    set ``info["reference_image_index"]`` and ``info["ok"]``: the constraints fit to at most
    ``max_residual_rms`` and at least ``min_cheirality`` of the points lie in front."""
    logger.info("self-calibration: %s; %.1f %% of the observed points in front of their cameras%s; "
                "calibration constraints fit to RMS %.2g (%s %g); started from %s",
                _focal_text(focal), 100.0 * frac,
                " (after mirroring the upgrade: its sign is arbitrary, this is expected)"
                if reflected else "", info["residual_rms"],
                "consistent: at most" if info["residual_rms"] <= opt.max_residual_rms else
                "inconsistent: above", opt.max_residual_rms, start_text(name))
    info["reference_image_index"] = ref
    info["ok"] = bool(info["residual_rms"] <= opt.max_residual_rms
                      and frac >= opt.min_cheirality)
    if not info["ok"]:
        logger.warning("self-calibration found no consistent metric upgrade (constraint "
                       "residual RMS %.3g, %.0f %% of points in front): the projective "
                       "reconstruction is probably inconsistent", info["residual_rms"],
                       100 * frac)


def _alternatives(candidates: list[dict], theta: np.ndarray, upgrade, prob: _Problem, Pc, f0,
                  f0_cam, inv_perm, opt: SelfCalibrationOptions,
                  log_prior: np.ndarray | None = None) -> list[SelfCalibrationResult]:
    """The other upgrades, best first, for the caller to rank on the images (e.g. by a metric
    bundle adjustment on a few tracks): the other refined candidates, then the unrefined
    upgrades for the reference camera's real focal prior (when it has one) and for
    ``fallback_focals``.  ``upgrade(θ)`` is :func:`_upgrade` of this problem; ``inv_perm``
    (n,) puts K, R, t back in the input order; ``log_prior`` (n_cam,) as in
    :func:`_prenormalise`."""
    alternatives = []
    seen = [theta]
    for c in sorted(candidates, key=lambda c: c["cost"]):
        # refinements that converged to the same upgrade add nothing
        if any(np.allclose(c["theta"], th, rtol=1e-4, atol=1e-6) for th in seen):
            continue
        seen.append(c["theta"])
        H_c, K_c, R_c, t_c, X_c, *_ = upgrade(c["theta"])
        alternatives.append(SelfCalibrationResult(
            H=H_c, K=K_c[inv_perm], R=R_c[inv_perm], t=t_c[inv_perm], X=X_c,
            focal=np.exp(prob.group_log_focal(c["theta"])) * f0_cam,
            method=c["name"], reliable=False,
            info=dict(method=c["name"], cost=c["cost"], ok=False)))
    # An inconsistent projective reconstruction (e.g. a near-planar scene, whose projective
    # frame is poorly fixed by the images) pulls every refinement into one wrong minimum.
    # Unrefined upgrades for fixed focal lengths span the plausible range instead; the
    # caller's metric BA then refines the focal length from the images.
    fixed = list(opt.fallback_focals)
    if log_prior is not None and np.isfinite(log_prior[prob.cam[0]]):
        fixed.insert(0, float(np.exp(log_prior[prob.cam[0]])))  # a real prior (EXIF) first
    for g in fixed:
        p_g = _plane_given_focal(Pc, g)
        if p_g is None:
            continue
        th = prob.initial_theta(p_g, g)
        H_c, K_c, R_c, t_c, X_c, *_ = upgrade(th)
        alternatives.append(SelfCalibrationResult(
            H=H_c, K=K_c[inv_perm], R=R_c[inv_perm], t=t_c[inv_perm], X=X_c,
            focal=np.exp(prob.group_log_focal(th)) * f0_cam,
            method=f"fixed_focal:{g * f0[0]:.0f}px", reliable=False,
            info=dict(method=f"fixed_focal:{g * f0[0]:.0f}px", ok=False)))
    return alternatives


# ---------------------------------------------------------------------------------------------


def self_calibrate(
    P: np.ndarray,
    X: np.ndarray,
    principal_points: np.ndarray | None,
    image_sizes: np.ndarray,
    camera_index: np.ndarray | None = None,
    focal_prior: np.ndarray | None = None,
    options: SelfCalibrationOptions | None = None,
    *,
    obs_image_index: np.ndarray | None = None,
    obs_point_index: np.ndarray | None = None,
) -> SelfCalibrationResult:
    """Upgrade a projective reconstruction to a metric one.

    Args:
        P: (n, 3, 4) projective cameras in pixel coordinates, ``x ~ P_i X``.
        X: (m, 4) homogeneous points in the same frame (NaN rows allowed).
        principal_points: (n, 2) principal point per image in pixels; None → image centres.
        image_sizes: (n, 2) ``(width, height)`` per image.
        camera_index: (n,) int in ``0..n_cam-1``; images with one index share the focal length.
            None → one camera per image.
        focal_prior: (n_cam,) focal prior in pixels, NaN where there is no real prior (never pass
            COLMAP's default ``1.2·max(w, h)`` guess as a prior).  None → no priors.
        options: :class:`SelfCalibrationOptions`.
        obs_image_index, obs_point_index: (n_obs,) optional observations (image index, point
            index) used for the cheirality test; without them all (camera, point) pairs count.

    Returns:
        :class:`SelfCalibrationResult`.
    """
    opt = options or SelfCalibrationOptions()
    P, X, sizes, pp, cam, n_cam, prior = _check_inputs(
        P, X, principal_points, image_sizes, camera_index, focal_prior)
    # the reference image is permuted to the front, undone at the end
    ref, perm, inv_perm, obs = reference_permutation(P.shape[0], obs_image_index,
                                                      obs_point_index)
    P, sizes, pp, cam = P[perm], sizes[perm], pp[perm], cam[perm]
    Pn, f0, f0_cam, log_prior = _prenormalise(P, sizes, pp, cam, n_cam, prior)
    Pc, Xc, Ainv = canonical_frame(Pn, X)
    prob = _Problem(Pc, cam, n_cam, log_prior, opt)
    starts, start_costs, chosen = _start_values(prob, Pc, f0, log_prior, opt)
    candidates = _refine_candidates(prob, starts, start_costs, chosen, Pc, Xc, obs, opt)
    best = _best_candidate(candidates, opt)
    theta = best["theta"]

    def upgrade(theta: np.ndarray):
        return _upgrade(theta, prob, Ainv, P, X, obs, opt)

    H, K, R, t, Xm, frac, reflected, d = upgrade(theta)
    focal = np.exp(prob.group_log_focal(theta)) * f0_cam  # NaN for groups without images
    info = _diagnostics(best, candidates, K, pp, prob.residuals(theta), frac, reflected, d)
    _judge(info, focal, frac, reflected, best["name"], ref, opt)
    if not info["ok"]:
        info["alternatives"] = _alternatives(candidates, theta, upgrade, prob, Pc, f0, f0_cam,
                                             inv_perm, opt, log_prior)
    return SelfCalibrationResult(H=H, K=K[inv_perm], R=R[inv_perm], t=t[inv_perm], X=Xm,
                                 focal=focal, method=best["name"], reliable=info["ok"],
                                 alternatives=list(info.get("alternatives", [])), info=info)

