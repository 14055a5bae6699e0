"""Fundamental matrices of near-planar pairs from their essential matrix, once the cameras are
known.

The F of a pair whose points lie near one plane (COLMAP's configurations PLANAR and
PLANAR_OR_PANORAMIC: a homography explains most of F's inliers) is ill-conditioned: the
homography fixes six of its seven degrees of freedom well and the epipole poorly.  On the
oblique aerial surveys a cluster's ADMM made such F's consistent with the others all the same,
and the projective BA then settled in a wrong basin: the frame *bent* as a whole (5–25 % of the
true inliers above 3 px, where the truth leaves under 1 %), and no metric upgrade with the known
cameras explained it (measured on the 98-image survey with focal priors: 3 of 5 clusters;
with those pairs' true F's instead, every cluster's frame took the upgrade with all its views).
With the calibration known, the five-point essential matrix (five degrees of freedom, and
well-posed on a plane: Nistér's solver is not degenerate there, unlike the 7/8-point F) gives
those pairs an F that is right: ``F = K2⁻ᵀ E K1⁻¹``.  pycolmap's LO-RANSAC does the estimate
(``pycolmap.estimate_essential_matrix``; its default 1,000 minimum trials are lowered, the
matches are the pair's verified inliers already).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CalibratedPairsOptions", "calibrated_fundamental"]


@dataclass
class CalibratedPairsOptions:
    """Options of :func:`calibrated_fundamental` and of the cluster rebuild that uses it.

    (controllers.component: a cluster under a decided calibration whose frame it does not
    explain in full.)"""

    #: Rebuild such a cluster's projective frame with its planar pairs' F from E.
    enabled: bool = True
    #: The pair configurations whose F is replaced (4 PLANAR, 6 PLANAR_OR_PANORAMIC).
    configs: tuple[int, ...] = (4, 6)
    #: RANSAC's inlier threshold (px), COLMAP's two-view default.
    max_error_px: float = 4.0
    #: RANSAC's fewest trials (pycolmap's default is 1,000; the pairs' matches are verified
    #: inliers, so a few dozen draws find the model).
    min_num_trials: int = 30
    #: RANSAC's most trials.
    max_num_trials: int = 2000
    #: RANSAC's confidence (it stops once this sure of the best model).
    confidence: float = 0.999
    #: At least this share of the matches must be E's inliers (else the pair keeps its F).
    min_inlier_ratio: float = 0.5


def calibrated_fundamental(x1: np.ndarray, x2: np.ndarray, camera1, camera2,
                           options: CalibratedPairsOptions | None = None,
                           seed: int = 0) -> np.ndarray | None:
    """F (3, 3) with x2ᵀ F x1 = 0 (COLMAP's convention), unit norm, from the essential matrix
    of the matched pixels ``x1``, ``x2`` (m, 2) of two pycolmap cameras; None when RANSAC finds
    none or it keeps fewer than ``min_inlier_ratio`` of the matches."""
    import pycolmap

    o = options or CalibratedPairsOptions()
    x1 = np.ascontiguousarray(x1, dtype=np.float64).reshape(-1, 2)
    x2 = np.ascontiguousarray(x2, dtype=np.float64).reshape(-1, 2)
    if len(x1) < 5 or len(x2) != len(x1):
        return None
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = float(o.max_error_px)
    ransac.min_num_trials = int(o.min_num_trials)
    ransac.max_num_trials = int(o.max_num_trials)
    ransac.confidence = float(o.confidence)
    ransac.min_inlier_ratio = float(o.min_inlier_ratio)
    ransac.random_seed = int(seed) % 2**31
    r = pycolmap.estimate_essential_matrix(x1, x2, camera1, camera2, ransac)
    if r is None or int(r["num_inliers"]) < o.min_inlier_ratio * len(x1):
        return None
    E = np.asarray(r["E"], dtype=np.float64)
    F = np.linalg.inv(camera2.calibration_matrix()).T @ E @ np.linalg.inv(
        camera1.calibration_matrix())
    n = np.linalg.norm(F)
    return F / n if np.isfinite(n) and n > 0 else None
