"""The metric upgrade of a projective reconstruction whose intrinsics are known.

With every ``K_i`` known, the upgrade ``P_i H ∝ K_i [R_i | t_i]`` needs only the plane at
infinity (3 unknowns; Hartley & Zisserman §19.5, the stratified upgrade), and every image
constrains it with five equations: in normalised coordinates ``P̃_i = K_i⁻¹ P_i`` and the
canonical frame of a reference image (``P̃_0 = [I | 0]``, ``H = [[I, 0], [−pᵀ, 1]]``), the
metric ``M_i = A_i − a_i pᵀ`` of ``P̃_i = [A_i | a_i]`` must be a multiple of a rotation, i.e.
``ω_i = M_i M_iᵀ ∝ I``: three zero off-diagonals and three equal diagonals.  There is no focal
search, no candidate to judge and no principal-point test: the upgrade of a cluster once the
component's cameras are calibrated (controllers.partitioned: calibrate once).

A projective reconstruction of a near-planar scene can hold views whose projective cameras
have no metric interpretation consistent with the others (the cause of an unreliable
self-calibration on oblique aerial surveys).  So the plane is found as a consensus: each
pair of images gives a candidate plane (linear least squares in ``q = p`` and ``r = pᵀp``
treated as free, as ``self_calibration`` does for a given focal), every candidate
and the all-images solution are scored by how many images they calibrate within
``max_view_error``, and the best is refined (``scipy.optimize.least_squares``, soft-L1) on the
images that agree.  The others are returned as inconsistent: the caller places them by
absolute pose on the model's points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from .self_calibration import (
    canonical_frame,
    metric_frame,
    reference_permutation,
    rq3,
)


@dataclass
class KnownCalibrationOptions:
    """Options of :func:`upgrade_with_calibration`."""

    #: An image agrees with the calibration when the calibration of its upgraded camera
    #: deviates from the known one by at most this: the RMS of skew, aspect and the principal
    #: point's offset (relative to the focal length) and of the log of the focal ratio.
    #: A consistent image of the surveys deviates by well under 1 %, one whose projective
    #: camera has no metric interpretation by tens of per cent.
    max_view_error: float = 0.05
    #: Points with ``|T| <= at_infinity_tol * ||X||`` after the upgrade are returned as NaN.
    at_infinity_tol: float = 1e-10
    #: Most residual evaluations of the refinement of the plane (scipy's least_squares).
    max_nfev: int = 50
    #: The most pairs of images whose planes are candidates (all of them up to 32 images).
    max_pairs: int = 500


@dataclass
class KnownCalibrationUpgrade:
    """The upgrade ``H`` (4, 4): ``P_i H ∝ K_i' [R_i | t_i]`` with ``K_i'`` close to the known
    ``K_i`` for the ``consistent`` images.

    ``R`` (n, 3, 3), ``t`` (n, 3) cam_from_world of every image (meaningful for the
    consistent ones), ``X`` (m, 3) metric points (NaN at infinity), ``view_error`` (n,) the
    RMS deviation of each image's upgraded calibration from its known one (relative units),
    ``consistent`` (n,) ``view_error <= max_view_error``; ``info``: diagnostics.
    """

    H: np.ndarray
    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    view_error: np.ndarray
    consistent: np.ndarray
    info: dict = field(default_factory=dict)


def _rows(Pc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The linear equations of every image in ``(q, r)``: ``M (n, 5, 4)``, ``b (n, 5)`` with
    ``M @ [q, r] = b`` for ``c(ω_i) = 0``, ``c(ω) = [ω01, ω02, ω12, ω00 − ω11, ω00 − ω22]`` and
    ``ω_i = A Aᵀ − A q aᵀ − a qᵀ Aᵀ + r a aᵀ`` (``Pc`` (n, 3, 4) canonical, normalised)."""
    A, a = Pc[:, :, :3], Pc[:, :, 3]
    W = A @ np.swapaxes(A, 1, 2)
    Cq = -(A[:, :, None, :] * a[:, None, :, None] + a[:, :, None, None] * A[:, None, :, :])
    Cr = a[:, :, None] * a[:, None, :]

    def c(S):  # (n, 3, 3[, k]) -> (n, 5[, k])
        return np.stack([S[:, 0, 1], S[:, 0, 2], S[:, 1, 2], S[:, 0, 0] - S[:, 1, 1],
                         S[:, 0, 0] - S[:, 2, 2]], axis=1)

    M = np.concatenate([c(Cq), c(Cr)[..., None]], axis=2)
    # each image's rows divided by its scale (ω of the plane p = 0), as the reweighting of
    # the linear self-calibration does
    scale = np.maximum(np.abs(W[:, 2, 2]) + np.abs(W[:, 0, 0]), 1e-12)
    return M / scale[:, None, None], -c(W) / scale[:, None]


