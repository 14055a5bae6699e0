"""The largest block of co-visible views whose projective cameras self-calibrate consistently.

Self-calibration asks one projective frame for one metric upgrade.  A frame can fit its images
well and still have none: parts of it are ill-conditioned — a facade seen nearly frontally, one
wall at a time, fixes a projective reconstruction poorly — and those parts pull the calibration
constraints apart.  On castle-P30's courtyard path the whole frame is inconsistent (constraint
RMS 0.44, 53 % of the points in front), and so are blocks of eight consecutive images along its
second half even with the true focal length given (their cameras come out 120–180° turned),
while the blocks of the first half self-calibrate to within 1–2 % of the true focal length
with rotations 0.2–0.6° off.

So when the whole frame has no consistent upgrade, the mapper upgrades the largest block that
has one and places the other images as an incremental mapper does, by absolute pose on the
block's points (COLMAP's ``register_next_image``, in the metric stage), then bundle-adjusts all.
Which images are trusted to the projective core is decided by the calibration constraints, not
by a guessed focal length.

The search: seed blocks of ``block_size`` views (a view and the views it shares most core
tracks with), seeds taken in order of co-visibility until every view is in a block (or
``max_seed_blocks`` were tried); each block
that self-calibrates consistently grows by its most co-visible views, ``growth`` of its size at
a time while it stays consistent, in halved steps after a step that is not.  The first grown
block that is large enough to be used (``min_fraction`` of the views) ends the search: on the
98-image survey, searching on for the largest cost 87 self-calibrations (63 s) for a block of
60 views.  Otherwise the largest grown block wins.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..log import logger


@dataclass
class CalibrationBlockOptions:
    """When and how the mapper looks for a consistent block."""

    #: Look for a consistent block when the whole frame has no consistent upgrade (off: the
    #: mapper goes straight to the upgrade candidates — refined starts and fixed focal lengths
    #: — ranked by a metric BA on the core tracks).
    enabled: bool = True
    #: Views in a seed block: the calibration constraints (4 per image: zero skew, unit aspect,
    #: the principal point) then number 32 for 9 unknowns (the absolute dual quadric's 8
    #: degrees of freedom and one shared focal length), enough to tell a consistent block.
    block_size: int = 8
    #: A consistent block grows by this fraction of its size per step (halved, down to one view,
    #: after a step that makes it inconsistent).
    growth: float = 0.25
    #: A block is used only when it holds at least this fraction of the frame's views (the
    #: rest are placed by absolute pose one after the other, without the global structure).
    min_fraction: float = 0.3
    #: At most this many seed blocks are tried (the search's cost at a thousand images; the
    #: seeds come most co-visible first).
    max_seed_blocks: int = 32

    def validate(self) -> str:
        """The first problem with these options, or ""."""
        if self.block_size < 4:
            return "calibration_blocks.block_size must be at least 4"
        if self.growth <= 0:
            return "calibration_blocks.growth must be positive"
        if not 0 < self.min_fraction <= 1:
            return "calibration_blocks.min_fraction must be in (0, 1]"
        return ""



def covisibility(obs_view: np.ndarray, obs_point: np.ndarray, n_views: int) -> np.ndarray:
    """(n_views, n_views) number of points two views both observe (0 on the diagonal), from
    observations ``obs_view``, ``obs_point`` (n_obs,) (a sparse incidence product)."""
    import scipy.sparse as sp

    if len(obs_view) == 0:
        return np.zeros((n_views, n_views))
    A = sp.csr_matrix((np.ones(len(obs_view)), (obs_view, obs_point)),
                      shape=(n_views, int(obs_point.max()) + 1))
    A.data[:] = 1.0  # a point observed twice in a view counts once
    C = (A @ A.T).toarray()
    np.fill_diagonal(C, 0.0)
    return C


def largest_consistent_block(
    C: np.ndarray, views: np.ndarray, calibrate: Callable[[np.ndarray], Any],
    options: CalibrationBlockOptions | None = None, enough: int | None = None,
) -> tuple[np.ndarray | None, Any]:
    """The largest set of ``views`` whose self-calibration is consistent (or the first grown
    block of at least ``enough`` views: the search stops there).

    Args:
        C: (n, n) co-visibility of all views (:func:`covisibility`).
        views: (k,) the candidate view indices (the registered views).
        calibrate: view indices (b,) -> a result with a ``reliable`` attribute, or None (failed)
            (:class:`~gpsfm_colmap.estimators.self_calibration.SelfCalibrationResult`).
        options: :class:`CalibrationBlockOptions`.

    Returns:
        (block (b,) sorted view indices, its calibration result), or (None, None) when no seed
        block is consistent.
    """
    opt = options or CalibrationBlockOptions()
    views = np.asarray(views)
    if len(views) < opt.block_size:
        return None, None
    sub = C[np.ix_(views, views)]
    covered = np.zeros(len(views), bool)
    best, best_sc = None, None
    n_tried = n_seeds = 0
    for s in np.argsort(-sub.sum(axis=1), kind="stable"):
        if covered[s]:
            continue
        if n_seeds == opt.max_seed_blocks:
            break
        n_seeds += 1
        nb = [u for u in np.argsort(-sub[s], kind="stable") if u != s][:opt.block_size - 1]
        block = np.array([s, *nb])
        covered[block] = True
        sc = calibrate(views[np.sort(block)])
        n_tried += 1
        if sc is None or not sc.reliable:
            continue
        k = max(1, int(round(opt.growth * len(block))))
        while len(block) < len(views) and k >= 1:
            rest = np.setdiff1d(np.arange(len(views)), block)
            add = rest[np.argsort(-sub[np.ix_(rest, block)].sum(axis=1), kind="stable")][:k]
            grown = np.r_[block, add]
            sc2 = calibrate(views[np.sort(grown)])
            n_tried += 1
            if sc2 is not None and sc2.reliable:
                block, sc = grown, sc2
                k = max(1, int(round(opt.growth * len(block))))
            else:  # the step took in an inconsistent view: smaller steps to the boundary
                k //= 2
        covered[block] = True
        logger.debug("consistent block: %d views", len(block))
        if best is None or len(block) > len(best):
            best, best_sc = block, sc
        if len(best) == len(views) or (enough is not None and len(best) >= enough):
            break
    logger.info("self-calibration blocks: %d tried, the largest consistent one has %s of %d "
                "views", n_tried, 0 if best is None else len(best), len(views))
    if best is None:
        return None, None
    return np.sort(views[best]), best_sc
