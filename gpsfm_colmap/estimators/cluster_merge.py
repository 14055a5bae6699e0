"""Metric cluster models brought into one frame by their shared images.

Each cluster of a partitioned component (processors.partition) is reconstructed alone and has
its own similarity frame.  Starting from the cluster with the most images, the cluster that
shares the most registered images with those already merged is aligned to the merged cluster
it shares most with — pycolmap's ``align_reconstructions_via_reprojections`` (the alignment
COLMAP's own merge of hierarchical clusters uses: a LO-RANSAC similarity from the shared
images' 3D points, judged by their reprojection in both models) — and kept only when its
shared cameras then agree with the other model's (rotation and centre): a cluster whose own
upgrade is wrong aligns badly, and its images are left to the merged model's absolute-pose
registration instead.  Each image takes its pose from its own leaf's cluster (where it is
surrounded by its neighbours, not at the edge), each camera its parameters from the cluster
with the most of its images.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pycolmap

from ..log import logger
from ..scene.camera import mean_focal_length


@dataclass
class ClusterMergeOptions:
    """When a cluster's model joins the merged one, and how the merged model is refined."""

    #: Shared registered images a cluster needs with the merged ones to be aligned.
    min_shared_images: int = 4
    #: pycolmap's alignment: fraction of the shared observations that must be inliers, and
    #: their reprojection threshold (COLMAP's defaults for merging clusters).
    min_inlier_observations: float = 0.3
    max_reproj_error_px: float = 8.0
    #: After the alignment, the shared images' rotations must agree to this median (degrees)
    #: and their centres to this median fraction of the target cluster's extent.
    max_rotation_deg: float = 1.0
    max_centre_fraction: float = 0.02
    #: A camera is one camera in every cluster: a cluster whose focal length of a camera is
    #: more than this fraction off the one a majority of the clusters that have it agree on,
    #: or off the other cluster's for the shared images of an alignment, is not merged (a
    #: wrong upgrade that its own pairs cannot tell: 28 % off on a 30-image cluster of the
    #: 198-image survey, the right ones within 0.2 %).
    max_focal_difference: float = 0.02
    #: Ceres' relative function tolerance of the merged model's metric BA (its Cauchy loss at
    #: 1 px, as the clusters').  With 1 px keypoint noise most inliers lie where the loss
    #: curves down: Ceres' corrected steps predict half the decrease they give (trust-region
    #: ratio 1.7–2.3 on every step), so the BA converges linearly and its last ~2/3 of the
    #: iterations change the cost by less than 1e-4 each.  1e-4 instead of 1e-6 moves the
    #: surveys' medians by less than rounding does and halves the time (60.7 → 32.3 s at 1008
    #: images); 1e-3 is less accurate.  (A 2 px loss converges as fast but keeps the seams'
    #: outliers below the 4 px filter: +5 % position error at 1008 images; docs/performance.md.)
    function_tolerance: float = 1e-4
    #: The merged model's final plain BA (after the verification) to this tolerance: at 1e-4 it
    #: stopped one iteration early at 1008 images (2 instead of 3), at 0.02728° / 49.5 mm
    #: against 0.02588° / 45.1 mm.
    final_function_tolerance: float = 1e-6


@dataclass
class ClusterAlignment:
    cluster: int
    target: int  #: the merged cluster it was aligned to (-1: the reference)
    shared_images: int
    rotation_deg: float = 0.0  #: median over the shared images, after the alignment
    centre_fraction: float = 0.0
    focal_difference: float = 0.0  #: median relative, over the shared images' cameras
    accepted: bool = True
    why: str = ""


@dataclass
class MergedClusters:
    image_ids: np.ndarray  #: (r,) the merged images, sorted
    K: np.ndarray  #: (r, 3, 3)
    R: np.ndarray  #: (r, 3, 3) cam_from_world rotations in the reference cluster's frame
    t: np.ndarray  #: (r, 3)
    camera_params: dict[int, np.ndarray]  #: camera_id -> pycolmap parameters
    alignments: list[ClusterAlignment] = field(default_factory=list)

    @property
    def merged_clusters(self) -> list[int]:
        return [a.cluster for a in self.alignments if a.accepted]


def _centres(rec: Any, ids: list[int]) -> np.ndarray:
    return np.array([rec.image(i).projection_center() for i in ids], np.float64)


def _rotations(rec: Any, ids: list[int]) -> np.ndarray:
    return np.array([rec.image(i).cam_from_world().rotation.matrix() for i in ids])


