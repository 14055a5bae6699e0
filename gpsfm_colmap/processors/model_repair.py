"""A model checked against the verified pairs it came from (processors.verification), and
repaired where only some images disagree: they are placed again by absolute pose, or removed."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..estimators.metric_ba import MetricBAOptions, metric_refinement
from ..estimators.registration import deregister_images, register_missing_images
from ..io.database import DatabaseData
from ..log import logger
from .verification import VerificationOptions, VerificationResult, verify_model


@dataclass
class VerificationStage:
    """The verification stage of one model: the check, what it repaired, the final check."""

    first: VerificationResult
    final: VerificationResult
    #: Images that failed the first check and were placed again by absolute pose.
    replaced_image_ids: list[int] = field(default_factory=list)
    #: Images that failed and were taken out of the model.
    removed_image_ids: list[int] = field(default_factory=list)
    #: Other images the repair's BA round removed (bogus camera or too few observations).
    deregistered_image_ids: list[int] = field(default_factory=list)
    #: Of removed_image_ids: those removed because they were still misfit (bent).
    misfit_removed_image_ids: list[int] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def passed(self) -> bool:
        return self.final.passed


def verify_and_repair(rec: Any, pairs: list, data: DatabaseData, image_ids: np.ndarray,
                      database_copy: Path | None, metric_options: MetricBAOptions,
                      options: VerificationOptions, register_min_inliers: int
                      ) -> VerificationStage:
    """The model ``rec`` (pycolmap.Reconstruction, changed in place) against its component's
    verified ``pairs`` (processors.verification); ``metric_options``: the metric refinement's
    BA round after the repair.

    Images that no verified triplet supports, whose pairs mostly disagree, or that the model
    explains far worse than their pairs' own F's do (misfit: bent), in a model that is
    supported as a whole, are taken out and placed again by absolute pose on the others'
    points (then one BA round); those that no verified triplet supports then, or that are
    still misfit, are removed.  A model that is not supported as a whole is left as it is:
    the caller does not write it as a success.
    """
    t0 = time.perf_counter()
    names = {i: im.name for i, im in data.images.items()}
    first = verify_model(rec, pairs, data.keypoints, options)
    logger.info("verification: %s", first.describe(names))
    stage = VerificationStage(first, first)
    if not first.suspect_image_ids or not first.model_supported:
        if not first.passed:
            logger.warning("the model disagrees with its verified pairs: %s",
                           first.describe(names))
        stage.seconds = time.perf_counter() - t0
        return stage
    # Suspects (no verified triplet, or most of their matches disagree) are placed again from
    # the other images' points alone; afterwards only verified-triplet support decides.
    failed = list(first.suspect_image_ids)
    deregister_images(rec, failed)
    db = str(database_copy) if database_copy else None
    placed = register_missing_images(rec, image_ids, db, metric_options,
                                     register_min_inliers, candidates=failed)
    if placed:
        info = metric_refinement(rec, dataclasses.replace(
            metric_options, num_rounds=1, triangulate_first=True, extra_params_from_round=0),
            database_path=db)
        stage.deregistered_image_ids = [int(i) for i in info["deregistered_image_ids"]
                                        if int(i) not in failed]
    final = verify_model(rec, pairs, data.keypoints, options)
    # A model the repair shows to be unsupported as a whole fails as it is: trimming it down to
    # the images that still agree would measure the majority against a shrunken model.
    # Images still misfit after being placed again are bent with their neighbours: removed.
    # (One that became misfit only now had no second chance: it stays, and the model fails.)
    bent = [i for i in final.misfit_image_ids if i in failed and i not in final.failed_image_ids]
    still = list(final.failed_image_ids) + bent if final.model_supported else []
    stage.misfit_removed_image_ids = bent if final.model_supported else []
    if still:
        deregister_images(rec, still)
        final = verify_model(rec, pairs, data.keypoints, options)
    posed = {int(i) for i in rec.reg_image_ids()}
    stage.final = final
    stage.replaced_image_ids = [i for i in placed if i in posed]
    stage.removed_image_ids = [i for i in failed if i not in posed] + \
        [i for i in still if i not in failed]
    logger.info("verification: %d suspect image(s): %d placed again by absolute pose, %d "
                "removed; %s", len(failed),
                len(stage.replaced_image_ids), len(stage.removed_image_ids),
                final.describe(names))
    stage.seconds = time.perf_counter() - t0
    return stage
