#!/usr/bin/env python
"""gpsfm-colmap against pycolmap's incremental and global (GLOMAP) mappers on one database.

    python scripts/benchmarks/compare_mappers.py DB [--gt GT_MODEL] [--image_path DIR] \
        [--csv OUT.csv]

Each mapper runs on its own temporary copy of the database (pycolmap's mappers open databases
read-write), in this one process, so the times are comparable; the ratio column is each
mapper's time over the incremental mapper's.  With ``--gt`` (a COLMAP model, text or binary, with
the same image names): median and max relative rotation error over all image pairs (degrees),
median and max camera-centre error after a similarity alignment, median focal error.

Mappers (``--mappers``, comma-separated): ``gpsfm-colmap``, ``incremental``, ``global``, and
for a like-with-like comparison of the principal point (ours frees it at the end where a
camera is shared by enough images; COLMAP's mappers fix it by default):
``gpsfm-colmap-fixed-pp`` (ours with it fixed, ``principal_point_min_images = 0``) and
``incremental-pp`` (the incremental mapper with ``ba_refine_principal_point``).
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

from gpsfm_colmap.controllers.mapper import MapperOptions, reconstruct
from gpsfm_colmap.errors import UnverifiedModelError
from gpsfm_colmap.evaluation import compare_to_ground_truth
from gpsfm_colmap.io.database import copy_database, read_database
from _common import pycolmap_mapper

COLUMNS = ["mapper", "seconds", "ratio", "models", "registered", "images", "points",
           "reproj_px", "focal_px", "rot_median_deg", "rot_max_deg", "pos_median", "pos_max",
           "focal_median_rel"]


def run_one(name: str, db: Path, image_path: str, work: Path) -> tuple[float, dict]:
    d = work / name
    d.mkdir()
    db_copy = copy_database(db, d / "database.db")
    out = d / "sparse"
    out.mkdir()
    if not image_path:  # pycolmap's mappers want an existing folder; the images are optional
        image_path = d / "images"
        image_path.mkdir()
    t0 = time.perf_counter()
    if name in ("gpsfm-colmap", "gpsfm-colmap-fixed-pp"):
        options = MapperOptions()
        if name == "gpsfm-colmap-fixed-pp":
            options.metric_ba.principal_point_min_images = 0
        try:
            models = reconstruct(db_copy, output_path=out, options=options)
        except UnverifiedModelError as e:  # the CLI's exit 3: no model written as a success
            print(f"gpsfm-colmap: {e}", file=sys.stderr)
            models = {}
    elif name in ("incremental", "global"):
        models = pycolmap_mapper(name, db_copy, image_path, out)
    elif name == "incremental-pp":
        models = pycolmap_mapper("incremental", db_copy, image_path, out,
                                 refine_principal_point=True)
    else:
        raise ValueError(name)
    return time.perf_counter() - t0, models


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("database", type=Path)
    ap.add_argument("--gt", type=Path, default=None, help="ground-truth COLMAP model folder")
    ap.add_argument("--image_path", default="", help="image folder (may be empty)")
    ap.add_argument("--mappers", default="gpsfm-colmap,incremental,global")
    ap.add_argument("--csv", type=Path, default=None)
    args = ap.parse_args(argv)

    pycolmap.logging.minloglevel = 2  # keep Ceres/COLMAP's own logging quiet
    n_images = len(read_database(args.database).images)
    gt = pycolmap.Reconstruction(str(args.gt)) if args.gt else None
    rows = []
    with tempfile.TemporaryDirectory(prefix="compare_") as tmp:
        for name in args.mappers.split(","):
            seconds, models = run_one(name, args.database, args.image_path, Path(tmp))
            best = max(models.values(), key=lambda r: r.num_reg_images()) if models else None
            row = {"mapper": name, "seconds": seconds, "models": len(models),
                   "images": n_images,
                   "registered": best.num_reg_images() if best else 0,
                   "points": best.num_points3D() if best else 0,
                   "reproj_px": best.compute_mean_reprojection_error() if best else np.nan,
                   "focal_px": np.median([c.mean_focal_length() for c in best.cameras.values()])
                   if best else np.nan}
            if gt is not None and best is not None:
                acc = compare_to_ground_truth(best, gt, num_images=n_images)
                for k in ("rot_median_deg", "rot_max_deg", "pos_median", "pos_max",
                          "focal_median_rel"):
                    row[k] = acc[k]
            rows.append(row)
    base = next((r["seconds"] for r in rows if r["mapper"] == "incremental"), None)
    for r in rows:
        r["ratio"] = r["seconds"] / base if base else np.nan
    print(f"# {args.database}")
    print(",".join(COLUMNS))
    for r in rows:
        print(",".join(_fmt(r.get(c, np.nan)) for c in COLUMNS))
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            for r in rows:
                w.writerow([_fmt(r.get(c, np.nan)) for c in COLUMNS])
    return 0


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{float(v):.4g}"


if __name__ == "__main__":
    sys.exit(main())
