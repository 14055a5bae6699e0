"""Projective resection: a 3×4 camera from 2-D/3-D correspondences (DLT inside RANSAC).

Used by the projective stage to re-place the few cameras that the ADMM placed wrongly and the
projective BA could not pull back (controllers/projective.py, ``repair``): with the points
triangulated from the cameras that agree with their tracks, each such camera is estimated again
from its own observations of those points.

Why by hand: pycolmap's absolute-pose estimators are calibrated (P3P / generalized pose with a
camera model); a projective camera has 11 degrees of freedom and no calibration, which is the
six-point DLT (Hartley & Zisserman, §7.1).  The hypotheses are batched: one SVD call for all
RANSAC samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ResectionOptions", "dlt_camera", "projective_resection"]


@dataclass
class ResectionOptions:
    """Options of :func:`projective_resection`."""

    #: RANSAC samples of six correspondences.
    iterations: int = 256
    #: A camera needs this many inliers ...
    min_inliers: int = 12
    #: ... and this fraction of its correspondences as inliers.
    min_inlier_ratio: float = 0.3
    #: Refits on the inliers after RANSAC (each re-selects the inliers).
    refits: int = 2
    #: Seed of the samples (the result is reproducible).
    seed: int = 0


def _design(X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(..., 2k, 12) DLT rows of points X (..., k, 4) and observations x (..., k, 2)."""
    shape = X.shape[:-1]
    A = np.zeros(shape[:-1] + (2 * shape[-1], 12))
    A[..., 0::2, 0:4] = X
    A[..., 0::2, 8:12] = -x[..., 0:1] * X
    A[..., 1::2, 4:8] = X
    A[..., 1::2, 8:12] = -x[..., 1:2] * X
    return A


def dlt_camera(X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Least-squares (algebraic) camera (3, 4), unit norm, from X (k, 4), x (k, 2), k ≥ 6."""
    A = _design(X / np.linalg.norm(X, axis=1, keepdims=True), x)
    return np.linalg.svd(A)[2][-1].reshape(3, 4)


def _errors(P: np.ndarray, X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Reprojection errors (..., k) of cameras P (..., 3, 4) on X (k, 4), x (k, 2); inf
    behind / at the camera plane."""
    p = np.einsum("...ij,kj->...ki", P, X)
    w = p[..., 2]
    ok = np.abs(w) > 1e-12
    e = np.linalg.norm(p[..., :2] / np.where(ok, w, 1.0)[..., None] - x, axis=-1)
    return np.where(ok, e, np.inf)


def projective_resection(X: np.ndarray, x: np.ndarray, max_error: float,
                         options: ResectionOptions | None = None
                         ) -> tuple[np.ndarray | None, np.ndarray]:
    """Camera of one image from its points.

    X: (k, 4) homogeneous points; x: (k, 2) their observations (same frame as the error
    threshold ``max_error``).  Returns ``(P (3, 4) unit norm, inliers (k,) bool)``, or
    ``(None, inliers of the best sample)`` when too few correspondences agree.
    """
    opt = options or ResectionOptions()
    k = len(X)
    none = np.zeros(k, bool)
    if k < max(6, opt.min_inliers):
        return None, none
    Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
    rng = np.random.default_rng(opt.seed)
    # six distinct indices per sample: the first six of a random permutation key
    sample = np.argsort(rng.random((opt.iterations, k)), axis=1)[:, :6]
    A = _design(Xn[sample], x[sample])                        # (iterations, 12, 12)
    P = np.linalg.svd(A)[2][:, -1].reshape(-1, 3, 4)
    inl = _errors(P, Xn, x) < max_error                       # (iterations, k)
    best = inl[np.argmax(inl.sum(axis=1))]
    if best.sum() < 6:
        return None, best
    P1 = dlt_camera(Xn[best], x[best])
    for _ in range(opt.refits):
        best = _errors(P1, Xn, x) < max_error
        if best.sum() < 6:
            return None, best
        P1 = dlt_camera(Xn[best], x[best])
    best = _errors(P1, Xn, x) < max_error
    if best.sum() < max(opt.min_inliers, opt.min_inlier_ratio * k):
        return None, best
    return P1, best
