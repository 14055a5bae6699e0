"""The metric upgrade the refinement starts from: self-calibration of the projective cameras
(estimators.self_calibration), and when it is unreliable a choice among candidate upgrades —
the largest consistently self-calibrating block of views (processors.calibration_blocks), the
other candidates of self-calibration — each judged by a metric BA on the core tracks."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..estimators.known_calibration import KnownCalibrationOptions, upgrade_with_calibration
from ..estimators.metric_ba import BAReport, MetricBAOptions, bundle_adjust
from ..estimators.metric_refinement import build_metric
from ..estimators.self_calibration import (
    SelfCalibrationOptions,
    SelfCalibrationResult,
    self_calibrate,
)
from ..estimators.triangulation import metric_cameras, triangulate_metric
from ..io.database import DatabaseData
from ..log import logger
from ..scene.camera import mean_focal_length, principal_point
from ..scene.component import ComponentProblem
from .calibration_blocks import CalibrationBlockOptions, covisibility, largest_consistent_block


@dataclass
class UpgradeChoiceOptions:
    """The upgrade choice's options (the mapper's, resolved for one run)."""

    self_calibration: SelfCalibrationOptions = field(default_factory=SelfCalibrationOptions)
    #: The metric BA that judges each candidate on the core tracks (the run's threads and
    #: principal-point decision applied).
    metric_ba: MetricBAOptions = field(default_factory=MetricBAOptions)
    calibration_blocks: CalibrationBlockOptions = field(default_factory=CalibrationBlockOptions)
    #: Try the largest consistent block (its other images must then be placed by absolute
    #: pose in the metric stage: only with the mapper's ``register_images``).
    use_blocks: bool = True
    #: Other candidates of self-calibration tried when it finds no consistent upgrade.
    max_candidates: int = 8
    #: The smallest block worth upgrading alone.
    min_model_size: int = 3
    #: The projective core ran on a subset of the tracks (the candidates are judged on it);
    #: False: self-calibration's upgrade, unjudged.
    core_tracks: bool = True
    #: The upgrade with known cameras (calibrated_upgrade).
    known_calibration: KnownCalibrationOptions = field(default_factory=KnownCalibrationOptions)


@dataclass
class UpgradeCandidate:
    method: str
    explained: int  #: core observations within the filter threshold after a metric BA
    core_observations: int = 0  #: core observations of its images
    #: The upgrade of the largest consistently self-calibrating block (its images only).
    block: bool = False


@dataclass
class UpgradeChoice:
    """Which metric upgrade the metric refinement starts from, and the evidence."""

    K: np.ndarray  #: (r, 3, 3) of the registered views
    R: np.ndarray  #: (r, 3, 3)
    t: np.ndarray  #: (r, 3)
    candidates: list[UpgradeCandidate] = field(default_factory=list)
    chosen: int = 0
    core_observations: int = 0
    core_ba: BAReport | None = None  #: the metric BA on the core tracks of the chosen upgrade
    #: The chosen upgrade's pycolmap.Reconstruction of the core tracks after ``core_ba``.
    core_reconstruction: Any = None
    #: camera_id -> (p,) parameters the metric refinement starts from (the principal-point
    #: test's: focal length, principal point and distortion fitted together; None: the
    #: database's principal point, the chosen focal length, no distortion).
    camera_params: dict[int, np.ndarray] | None = None
    #: When the chosen upgrade is a consistent block's: the projective result with only the
    #: block's views registered, and the block's SelfCalibrationResult.
    projective: Any = None  #: ProjectiveResult (controllers.projective)
    self_calibration: SelfCalibrationResult | None = None

    @property
    def explains_core(self) -> bool:
        """More than half of its core observations within the filter threshold: a wrong
        upgrade explains a few per cent (entry-P10: ≤ 9 % against 61–89 %)."""
        if not self.candidates:
            return True
        c = self.candidates[self.chosen]
        return c.explained >= 0.5 * c.core_observations


def self_calibration_stage(problem: ComponentProblem, proj, data: DatabaseData,
                           options: UpgradeChoiceOptions):
    """The metric upgrade of the registered views (estimators.self_calibration)."""
    sc = self_calibrate_views(problem, proj, data, options, np.flatnonzero(proj.registered))
    if not sc.reliable:
        logger.warning("self-calibration is unreliable for this component; the metric "
                       "bundle adjustment may not recover")
    return sc


def consistent_block_stage(problem: ComponentProblem, proj, data: DatabaseData,
                           options: UpgradeChoiceOptions):
    """The self-calibration of the largest block of registered views that has a consistent
    one (processors.calibration_blocks), with the projective result restricted to it (the
    other views unplaced: the metric stage places them by absolute pose); None when no block
    of ``calibration_blocks.min_fraction`` of the views is consistent."""
    reg = np.flatnonzero(proj.registered)

    def calibrate(views: np.ndarray):
        with _QuietSelfCalibration():  # the blocks that fail say nothing new
            try:
                return self_calibrate_views(problem, proj, data, options, views)
            except (RuntimeError, ValueError, np.linalg.LinAlgError) as e:
                # (e.g. nearly collinear views: no start value): an inconsistent block
                logger.debug("block of %d views: self-calibration failed (%s)", len(views), e)
                return None

    block, block_sc, enough = _largest_block(problem, reg, calibrate, options)
    if block is None or len(block) < enough:
        logger.info("no block of %.0f %% of the images self-calibrates consistently (largest "
                    "%d of %d)", 100 * options.calibration_blocks.min_fraction,
                    0 if block is None else len(block), len(reg))
        return None
    logger.info("self-calibration: the largest consistent block has %d of %d images (focal "
                "length %s px); upgraded alone, the other %d images to be placed by absolute "
                "pose on its points", len(block), len(reg),
                ", ".join(f"{f:.1f}" for f in block_sc.focal if np.isfinite(f)),
                len(reg) - len(block))
    return block_sc, only_views(proj, block, "outside the largest block of images that "
                                "self-calibrates consistently")


def _largest_block(problem: ComponentProblem, reg: np.ndarray, calibrate,
                   options: UpgradeChoiceOptions):
    """processors.calibration_blocks' search over the registered views ``reg`` with
    ``calibrate`` (views -> a result with ``reliable``, or None), co-visibility from the core
    tracks; returns ``(block, its result, the size that is enough)``."""
    co = problem.core_obs
    C = covisibility(problem.obs_view[co], problem.core_index[problem.tracks.obs_track[co]],
                     len(problem.image_ids))
    enough = max(options.min_model_size,
                 int(np.ceil(options.calibration_blocks.min_fraction * len(reg))))
    block, result = largest_consistent_block(C, reg, calibrate, options.calibration_blocks,
                                             enough=enough)
    return block, result, enough


def only_views(proj, views: np.ndarray, why: str):
    """``proj`` (a ProjectiveResult) with only ``views`` registered; its other registered
    views unplaced, for ``why`` (the metric stage places them by absolute pose)."""
    registered = np.zeros_like(proj.registered)
    registered[views] = True
    unplaced = dict(proj.unplaced)
    unplaced.update({int(v): why for v in np.flatnonzero(proj.registered)
                     if not registered[v]})
    return dataclasses.replace(proj, registered=registered, unplaced=unplaced)


def core_observations_among(problem: ComponentProblem, views: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """The core observations among ``views`` (b,) sorted view indices, as (index into
    ``views`` (o,), core point index (o,)): what the upgrades test cheirality on."""
    pos = np.full(len(problem.image_ids), -1)
    pos[views] = np.arange(len(views))
    co = problem.core_obs
    ov = problem.obs_view[co]
    inside = pos[ov] >= 0
    return pos[ov][inside], problem.core_index[problem.tracks.obs_track[co]][inside]


class _QuietSelfCalibration:
    """Self-calibration's warnings off (the block search tries many blocks that fail)."""

    def __enter__(self):
        self.level = logger.level
        logger.setLevel(max(self.level, logging.ERROR))

    def __exit__(self, *exc):
        logger.setLevel(self.level)


