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
