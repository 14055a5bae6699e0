"""Whether the metric refinement frees the principal points, and what that decision does to the
metric BA's options (estimators.metric_ba.check_principal_points is the test)."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..estimators.metric_ba import (
    MetricBAOptions,
    PrincipalPointTest,
    check_principal_points,
    principal_point_cameras,
)
from ..estimators.triangulation import metric_cameras
from ..io.database import DatabaseData
from ..log import logger
from .upgrade_choice import UpgradeChoice


def principal_point_stage(choice: UpgradeChoice, reg_ids: np.ndarray, data: DatabaseData,
                          o: MetricBAOptions) -> PrincipalPointTest | None:
    """Whether the metric refinement frees the principal points: every camera of the model
    shared by enough images, at COLMAP's default principal point, and the core tracks telling
    it (estimators.metric_ba.check_principal_points); None when not tested.  ``o``: the metric
    BA's options (under any decision already taken).  When they are freed, ``choice`` starts
    the refinement from the test's converged cameras of ``reg_ids`` (its K, R, t and
    ``camera_params``).  ``choice.core_reconstruction`` is let go."""
    rec, choice.core_reconstruction = choice.core_reconstruction, None
    if o.refine_principal_point or rec is None or o.principal_point_min_images <= 0:
        return None
    cams = principal_point_cameras(rec, data.cameras, o.principal_point_min_images)
    model_cams = {int(rec.image(i).camera_id) for i in rec.reg_image_ids()}
    if not cams or set(cams) != model_cams:
        # (pycolmap frees the principal points of all cameras or of none, and a camera with
        # few images or a calibrated one must keep its own)
        logger.info("principal points fixed: %d of the model's %d camera(s) have %d or more "
                    "images and the default principal point", len(cams), len(model_cams),
                    o.principal_point_min_images)
        return None
    checked = check_principal_points(rec, cams, o)
    if checked is None:
        return None
    test, tested = checked
    if test.free:
        choice.K, choice.R, choice.t = metric_cameras(tested, reg_ids)
        choice.camera_params = test.camera_params
    shifts = ", ".join(f"camera {c} {s:.1f} px" for c, s in test.shift_px.items())
    if test.free:
        logger.info("principal points refined: the core tracks tell them (%s from the image "
                    "centre; likelihood ratio %.3g > %.3g, %.2f s)", shifts, test.statistic,
                    test.threshold, test.seconds)
    elif not test.converged:
        logger.info("principal points fixed at the image centres: the test's BAs found no "
                    "optimum within %d iterations (a long valley, as of nearly parallel "
                    "views; free: %s)", o.principal_point_test_max_iterations, shifts)
    elif not test.within_limit:
        logger.warning("principal points fixed at the image centres: free, one moved more "
                       "than %.0f%% of its image (%s)", 100 * o.max_principal_point_shift,
                       shifts)
    else:
        logger.info("principal points fixed at the image centres: the core tracks do not tell "
                    "them (likelihood ratio %.3g ≤ %.3g; free: %s)", test.statistic,
                    test.threshold, shifts)
    return test


def with_principal_points(o: MetricBAOptions, test: PrincipalPointTest | None) -> MetricBAOptions:
    """The metric BA's options ``o`` freeing the principal points the test freed (and only those
    cameras': MetricBAOptions.principal_point_camera_ids); ``o`` when it freed none."""
    if test is None or not test.free:
        return o
    return dataclasses.replace(o, refine_principal_point=True,
                               principal_point_camera_ids=tuple(sorted(test.camera_params)))


def decided(o: MetricBAOptions, test: PrincipalPointTest) -> MetricBAOptions:
    """The metric BA's options ``o`` under a test's decision taken elsewhere (the first
    cluster's, for the others): the freed cameras refined, or (fixed) no further test."""
    if test.free:
        return with_principal_points(o, test)
    return dataclasses.replace(o, principal_point_min_images=0)
