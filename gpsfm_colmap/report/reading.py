"""Reading the mapper's result for the figures, the HTML and the run summary.

The names of the images, the images in no model and why, COLMAP-style model numbers, the
metric reprojection errors, a model's projective parts (its own or its clusters') and what
happened to its cluster workers.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..scene.camera import mean_focal_length

if TYPE_CHECKING:  # (the results import no report)
    from ..controllers.results import MapperResult, ModelResult


def image_name(result: MapperResult, image_id: int) -> str:
    """The database name of ``image_id`` ("image N" where the database has none)."""
    im = result.data.images.get(int(image_id))
    return im.name if im is not None else f"image {image_id}"


def image_names(result: MapperResult) -> dict[int, str]:
    """image_id -> database name, for every image of the run's database."""
    return {int(i): im.name for i, im in result.data.images.items()}


def images_not_placed(result: MapperResult) -> dict[int, str]:
    """image_id -> why, for every database image in no model.

    ``result.unplaced`` first; then images the metric BA deregistered
    (``ModelResult.metric.deregistered_image_ids``) and images the verification removed
    (``ModelResult.verification.removed_image_ids``); then any other image in no model.
    """
    reasons = {int(i): str(why) for i, why in result.unplaced.items()}
    placed: set[int] = set()
    for m in result.models:
        if m.metric is not None:
            for i in m.metric.deregistered_image_ids:
                reasons.setdefault(int(i), "removed by the metric bundle adjustment (bogus "
                                           "camera or too few observations)")
        if m.verification is not None:
            for i in m.verification.removed_image_ids:
                reasons.setdefault(int(i), "removed by the verification (its verified pairs "
                                           "contradict its placement)")
        if m.written:  # a model that failed verification and was not written places nothing
            placed.update(int(i) for i in m.reconstruction.reg_image_ids())
    if result.models:
        for i in result.data.images:
            if int(i) not in placed:
                reasons.setdefault(int(i), "in no model (no reason recorded)")
    return {i: why for i, why in sorted(reasons.items()) if i not in placed}


def verification_status(m: ModelResult) -> str:
    """'verified', 'FAILED' or 'not checked' (verification off)."""
    if m.verification is None:
        return "not checked"
    return "verified" if m.verified else "FAILED"


def cam_from_world(image: Any) -> Any:
    """``image.cam_from_world`` (a method in pycolmap 4, a property before)."""
    cfw = image.cam_from_world
    return cfw() if callable(cfw) else cfw


def model_statistics(rec: Any, n_images_total: int) -> dict[str, Any]:
    """COLMAP-style numbers of one ``pycolmap.Reconstruction`` (those of the summary table)."""
    n_points = int(rec.num_points3D())
    return {
        "registered": int(rec.num_reg_images()),
        "total": int(n_images_total),
        "points": n_points,
        "observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()) if n_points else float("nan"),
        "mean_reprojection_error": (float(rec.compute_mean_reprojection_error()) if n_points
                                    else float("nan")),
        "focal_lengths": sorted(mean_focal_length(c) for c in rec.cameras.values()),
    }


def metric_reprojection_errors(rec: Any) -> np.ndarray:
    """(n_obs,) reprojection error in pixels of every observation of ``rec``'s 3-D points."""
    xyz = {int(pid): np.asarray(p.xyz, float) for pid, p in rec.points3D.items()}
    errors = []
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        obs = image.get_observation_points2D()
        if len(obs) == 0:
            continue
        xy = np.array([p.xy for p in obs], float)
        X = np.array([xyz[int(p.point3D_id)] for p in obs], float)
        T = np.asarray(cam_from_world(image).matrix(), float)  # (3, 4)
        Xc = X @ T[:, :3].T + T[:, 3]
        front = Xc[:, 2] > 1e-12
        if not front.any():
            continue
        uv = np.asarray(rec.cameras[image.camera_id].img_from_cam(Xc[front]), float)
        errors.append(np.linalg.norm(uv[:, :2] - xy[front], axis=1))
    return np.concatenate(errors) if errors else np.zeros(0)


def projective_parts(m: ModelResult) -> list[tuple[Any, np.ndarray]]:
    """(ProjectiveResult, (n,) its views' image ids) of a model: its own projective
    reconstruction, or each of a partitioned model's clusters'."""
    if m.projective is not None:
        return [(m.projective, np.asarray(m.image_ids, dtype=np.int64))]
    return [(c.projective, np.asarray(c.image_ids, dtype=np.int64))
            for c in (m.clusters or []) if c is not None and c.projective is not None]


def cluster_worker_notes(m: ModelResult) -> dict[int, str]:
    """Cluster index -> what happened to its worker, for the clusters of a partitioned model
    whose worker was lost (Dask ran the cluster again on another worker) or gave no answer
    (it died: the cluster was run again in the main process; it hung: the cluster was given
    up)."""
    stage = m.cluster_stage
    if stage is None:
        return {}
    notes = {}
    for k, n in sorted(stage.rerun_elsewhere.items()):
        notes[k] = (f"its worker was lost, run again on another worker ({n} starts in all)")
    for k, why in sorted(stage.worker_errors.items()):
        notes[k] = why + (", run again in the main process" if k in stage.rerun_here else
                          ", given up")
    return dict(sorted(notes.items()))
