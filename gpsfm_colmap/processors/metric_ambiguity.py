"""Models whose metric upgrade is ambiguous: camera centres on one line (a forward-moving
sequence, one straight flight line) and no focal-length prior."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..io.database import DatabaseData
from ..log import logger


def centre_spread(rec: Any) -> float:
    """σ2/σ1 of the registered images' centred camera centres: 0 when they lie on one line."""
    C = np.array([rec.image(i).projection_center() for i in rec.reg_image_ids()], np.float64)
    if len(C) < 3 or not np.all(np.isfinite(C)):
        return 0.0
    s = np.linalg.svd(C - C.mean(axis=0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def metric_ambiguity(rec: Any, image_ids: np.ndarray, data: DatabaseData,
                     min_centre_spread: float, label: str) -> str:
    """Why the model ``rec`` of the component's ``image_ids`` must not be written (its camera
    centres lie on one line, as in a forward-moving sequence, and no focal-length prior fixes
    the metric upgrade), or ""."""
    spread = centre_spread(rec)
    prior = any(data.cameras[data.images[int(i)].camera_id].has_prior_focal_length
                for i in image_ids)
    if spread >= min_centre_spread:
        return ""
    if prior:
        logger.warning("%s: camera centres nearly collinear (spread %.2g); the model relies on "
                       "the focal-length prior", label, spread)
        return ""
    logger.warning("%s: the camera centres of its %d placed images lie on one line (spread "
                   "%.2g < %g: a forward-moving sequence); without a focal-length prior its "
                   "metric upgrade is ambiguous, so no model is written for it", label,
                   rec.num_reg_images(), spread, min_centre_spread)
    return ("camera centres collinear (forward-moving sequence): the metric upgrade is "
            "ambiguous without a focal prior")
