"""The mapper: a COLMAP database in, COLMAP sparse models out.

Reads top to bottom like the guide's diagram::

    read database (read-only)
    -> EFNS F for every usable pair (COLMAP's F where EFNS does not converge), and the
       matches it keeps (those within 3 σ̂ of its F: F is fitted again without the others)
    -> tracks + view graph from the kept matches
    -> per view-graph component: triplet cover -> ADMM -> projective cameras
       -> triangulation -> projective BA                       (controllers.projective)
    -> self-calibration (metric upgrade)                        (estimators.self_calibration)
    -> pycolmap model + metric BA, track completion/filtering   (estimators.metric_ba)
    -> write OUT/0, OUT/1, ... (largest first, each complete or absent)
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError
from ..estimators.efns import EFNSOptions, efns_fundamental_batch
from ..estimators.metric_ba import (MetricBAOptions, build_reconstruction, bundle_adjust,
                                   database_cache, metric_refinement, triangulator_options)
from ..estimators.self_calibration import SelfCalibrationOptions, self_calibrate
from ..estimators.triangulation import triangulate_tracks
from ..io.database import (DatabaseData, ReadOptions, check_database_path, read_database,
                           write_sanitized_copy)
from ..io.model_writer import prepare_output_path, write_models
from ..log import StageTimer, logger, progress, quiet_pycolmap
from ..scene.tracks import TrackOptions, Tracks, build_tracks
from ..scene.view_graph import ViewGraph
from ..estimators.projective_ba import ProjectiveBAOptions
from .projective import ProjectiveOptions, projective_reconstruction


@dataclass
class MapperOptions:
    """All options of the mapper; the nested dataclasses are each stage's own."""

    read: ReadOptions = field(default_factory=ReadOptions)
    tracks: TrackOptions = field(default_factory=TrackOptions)
    #: Re-estimate every pair's F by maximum likelihood (EFNS) before the global stage.
    use_efns: bool = True
    #: Started from COLMAP's F (same optimum as a Taubin start on real data, one step fewer).
    #: Matches farther than 3 σ̂ (the pair's robust noise level, at least 0.5 px) from the ML F
    #: are dropped, F is re-estimated once without them, and the tracks are built from the rest:
    #: a matcher's 4 px epipolar band lets through wrong matches on repeated structure, which
    #: then chain into wrong tracks.
    efns: EFNSOptions = field(default_factory=lambda: EFNSOptions(
        init="given", outlier_sigmas=3.0, max_drop_rounds=1))
    #: Build the tracks from the matches EFNS kept (True) or from all of COLMAP's inliers.
    tracks_from_efns_inliers: bool = True
    #: The projective BA with a Cauchy loss (2 px, then 0.5 px) instead of the paper's Huber
    #: (0.3, 0.01 px): wrong matches that survive the epipolar test (repeated structure) pull
    #: a Huber BA into a wrong minimum; a redescending loss ignores them (docs/method.md).
    projective: ProjectiveOptions = field(default_factory=lambda: ProjectiveOptions(
        loss_scale_px=(2.0, 0.5), ba=ProjectiveBAOptions(loss="cauchy")))
    self_calibration: SelfCalibrationOptions = field(default_factory=SelfCalibrationOptions)
    #: Ceres' relative function tolerance 1e-3: on the Strecha scenes the same rotations (to
    #: 1e-4 degrees) and focal lengths (to 1e-4 relative) as 1e-6, in a quarter of the
    #: iterations (the metric BA starts from cameras already refined on the core tracks).
    metric_ba: MetricBAOptions = field(
        default_factory=lambda: MetricBAOptions(function_tolerance=1e-3))
    #: The projective core runs on each image's this many longest tracks (0: all); every track
    #: is triangulated from the metric cameras afterwards.
    core_tracks_per_image: int = 1000
    #: After the BA on the core tracks: complete the tracks, then one full BA and filter (True),
    #: instead of BA, filter, complete, BA, filter (metric_ba.num_rounds = 2).  The same
    #: rotations and focal lengths on the Strecha scenes with one full BA fewer.
    metric_single_round: bool = True
    #: After the metric BA, place the component's images that are not in the model (no
    #: triplet reached them, or the BA removed them) by absolute pose on the model's points,
    #: and re-localise weak ones (below).
    register_images: bool = True
    #: Inliers an absolute pose needs to place an image.
    register_min_inliers: int = 30
    #: Re-localise (absolute pose on the other images' points) every image that keeps fewer
    #: than this fraction of the median share of its observations after the metric BA;
    #: 0 turns it off.
    relocalize_min_fraction: float = 0.25
    #: When no upgrade explains half the core observations, build the projective
    #: reconstruction once more from every valid triplet (a non-minimal cover).
    projective_retry: bool = True
    #: When self-calibration finds no consistent upgrade, also try this many of its other
    #: candidates (each through a metric BA on the core tracks) and keep the best.
    max_upgrade_candidates: int = 8
    #: Components with fewer images are not reconstructed (a triplet needs 3).
    min_model_size: int = 3
    #: A model whose camera centres lie on one line (second / first singular value of the
    #: centred centres below this: a forward-moving sequence) has an ambiguous metric upgrade;
    #: without a focal-length prior it is not written (its images are reported as not placed).
    min_centre_spread: float = 0.01
    #: Replace models already in the output folder.
    overwrite: bool = False
    #: Also write each model's projective cameras as ``projective_cameras.txt``.
    write_projective: bool = False
    #: Write binary (True) or text (False) models.
    binary: bool = True
    #: Seed of every random choice (the same database and options give the same model).
    seed: int = 0

    # -- command line: the flags are listed in _CLI_OPTIONS below -----------------------------
    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        default = cls()
        for flag, path, help_text in _CLI_OPTIONS:
            value = _get(default, path)
            if isinstance(value, bool):
                parser.add_argument(f"--{flag}", type=_parse_bool, default=int(value),
                                    metavar="{0,1}", help=help_text)
            else:
                parser.add_argument(f"--{flag}", type=type(value), default=value, help=help_text)
        parser.add_argument("--report_path", default=None,
                            help="write a diagnostics report (report.html with figures) here")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "MapperOptions":
        opts = cls()
        for flag, path, _ in _CLI_OPTIONS:
            if hasattr(args, flag):
                value = getattr(args, flag)
                _set(opts, path, bool(value) if isinstance(_get(opts, path), bool) else value)
        opts.validate()
        return opts

    def validate(self) -> None:
        checks = [
            (self.read.min_num_inliers >= 7, "min_num_inliers must be at least 7"),
            (self.min_model_size >= 3, "min_model_size must be at least 3"),
            (0 <= self.seed < 2**32, "seed must be between 0 and 4294967295"),
            (self.read.lock_timeout_s >= 0, "database_lock_timeout must not be negative"),
            (0 <= self.min_centre_spread < 1, "min_centre_spread must be in [0, 1)"),
            (self.core_tracks_per_image >= 0, "core_tracks_per_image must be 0 or more"),
            (not self.efns.outlier_sigmas or self.efns.outlier_sigmas >= 1,
             "efns_outlier_sigmas must be 0 or at least 1"),
            (0 <= self.projective.cover.min_collinearity < 10,
             "min_collinearity must be in [0, 10)"),
            (self.projective.admm.max_iterations >= 1, "admm_max_iterations must be at least 1"),
            (self.metric_ba.filter_max_reproj_error > 0,
             "filter_max_reproj_error must be positive"),
            (0 <= self.metric_ba.filter_min_tri_angle < 90,
             "filter_min_tri_angle must be in [0, 90) degrees"),
        ]
        for ok, message in checks:
            if not ok:
                raise UserError(f"Invalid option: {message}.")


