"""Metric refinement of one model: every track triangulated from metric cameras, pycolmap's
bundle adjustment with track completion, weak images re-localised and missing ones placed by
absolute pose (estimators.registration), then one more round."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..io.database import DatabaseData
from ..scene.component import ComponentProblem
from .metric_ba import BAReport, MetricBAOptions, build_reconstruction, metric_refinement
from .registration import register_missing_images, relocalize_weak_images
from .triangulation import triangulate_metric


@dataclass
class MetricRefinementOptions:
    """The metric refinement's options (the mapper's, resolved for one run)."""

    #: The metric BA (the run's threads and principal-point decision applied).
    ba: MetricBAOptions = field(default_factory=MetricBAOptions)
    #: The cameras were settled on the core tracks (the projective core used a subset of the
    #: tracks): distortion is refined from the first round on.
    core_tracks: bool = True
    #: With ``core_tracks``: complete the tracks first, then one BA and a filter (the same
    #: rotations and focal lengths on the Strecha scenes as two rounds, one full BA fewer).
    single_round: bool = True
    #: Place the images that are not in the model by absolute pose on its points.
    register_images: bool = True
    #: Inliers an absolute pose needs to place an image.
    register_min_inliers: int = 30
    #: Re-localise every image that keeps fewer than this fraction of the median share of its
    #: observations after the metric BA (0: off).
    relocalize_min_fraction: float = 0.25

    def round_options(self) -> MetricBAOptions:
        """The full metric BA's options: with the cameras settled on the core tracks, complete
        the tracks first, then one BA (distortion included) and a filter.  (The plain
        least-squares polish runs once, after the verification: the final BA.)"""
        o = dataclasses.replace(self.ba, final_loss=None)
        if self.core_tracks and self.single_round:
            o = dataclasses.replace(o, extra_params_from_round=0, triangulate_first=True,
                                    num_rounds=1)
        elif self.core_tracks:  # distortion from the first round
            o = dataclasses.replace(o, extra_params_from_round=0)
        return o


@dataclass
class MetricRefinementResult:
    """The metric refinement of one component (pycolmap BA, track completion, registration)."""

    reconstruction: Any  #: pycolmap.Reconstruction
    rounds: list[dict]  #: per BA round: costs, iterations, filtered/completed/merged counts
    final: dict  #: images, points, observations, mean reprojection error, focal per camera
    deregistered_image_ids: list[int] = field(default_factory=list)
    relocalized_image_ids: list[int] = field(default_factory=list)
    registered_by_pose_ids: list[int] = field(default_factory=list)
    #: The metric BA on the core tracks the cameras came from (the upgrade choice's), if any.
    core_ba: BAReport | None = None


def build_metric(problem: ComponentProblem, registered: np.ndarray, data: DatabaseData, K, R,
                 t, max_err: float, in_core: np.ndarray | None = None):
    """Tracks of the ``registered`` (n,) bool views triangulated from metric cameras
    K (r, 3, 3) [R (r, 3, 3) | t (r, 3)] into a pycolmap reconstruction."""
    keep, ov, ot, oxy = problem.registered_observations(registered)
    reg = np.flatnonzero(registered)
    sub = problem.tracks
    X, ok = triangulate_metric(K, R, t, problem.sizes[reg], ov, ot, oxy, sub.n_tracks, max_err,
                               obs_mask=in_core)
    sel = np.flatnonzero(keep)[ok if in_core is None else ok & in_core]
    return build_reconstruction(
        data.cameras, data.images, data.keypoints, problem.image_ids[reg], K, R, t, X,
        sub.obs_image_id[sel], sub.obs_point2D_idx[sel], sub.obs_track[sel])


def refine_metric(problem: ComponentProblem, registered: np.ndarray, K, R, t,
                  camera_params: dict | None, data: DatabaseData,
                  options: MetricRefinementOptions, database_copy: Path | None,
                  register_first: bool = False) -> MetricRefinementResult:
    """Every track triangulated from the cameras K, R, t of the ``registered`` views,
    pycolmap's BA with track completion; weak images re-localised, missing ones placed by
    absolute pose, then one more round (``register_first``: the missing ones placed before
    the first BA, which then refines them too — for cameras that are already metric and
    refined, as a merge's).  ``camera_params``: camera_id -> (p,) parameters to start from
    (None: the database's principal point, the given focal length, no distortion).
    Raises ValueError when nothing is left to refine."""
    metric_options = options.round_options()
    db = str(database_copy) if database_copy else None
    rec = build_metric(problem, registered, data, K, R, t, options.ba.filter_max_reproj_error * 4)
    for camera_id, params in (camera_params or {}).items():
        rec.cameras[int(camera_id)].params = params
    first = register_missing_images(rec, problem.image_ids, db, metric_options,
                                    options.register_min_inliers) \
        if register_first and options.register_images else []
    info = metric_refinement(rec, metric_options, database_path=db)
    result = MetricRefinementResult(rec, info["rounds"], info["final"],
                                    list(info["deregistered_image_ids"]))
    result.registered_by_pose_ids = [i for i in first
                                     if i not in result.deregistered_image_ids]
    # An image that kept few of its observations has a pose the metric BA could not pull back
    # (a projectively distorted camera, e.g. a near-planar view of a facade): re-localise it
    # on the other images' points.  Images no triplet reached, or that the metric BA removed,
    # are placed by absolute pose on the model's points, as an incremental mapper registers
    # its next image.
    reg_ids = problem.image_ids[np.flatnonzero(registered)]
    moved = relocalize_weak_images(rec, data, problem.tracks, reg_ids,
                                   options.relocalize_min_fraction)
    added = register_missing_images(rec, problem.image_ids, db, metric_options,
                                    options.register_min_inliers) \
        if options.register_images else []
    result.relocalized_image_ids = moved
    # Complete the new images' tracks, then one more BA + filter round; images that round
    # removes (their camera moved with the new ones) get one more chance by absolute pose,
    # and one more round.
    for k in range(2):
        if not (moved or added):
            break
        again = metric_refinement(rec, dataclasses.replace(
            metric_options, num_rounds=1, triangulate_first=True, extra_params_from_round=0),
            database_path=db)
        result.rounds += again["rounds"]
        result.final = again["final"]
        result.registered_by_pose_ids += added
        lost = [int(i) for i in again["deregistered_image_ids"]]
        result.deregistered_image_ids = [i for i in result.deregistered_image_ids
                                         if i not in result.registered_by_pose_ids] + lost
        moved, added = [], []
        if k == 0 and lost and options.register_images:
            added = register_missing_images(rec, problem.image_ids, db, metric_options,
                                            options.register_min_inliers, candidates=lost)
    return result
