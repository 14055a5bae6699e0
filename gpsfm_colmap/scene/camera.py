"""Camera helpers shared by the mapper, the report and the evaluation."""

from __future__ import annotations

from typing import Any

import numpy as np


def mean_focal_length(camera: Any) -> float:
    """The mean of a camera's focal-length parameters (pixels).

    ``camera``: a ``pycolmap.Camera``, or anything with ``model``, ``width``, ``height`` and
    ``params`` (e.g. :class:`gpsfm_colmap.io.database.Camera`), whose parameters are read in
    COLMAP's order for its model.
    """
    if not hasattr(camera, "focal_length_idxs"):
        import pycolmap

        camera = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                                 params=camera.params)
    return float(np.mean([camera.params[i] for i in camera.focal_length_idxs()]))


def principal_point(camera: Any) -> np.ndarray:
    """(2,) a camera's principal point (pixels); the image centre for a model COLMAP does not
    know.  ``camera`` as in :func:`mean_focal_length`."""
    if not hasattr(camera, "principal_point_idxs"):
        if not getattr(camera, "model_known", True):
            return np.array([camera.width / 2.0, camera.height / 2.0])
        import pycolmap

        camera = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                                 params=camera.params)
    idx = list(camera.principal_point_idxs())
    if not idx:
        return np.array([camera.width / 2.0, camera.height / 2.0])
    return np.array([camera.params[i] for i in idx], dtype=np.float64)