def _parse_bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected 0 or 1, got {s!r}")


def _get(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _set(obj: Any, path: str, value: Any) -> None:
    *head, last = path.split(".")
    for part in head:
        obj = getattr(obj, part)
    setattr(obj, last, value)


_CLI_OPTIONS: list[tuple[str, str, str]] = [
    ("min_num_inliers", "read.min_num_inliers", "pairs with fewer inlier matches are not used"),
    ("use_efns", "use_efns", "re-estimate each pair's F by maximum likelihood (EFNS)"),
    ("efns_outlier_sigmas", "efns.outlier_sigmas",
     "EFNS drops matches farther than this many robust sigmas from its F (0: keeps all)"),
    ("min_model_size", "min_model_size", "smallest component (images) to reconstruct"),
    ("min_centre_spread", "min_centre_spread",
     "drop models whose camera centres are collinear (spread below this) unless a focal prior "
     "fixes the metric upgrade"),
    ("core_tracks_per_image", "core_tracks_per_image",
     "the projective stage uses each image's this many longest tracks (0: all)"),
    ("min_collinearity", "projective.cover.min_collinearity",
     "triplets with a smaller collinearity score l_k are not used (the paper's delta1)"),
    ("admm_max_iterations", "projective.admm.max_iterations", "most ADMM iterations"),
    ("refine_focal_length", "metric_ba.refine_focal_length", "metric BA refines focal lengths"),
    ("refine_principal_point", "metric_ba.refine_principal_point",
     "metric BA refines principal points"),
    ("refine_extra_params", "metric_ba.refine_extra_params",
     "metric BA refines the distortion parameters of the database's camera model"),
    ("filter_max_reproj_error", "metric_ba.filter_max_reproj_error",
     "observations with a larger reprojection error (px) are removed"),
    ("filter_min_tri_angle", "metric_ba.filter_min_tri_angle",
     "points with a smaller triangulation angle (degrees) are removed"),
    ("register_images", "register_images",
     "place images no triplet reached (or the metric BA removed) by absolute pose"),
    ("register_min_inliers", "register_min_inliers",
     "inliers an absolute pose needs to place an image"),
    ("overwrite", "overwrite", "replace models already in the output folder"),
    ("write_projective", "write_projective", "also write projective_cameras.txt per model"),
    ("binary", "binary", "write binary (1) or text (0) models"),
    ("seed", "seed", "random seed"),
]


# --------------------------------------------------------------------------------------------
@dataclass
class ModelResult:
    """One reconstructed component."""

    reconstruction: Any  #: pycolmap.Reconstruction
    image_ids: np.ndarray  #: (n,) the component's image ids
    unplaced: dict[int, str]  #: image_id -> why it was not placed
    projective: Any = None  #: ProjectiveResult
    self_calibration: Any = None
    metric_info: dict = field(default_factory=dict)


@dataclass
class MapperResult:
    models: list[ModelResult]
    unplaced: dict[int, str]  #: every image of the database that is in no model, with the reason
    times: dict[str, float]
    data: DatabaseData
    efns: dict = field(default_factory=dict)


def _principal_point(cam) -> np.ndarray:
    import pycolmap

    if cam.model_known:
        c = pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height, params=cam.params)
        idx = list(c.principal_point_idxs())
        if idx:
            return np.array([c.params[i] for i in idx], dtype=np.float64)
    return np.array([cam.width / 2.0, cam.height / 2.0])


