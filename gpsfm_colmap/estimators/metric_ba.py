"""Metric refinement with pycolmap (Ceres): build a ``pycolmap.Reconstruction`` from the
self-calibrated cameras and the tracks, bundle-adjust it, filter, complete/merge tracks.

* :func:`build_reconstruction` turns ``K, R, t, X`` + observations into a COLMAP 4.x
  reconstruction: one camera (with a trivial rig) per database camera, one image with a trivial,
  registered frame per registered image carrying *all* its keypoints (so point2D indices are the
  database's), one 3D point per finite track with ``point3D_id = track index + 1``.
* :func:`metric_refinement` runs pycolmap's bundle adjuster (focal length and distortion refined,
  principal point fixed by default, robust loss), filters observations with
  ``pycolmap.ObservationManager`` (reprojection error, triangulation angle, negative depth) and —
  given a *temporary copy* of the database — completes and merges tracks and triangulates
  left-out observations with ``pycolmap.IncrementalTriangulator`` over a
  ``pycolmap.DatabaseCache`` correspondence graph, then bundle-adjusts again.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pycolmap

from ..log import logger
from ..scene.camera import principal_point

__all__ = [
    "MetricBAOptions",
    "build_reconstruction",
    "metric_refinement",
    "bundle_adjust",
    "principal_point_cameras",
    "check_principal_points",
    "database_cache",
    "triangulator_options",
]

_LOSSES = {
    "trivial": pycolmap.LossFunctionType.TRIVIAL,
    "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
    "cauchy": pycolmap.LossFunctionType.CAUCHY,
    "huber": pycolmap.LossFunctionType.HUBER,
}


@dataclass
class MetricBAOptions:
    """Options of :func:`metric_refinement`."""

    refine_focal_length: bool = True
    #: Refine the principal points in every metric BA (COLMAP's default: fixed).  The mapper
    #: sets it for a model whose images tell them (``principal_point_min_images``).
    refine_principal_point: bool = False
    #: The mapper frees the principal points for the metric refinement when every camera of
    #: the model is shared by at least this many registered images, has COLMAP's default
    #: principal point (the image centre; another one is a calibration: kept), and the
    #: images tell it (:func:`check_principal_points`, on the core tracks).  0 turns it off.
    #: A camera's pixel grid is rarely centred on the optical axis: the Strecha ground
    #: truth's lies 23 px (0.6 %) from the centre, and a principal point fixed there turns
    #: every pose by as much (docs/results.md).
    principal_point_min_images: int = 3
    #: With ``refine_principal_point``: the cameras whose principal points may move (None:
    #: all).  A BA with a registered image of another camera holds every principal point
    #: (pycolmap frees all or none): an image placed later by absolute pose must not move a
    #: principal point its camera was never tested for.
    principal_point_camera_ids: tuple[int, ...] | None = None
    #: Significance level of the test that frees the principal points (a likelihood ratio
    #: against χ² with 2 degrees of freedom per camera; 1e-5: 23.0 for one camera).  Below
    #: the Gaussian 1e-3 (13.8): on 30 synthetic scenes of 6 images with the principal point
    #: at the centre the statistic had median 1.4 (χ²: 1.39) but 90th percentile 6.5 (4.6)
    #: and maximum 14.0 — residuals after a robust BA have heavier tails.  A principal
    #: point 14 px off gave 70–400, the Strecha scenes' (23 px) 193–1,270.
    principal_point_significance: float = 1e-5
    #: The test runs on about this many of the core tracks' points (each image's longest):
    #: its statistic grows with the observations, and a few thousand points tell a principal
    #: point 1 % off by two orders of magnitude above the threshold, at a fraction of the
    #: cost of a survey's core (14k points at 98 images).
    principal_point_test_points: int = 3000
    #: The test's BAs stop after this many iterations; a principal point whose free BA (or the
    #: fixed one after it) has not converged by then stays fixed.  The Strecha scenes' test
    #: BAs converge in 10-18; the aerial surveys' nearly parallel views leave a long valley
    #: (focal length against distance) that a BA creeps along for 75-200 iterations, 1-2 s,
    #: with the principal point wandering 7-100 px and a ratio of 0-8 at its end.
    principal_point_test_max_iterations: int = 50
    #: The principal points stay fixed when the test moves one farther than this fraction of
    #: the image's larger side (a lens shift or a crop beyond it is not estimated from the
    #: images; give it in the database).
    max_principal_point_shift: float = 0.05
    #: Refine the distortion parameters of the database's camera model.  They start at 0 and are
    #: only freed from the second round on, once the focal length and poses have settled.
    refine_extra_params: bool = True
    max_num_iterations: int = 100
    #: Ceres stopping tolerances (COLMAP's defaults are 0, 1e-4, 0: it then often runs to
    #: max_num_iterations for changes far below the noise).
    function_tolerance: float = 1e-6
    gradient_tolerance: float = 1e-10
    parameter_tolerance: float = 1e-8
    #: Ceres solves with SPARSE_SCHUR up to this many images, ITERATIVE_SCHUR above
    #: (pycolmap's ``max_num_images_direct_sparse_cpu_solver``, 1000 by default).  The merged
    #: model of the 1008-image survey (1.3 M observations), 5 LM iterations: 27.9 s sparse
    #: against 82.8 s iterative (3.0×), the same cost; above 2000 images not measured.
    max_num_images_direct_sparse_solver: int = 2000
    #: Robust loss of the reprojection residuals: "trivial", "soft_l1", "cauchy" or "huber".
    loss: str = "cauchy"
    #: Scale of the robust loss in pixels.
    loss_scale: float = 1.0
    #: After the last round's filter, one more BA with this loss (e.g. "trivial": plain
    #: least squares, as COLMAP's global BA), then the filter once more; None (this class's
    #: default; the mapper sets "trivial") or the same as ``loss`` skips it
    #: (:func:`final_bundle_adjustment`).  The mapper runs it once, after the verification
    #: (MapperOptions.metric_ba says why), not after each refinement: there, with the
    #: principal points fixed, it made the Strecha scenes 1-3 % worse.
    final_loss: str | None = None
    #: Observations with a larger reprojection error (px) are removed after each BA.
    filter_max_reproj_error: float = 4.0
    #: Points whose largest pairwise triangulation angle is below this (degrees) are removed.
    filter_min_tri_angle: float = 1.5
    #: With a database: add observations of existing tracks / merge tracks
    #: (IncrementalTriangulator.complete_all_tracks / merge_all_tracks).
    complete_tracks: bool = True
    merge_tracks: bool = True
    #: With a database: triangulate matched observations that are in no track yet
    #: (IncrementalTriangulator.complete_image on every registered image).
    triangulate_new_points: bool = True
    #: First round (0-based) that refines the distortion parameters (0 when the poses and focal
    #: lengths are already settled, e.g. by a BA on a subset of the points).
    extra_params_from_round: int = 1
    #: Rounds of (BA, filter[, triangulate]); the last round ends with a BA and a filter.
    num_rounds: int = 2
    #: Triangulate / complete / merge *before* each round's BA instead of after it (every round
    #: then ends with a BA and a filter): for cameras that are already refined (e.g. on a subset
    #: of the points), one round does what two do otherwise, with one BA fewer.
    triangulate_first: bool = False
    #: Deregister images whose camera became bogus (focal ratio outside [0.1, 10], |k| > 1)
    #: or that keep fewer than this many observations (pycolmap.ObservationManager.filter_frames).
    min_num_observations_per_image: int = 10
    #: Ceres threads (-1: all).
    num_threads: int = -1
    #: Seed of the triangulator's RANSAC (deterministic output).
    random_seed: int = 0
    #: Print Ceres' summary.
    print_summary: bool = False

    def validate(self) -> str:
        """The first problem with these options, or ""."""
        checks = [
            (self.filter_max_reproj_error > 0, "filter_max_reproj_error must be positive"),
            (0 <= self.filter_min_tri_angle < 90,
             "filter_min_tri_angle must be in [0, 90) degrees"),
            (self.principal_point_min_images >= 0,
             "principal_point_min_images must be 0 or more"),
            (0 < self.principal_point_significance < 1,
             "metric_ba.principal_point_significance must be in (0, 1)"),
            (self.max_principal_point_shift > 0,
             "metric_ba.max_principal_point_shift must be positive"),
            (self.principal_point_test_max_iterations >= 1,
             "metric_ba.principal_point_test_max_iterations must be at least 1"),
        ]
        return next((message for ok, message in checks if not ok), "")


# ---------------------------------------------------------------------------------------------
# building the reconstruction


def _model_name(model: Any) -> str:
    return model if isinstance(model, str) else getattr(model, "name", str(model))


def _add_cameras(rec: pycolmap.Reconstruction, cameras: Mapping[int, Any],
                 images: Mapping[int, Any], image_ids: np.ndarray, K: np.ndarray) -> None:
    """One camera (with a trivial rig) per database camera used by a registered image.

    ``image_ids`` (n,), ``K`` (n, 3, 3): the focal is the mean of the camera's images' focals
    ``(K_00 + K_11) / 2``; the principal point is the database's, the distortion 0.
    """
    cam_of = np.array([images[int(i)].camera_id for i in image_ids], dtype=np.int64)
    focal_img = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    for camera_id in np.unique(cam_of):
        db_cam = cameras[int(camera_id)]
        f = float(np.mean(focal_img[cam_of == camera_id]))
        cam = pycolmap.Camera.create_from_model_name(
            int(camera_id), _model_name(db_cam.model), f, int(db_cam.width), int(db_cam.height))
        params = np.array(cam.params, dtype=float)
        db_params = np.asarray(db_cam.params, dtype=float)
        pp_idx = list(cam.principal_point_idxs())
        if db_params.shape == params.shape:
            params[pp_idx] = db_params[pp_idx]
        params[list(cam.focal_length_idxs())] = f
        params[list(cam.extra_params_idxs())] = 0.0
        cam.params = params
        cam.has_prior_focal_length = bool(getattr(db_cam, "has_prior_focal_length", False))
        rec.add_camera_with_trivial_rig(cam)


def _add_images(rec: pycolmap.Reconstruction, images: Mapping[int, Any],
                keypoints: Mapping[int, np.ndarray], image_ids: np.ndarray, R: np.ndarray,
                t: np.ndarray) -> None:
    """The images ``image_ids`` (n,) with all their keypoints and registered trivial frames of
    pose cam_from_world ``(R (n, 3, 3), t (n, 3))``."""
    for k, image_id in enumerate(image_ids):
        db_im = images[int(image_id)]
        kp = np.asarray(keypoints[int(image_id)], dtype=np.float64)[:, :2]
        im = pycolmap.Image(name=db_im.name, keypoints=np.ascontiguousarray(kp),
                            camera_id=int(db_im.camera_id), image_id=int(image_id))
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R[k]), t[k])
        rec.add_image_with_trivial_frame(im, pose)


def _valid_observations(image_ids: np.ndarray, keypoints: Mapping[int, np.ndarray],
                        X: np.ndarray, oi: np.ndarray, op: np.ndarray, ot: np.ndarray):
    """The observations of registered images, existing keypoints and finite points.

    ``oi``, ``op``, ``ot`` (n_obs,): image id, keypoint index, row of ``X`` (m, 3).  Returns
    ``(oi, op, ot, k_of)`` of the valid ones (``k_of``: row of the image in ``image_ids``),
    ``kp_all`` (sum n_kp, 2) the registered images' keypoints one after the other,
    ``kp_offset`` (n + 1,) where each image's start and ``n_kp`` (n,) their counts.
    """
    n = len(image_ids)
    # row of each observation's image in image_ids (-1: not registered)
    sorter = np.argsort(image_ids)
    pos = np.clip(np.searchsorted(image_ids, oi, sorter=sorter), 0, max(n - 1, 0))
    k_of = sorter[pos] if n else np.full(len(oi), -1)
    k_of = np.where(image_ids[k_of] == oi, k_of, -1) if n else k_of
    kp_all = [np.asarray(keypoints[int(i)], dtype=np.float64)[:, :2] for i in image_ids]
    n_kp = np.array([len(k) for k in kp_all], dtype=np.int64)
    kp_offset = np.concatenate([[0], np.cumsum(n_kp)])
    kp_all = np.concatenate(kp_all) if n else np.zeros((0, 2))
    valid = (k_of >= 0) & (ot >= 0) & (ot < len(X)) & (op >= 0)
    valid[valid] &= op[valid] < n_kp[k_of[valid]]
    valid[valid] &= np.all(np.isfinite(X[ot[valid]]), axis=1)
    oi, op, ot, k_of = oi[valid], op[valid], ot[valid], k_of[valid]
    return oi, op, ot, k_of, kp_all, kp_offset, n_kp


def _pinhole_errors(K, R, t, X, xy, k_of, ot) -> np.ndarray:
    """(k,) reprojection error in px of the observations ``xy`` (k, 2) of points ``X[ot]`` in
    images ``k_of`` with the pinhole part ``K (R X + t)``; inf where not finite."""
    Xc = np.einsum("oij,oj->oi", R[k_of], X[ot]) + t[k_of]
    x = np.einsum("oij,oj->oi", K[k_of], Xc)
    with np.errstate(invalid="ignore", divide="ignore"):
        err = np.linalg.norm(x[:, :2] / x[:, 2:3] - xy, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def _one_per_track_image(oi, op, ot, k_of, err):
    """Of several observations of a track in one image only the one with the smallest error
    ``err`` (k,); returns ``(oi, op, ot, err)`` sorted by track, image."""
    order = np.lexsort((err, k_of, ot))  # by track, image, error
    oi, op, ot, k_of = oi[order], op[order], ot[order], k_of[order]
    first = np.ones(len(ot), dtype=bool)
    first[1:] = (ot[1:] != ot[:-1]) | (k_of[1:] != k_of[:-1])
    return oi[first], op[first], ot[first], err[order][first]


def _one_track_per_keypoint(oi, op, ot, err, n_kp):
    """A keypoint claimed by two tracks stays with the one that reprojects best.

    ``n_kp`` (n,) keypoints per image bounds the keypoint index.  Returns ``(oi, op, ot, err,
    n_conflicts)``: the kept observations and how many were dropped.
    """
    key = oi * (int(n_kp.max(initial=0)) + 1) + op
    order = np.lexsort((ot, err, key))
    _, keep_idx = np.unique(key[order], return_index=True)
    keep = np.zeros(len(ot), dtype=bool)
    keep[order[keep_idx]] = True
    n_conflicts = int(np.sum(~keep))
    return oi[keep], op[keep], ot[keep], err[keep], n_conflicts


def _add_points(rec: pycolmap.Reconstruction, X: np.ndarray, oi, op, ot, err,
                min_track_length: int) -> tuple[int, float]:
    """One 3D point (``point3D_id = j + 1``) per track ``j`` with at least ``min_track_length``
    observations ``(oi, op, ot)`` (k,).  Returns (points added, median ``err`` (k,) of their
    observations in px, NaN when none)."""
    # group by track
    order = np.argsort(ot, kind="stable")
    oi, op, ot, err = oi[order], op[order], ot[order], err[order]
    tracks, starts, counts = np.unique(ot, return_index=True, return_counts=True)
    long_enough = counts >= min_track_length
    # The one Python loop left (pycolmap adds points one by one); plain ints and
    # Track.add_element(image_id, point2D_idx) are ~2.5x faster than TrackElement lists.
    oil, opl = oi.tolist(), op.tolist()
    for j, s, e in zip(tracks[long_enough].tolist(), starts[long_enough].tolist(),
                       (starts + counts)[long_enough].tolist()):
        track = pycolmap.Track()
        for i, p in zip(oil[s:e], opl[s:e]):
            track.add_element(i, p)
        pt = pycolmap.Point3D()
        pt.xyz = X[j]
        pt.track = track
        rec.add_point3D_with_id(j + 1, pt)
    rec.update_point_3d_errors()
    used = np.repeat(long_enough, counts)
    return int(long_enough.sum()), float(np.median(err[used])) if used.any() else float("nan")


def build_reconstruction(
    cameras: Mapping[int, Any],
    images: Mapping[int, Any],
    keypoints: Mapping[int, np.ndarray],
    image_ids: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    X: np.ndarray,
    obs_image_id: np.ndarray,
    obs_point2D_idx: np.ndarray,
    obs_track: np.ndarray,
    min_track_length: int = 2,
) -> pycolmap.Reconstruction:
    """A ``pycolmap.Reconstruction`` from a metric reconstruction and its tracks.

    Args:
        cameras: ``camera_id → Camera`` with ``.camera_id, .model`` (COLMAP model name),
            ``.width, .height, .params`` (np.ndarray) and ``.has_prior_focal_length``.
        images: ``image_id → Image`` with ``.image_id, .name, .camera_id``.
        keypoints: ``image_id → (N, 2+)`` keypoints in pixels (all of them, database order).
        image_ids: (n,) the registered images, in the order of ``K, R, t``.
        K: (n, 3, 3) calibrations (the focal of a camera is the mean of its images' focals).
        R: (n, 3, 3) rotations, t: (n, 3) translations (cam_from_world).
        X: (m, 3) points; non-finite rows are skipped.
        obs_image_id, obs_point2D_idx, obs_track: (n_obs,) observations: image id, keypoint index
            in that image, row of ``X``.
        min_track_length: tracks with fewer valid observations are skipped.

    Returns:
        The reconstruction.  Principal points come from the database parameters, distortion is 0.
        Point ``j`` of ``X`` gets ``point3D_id = j + 1``.  Within a track, of several
        observations in one image only the one with the smallest reprojection error is kept;
        a keypoint claimed by two tracks stays with the track it reprojects best in.
    """
    image_ids = np.asarray(image_ids, dtype=np.int64)
    K, R, t, X = (np.asarray(a, dtype=float) for a in (K, R, t, X))
    n = len(image_ids)
    if K.shape != (n, 3, 3) or R.shape != (n, 3, 3) or t.shape != (n, 3):
        raise ValueError("K, R, t must be (n, 3, 3), (n, 3, 3), (n, 3) for n image_ids")
    rec = pycolmap.Reconstruction()
    _add_cameras(rec, cameras, images, image_ids, K)
    _add_images(rec, images, keypoints, image_ids, R, t)
    # observations: keep valid ones, one per (track, image) (the best), one track per keypoint
    oi, op, ot, k_of, kp_all, kp_offset, n_kp = _valid_observations(
        image_ids, keypoints, X, np.asarray(obs_image_id, dtype=np.int64),
        np.asarray(obs_point2D_idx, dtype=np.int64), np.asarray(obs_track, dtype=np.int64))
    # reprojection error with the pinhole part, for choosing among duplicates
    err = _pinhole_errors(K, R, t, X, kp_all[kp_offset[k_of] + op], k_of, ot)
    oi, op, ot, err = _one_per_track_image(oi, op, ot, k_of, err)
    oi, op, ot, err, n_conflicts = _one_track_per_keypoint(oi, op, ot, err, n_kp)
    n_points, median_err = _add_points(rec, X, oi, op, ot, err, min_track_length)
    logger.info("reconstruction built: %d cameras, %d images, %d points (%d conflicting "
                "observations dropped), median observation reprojection error %.3f px",
                rec.num_cameras(), rec.num_reg_images(), n_points, n_conflicts, median_err)
    return rec


# ---------------------------------------------------------------------------------------------
# bundle adjustment and filtering


@dataclass
class BAReport:
    """What one pycolmap bundle adjustment did (Ceres costs: ½ Σ ρ(r²))."""

    initial_cost: float
    final_cost: float
    iterations: int
    termination: str  #: Ceres' termination type (CONVERGENCE, NO_CONVERGENCE, FAILURE, ...)
    usable: bool  #: Ceres' ``is_solution_usable``
    num_residuals: int
    seconds: float
    loss: str
    loss_scale: float
    function_tolerance: float
    #: Observations the filter after it removed (the final BA's; None: no filter ran).
    filtered_observations: int | None = None


@dataclass
class PrincipalPointTest:
    """The principal-point test (:func:`check_principal_points`) of one model."""

    free: bool  #: significant and within the limit: the refinement frees them
    significant: bool  #: the likelihood ratio above the χ² quantile
    within_limit: bool  #: no principal point moved farther than the limit
    converged: bool  #: both BAs at an optimum
    statistic: float  #: the likelihood ratio m (C0 − C1) / C0
    threshold: float  #: its χ² quantile
    shift_px: dict[int, float]  #: camera_id -> how far its principal point moved (px)
    principal_point: dict[int, tuple]  #: camera_id -> (x, y) after the free BA
    camera_params: dict[int, np.ndarray]  #: camera_id -> (p,) all its parameters, free BA
    initial_cost: float  #: C0, the fixed BA's (nan when it was not run)
    final_cost: float  #: C1, the free BA's
    seconds: float


def bundle_adjust(rec: pycolmap.Reconstruction, options: MetricBAOptions | None = None,
                  refine_extra_params: bool | None = None,
                  constant_camera_ids: Sequence[int] = ()) -> BAReport:
    """One pycolmap bundle adjustment of all registered images and their points (in place).

    The gauge is fixed by two camera poses (``BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD``);
    the intrinsics of ``constant_camera_ids`` are held.
    """
    o = options or MetricBAOptions()
    bo = pycolmap.BundleAdjustmentOptions()
    bo.refine_focal_length = o.refine_focal_length
    refine_pp = o.refine_principal_point
    if refine_pp and o.principal_point_camera_ids is not None:
        refine_pp = {int(rec.image(i).camera_id) for i in rec.reg_image_ids()} <= set(
            o.principal_point_camera_ids)
    bo.refine_principal_point = refine_pp
    bo.refine_extra_params = o.refine_extra_params if refine_extra_params is None else \
        refine_extra_params
    bo.print_summary = o.print_summary
    if o.loss not in _LOSSES:
        raise ValueError(f"unknown loss {o.loss!r}; use one of {sorted(_LOSSES)}")
    bo.ceres.loss_function_type = _LOSSES[o.loss]
    bo.ceres.loss_function_scale = o.loss_scale
    bo.ceres.max_num_images_direct_sparse_cpu_solver = int(o.max_num_images_direct_sparse_solver)
    bo.ceres.solver_options.max_num_iterations = o.max_num_iterations
    bo.ceres.solver_options.num_threads = o.num_threads
    bo.ceres.solver_options.function_tolerance = o.function_tolerance
    bo.ceres.solver_options.gradient_tolerance = o.gradient_tolerance
    bo.ceres.solver_options.parameter_tolerance = o.parameter_tolerance
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    for camera_id in constant_camera_ids:
        config.set_constant_cam_intrinsics(int(camera_id))
    if len(rec.reg_image_ids()) >= 2:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    t0 = time.perf_counter()
    summary = pycolmap.create_default_bundle_adjuster(bo, config, rec).solve()
    dt = time.perf_counter() - t0
    cs = getattr(summary, "ceres_summary", None)  # absent when there was nothing to solve
    nan = float("nan")
    return BAReport(
        initial_cost=float(cs.initial_cost) if cs is not None else nan,
        final_cost=float(cs.final_cost) if cs is not None else nan,
        iterations=int(cs.num_successful_steps + cs.num_unsuccessful_steps) if cs is not None
        else 0,
        termination=str(summary.termination_type).split(".")[-1],
        usable=bool(summary.is_solution_usable()),
        num_residuals=int(summary.num_residuals),
        seconds=dt,
        loss=o.loss,
        loss_scale=float(o.loss_scale),
        function_tolerance=float(o.function_tolerance),
    )


def _stats(rec: pycolmap.Reconstruction) -> dict:
    rec.update_point_3d_errors()
    return dict(
        num_reg_images=rec.num_reg_images(),
        num_points3D=rec.num_points3D(),
        num_observations=rec.compute_num_observations(),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error())
        if rec.num_points3D() else float("nan"),
        focal={int(c): float(cam.mean_focal_length()) for c, cam in rec.cameras.items()},
    )


def database_cache(db: pycolmap.Database, image_names: set[str]) -> pycolmap.DatabaseCache:
    """pycolmap's in-memory correspondence graph of ``image_names`` (glog quiet unless DEBUG)."""
    copts = pycolmap.DatabaseCacheOptions()
    copts.image_names = image_names
    # DatabaseCache logs a dozen INFO lines through glog; keep them for --verbose only
    old_level = pycolmap.logging.minloglevel
    if not logger.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = max(old_level, 1)
    try:
        return pycolmap.DatabaseCache.create(db, copts)
    finally:
        pycolmap.logging.minloglevel = old_level


def triangulator_options(o: MetricBAOptions) -> pycolmap.IncrementalTriangulatorOptions:
    """Triangulation, completion and merging with the refinement's filter thresholds."""
    topt = pycolmap.IncrementalTriangulatorOptions()
    topt.complete_max_reproj_error = o.filter_max_reproj_error
    topt.merge_max_reproj_error = o.filter_max_reproj_error
    topt.min_angle = o.filter_min_tri_angle
    topt.random_seed = o.random_seed
    return topt


def open_triangulator(rec: pycolmap.Reconstruction, database_path: str, o: MetricBAOptions):
    """Correspondence graph (DatabaseCache), ObservationManager and IncrementalTriangulator over
    ``rec``, or ``None`` (with a logged reason) when the database does not fit ``rec``.

    ``pycolmap.Database.open`` may migrate the file in place: the caller passes a temporary copy.
    """
    db = pycolmap.Database.open(str(database_path))
    try:
        for image_id in rec.reg_image_ids():
            im = rec.image(image_id)
            if not db.exists_image(image_id) or db.read_image(image_id).name != im.name:
                logger.warning("track completion skipped: image %d (%s) is not in the database",
                               image_id, im.name)
                return None
            if db.num_keypoints_for_image(image_id) != im.num_points2D():
                logger.warning("track completion skipped: image %d has %d keypoints in the "
                               "database but %d points2D", image_id,
                               db.num_keypoints_for_image(image_id), im.num_points2D())
                return None
        cache = database_cache(db, {rec.image(i).name for i in rec.reg_image_ids()})
    finally:
        db.close()
    graph = cache.correspondence_graph
    for image_id in rec.reg_image_ids():
        if not graph.exists_image(image_id):
            logger.warning("track completion skipped: image %d has no correspondences", image_id)
            return None
    obs_manager = pycolmap.ObservationManager(rec, graph)
    triangulator = pycolmap.IncrementalTriangulator(graph, rec, obs_manager)
    topt = triangulator_options(o)
    # keep the objects that must outlive the triangulator together
    return dict(cache=cache, graph=graph, obs_manager=obs_manager, triangulator=triangulator,
                options=topt)


def final_bundle_adjustment(rec: pycolmap.Reconstruction, options: MetricBAOptions,
                            obs_manager: Any = None) -> BAReport | None:
    """One BA with ``options.final_loss`` (the mapper's: plain least squares, as COLMAP's global
    BA) and the filter once more, in place; None when there is nothing to adjust.  The
    robust rounds of :func:`metric_refinement` have removed the outliers by then."""
    if not options.final_loss or rec.num_points3D() == 0 or rec.num_reg_images() < 2:
        return None
    o = dataclasses.replace(options, loss=options.final_loss)
    obs_manager = obs_manager or pycolmap.ObservationManager(rec)
    out = bundle_adjust(rec, o, refine_extra_params=o.refine_extra_params)
    out.filtered_observations = int(
        obs_manager.filter_all_points3D(o.filter_max_reproj_error, o.filter_min_tri_angle))
    logger.info("metric BA, %s loss: cost %.4g → %.4g (%d it, %.2f s), %d observations "
                "filtered", o.final_loss, out.initial_cost, out.final_cost,
                out.iterations, out.seconds, out.filtered_observations)
    return out


def principal_point_cameras(rec: pycolmap.Reconstruction, database_cameras: Mapping[int, Any],
                            min_images: int) -> list[int]:
    """The cameras of ``rec`` whose principal point :func:`check_principal_points` may free:
    shared by at least ``min_images`` registered images (fewer views do not separate a
    principal-point shift from a rotation of each camera), with the database's principal
    point at the image centre, COLMAP's default (another one is a calibration: kept)."""
    if min_images <= 0:
        return []
    counts: dict[int, int] = {}
    for image_id in rec.reg_image_ids():
        cid = int(rec.image(image_id).camera_id)
        counts[cid] = counts.get(cid, 0) + 1
    out = []
    for cid, n in sorted(counts.items()):
        cam = database_cameras.get(cid)
        if n < min_images or cam is None:
            continue
        if np.allclose(principal_point(cam), [cam.width / 2.0, cam.height / 2.0], atol=1e-6,
                       rtol=0):
            out.append(cid)
    return out


def _outside_longest_per_image(rec: pycolmap.Reconstruction, budget: int) -> list[int]:
    """Point ids outside the union of every registered image's ``budget / images`` longest
    tracks (at least 10 each): a subset that still holds every image's pose."""
    ids = list(rec.reg_image_ids())
    per_image = max(10, budget // max(len(ids), 1))
    length = {pid: p.track.length() for pid, p in rec.points3D.items()}
    keep: set[int] = set()
    for image_id in ids:
        mine = [p.point3D_id for p in rec.image(image_id).points2D if p.has_point3D()]
        mine.sort(key=lambda pid: (-length[pid], pid))
        keep.update(mine[:per_image])
    return [pid for pid in length if pid not in keep]


def check_principal_points(rec: pycolmap.Reconstruction, camera_ids: Sequence[int],
                          options: MetricBAOptions | None = None
                          ) -> tuple[PrincipalPointTest, pycolmap.Reconstruction] | None:
    """Do the images tell the principal points of ``camera_ids``?  (``rec`` is not changed.)

    Two converged BAs of a copy of ``rec`` (about ``options.principal_point_test_points`` of
    its points: each image's longest tracks) on the same observations, distortion as
    ``options.refine_extra_params`` says and every other camera's intrinsics held: the
    principal points of ``camera_ids`` free (cost C1 over m scalar residuals), then fixed
    again at the database's, starting from the free optimum (cost C0).  They are free for
    the rest of the refinement (``"free"``) when the likelihood ratio m (C0 − C1) / C0 is
    above the χ² quantile of 2 k degrees of freedom at ``options.principal_point_significance``
    (k cameras) and no principal point moved farther than ``options.max_principal_point_shift``
    of its image's larger side: a camera whose images do not tell its principal point from its
    rotation (few or nearly parallel views) keeps the database's, as COLMAP's mappers keep it.

    Both BAs stop after ``options.principal_point_test_max_iterations``; when either has not
    converged by then (or failed) there is no pair of optima to compare, and the principal
    points stay at the database's.

    Returns None when there is nothing to test, else the :class:`PrincipalPointTest` and the
    copy of ``rec`` after the free BA (a start for the refinement).
    """
    # scipy.special, not scipy.stats: the same quantile (chdtri = chi2.isf) without the 1 s
    # import of scipy.stats, a fifth of a small scene's run
    from scipy.special import chdtri

    o = options or MetricBAOptions()
    camera_ids = [int(c) for c in camera_ids if int(c) in rec.cameras]
    if not camera_ids or rec.num_reg_images() < 2 or rec.num_points3D() == 0:
        return None
    t0 = time.perf_counter()
    rec = pycolmap.Reconstruction(rec)
    if rec.num_points3D() > o.principal_point_test_points > 0:
        for pid in _outside_longest_per_image(rec, o.principal_point_test_points):
            rec.delete_point3D(pid)
    # converged: the principal point moves slowly, and Ceres' 1e-3 would stop it half-way;
    # 1e-5 puts the statistic within ~0.1 of its limit on the Strecha core tracks (m ~ 1e4)
    converged = dataclasses.replace(o, function_tolerance=min(o.function_tolerance, 1e-5),
                                    max_num_iterations=o.principal_point_test_max_iterations,
                                    refine_principal_point=False,
                                    principal_point_camera_ids=None)

    def pp(c: int) -> np.ndarray:
        cam = rec.cameras[c]
        return np.array([cam.principal_point_x, cam.principal_point_y])

    pp0 = {c: pp(c) for c in camera_ids}
    others = sorted({int(rec.image(i).camera_id) for i in rec.reg_image_ids()}
                    - set(camera_ids))
    # The ratio needs two optima.  The start (the upgrade choice's BA, stopped at 1e-3) may
    # lie in a long valley (nearly parallel views: focal length against distance) that a BA
    # creeps along, fixed or free, for 75-200 iterations; Ceres' relative tolerance can stop
    # it there early, and a second BA then removes the rest of the valley with or without
    # the principal point: fixed first, then free, once freed a centred principal point
    # 11 px off on the 98-image survey (rotations 3x worse).  So the free BA runs first, and
    # the fixed one from the free optimum, the principal point put back: next to its own
    # optimum (8-21 iterations on the Strecha scenes and the surveys).  A BA that does not
    # converge within the cap has found no optimum: no test.
    def optimum(r: BAReport) -> bool:  # (NO_CONVERGENCE: the cap; FAILURE: Ceres gave up)
        return r.usable and r.termination in ("CONVERGENCE", "USER_SUCCESS")

    free = bundle_adjust(rec, dataclasses.replace(converged, refine_principal_point=True),
                         constant_camera_ids=others)
    converged_both = optimum(free)
    c0, c1 = float("nan"), free.final_cost
    if converged_both:  # (else no optimum to compare: fixed, without a second BA)
        fixed_rec = pycolmap.Reconstruction(rec)
        for c in camera_ids:
            cam = fixed_rec.cameras[c]
            cam.principal_point_x, cam.principal_point_y = pp0[c]
        fixed = bundle_adjust(fixed_rec, converged, constant_camera_ids=others)
        converged_both = optimum(fixed)
        c0 = fixed.final_cost
    m = free.num_residuals
    # (≥ 0: a fixed model is a special case of the free one, but the free BA too may stop
    # short of its optimum; a non-finite cost says nothing: fixed.  Not guarded: a fixed BA
    # that Ceres' relative tolerance stops on a slope above its optimum — it starts next to
    # it here — would make C0 too high.)
    statistic = max(0.0, float(m * (c0 - c1) / c0)) if converged_both and \
        np.isfinite(c0) and np.isfinite(c1) and c0 > 0 else 0.0
    threshold = float(chdtri(2 * len(camera_ids), o.principal_point_significance))
    shift = {c: float(np.linalg.norm(pp(c) - pp0[c])) for c in camera_ids}
    within = bool(free.usable) and all(
        np.isfinite(s) and s <= o.max_principal_point_shift *
        max(rec.cameras[c].width, rec.cameras[c].height) for c, s in shift.items())
    significant = statistic > threshold
    test = PrincipalPointTest(
        free=within and significant, significant=significant, within_limit=within,
        converged=converged_both, statistic=statistic, threshold=threshold, shift_px=shift,
        principal_point={c: tuple(pp(c)) for c in camera_ids},
        camera_params={c: np.array(rec.cameras[c].params) for c in camera_ids},
        initial_cost=c0, final_cost=c1, seconds=time.perf_counter() - t0)
    return test, rec


def metric_refinement(rec: pycolmap.Reconstruction, options: MetricBAOptions | None = None,
                      database_path: str | None = None) -> dict:
    """Refine a metric reconstruction in place: BA, filter, complete/merge tracks, BA, ...

    Args:
        rec: from :func:`build_reconstruction`.
        options: :class:`MetricBAOptions`.
        database_path: optional path of a TEMPORARY COPY of the COLMAP database (opened with
            ``pycolmap.Database.open``, which may migrate it) for track completion / merging and
            triangulation of left-out observations.  None: BA and filtering only.

    Returns:
        info: ``initial``/``final`` stats (images, points, observations, mean reprojection error,
        focal per camera), per-round ``rounds`` (BA costs and seconds, filtered, completed,
        merged, triangulated observations), ``deregistered_image_ids``, ``seconds``.
    """
    o = options or MetricBAOptions()
    t_start = time.perf_counter()
    info: dict = dict(initial=_stats(rec), rounds=[], deregistered_image_ids=[])
    if rec.num_points3D() == 0 or rec.num_reg_images() < 2:
        raise ValueError("metric refinement needs at least 2 registered images and 1 point")

    tri = None
    if database_path is not None and (o.complete_tracks or o.merge_tracks
                                      or o.triangulate_new_points):
        tri = open_triangulator(rec, database_path, o)
    obs_manager = tri["obs_manager"] if tri else pycolmap.ObservationManager(rec)
    # points behind a camera (from the projective stage's outliers) cannot be fixed by BA
    info["prefiltered_negative_depth"] = int(obs_manager.filter_observations_with_negative_depth())

    def triangulate(rinfo: dict) -> None:
        t0 = time.perf_counter()
        tr, topt = tri["triangulator"], tri["options"]
        if o.triangulate_new_points:
            rinfo["triangulated"] = int(sum(tr.complete_image(topt, i)
                                            for i in rec.reg_image_ids()))
        if o.complete_tracks:
            rinfo["completed"] = int(tr.complete_all_tracks(topt))
        if o.merge_tracks:
            rinfo["merged"] = int(tr.merge_all_tracks(topt))
        rinfo["triangulation_seconds"] = time.perf_counter() - t0

    for r in range(max(1, o.num_rounds)):
        last = r == max(1, o.num_rounds) - 1
        rinfo: dict = {}
        if tri is not None and o.triangulate_first:
            triangulate(rinfo)
        # distortion starts at 0: free it once focal and poses have settled
        extra = o.refine_extra_params and (r >= o.extra_params_from_round or o.num_rounds <= 1)
        rinfo["ba"] = bundle_adjust(rec, o, refine_extra_params=extra)
        rinfo["filtered_observations"] = int(
            obs_manager.filter_all_points3D(o.filter_max_reproj_error, o.filter_min_tri_angle))
        rinfo["filtered_negative_depth"] = int(
            obs_manager.filter_observations_with_negative_depth())
        bad_frames = obs_manager.filter_frames(0.1, 10.0, 1.0, o.min_num_observations_per_image)
        removed: list[int] = []
        for frame_id in bad_frames:
            removed += [d.id for d in rec.frame(frame_id).data_ids]
            obs_manager.deregister_frame(frame_id)
        if removed:   # one line for all of them: a failed model can lose every image here
            shown = ", ".join(map(str, removed[:10])) + (
                f" and {len(removed) - 10} more" if len(removed) > 10 else "")
            logger.warning("metric refinement: deregistering %d image(s) (bogus camera or too "
                           "few observations): %s", len(removed), shown)
            info["deregistered_image_ids"] += removed
        if tri is not None and not last and not o.triangulate_first:
            triangulate(rinfo)
        rinfo.update(_stats(rec))
        info["rounds"].append(rinfo)
        logger.info("metric BA round %d: cost %.4g → %.4g (%d it, %.2f s), %d observations "
                    "filtered, %s; %d points, mean reprojection error %.3f px", r + 1,
                    rinfo["ba"].initial_cost, rinfo["ba"].final_cost,
                    rinfo["ba"].iterations, rinfo["ba"].seconds,
                    rinfo["filtered_observations"],
                    ", ".join(f"{k} {rinfo[k]}" for k in ("triangulated", "completed", "merged")
                              if k in rinfo) or "no track completion",
                    rinfo["num_points3D"], rinfo["mean_reprojection_error"])
    if o.final_loss and o.final_loss != o.loss:
        info["polish"] = final_bundle_adjustment(rec, o, obs_manager)
    info["final"] = _stats(rec)
    info["seconds"] = time.perf_counter() - t_start
    return info
