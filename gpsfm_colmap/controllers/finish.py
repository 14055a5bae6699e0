"""The tail both component mappers share: metric refinement → verification (the model as a
``ModelResult``), then the final BA → size check."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..estimators.metric_ba import MetricBAOptions, final_bundle_adjustment
from ..estimators.metric_refinement import MetricRefinementResult, refine_metric
from ..io.database import DatabaseData
from ..log import StageTimer, logger
from ..processors.model_repair import VerificationStage, verify_and_repair
from ..scene.component import ComponentProblem
from ..scene.tracks import Tracks
from ..scene.view_graph import ViewGraph
from .options import MapperOptions
from .plan import RunPlan
from .results import ModelResult


@dataclass
class ComponentInputs:
    """What every component and cluster mapper of a run reads (a cluster worker holds a copy)."""

    data: DatabaseData  #: the database as read (a worker's: the component's part only)
    tracks: Tracks
    F: dict[int, np.ndarray]  #: pair_id -> (3, 3) F, x2ᵀ F x1 = 0
    #: (image_id1, image_id2) of the suspects the cover and ADMM down-weight.
    down_weighted: frozenset
    #: The run's private copy of the database (pycolmap's track completion reads one), or None.
    database_copy: Path | None


@dataclass
class Start:
    """The metric cameras the refinement starts from: K (r, 3, 3) [R (r, 3, 3) | t (r, 3)] of
    the ``registered`` (n,) bool views, and camera_id -> (p,) parameters (None: the database's
    principal point, the given focal length, no distortion)."""

    registered: np.ndarray
    unplaced: dict[int, str]  #: view -> why it has no camera yet
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    camera_params: dict | None = None


def refine_and_verify(problem: ComponentProblem, start: Start, graph: ViewGraph,
                      inputs: ComponentInputs, plan: RunPlan, timer: StageTimer,
                      metric_ba: MetricBAOptions | None = None, register_first: bool = False,
                      core_ba_note: str = "") -> ModelResult | None:
    """Metric refinement from ``start`` (``metric_ba``: its BA, else the plan's), then the
    verification against the component's verified pairs; None when nothing is left to
    refine.  The model's other fields are the caller's to fill."""
    options = plan.options
    refinement = options.metric_refinement(metric_ba or plan.metric_ba())
    with timer("metric refinement"):
        if core_ba_note:
            logger.info("%s", core_ba_note)
        try:
            metric = refine_metric(problem, start.registered, start.K, start.R, start.t,
                                   start.camera_params, inputs.data, refinement,
                                   inputs.database_copy, register_first=register_first)
        except ValueError as e:  # nothing left to refine
            logger.warning("component of %d images: metric refinement failed (%s)",
                           len(problem.image_ids), e)
            return None
    check = None
    if options.verify:
        with timer("verification"):
            check = verify_and_repair(metric.reconstruction, graph.pairs, inputs.data,
                                      problem.image_ids, inputs.database_copy,
                                      refinement.round_options(), options.verification,
                                      options.register_min_inliers)
    return ModelResult(metric.reconstruction, problem.image_ids,
                       unplaced_images(start.unplaced, metric, check, problem.image_ids),
                       metric=metric, verification=check)


def finish(m: ModelResult, metric_ba: MetricBAOptions, options: MapperOptions,
           timer: StageTimer) -> ModelResult | None:
    """The final BA, plain least squares (``metric_ba`` with its ``final_loss``), then the
    size check: None when fewer than ``min_model_size`` images are left."""
    with timer("final BA"):
        m.final_ba = final_bundle_adjustment(m.reconstruction, metric_ba)
    if m.reconstruction.num_reg_images() < options.min_model_size:
        return None
    return m


def unplaced_images(unplaced_views: dict[int, str], metric: MetricRefinementResult,
                    check: VerificationStage | None, image_ids: np.ndarray) -> dict[int, str]:
    """image_id -> why it is not in the model, for the component's images (``unplaced_views``:
    view -> why the start had no camera for it)."""
    unplaced = {int(image_ids[v]): why for v, why in unplaced_views.items()}
    for i in metric.registered_by_pose_ids + (check.replaced_image_ids if check else []):
        unplaced.pop(int(i), None)
    for i in metric.deregistered_image_ids:
        unplaced[int(i)] = ("removed by the metric bundle adjustment (its camera did not fit "
                            "the other images)")
    for i in (check.deregistered_image_ids if check else []):
        unplaced[int(i)] = ("removed by the metric bundle adjustment after the verification's "
                            "repair (its camera did not fit the other images)")
    for i in (check.removed_image_ids if check else []):
        unplaced[int(i)] = ("its verified pairs contradict its placement, and absolute pose "
                            "could not place it consistently")
    for i in (check.misfit_removed_image_ids if check else []):
        unplaced[int(i)] = ("the model explains its verified pairs far worse than their own "
                            "two-view geometries (bent), also after placing it again by "
                            "absolute pose")
    return unplaced
