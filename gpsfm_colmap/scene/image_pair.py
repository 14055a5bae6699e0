"""An image pair: one verified two-view geometry (COLMAP's ``two_view_geometries`` row).

Conventions (COLMAP's): ``pair_id = image_id1 * 2147483647 + image_id2`` with
``image_id1 < image_id2``; F is 3x3 with ``x2^T F x1 = 0`` for (image_id1, image_id2); the inlier
matches are keypoint indices (K, 2) in image_id1, image_id2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def pair_id_from_image_ids(image_id1: int, image_id2: int) -> int:
    """COLMAP's pair id (pycolmap's own function, so the convention cannot drift)."""
    import pycolmap

    return int(pycolmap.image_pair_to_pair_id(int(image_id1), int(image_id2)))


def image_ids_from_pair_id(pair_id: int) -> tuple[int, int]:
    import pycolmap

    id1, id2 = pycolmap.pair_id_to_image_pair(int(pair_id))
    return int(id1), int(id2)


@dataclass
class Pair:
    """A verified image pair (one row of ``two_view_geometries``)."""

    image_id1: int
    image_id2: int
    config: int
    F: np.ndarray | None  #: (3, 3) with x2^T F x1 = 0, or None when absent
    matches: np.ndarray  #: (K, 2) uint32 inlier keypoint indices in image_id1, image_id2

    @property
    def pair_id(self) -> int:
        return pair_id_from_image_ids(self.image_id1, self.image_id2)

    @property
    def num_inliers(self) -> int:
        return int(self.matches.shape[0])
