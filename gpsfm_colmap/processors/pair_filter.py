"""The geometric pair filter: leave out verified pairs whose matches disagree with their own F.

The reader (:func:`gpsfm_colmap.io.database.read_database`) only reads: it drops pairs it cannot
use as data (damaged blobs, a missing or rank-deficient F, too few inliers).  This filter runs
on what it read, as GLOMAP's relative-pose filter runs on the view graph: a pair whose inlier
matches mostly lie far from the epipolar lines of its own F is damaged (its F or its matches
were replaced) and is excluded, counted in ``DatabaseData.excluded`` under
``"inlier matches disagree with its F"``.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..estimators.efns import sampson_distance
from ..io.database import DatabaseData
from ..log import logger

#: The reason the filter's exclusions are counted under in ``DatabaseData.excluded``.
DISAGREE = "inlier matches disagree with its F"


@dataclass
class PairFilterOptions:
    """Which of the pairs the reader kept are geometrically consistent enough to serve."""

    #: A pair whose inlier matches mostly disagree with its own F is damaged (its F or its
    #: matches were replaced): excluded when fewer than ``min_consistent_fraction`` of its
    #: matches lie within ``consistency_px`` (Sampson distance, pixels) of their epipolar lines.
    #: COLMAP's inliers lie within its max_error (4 px) of the model; calibrated pairs measured
    #: in distorted pixels stray further (a few percent beyond 8 px on Sceaux), hence the slack.
    #: 0 disables the check.
    min_consistent_fraction: float = 0.5
    consistency_px: float = 8.0


def filter_pairs(data: DatabaseData, options: PairFilterOptions | None = None) -> DatabaseData:
    """``data`` without the pairs whose inlier matches disagree with their F.

    Returns a new :class:`DatabaseData` (``data`` is not changed) whose ``pairs`` keep their
    order and whose ``excluded`` counts the pairs left out here on top of the reader's reasons.
    """
    options = options or PairFilterOptions()
    if options.min_consistent_fraction <= 0:
        return data
    kept = []
    n_out = 0
    for p in data.pairs:
        if p.num_inliers:
            x1 = data.keypoints[p.image_id1][p.matches[:, 0]]
            x2 = data.keypoints[p.image_id2][p.matches[:, 1]]
            d = sampson_distance(p.F, x1, x2)
            if np.mean(d <= options.consistency_px) < options.min_consistent_fraction:
                n_out += 1
                continue
        kept.append(p)
    if not n_out:
        return data
    excluded = Counter(data.excluded)
    excluded[DISAGREE] += n_out
    logger.info("verified pairs left out: %s: %d", DISAGREE, n_out)
    return dataclasses.replace(data, pairs=kept, excluded=excluded)