def self_calibrate_views(problem: ComponentProblem, proj, data: DatabaseData,
                         options: UpgradeChoiceOptions, views: np.ndarray):
    """Self-calibration of the projective cameras of ``views`` (k,) sorted view indices, with
    the core observations among them (for cheirality)."""
    cam_ids = np.array([data.images[int(problem.image_ids[v])].camera_id for v in views])
    uniq_cams, cam_index = np.unique(cam_ids, return_inverse=True)
    pps = np.stack([principal_point(problem.cameras[v]) for v in views])
    focal_prior = np.array([
        mean_focal_length(data.cameras[c]) if data.cameras[c].has_prior_focal_length and
        data.cameras[c].model_known else np.nan for c in uniq_cams
    ])
    obs_image, obs_point = core_observations_among(problem, views)
    return self_calibrate(
        proj.P[views], proj.X, principal_points=pps, image_sizes=problem.sizes[views],
        camera_index=cam_index, focal_prior=focal_prior, options=options.self_calibration,
        obs_image_index=obs_image, obs_point_index=obs_point,
    )


def judge_candidate(problem: ComponentProblem, proj, data: DatabaseData, method: str,
                    K: np.ndarray, R: np.ndarray, t: np.ndarray, options: UpgradeChoiceOptions,
                    camera_params: dict[int, np.ndarray] | None = None):
    """A candidate upgrade K (r, 3, 3) [R (r, 3, 3) | t (r, 3)] of ``proj``'s registered
    views judged on the core tracks: triangulated, one metric BA (``camera_params``:
    camera_id -> (p,) parameters to start from), and the core observations within the filter
    threshold counted.  Returns ``(UpgradeCandidate, the core reconstruction, its BAReport,
    (K, R, t) after the BA)``."""
    threshold = options.metric_ba.filter_max_reproj_error
    reg = np.flatnonzero(proj.registered)
    _, ov, ot, oxy = problem.registered_observations(proj.registered)
    in_core = problem.core[ot]
    rec = build_metric(problem, proj.registered, data, K, R, t, threshold * 4, in_core=in_core)
    for camera_id, params in (camera_params or {}).items():
        if rec.exists_camera(int(camera_id)):
            rec.cameras[int(camera_id)].params = params
    pre = bundle_adjust(rec, options.metric_ba, refine_extra_params=False)
    K, R, t = metric_cameras(rec, problem.image_ids[reg])
    _, ok = triangulate_metric(K, R, t, problem.sizes[reg], ov, ot, oxy,
                               problem.tracks.n_tracks, threshold, obs_mask=in_core)
    return UpgradeCandidate(method, int(ok.sum()), int(in_core.sum())), rec, pre, (K, R, t)


