"""The run summary that the mapper logs at the end of a run (COLMAP-style)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..log import logger
from ..scene.camera import mean_focal_length
from .reading import cluster_worker_notes

if TYPE_CHECKING:  # (the results import no report)
    from ..controllers.results import MapperResult


def focal_lengths_text(focals: list[float], most: int = 12) -> str:
    """The focal lengths of a model's cameras, one per camera (sorted, as the report's table
    lists them; equal values are not merged): all of them up to ``most`` cameras, else their
    range and median."""
    f = sorted(float(x) for x in focals)
    if len(f) <= most:
        return (f"focal length{'s' if len(f) > 1 else ''} {', '.join(f'{x:.1f}' for x in f)} px"
                + (f" ({len(f)} cameras)" if len(f) > 1 else ""))
    return (f"focal lengths {f[0]:.1f}-{f[-1]:.1f} px, median {float(np.median(f)):.1f} px "
            f"({len(f)} cameras)")


def log_summary(result: MapperResult, write_unverified: bool = False) -> None:
    """COLMAP-style summary: per model, per stage, and the images that were not placed."""
    n_images = len(result.data.images)
    names = {i: im.name for i, im in result.data.images.items()}
    lines = ["Summary:"]
    k = 0
    for m in result.models:
        rec = m.reconstruction
        focals = focal_lengths_text([mean_focal_length(c) for c in rec.cameras.values()])
        if m.written and (m.verified or write_unverified):
            label = f"model {k}"
            k += 1
        else:
            label = "model (not written)"
        if m.verification is not None:
            v = m.verification.final
            status = (f"verified ({100 * v.model_agreement:.0f} % of the matches between its "
                      "images agree with it)" if m.verified else
                      f"FAILED verification: {v.describe(names, max_items=3)}")
        else:
            status = "not verified (--verify 0)"
        if m.rebuilt_because:
            status += f"; built again from every valid triplet ({m.rebuilt_because})"
        if m.clusters is not None:
            merged = len(m.merge.merged_clusters) if m.merge is not None else 0
            status += (f"; reconstructed as {len(m.clusters)} overlapping clusters, {merged} "
                       "merged")
            workers = cluster_worker_notes(m)
            if workers:
                status += "".join(f"; cluster {k + 1}: {why}" for k, why in workers.items())
        up = m.upgrade
        if up is not None and up.candidates and not m.self_calibration_consistent:
            c = up.candidates[up.chosen]
            if c.block:
                status += (f"; metric upgrade from its largest consistently self-calibrating "
                           f"block ({int(m.projective.registered.sum())} images; the others "
                           "placed by absolute pose)")
            elif c.method.startswith("fixed_focal"):
                status += (f"; metric upgrade from a focal-length guess ({c.method[12:]}): "
                           "self-calibration found no consistent upgrade, and the metric BA "
                           "refined the guess")
        pp = m.principal_points
        if pp is not None and pp.free:
            offsets = []
            for cam in (rec.cameras[c] for c in pp.camera_params if c in rec.cameras):
                off = np.hypot(cam.principal_point_x - cam.width / 2.0,
                               cam.principal_point_y - cam.height / 2.0)
                offsets.append(f"{off:.1f}")
            status += (f"; principal point(s) refined, {', '.join(offsets)} px from the image "
                       "centre")
        repaired = m.projective.repaired if m.projective is not None else None
        if repaired:
            status += (f"; {len(repaired)} projective camera(s) placed again by resection "
                       "after the projective BA")
        lines.append(
            f"  {label}: {rec.num_reg_images()}/{n_images} images, "
            f"{rec.num_points3D()} points, {rec.compute_num_observations()} observations, "
            f"mean track length {rec.compute_mean_track_length():.2f}, "
            f"mean reprojection error {rec.compute_mean_reprojection_error():.3f} px, "
            f"{focals}; {status}"
        )
    if not result.models:
        lines.append("  no model")
    lines.append("  time per stage: " + ", ".join(
        f"{k} {v:.2f} s" for k, v in result.times.items()))
    if result.compile_seconds >= 0.5:
        lines.append(f"  of which compiling numba's kernels: {result.compile_seconds:.1f} s (once "
                     "after installing; later runs load them from numba's cache)")
    if result.cluster_times:  # inside the "clusters" stage, summed over the processes
        lines.append("  inside the clusters (seconds summed over the clusters, side by side "
                     "on the workers): " + ", ".join(
                         f"{k} {v:.2f} s" for k, v in result.cluster_times.items()))
    if result.unplaced:
        lines.append(f"  images not placed: {len(result.unplaced)}")
        for image_id, why in sorted(result.unplaced.items())[:50]:
            lines.append(f"    {result.data.images[image_id].name}: {why}")
    for line in lines:
        logger.info(line)