def _merged_cameras(recs: list[Any], merged: list[int], ids: list[int]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Rotations (n, 3, 3), centres (n, 3) and focal lengths (n,) of ``ids`` in the merged
    clusters' frame (each from the first merged cluster that has it), and the merged centres'
    extent (their bounding-box diagonal)."""
    first = {}
    for j in merged:
        for i in recs[j].reg_image_ids():
            first.setdefault(int(i), j)
    R = np.array([recs[first[i]].image(i).cam_from_world().rotation.matrix() for i in ids])
    C = np.array([recs[first[i]].image(i).projection_center() for i in ids], np.float64)
    f = np.array([_focal(recs[first[i]], i) for i in ids])
    all_C = np.array([recs[j].image(i).projection_center() for i, j in first.items()])
    extent = float(np.linalg.norm(all_C.max(axis=0) - all_C.min(axis=0))) or 1.0
    return R, C, f, extent


def _agreement(src: Any, recs: list[Any], merged: list[int], shared: list[int]
               ) -> tuple[float, float, float]:
    """Medians over the shared images, after the alignment: the rotation angle (degrees)
    between ``src``'s camera and the merged one, their centres' distance over the merged
    extent, and |f_src / f_merged - 1|."""
    R_t, C_t, f_t, extent = _merged_cameras(recs, merged, shared)
    R_s = _rotations(src, shared)
    cos = (np.einsum("nij,nij->n", R_s, R_t) - 1.0) / 2.0
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    d = np.linalg.norm(_centres(src, shared) - C_t, axis=1)
    f_s = np.array([_focal(src, i) for i in shared])
    return (float(np.median(angle)), float(np.median(d) / extent),
            float(np.median(np.abs(f_s / f_t - 1.0))))


def _similarity_from_cameras(src: Any, recs: list[Any], merged: list[int],
                             shared: list[int]) -> pycolmap.Sim3d:
    """The similarity X_merged = s R X_src + t that maps ``src``'s shared cameras onto the
    merged ones: R from their orientations (the chordal mean of R_merged_iᵀ R_src_i, which
    needs no spread of the centres), then s and t from the centres by least squares."""
    R_t, C_t, _, _ = _merged_cameras(recs, merged, shared)
    R_s, C_s = _rotations(src, shared), _centres(src, shared)
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", R_t, R_s))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    ds, dt = C_s - C_s.mean(axis=0), C_t - C_t.mean(axis=0)
    denom = float((ds ** 2).sum())
    scale = float(np.einsum("ni,ni->", dt, ds @ R.T) / denom) if denom > 0 else 1.0
    if not scale > 0:
        scale = 1.0
    t = C_t.mean(axis=0) - scale * R @ C_s.mean(axis=0)
    return pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), t)


def _focal(rec: Any, image_id: int) -> float:
    return mean_focal_length(rec.camera(rec.image(image_id).camera_id))


def _focal_outliers(recs: list[Any], max_difference: float) -> dict[int, float]:
    """cluster -> relative difference, for the clusters whose focal length of a camera is
    more than ``max_difference`` off the focal length that a strict majority of the clusters
    with that camera (three or more) agree on; no majority, no verdict (the alignments' own
    checks still apply)."""
    focals: dict[int, dict[int, float]] = {}  # camera_id -> cluster -> focal
    for k, rec in enumerate(recs):
        if rec is None:
            continue
        for c in {int(rec.image(i).camera_id) for i in rec.reg_image_ids()}:
            focals.setdefault(c, {})[k] = mean_focal_length(rec.camera(c))
    out: dict[int, float] = {}
    for per_cluster in focals.values():
        if len(per_cluster) < 3:
            continue
        ks = sorted(per_cluster)
        f = np.array([per_cluster[k] for k in ks])
        agree = np.abs(f[None, :] / f[:, None] - 1.0) <= max_difference  # (centre, member)
        centre = int(np.argmax(agree.sum(axis=1)))  # the most agreed-with (first on ties)
        if 2 * agree[centre].sum() <= len(ks):
            continue
        for j, k in enumerate(ks):
            if not agree[centre, j]:
                out[k] = max(out.get(k, 0.0), abs(f[j] / f[centre] - 1.0))
    return out


def merge_clusters(recs: list[Any], leaves: list[np.ndarray],
                   options: ClusterMergeOptions | None = None) -> MergedClusters:
    """The clusters' cameras in one frame.

    Args:
        recs: per cluster, its metric ``pycolmap.Reconstruction`` (None: the cluster gave no
            model).  The accepted ones are transformed in place into the reference frame.
        leaves: per cluster, (m,) the image ids of its leaf (the images it owns).

    Returns:
        The merged cameras of every image some accepted cluster registered.
    """
    options = options or ClusterMergeOptions()
    reg = [set() if r is None else {int(i) for i in r.reg_image_ids()} for r in recs]
    alignments: list[ClusterAlignment] = []
    for k, off in sorted(_focal_outliers(recs, options.max_focal_difference).items()):
        alignments.append(ClusterAlignment(
            k, -1, 0, accepted=False, why=f"its focal length is {100 * off:.1f} % off the other "
            "clusters' (the same camera)"))
        reg[k] = set()
    order = sorted((k for k in range(len(recs)) if reg[k]), key=lambda k: -len(reg[k]))
    if not order:
        raise ValueError("no cluster model could be merged")
    merged = [order[0]]
    alignments.insert(0, ClusterAlignment(order[0], -1, 0))
    pending = set(order[1:])
    while pending:
        # the pending cluster with the most images shared with the merged ones
        union = set().union(*(reg[j] for j in merged))
        n_shared, k = max((len(reg[k] & union), k) for k in sorted(pending))
        if n_shared < options.min_shared_images:
            for k in sorted(pending):
                alignments.append(ClusterAlignment(
                    k, -1, len(reg[k] & union), accepted=False,
                    why=f"fewer than {options.min_shared_images} images shared with the "
                    "merged clusters"))
            break
        pending.discard(k)
        shared = sorted(reg[k] & union)
        n_best, j = max((len(reg[k] & reg[j]), j) for j in merged)
        a = ClusterAlignment(k, j, n_shared)
        alignments.append(a)
        sim = None
        if n_best >= options.min_shared_images:  # the 3D points of one merged cluster
            sim = pycolmap.align_reconstructions_via_reprojections(
                recs[k], recs[j], min_inlier_observations=options.min_inlier_observations,
                max_reproj_error=options.max_reproj_error_px)
        if sim is None:  # the shared cameras of all merged clusters
            sim = _similarity_from_cameras(recs[k], recs, merged, shared)
        recs[k].transform(sim)
        a.rotation_deg, a.centre_fraction, a.focal_difference = \
            _agreement(recs[k], recs, merged, shared)
        if a.focal_difference > options.max_focal_difference:
            a.accepted = False
            a.why = (f"its shared images' focal lengths differ by a median "
                     f"{100 * a.focal_difference:.1f} %")
            continue
        if a.rotation_deg > options.max_rotation_deg or \
                a.centre_fraction > options.max_centre_fraction:
            a.accepted = False
            a.why = ("its shared cameras disagree after the alignment (median "
                     f"{a.rotation_deg:.2f}°, centres {100 * a.centre_fraction:.2f} % of the "
                     "extent)")
            continue
        merged.append(k)
    for a in alignments:
        logger.debug("cluster %d -> %d: %d shared, %.3f deg, %.3g, %s", a.cluster, a.target,
                     a.shared_images, a.rotation_deg, a.centre_fraction, a.accepted)

    owner: dict[int, int] = {}
    for k in merged:  # an image's own leaf first, else the first merged cluster that has it
        for i in np.asarray(leaves[k]).tolist():
            if int(i) in reg[k]:
                owner[int(i)] = k
    for k in merged:
        for i in sorted(reg[k]):
            owner.setdefault(i, k)
    camera_params: dict[int, np.ndarray] = {}
    camera_K: dict[int, np.ndarray] = {}
    counts: dict[int, int] = {}
    for k in merged:
        per_cam: dict[int, int] = {}
        for i in reg[k]:
            c = int(recs[k].image(i).camera_id)
            per_cam[c] = per_cam.get(c, 0) + 1
        for c, n in sorted(per_cam.items()):
            if n > counts.get(c, 0):
                counts[c] = n
                camera_params[c] = np.array(recs[k].camera(c).params, np.float64)
                camera_K[c] = np.array(recs[k].camera(c).calibration_matrix())
    image_ids = np.array(sorted(owner), np.int64)
    K, R, t = [], [], []
    for i in image_ids.tolist():
        im = recs[owner[i]].image(i)
        pose = im.cam_from_world()
        K.append(camera_K[int(im.camera_id)])
        R.append(pose.rotation.matrix())
        t.append(pose.translation)
    return MergedClusters(image_ids, np.array(K), np.array(R), np.array(t), camera_params,
                          alignments)
