"""Placing images by absolute pose on a model's points (pycolmap: LO-RANSAC P3P + refinement).

* :func:`register_missing_images` places the images a model lacks as COLMAP's incremental mapper
  registers its next image (``pycolmap.IncrementalMapper.register_next_image``);
* :func:`relocalize_weak_images` re-estimates the pose of images the metric BA left with few
  observations;
* :func:`deregister_images` takes images out of a model (their observations go, points seen by
  fewer than two images go with them).
"""

from __future__ import annotations

import numpy as np

from ..io.database import DatabaseData
from ..log import logger
from ..scene.tracks import Tracks
from .metric_ba import MetricBAOptions, database_cache, triangulator_options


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
                            options: MetricBAOptions, min_inliers: int = 30,
                            candidates: list[int] | None = None) -> list[int]:
    """Place the component's images that are not in the model; returns the placed ids.

    These are images no triplet reached, or that the metric BA removed.  They are registered
    as COLMAP's incremental mapper registers its next image
    (``pycolmap.IncrementalMapper.register_next_image``: 2D-3D matches through the
    database's correspondence graph, LO-RANSAC absolute pose, refinement, at least
    ``min_inliers`` inliers and a quarter of the matches), then their observations are
    triangulated.  ``candidates`` (default: every image of ``image_ids`` without a pose) limits
    which images are tried; the correspondences come from all of ``image_ids``.
    ``database_path`` must be a temporary copy (pycolmap opens it read-write).  The caller
    bundle-adjusts afterwards.
    """
    import pycolmap

    if database_path is None:
        return []
    missing = [int(i) for i in (image_ids if candidates is None else candidates)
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


def deregister_images(rec, image_ids) -> None:
    """Remove the poses (and observations) of ``image_ids`` from ``rec`` (pycolmap)."""
    import pycolmap

    obs = pycolmap.ObservationManager(rec)
    for i in image_ids:
        if rec.exists_image(int(i)) and rec.image(int(i)).has_pose:
            obs.deregister_frame(rec.image(int(i)).frame_id)