def _focal(cam) -> float:
    import pycolmap

    c = pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height, params=cam.params)
    return float(np.mean([c.params[i] for i in c.focal_length_idxs()]))


def refine_fundamental_matrices(
    data: DatabaseData, options: MapperOptions
) -> tuple[dict[int, np.ndarray], dict]:
    """EFNS for every usable pair: pair_id -> F (x2ᵀ F x1 = 0), and a summary.

    The summary's ``inlier_masks`` maps pair_id -> (n_matches,) bool, the matches the
    estimate kept, for the pairs where EFNS dropped some (the others keep all).
    """
    F = {p.pair_id: p.F for p in data.pairs}
    summary = {"pairs": len(data.pairs), "refined": 0, "fallback": 0, "rms_before": [],
               "rms_after": [], "dropped_matches": 0,
               "inlier_masks": {}}
    if not options.use_efns or not data.pairs:
        return F, summary
    x1s = [data.keypoints[p.image_id1][p.matches[:, 0]] for p in data.pairs]
    x2s = [data.keypoints[p.image_id2][p.matches[:, 1]] for p in data.pairs]
    F_init = [p.F for p in data.pairs]
    try:
        F_new, infos = efns_fundamental_batch(x1s, x2s, F_inits=F_init, options=options.efns)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError) as e:
        logger.warning("EFNS failed (%s: %s); COLMAP's F used for every pair", type(e).__name__, e)
        summary["fallback"] = len(data.pairs)
        return F, summary
    for p, Fk, info in zip(data.pairs, F_new, infos):
        if info.converged and np.all(np.isfinite(Fk)):
            F[p.pair_id] = Fk
            summary["refined"] += 1
            if info.inlier_mask is not None and info.inlier_mask.shape == (p.num_inliers,) \
                    and not info.inlier_mask.all():
                summary["inlier_masks"][p.pair_id] = info.inlier_mask
                summary["dropped_matches"] += int((~info.inlier_mask).sum())
        else:
            summary["fallback"] += 1
        summary["rms_after"].append(float(info.rms_px))
        before = info.rms_px_init
        summary["rms_before"].append(float(before) if before is not None else float("nan"))
    if summary["fallback"]:
        logger.info("EFNS did not converge on %d of %d pairs; COLMAP's F used there",
                    summary["fallback"], len(data.pairs))
    n_matches = sum(p.num_inliers for p in data.pairs)
    logger.info("EFNS: %d of %d pairs refined; %d of %d matches (%.1f %%) farther than the "
                "outlier threshold from their F", summary["refined"], len(data.pairs),
                summary["dropped_matches"], n_matches,
                100.0 * summary["dropped_matches"] / max(n_matches, 1))
    return F, summary


def pairs_for_tracks(data: DatabaseData, summary: dict, options: MapperOptions) -> list:
    """The usable pairs with only the matches EFNS kept (pairs left with fewer than
    ``read.min_num_inliers`` are not used)."""
    if not options.tracks_from_efns_inliers:
        return list(data.pairs)
    out, lost = [], 0
    for p in data.pairs:
        mask = summary["inlier_masks"].get(p.pair_id)
        q = p if mask is None else dataclasses.replace(p, matches=p.matches[mask])
        if q.num_inliers >= options.read.min_num_inliers:
            out.append(q)
        else:
            lost += 1
    if lost:
        logger.info("%d pairs have fewer than %d matches within the EFNS threshold; not used",
                    lost, options.read.min_num_inliers)
    return out


def select_core_tracks(obs_view: np.ndarray, obs_track: np.ndarray, n_tracks: int,
                       per_view: int) -> np.ndarray:
    """(n_tracks,) bool: the union over images of each image's ``per_view`` longest tracks.

    The cameras are over-determined by a few hundred well-spread tracks per image; the projective
    core (ADMM needs none, its BA is the costly part) runs on these, and every track is
    triangulated from the metric cameras afterwards.  ``per_view <= 0`` selects all.
    """
    if per_view <= 0:
        return np.ones(n_tracks, bool)
    length = np.bincount(obs_track, minlength=n_tracks)
    order = np.lexsort((-length[obs_track], obs_view))  # by image, longest track first
    v, t = obs_view[order], obs_track[order]
    rank = np.arange(v.size) - np.searchsorted(v, v, side="left")
    sel = np.zeros(n_tracks, bool)
    sel[t[rank < per_view]] = True
    return sel


