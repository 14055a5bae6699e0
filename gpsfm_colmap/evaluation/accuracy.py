"""Accuracy of a reconstruction against ground truth (images matched by name).

Used by the demo, the benchmarks (``scripts/benchmarks/``) and the tests: relative rotation error
over all pairs of registered images (independent of the gauge), camera-centre error after a
similarity alignment (``pycolmap.estimate_sim3d``), focal error, reprojection error.
"""

from __future__ import annotations

import numpy as np

from ..scene.camera import mean_focal_length


def _poses_by_name(rec) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """name -> (R cam_from_world (3,3), centre (3,), mean focal) for registered images."""
    out = {}
    for image_id in rec.reg_image_ids():
        im = rec.image(image_id)
        pose = im.cam_from_world()
        R = pose.rotation.matrix()
        c = -R.T @ pose.translation
        out[im.name] = (R, c, mean_focal_length(rec.camera(im.camera_id)))
    return out


def compare_to_ground_truth(rec, gt, num_images: int | None = None) -> dict[str, float]:
    """Errors of ``rec`` against ``gt`` (both pycolmap.Reconstruction).

    Returns a dict: registered, common, rot_median_deg, rot_max_deg (relative rotations over all
    pairs of common images), pos_median, pos_max (camera centres after a similarity alignment, in
    the ground truth's units), focal_median_rel (relative focal error), reproj_px.
    """
    est, ref = _poses_by_name(rec), _poses_by_name(gt)
    names = sorted(set(est) & set(ref))
    res: dict[str, float] = {
        "registered": float(len(est)),
        "common": float(len(names)),
        "images": float(num_images if num_images is not None else len(ref)),
        "reproj_px": float(rec.compute_mean_reprojection_error()),
    }
    if len(names) < 2:
        return res | {k: float("nan") for k in
                      ("rot_median_deg", "rot_max_deg", "pos_median", "pos_max",
                       "focal_median_rel")}
    R_e = np.stack([est[n][0] for n in names])
    R_g = np.stack([ref[n][0] for n in names])
    i, j = np.triu_indices(len(names), 1)
    rel_e = R_e[j] @ np.transpose(R_e[i], (0, 2, 1))
    rel_g = R_g[j] @ np.transpose(R_g[i], (0, 2, 1))
    d = np.einsum("kab,kab->k", rel_e, rel_g)  # trace(rel_e rel_gᵀ)
    ang = np.degrees(np.arccos(np.clip((d - 1.0) / 2.0, -1.0, 1.0)))
    res["rot_median_deg"] = float(np.median(ang))
    res["rot_max_deg"] = float(np.max(ang))
    c_e = np.stack([est[n][1] for n in names])
    c_g = np.stack([ref[n][1] for n in names])
    pos = np.full(len(names), np.nan)
    if len(names) >= 3:
        import pycolmap

        sim = pycolmap.estimate_sim3d(c_e, c_g)
        if sim is not None:
            aligned = np.array([sim * c for c in c_e])
            pos = np.linalg.norm(aligned - c_g, axis=1)
    res["pos_median"] = float(np.median(pos))
    res["pos_max"] = float(np.max(pos))
    f_e = np.array([est[n][2] for n in names])
    f_g = np.array([ref[n][2] for n in names])
    res["focal_median_rel"] = float(np.median(np.abs(f_e - f_g) / f_g))
    return res


def format_comparison(res: dict[str, float]) -> str:
    return (
        f"registered {int(res['registered'])}/{int(res['images'])}, "
        f"rotation error median {res['rot_median_deg']:.3f} deg (max {res['rot_max_deg']:.3f}), "
        f"position error median {res['pos_median']:.4f} (max {res['pos_max']:.4f}), "
        f"focal error {100 * res['focal_median_rel']:.3f} %, "
        f"reprojection {res['reproj_px']:.3f} px"
    )