def calibration_residuals(Pc: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(h, n, 5) each image's upgraded calibration against the identity for planes ``p``
    (h, 3): skew, aspect and the principal point's offset relative to the focal length, and
    the log of the focal length (``Pc`` (n, 3, 4) canonical, normalised: the known K is I);
    NaN or inf where a camera degenerates."""
    M = Pc[None, :, :, :3] - Pc[None, :, :, 3:4] * p[:, None, None, :]
    K, _ = rq3(M)
    K = K / K[..., 2:3, 2:3]
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    f = 0.5 * (fx + fy)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([K[..., 0, 1] / f, (fx - fy) / f, K[..., 0, 2] / f, K[..., 1, 2] / f,
                         np.log(np.abs(f))], axis=-1)


def view_errors(Pc: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(h, n) the RMS of :func:`calibration_residuals` per image (inf where not finite)."""
    with np.errstate(invalid="ignore", over="ignore"):
        e = np.sqrt(np.mean(calibration_residuals(Pc, p) ** 2, axis=-1))
    return np.where(np.isfinite(e), e, np.inf)


def upgrade_with_calibration(
    P: np.ndarray,
    X: np.ndarray,
    K: np.ndarray,
    options: KnownCalibrationOptions | None = None,
    *,
    obs_image_index: np.ndarray | None = None,
    obs_point_index: np.ndarray | None = None,
) -> KnownCalibrationUpgrade:
    """Upgrade a projective reconstruction with known intrinsics.

    Args:
        P: (n, 3, 4) projective cameras in pixel coordinates, ``x ~ P_i X``, n ≥ 2.
        X: (m, 4) homogeneous points in the same frame (NaN rows allowed).
        K: (n, 3, 3) the known calibration of each image.
        obs_image_index, obs_point_index: (n_obs,) observations (image index, point index)
            for the cheirality test; without them all (camera, point) pairs count.

    Returns:
        :class:`KnownCalibrationUpgrade`.
    """
    opt = options or KnownCalibrationOptions()
    P, X, K = (np.asarray(a, dtype=float) for a in (P, X, K))
    n = P.shape[0]
    if P.shape != (n, 3, 4) or K.shape != (n, 3, 3) or X.ndim != 2 or X.shape[1] != 4:
        raise ValueError(f"P (n, 3, 4), K (n, 3, 3), X (m, 4) expected, got {P.shape}, "
                         f"{K.shape}, {X.shape}")
    if n < 2:
        raise ValueError("an upgrade needs at least 2 cameras")
    ref, perm, inv_perm, obs = reference_permutation(n, obs_image_index, obs_point_index)
    Pn = np.linalg.solve(K[perm], P[perm])
    Pn /= np.linalg.norm(Pn, axis=(1, 2), keepdims=True)
    Pc, Xc, Ainv = canonical_frame(Pn, X)
    M, b = _rows(Pc[1:])
    # Candidates: the plane of each pair of images (one image's five equations have rank 3
    # in (q, r): a pair fixes the plane), and the least-squares plane of all of them.
    i, j = np.triu_indices(n - 1, k=1)
    if i.size > opt.max_pairs:  # (a fixed subset: the same planes every run)
        keep = np.random.default_rng(0).choice(i.size, opt.max_pairs, replace=False)
        i, j = i[np.sort(keep)], j[np.sort(keep)]
    Mp = np.concatenate([M[i], M[j]], axis=1)  # (pairs, 10, 4)
    bp = np.concatenate([b[i], b[j]], axis=1)
    sols = (np.linalg.pinv(Mp) @ bp[:, :, None])[:, :, 0]
    least_squares_plane = np.linalg.lstsq(M.reshape(-1, 4), b.ravel(), rcond=None)[0][:3]
    planes = np.vstack([sols[:, :3], least_squares_plane])
    planes = planes[np.all(np.isfinite(planes), axis=1)]
    if not len(planes):
        raise RuntimeError("upgrade with a known calibration: no plane at infinity")
    err = view_errors(Pc, planes)
    # the most images within the threshold; among those, the smallest truncated error
    score = (err <= opt.max_view_error).sum(axis=1) - np.minimum(
        err, opt.max_view_error).sum(axis=1) / (opt.max_view_error * n + 1.0)
    best = int(np.argmax(score))
    p0 = planes[best]
    agree = err[best] <= opt.max_view_error

    def residuals(p):  # (one residual kind after the other, each over the images)
        r = calibration_residuals(Pc[agree], p[None])[0].T.ravel()
        return np.where(np.isfinite(r), r, 1e3)

    p = p0
    if agree.sum() >= 2:
        sol = least_squares(residuals, p0, loss="soft_l1", f_scale=opt.max_view_error,
                            max_nfev=opt.max_nfev, x_scale="jac")
        if np.all(np.isfinite(sol.x)) and (view_errors(Pc, sol.x[None])[0] <= opt.max_view_error
                                           ).sum() >= agree.sum():
            p = sol.x
    e = view_errors(Pc, p[None])[0]
    Hc = np.eye(4)
    Hc[3, :3] = -p
    H, _, R, t, Xm, frac, reflected, d = metric_frame(Ainv @ Hc, P[perm], X, obs,
                                                     opt.at_infinity_tol)
    consistent = e <= opt.max_view_error
    info = dict(reference_image_index=int(ref), cheirality_fraction=float(frac),
                reflected=bool(reflected), scale_median_camera_distance=d,
                median_view_error=float(np.median(e[consistent])) if consistent.any()
                else float("nan"))
    return KnownCalibrationUpgrade(H=H, R=R[inv_perm], t=t[inv_perm], X=Xm,
                                   view_error=e[inv_perm], consistent=consistent[inv_perm],
                                   info=info)