def relocalize_weak_images(rec, data: DatabaseData, tracks: Tracks, image_ids: np.ndarray,
                           min_fraction: float) -> list[int]:
    """Re-localise registered images with few observations left; returns their ids.

    An image is weak when it keeps fewer than ``min_fraction`` × the median fraction of its
    track observations in ``rec``.  Its pose is estimated again (LO-RANSAC P3P + refinement,
    pycolmap) from its keypoints whose tracks have a 3-D point in ``rec``, and its
    observations are replaced by the inliers; the pose is kept only if the inliers outnumber
    its current observations.
    """
    import pycolmap

    if min_fraction <= 0:
        return []
    reg = [int(i) for i in image_ids if rec.exists_image(int(i)) and rec.image(int(i)).has_pose]
    if len(reg) < 3:
        return []
    n_track_obs = {i: int((tracks.obs_image_id == i).sum()) for i in reg}
    kept = {i: rec.image(i).num_points3D for i in reg}
    frac = np.array([kept[i] / max(n_track_obs[i], 1) for i in reg])
    weak = [i for i, f in zip(reg, frac) if f < min_fraction * np.median(frac)]
    fixed = []
    for i in weak:
        sel = tracks.obs_image_id == i
        pid = tracks.obs_track[sel] + 1                      # point3D id = track index + 1
        k2d = tracks.obs_point2D_idx[sel]
        has = np.array([rec.exists_point3D(int(p)) for p in pid], bool)
        if has.sum() < 20:
            continue
        pid, k2d = pid[has], k2d[has]
        xyz = np.array([rec.point3D(int(p)).xyz for p in pid])
        xy = np.asarray(data.keypoints[i][k2d, :2], np.float64) + 0.0
        im = rec.image(i)
        cam = rec.camera(im.camera_id)
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = 4.0
        res = pycolmap.estimate_and_refine_absolute_pose(xy, xyz, cam, est)
        if res is None or int(res["num_inliers"]) <= kept[i]:
            continue
        inl = np.asarray(res["inlier_mask"], bool)
        for k, p2 in enumerate(im.points2D):
            if p2.has_point3D():
                rec.delete_observation(i, k)
        rec.frame(im.frame_id).set_cam_from_world(im.camera_id, res["cam_from_world"])
        for p, k in zip(pid[inl], k2d[inl]):
            if rec.exists_point3D(int(p)) and not rec.image(i).points2D[int(k)].has_point3D():
                rec.add_observation(int(p), pycolmap.TrackElement(i, int(k)))
        logger.info("image %d re-localised: %d -> %d observations", i, kept[i], int(inl.sum()))
        fixed.append(i)
    return fixed


def register_missing_images(rec, image_ids: np.ndarray, database_path: str | None,
                            options: MetricBAOptions, min_inliers: int = 30) -> list[int]:
    """Place the component's images that are not in the model; returns the placed ids.

    These are images no triplet reached, or that the metric BA removed.  They are registered
    as COLMAP's incremental mapper registers its next image
    (``pycolmap.IncrementalMapper.register_next_image``: 2D-3D matches through the
    database's correspondence graph, LO-RANSAC absolute pose, refinement, at least
    ``min_inliers`` inliers and a quarter of the matches), then their observations are
    triangulated.  ``database_path`` must be a temporary copy (pycolmap opens it read-write).
    The caller bundle-adjusts afterwards.
    """
    import pycolmap

    if database_path is None:
        return []
    missing = [int(i) for i in image_ids
               if not (rec.exists_image(int(i)) and rec.image(int(i)).has_pose)]
    if not missing or rec.num_reg_images() < 2:
        return []
    db = pycolmap.Database.open(str(database_path))
    try:
        cache = database_cache(db, {db.read_image(int(i)).name for i in image_ids
                                    if db.exists_image(int(i))})
    finally:
        db.close()
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(rec)   # adds the cache's images and cameras rec lacks
    mopts = pycolmap.IncrementalMapperOptions()
    mopts.abs_pose_max_error = options.filter_max_reproj_error
    mopts.abs_pose_min_num_inliers = min_inliers
    mopts.filter_max_reproj_error = options.filter_max_reproj_error
    mopts.filter_min_tri_angle = options.filter_min_tri_angle
    mopts.random_seed = options.random_seed
    topt = triangulator_options(options)
    placed = []
    # several passes: an image placed now may carry the points the next one needs
    for _ in range(3):
        progress_made = False
        for i in missing:
            if i in placed or not rec.exists_image(i):
                continue
            try:
                ok = mapper.register_next_image(mopts, i)
            except Exception as e:  # pycolmap raises on images it cannot use
                logger.debug("image %d: registration failed: %s", i, e)
                ok = False
            if ok:
                n_tri = mapper.triangulate_image(topt, i)
                logger.info("image %d placed by absolute pose (%d observations, %d new)", i,
                            rec.image(i).num_points3D, n_tri)
                placed.append(i)
                progress_made = True
        if not progress_made or len(placed) == len(missing):
            break
    mapper.end_reconstruction(False)
    for i in missing:
        if i not in placed:
            logger.info("image %d could not be placed by absolute pose either", i)
    return placed