def choose_upgrade(problem: ComponentProblem, proj, sc, data: DatabaseData,
                   options: UpgradeChoiceOptions) -> UpgradeChoice:
    """Self-calibration's upgrade; when it is unreliable, the first of these whose metric BA on
    the core tracks explains half of its core observations (else the one that explains the
    largest share; the images decide): self-calibration's own, the upgrade of the largest
    consistently self-calibrating block (consistent_block_stage: its other images are placed
    by absolute pose later), the other candidates (refined starts, then fixed focal
    lengths)."""
    if not options.core_tracks:
        return UpgradeChoice(sc.K, sc.R, sc.t)
    threshold = options.metric_ba.filter_max_reproj_error

    def candidates():
        yield sc, proj
        if sc.reliable:
            return
        # (the block's other images must be placed by absolute pose in the metric stage)
        if options.calibration_blocks.enabled and options.use_blocks:
            block = consistent_block_stage(problem, proj, data, options)
            if block is not None:
                yield block
        for alternative in sc.alternatives[:options.max_candidates]:
            yield alternative, proj

    choice = UpgradeChoice(sc.K, sc.R, sc.t)
    best_rec, best_share = None, -1.0
    for k, (cand, p) in enumerate(candidates()):
        reg = np.flatnonzero(p.registered)
        c, rec, pre, (K, R, t) = judge_candidate(problem, p, data, cand.method, cand.K, cand.R,
                                                 cand.t, options)
        c.block = p is not proj
        choice.candidates.append(c)
        if not sc.reliable:
            logger.info("upgrade candidate %d (%s%s): %d of %d core observations within %.0f "
                        "px after a metric BA (%d iterations, %.2f s)", k, cand.method,
                        f", a block of {reg.size} images" if c.block else "", c.explained,
                        c.core_observations, threshold, pre.iterations, pre.seconds)
        share = c.explained / max(c.core_observations, 1)
        if share > best_share:
            choice.chosen, choice.K, choice.R, choice.t, choice.core_ba = k, K, R, t, pre
            choice.core_observations = c.core_observations
            choice.projective = p if c.block else None
            choice.self_calibration = cand if c.block else None
            choice.core_reconstruction = rec
            best_rec, best_share = rec, share
        if choice.explains_core:
            break
    if len(choice.candidates) > 1:  # a doubtful start: converge on the core tracks first
        reg_ids = problem.image_ids[np.flatnonzero(
            (choice.projective or proj).registered)]
        choice.core_ba = bundle_adjust(best_rec, dataclasses.replace(
            options.metric_ba, function_tolerance=1e-6, max_num_iterations=200),
            refine_extra_params=False)
        choice.K, choice.R, choice.t = metric_cameras(best_rec, reg_ids)
    return choice


def calibrated_cameras(data: DatabaseData, calibration: dict[int, np.ndarray]) -> dict:
    """camera_id -> pycolmap.Camera of the database camera's model with the parameters of
    ``calibration`` (camera_id -> (p,)), for the cameras the database knows the model of."""
    import pycolmap

    out = {}
    for camera_id, params in calibration.items():
        c = data.cameras.get(int(camera_id))
        if c is not None and c.model_known:
            out[int(camera_id)] = pycolmap.Camera(model=c.model, width=c.width,
                                                  height=c.height, params=params)
    return out


def calibration_matrices(problem: ComponentProblem, data: DatabaseData,
                         calibration: dict[int, np.ndarray]) -> np.ndarray | None:
    """(n, 3, 3) the calibration of every view of ``problem`` from ``calibration`` (camera_id
    -> (p,) COLMAP parameters of the camera's model), or None when a view's camera has none."""
    K = {c: cam.calibration_matrix()
         for c, cam in calibrated_cameras(data, calibration).items()}
    cams = [data.images[int(i)].camera_id for i in problem.image_ids]
    if any(c not in K for c in cams):
        return None
    return np.array([K[c] for c in cams])