def _metric_cameras(rec, image_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K (n, 3, 3), R (n, 3, 3), t (n, 3) of ``image_ids`` in a pycolmap reconstruction."""
    K, R, t = [], [], []
    for image_id in image_ids:
        im = rec.image(int(image_id))
        pose = im.cam_from_world()
        K.append(rec.camera(im.camera_id).calibration_matrix())
        R.append(pose.rotation.matrix())
        t.append(pose.translation)
    return np.array(K), np.array(R), np.array(t)


def triangulate_metric(K: np.ndarray, R: np.ndarray, t: np.ndarray, sizes: np.ndarray,
                       obs_view: np.ndarray, obs_track: np.ndarray, obs_xy: np.ndarray,
                       n_tracks: int, max_error_px: float, obs_mask: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Every track triangulated from metric cameras K_i [R_i | t_i].

    Linear (DLT, the projective core's batched triangulation) in image coordinates centred and
    scaled by max(w, h) for conditioning.  Observations reprojecting worse than ``max_error_px``
    or behind their camera are dropped and their tracks re-triangulated once.

    Returns X (n_tracks, 3) (NaN where fewer than 2 good observations remain) and
    obs_ok (n_obs,) bool.
    """
    T = np.zeros((len(K), 3, 3))
    s = sizes.max(axis=1)
    T[:, 0, 0] = T[:, 1, 1] = 1.0 / s
    T[:, :2, 2] = -sizes / 2 / s[:, None]
    T[:, 2, 2] = 1.0
    P = K @ np.concatenate([R, t[:, :, None]], axis=2)                   # (n, 3, 4)
    Pn = T @ P
    xn = (obs_xy - sizes[obs_view] / 2) / s[obs_view, None]
    obs_ok = np.ones(len(obs_view), bool) if obs_mask is None else np.asarray(obs_mask).copy()
    X = np.full((n_tracks, 3), np.nan)
    for _ in range(2):
        Xh, ok = triangulate_tracks(Pn, obs_view, obs_track, xn, n_tracks, obs_mask=obs_ok)
        with np.errstate(divide="ignore", invalid="ignore"):
            X = Xh[:, :3] / Xh[:, 3:4]
        X[~ok | ~np.isfinite(X).all(axis=1)] = np.nan
        proj = np.einsum("kij,kj->ki", P[obs_view], np.c_[X[obs_track], np.ones(len(obs_view))])
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(proj[:, :2] / proj[:, 2:3] - obs_xy, axis=1)
        good = (proj[:, 2] > 0) & (err <= max_error_px)
        good &= np.isfinite(err)
        if np.array_equal(good & obs_ok, obs_ok):
            break
        obs_ok &= good
    count = np.bincount(obs_track[obs_ok], minlength=n_tracks)
    X[count < 2] = np.nan
    obs_ok &= count[obs_track] >= 2
    return X, obs_ok


def centre_spread(rec: Any) -> float:
    """σ2/σ1 of the registered images' centred camera centres: 0 when they lie on one line."""
    C = np.array([rec.image(i).projection_center() for i in rec.reg_image_ids()], np.float64)
    if len(C) < 3 or not np.all(np.isfinite(C)):
        return 0.0
    s = np.linalg.svd(C - C.mean(axis=0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def reconstruct_component(
    data: DatabaseData, tracks: Tracks, graph: ViewGraph, F: dict[int, np.ndarray],
    options: MapperOptions, timer: StageTimer, database_copy: Path | None,
) -> ModelResult | None:
    """Projective reconstruction, self-calibration and metric refinement of one component."""
    image_ids = graph.image_ids
    index = {int(i): k for k, i in enumerate(image_ids)}
    # The paper's convention: x_iᵀ F_ij x_j = 0; COLMAP's F of (id1, id2) is F_{id2 id1}.
    F_hat, weights = {}, {}
    for p in graph.pairs:
        i, j = index[p.image_id1], index[p.image_id2]
        F_hat[(i, j)] = F[p.pair_id].T
        weights[(i, j)] = float(p.num_inliers)
    sub = tracks.subset(image_ids.tolist())
    obs_view = np.searchsorted(image_ids, sub.obs_image_id)
    cams = [data.cameras[data.images[int(i)].camera_id] for i in image_ids]
    sizes = np.array([[c.width, c.height] for c in cams], dtype=np.float64)

    # The projective core on a subset of the tracks (its BA is the costly part).
    core = select_core_tracks(obs_view, sub.obs_track, sub.n_tracks,
                              options.core_tracks_per_image)
    core_obs = core[sub.obs_track]
    core_index = np.cumsum(core) - 1
    # A projective reconstruction that no metric upgrade explains (self-calibration found no
    # consistent one, and none of its candidates fits half the core observations after a
    # metric BA) is built again once from every valid triplet of the view graph (a
    # non-minimal cover: more redundancy in ADMM, a different start for the projective BA).
    attempts = [options.projective]
    if options.projective_retry and options.core_tracks_per_image > 0:
        attempts.append(dataclasses.replace(options.projective, cover=dataclasses.replace(
            options.projective.cover, minimal=False)))
    for attempt, projective_options in enumerate(attempts):
        with timer("projective reconstruction"):
            proj = projective_reconstruction(
                F_hat, weights, obs_view[core_obs], core_index[sub.obs_track[core_obs]],
                sub.obs_xy[core_obs], n_views=len(image_ids), image_sizes=sizes,
                options=projective_options,
            )
        logger.info("projective reconstruction: %d/%d images, %d of %d tracks, median "
                    "reprojection error %.3f px", int(proj.registered.sum()), len(image_ids),
                    int(core.sum()), sub.n_tracks, float(np.nanmedian(proj.obs_residual_px)))
        unplaced = {int(image_ids[v]): why for v, why in proj.unplaced.items()}
        reg = np.flatnonzero(proj.registered)
        if reg.size < options.min_model_size:
            for v in range(len(image_ids)):
                unplaced.setdefault(int(image_ids[v]), "its component could not be reconstructed")
            logger.warning("component of %d images: only %d placed; no model", len(image_ids),
                           reg.size)
            return None

        # Self-calibration on the registered views.
        cam_ids = np.array([data.images[int(image_ids[v])].camera_id for v in reg])
        uniq_cams, cam_index = np.unique(cam_ids, return_inverse=True)
        pps = np.stack([_principal_point(cams[v]) for v in reg])
        focal_prior = np.array([
            _focal(data.cameras[c]) if data.cameras[c].has_prior_focal_length and
            data.cameras[c].model_known else np.nan for c in uniq_cams
        ])
        reg_pos = np.full(len(image_ids), -1)
        reg_pos[reg] = np.arange(reg.size)
        core_reg = proj.registered[obs_view[core_obs]]
        with timer("self-calibration"):
            sc = self_calibrate(
                proj.P[reg], proj.X, principal_points=pps, image_sizes=sizes[reg],
                camera_index=cam_index, focal_prior=focal_prior, options=options.self_calibration,
                obs_image_index=reg_pos[obs_view[core_obs]][core_reg],
                obs_point_index=core_index[sub.obs_track[core_obs]][core_reg],
            )
        if not sc.info.get("ok", True):
            logger.warning("self-calibration is unreliable for this component; the metric "
                           "bundle adjustment may not recover")

        # Metric refinement with pycolmap: first the cameras on the core tracks (a tenth of
        # the points, the same cameras), then every track triangulated from them, then the
        # full BA.
        with timer("metric bundle adjustment"):
            keep = proj.registered[obs_view]
            ov, ot, oxy = reg_pos[obs_view[keep]], sub.obs_track[keep], sub.obs_xy[keep]
            max_err = options.metric_ba.filter_max_reproj_error * 4
            K, R, t = sc.K, sc.R, sc.t
            if options.core_tracks_per_image > 0:
                in_core = core[ot]

                def core_ba(K, R, t):
                    """Metric BA on the core tracks: refined cameras, inlier count."""
                    X, ok = triangulate_metric(K, R, t, sizes[reg], ov, ot, oxy, sub.n_tracks,
                                               max_err, obs_mask=in_core)
                    sel = np.flatnonzero(keep)[ok & in_core]
                    rec = build_reconstruction(
                        data.cameras, data.images, data.keypoints, image_ids[reg], K, R, t, X,
                        sub.obs_image_id[sel], sub.obs_point2D_idx[sel], sub.obs_track[sel])
                    pre = bundle_adjust(rec, options.metric_ba, refine_extra_params=False)
                    K, R, t = _metric_cameras(rec, image_ids[reg])
                    _, ok = triangulate_metric(K, R, t, sizes[reg], ov, ot, oxy, sub.n_tracks,
                                               options.metric_ba.filter_max_reproj_error,
                                               obs_mask=in_core)
                    return K, R, t, int(ok.sum()), pre, rec

                # An unreliable upgrade: let the images decide between the candidate upgrades
                # (the one whose metric BA explains the most core observations).
                upgrades = [sc] + list(sc.info.get("alternatives", []))[
                    :options.max_upgrade_candidates]
                best = None
                for k, cand in enumerate(upgrades):
                    K_c, R_c, t_c, n_in, pre, rec_c = core_ba(cand.K, cand.R, cand.t)
                    if len(upgrades) > 1:
                        logger.info("upgrade candidate %d (%s): %d of %d core observations "
                                    "within %.0f px after a metric BA", k,
                                    cand.info.get("method"), n_in, int(in_core.sum()),
                                    options.metric_ba.filter_max_reproj_error)
                    if best is None or n_in > best[3]:
                        best = (K_c, R_c, t_c, n_in, pre, rec_c)
                        # More than half the core observations within the filter threshold: a
                    # wrong upgrade explains a few per cent (entry-P10: ≤ 9 % against 61-89 %).
                    if n_in >= 0.5 * in_core.sum():
                        break
                K, R, t, _, pre, rec_c = best
                if len(upgrades) > 1:  # a doubtful start: converge on the core tracks first
                    pre = bundle_adjust(rec_c, dataclasses.replace(
                        options.metric_ba, function_tolerance=1e-6, max_num_iterations=200),
                        refine_extra_params=False)
                    K, R, t = _metric_cameras(rec_c, image_ids[reg])
                if best[3] >= 0.5 * in_core.sum() or attempt == len(attempts) - 1:
                    break
                logger.warning("no metric upgrade explains half of the core observations (best "
                               "%d of %d); building the projective reconstruction again from "
                               "every valid triplet", best[3], int(in_core.sum()))
            else:
                break
    with timer("metric bundle adjustment"):
        if options.core_tracks_per_image > 0:
            logger.info("metric BA on the core tracks: %d iterations, %.2f s", pre["iterations"],
                        pre["seconds"])
        metric_options = options.metric_ba
        if options.core_tracks_per_image > 0 and options.metric_single_round:
            # poses and focal settled on the core tracks: complete the tracks first, then one
            # BA (distortion included) and a filter
            metric_options = dataclasses.replace(metric_options, extra_params_from_round=0,
                                                 triangulate_first=True, num_rounds=1)
        elif options.core_tracks_per_image > 0:  # distortion from the first round
            metric_options = dataclasses.replace(metric_options, extra_params_from_round=0)
        X, ok = triangulate_metric(K, R, t, sizes[reg], ov, ot, oxy, sub.n_tracks, max_err)
        sel = np.flatnonzero(keep)[ok]
        rec = build_reconstruction(
            data.cameras, data.images, data.keypoints, image_ids[reg], K, R, t, X,
            sub.obs_image_id[sel], sub.obs_point2D_idx[sel], sub.obs_track[sel],
        )
        try:
            info = metric_refinement(rec, metric_options,
                                     database_path=str(database_copy) if database_copy else None)
            # An image that kept few of its observations has a pose the metric BA could not
            # pull back (a projectively distorted camera, e.g. a near-planar view of a
            # facade): re-localise it on the other images' points, then refine again.
            # Images no triplet reached, or that the metric BA removed, are placed by absolute
            # pose on the model's points, as an incremental mapper registers its next image.
            moved = relocalize_weak_images(rec, data, sub, image_ids[reg],
                                           options.relocalize_min_fraction)
            added = register_missing_images(
                rec, image_ids, str(database_copy) if database_copy else None, metric_options,
                options.register_min_inliers) if options.register_images else []
            if moved or added:  # complete their tracks, then one more BA + filter round
                again = metric_refinement(
                    rec, dataclasses.replace(metric_options, num_rounds=1,
                                             triangulate_first=True, extra_params_from_round=0),
                    database_path=str(database_copy) if database_copy else None)
                info["rounds"] += again["rounds"]
                info["final"] = again["final"]
                info["deregistered_image_ids"] = [
                    i for i in info["deregistered_image_ids"] if i not in added
                ] + again["deregistered_image_ids"]
                info["relocalized_image_ids"] = moved
                info["registered_by_pose_ids"] = added
                for i in added:
                    unplaced.pop(int(i), None)
        except ValueError as e:  # nothing left to refine
            logger.warning("component of %d images: metric refinement failed (%s); no model",
                           len(image_ids), e)
            return None
    if rec.num_reg_images() < options.min_model_size:
        return None
    return ModelResult(rec, image_ids, unplaced, proj, sc, info)


def run_mapper(
    database_path: str | os.PathLike, options: MapperOptions | None = None
) -> MapperResult:
    """The whole pipeline without writing anything: database in, reconstructions out."""
    with quiet_pycolmap():
        return _run_mapper(database_path, options or MapperOptions())


def _run_mapper(database_path: str | os.PathLike, options: MapperOptions) -> MapperResult:
    options.validate()
    np.random.seed(options.seed)
    timer = StageTimer()
    t_start = time.perf_counter()

    with timer("read database"):
        data = read_database(database_path, options.read)
    if not data.images:
        raise UserError(f"Database {data.path} has no images; run colmap feature_extractor first.")
    if not data.keypoints:
        raise UserError(f"Database {data.path} has no keypoints; run colmap feature_extractor.")
    if data.num_verified_pairs == 0:
        raise UserError(f"Database {data.path} has no verified image pairs; "
                        "run a colmap matcher (e.g. exhaustive_matcher) first.")
    if not data.pairs:
        reasons = ", ".join(f"{k}: {v}" for k, v in data.excluded.items())
        raise UserError(f"None of the {data.num_verified_pairs} verified pairs can be used "
                        f"({reasons}).")

    with timer("EFNS fundamental matrices"):
        F, efns_summary = refine_fundamental_matrices(data, options)
        pairs = pairs_for_tracks(data, efns_summary, options)
    if not pairs:
        raise UserError(f"None of the {len(data.pairs)} usable pairs keeps "
                        f"{options.read.min_num_inliers} matches that fit its fundamental matrix.")

    with timer("tracks and view graph"):
        tracks = build_tracks(data.keypoints, pairs, options.tracks)
        graph = ViewGraph.from_pairs(pairs)
        components = graph.components()
    logger.info("%d images, %d usable pairs, %d tracks, %d view-graph component(s): %s",
                len(data.images), len(pairs), tracks.n_tracks, len(components),
                " ".join(str(c.size) for c in components))
    in_graph = set(graph.image_ids.tolist())
    unplaced: dict[int, str] = {
        i: ("it has no usable keypoints" if i not in data.keypoints else
            "in no usable verified pair") for i in data.images if i not in in_graph
    }
    big = [c for c in components if c.size >= options.min_model_size]
    for c in components:
        if c.size < options.min_model_size:
            for i in c:
                unplaced[int(i)] = (f"its view-graph component has only {c.size} image(s) "
                                    f"(< {options.min_model_size})")
    if not big:
        raise UserError(f"No view-graph component has {options.min_model_size} or more images; "
                        "this method needs image triplets (match more images).")

    models: list[ModelResult] = []
    tmpdir = tempfile.mkdtemp(prefix="gpsfm_")
    try:
        # pycolmap's track completion reads a database: give it a private copy, never the user's.
        # The copy holds only what the reader accepted (COLMAP's C++ reader must not meet
        # damaged blobs).
        database_copy = write_sanitized_copy(data, Path(tmpdir) / "database.db")
        for k, comp in enumerate(progress(big, "components", unit="component")):
            logger.info("component %d/%d: %d images", k + 1, len(big), comp.size)
            try:
                m = reconstruct_component(data, tracks, graph.subgraph(comp), F, options, timer,
                                          database_copy)
            except Exception as e:  # one component's failure must not cost the others
                logger.warning("component %d/%d (%d images) failed: %s: %s; no model for it",
                               k + 1, len(big), comp.size, type(e).__name__, e,
                               exc_info=logger.isEnabledFor(logging.DEBUG))
                for i in comp:
                    unplaced[int(i)] = f"its component failed ({type(e).__name__}: {e})"
                continue
            if m is not None:
                spread = centre_spread(m.reconstruction)
                prior = any(data.cameras[data.images[int(i)].camera_id].has_prior_focal_length
                            for i in m.image_ids)
                if spread < options.min_centre_spread and not prior:
                    logger.warning(
                        "component %d/%d: the camera centres of its %d placed images lie on one "
                        "line (spread %.2g < %g: a forward-moving sequence); without a focal-"
                        "length prior its metric upgrade is ambiguous, so no model is written "
                        "for it", k + 1, len(big), m.reconstruction.num_reg_images(), spread,
                        options.min_centre_spread)
                    for i in comp:
                        unplaced[int(i)] = ("camera centres collinear (forward-moving sequence): "
                                            "the metric upgrade is ambiguous without a focal prior")
                    continue
                if spread < options.min_centre_spread:
                    logger.warning("component %d/%d: camera centres nearly collinear (spread "
                                   "%.2g); the model relies on the focal-length prior", k + 1,
                                   len(big), spread)
            if m is None:
                for i in comp:
                    unplaced.setdefault(int(i), "its component could not be reconstructed")
                continue
            for image_id in m.metric_info.get("deregistered_image_ids", []):
                m.unplaced[int(image_id)] = "removed by the metric bundle adjustment " \
                    "(its camera did not fit the other images)"
            unplaced.update(m.unplaced)
            models.append(m)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    models.sort(key=lambda m: -m.reconstruction.num_reg_images())
    timer.times["total"] = time.perf_counter() - t_start
    return MapperResult(models, unplaced, timer.times, data, efns_summary)


def reconstruct(
    database_path: str | os.PathLike,
    image_path: str | os.PathLike | None = None,
    output_path: str | os.PathLike | None = None,
    options: MapperOptions | None = None,
    report_path: str | os.PathLike | None = None,
) -> dict[int, Any]:
    """Reconstruct a COLMAP database; returns ``{k: pycolmap.Reconstruction}`` (largest first).

    ``output_path``, if given, receives ``output_path/k`` per model, each written completely or
    not at all.  ``image_path`` only colours the points (it may be missing or hold no images).
    The database is only read.
    """
    options = options or MapperOptions()
    options.validate()
    check_database_path(database_path)  # a wrong path fails before the output folder is made
    out = prepare_output_path(output_path, options.overwrite) if output_path else None
    if report_path is not None:
        from ..report import prepare_report_path

        report_path = prepare_report_path(Path(report_path))  # fail now, not after the run
    result = run_mapper(database_path, options)
    recs = [m.reconstruction for m in result.models]
    if image_path is not None and Path(image_path).is_dir():
        colour_points(recs, Path(image_path))
    log_summary(result)
    if out is not None:
        if not recs:
            why = sorted({w for w in result.unplaced.values()})
            raise UserError("No model could be reconstructed; nothing was written "
                            f"(images not placed: {'; '.join(why[:3]) or 'none'}).")
        projective = None
        if options.write_projective:
            projective = []
            for m in result.models:
                names = {int(i): result.data.images[int(i)].name for i in m.image_ids}
                projective.append({names[int(i)]: m.projective.P[v]
                                   for v, i in enumerate(m.image_ids)
                                   if m.projective.registered[v]})
        write_models(recs, out, binary=options.binary, projective=projective)
    if report_path is not None:
        from ..report import write_report

        write_report(result, Path(report_path))
    return dict(enumerate(recs))


def colour_points(recs: list, image_path: Path) -> None:
    """Colour the points from the images found under ``image_path`` (cosmetic: a missing
    image, or a folder without the images, gives one warning, never a lost model)."""
    names = {rec.image(i).name for rec in recs for i in rec.reg_image_ids()}
    found = {n for n in names if (image_path / n).is_file()}
    if len(found) < len(names):
        logger.warning("%d of %d images not found under %s%s", len(names) - len(found),
                       len(names), image_path,
                       "; the points are not coloured" if not found else
                       "; their points keep the default colour")
    if not found:
        return
    with quiet_pycolmap():   # COLMAP logs one line per unreadable image itself
        for rec in recs:
            try:
                rec.extract_colors_for_all_images(str(image_path))
            except Exception as e:  # colours are cosmetic; never lose a model for them
                logger.warning("could not colour the points from %s: %s", image_path, e)


def log_summary(result: MapperResult) -> None:
    """COLMAP-style summary: per model, per stage, and the images that were not placed."""
    n_images = len(result.data.images)
    lines = ["Summary:"]
    for k, m in enumerate(result.models):
        rec = m.reconstruction
        focals = sorted({round(float(np.mean([c.params[i] for i in c.focal_length_idxs()])), 1)
                         for c in rec.cameras.values()})
        lines.append(
            f"  model {k}: {rec.num_reg_images()}/{n_images} images, "
            f"{rec.num_points3D()} points, {rec.compute_num_observations()} observations, "
            f"mean track length {rec.compute_mean_track_length():.2f}, "
            f"mean reprojection error {rec.compute_mean_reprojection_error():.3f} px, "
            f"focal length(s) {', '.join(f'{f:g}' for f in focals)} px"
        )
    if not result.models:
        lines.append("  no model")
    lines.append("  time per stage: " + ", ".join(
        f"{k} {v:.2f} s" for k, v in result.times.items()))
    if result.unplaced:
        lines.append(f"  images not placed: {len(result.unplaced)}")
        for image_id, why in sorted(result.unplaced.items())[:50]:
            lines.append(f"    {result.data.images[image_id].name}: {why}")
    for line in lines:
        logger.info(line)