def calibrated_upgrade(problem: ComponentProblem, proj, data: DatabaseData,
                       calibration: dict[int, np.ndarray], options: UpgradeChoiceOptions
                       ) -> UpgradeChoice | None:
    """The metric upgrade of ``proj`` with the component's cameras known (``calibration``:
    camera_id -> (p,) parameters; estimators.known_calibration), judged on the core tracks by
    one metric BA (``options.metric_ba``: the intrinsics held).  When fewer than half of the
    views agree with the calibration (a projective frame of a near-planar scene can be bent
    as a whole, each part consistent on its own), the largest co-visible block that agrees
    (processors.calibration_blocks) is upgraded and the other views are left to be placed
    by absolute pose.  None when a view's camera is not in ``calibration`` or no block of
    ``calibration_blocks.min_fraction`` of the views agrees."""
    K_all = calibration_matrices(problem, data, calibration)
    if K_all is None:
        return None
    reg = np.flatnonzero(proj.registered)
    n = reg.size

    def upgrade(views: np.ndarray):
        try:
            return _calibrated_views(problem, proj, K_all, views, options)
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as e:
            logger.debug("%d views: the upgrade with the calibration failed (%s)", len(views),
                         e)
            return None

    up = upgrade(reg)
    if up is None:
        return None
    if up.consistent.sum() >= max(options.min_model_size, 0.5 * n):
        return _judged(problem, proj, data, "known calibration", reg[up.consistent], up, K_all,
                       calibration, options)
    block, up_block, enough = _largest_block(problem, reg, upgrade, options)
    if block is None or len(block) < enough:
        logger.info("upgrade with the component's calibration: no block of %.0f %% of the "
                    "images agrees with it (largest %d of %d)",
                    100 * options.calibration_blocks.min_fraction,
                    0 if block is None else len(block), n)
        return None
    return _judged(problem, proj, data, "known calibration, a consistent block",
                   np.sort(np.asarray(block)), up_block, K_all, calibration, options)


def _judged(problem: ComponentProblem, proj, data: DatabaseData, method: str,
            views: np.ndarray, up: "_CalibratedViews", K_all: np.ndarray,
            calibration: dict[int, np.ndarray], options: UpgradeChoiceOptions
            ) -> UpgradeChoice:
    """The upgrade ``up`` of ``views`` (the others left to be placed by absolute pose) judged
    on the core tracks (judge_candidate) as an UpgradeChoice."""
    reg = np.flatnonzero(proj.registered)
    p = proj if views.size == reg.size else only_views(
        proj, views, "its projective camera disagrees with the component's calibration")
    at = np.searchsorted(up.views, views)
    c, rec, pre, (K, R, t) = judge_candidate(problem, p, data, method, K_all[views],
                                             up.R[at], up.t[at], options,
                                             camera_params=calibration)
    c.block = views.size < reg.size
    logger.info("upgrade with the component's calibration (%s, %d of %d images): %d of %d "
                "core observations within %.0f px after a metric BA (%d iterations, %.2f s)",
                method, views.size, reg.size, c.explained, c.core_observations,
                options.metric_ba.filter_max_reproj_error, pre.iterations, pre.seconds)
    return UpgradeChoice(K, R, t, candidates=[c], core_observations=c.core_observations,
                         core_ba=pre, core_reconstruction=rec,
                         camera_params={int(k): np.asarray(v, dtype=float).copy()
                                        for k, v in calibration.items()},
                         projective=p if c.block else None)


@dataclass
class _CalibratedViews:
    """estimators.known_calibration's upgrade of some views (``views`` (b,) sorted)."""

    views: np.ndarray
    R: np.ndarray  #: (b, 3, 3)
    t: np.ndarray  #: (b, 3)
    consistent: np.ndarray  #: (b,) bool

    @property
    def reliable(self) -> bool:  # (processors.calibration_blocks asks)
        return bool(self.consistent.all())


def _calibrated_views(problem: ComponentProblem, proj, K_all: np.ndarray, views: np.ndarray,
                      options: UpgradeChoiceOptions) -> _CalibratedViews:
    """The upgrade of ``views`` (b,) sorted view indices with their known K (``K_all`` (n, 3,
    3)), with the core observations among them (for cheirality)."""
    obs_image, obs_point = core_observations_among(problem, views)
    up = upgrade_with_calibration(proj.P[views], proj.X, K_all[views],
                                  options.known_calibration, obs_image_index=obs_image,
                                  obs_point_index=obs_point)
    return _CalibratedViews(np.asarray(views), up.R, up.t, up.consistent)
