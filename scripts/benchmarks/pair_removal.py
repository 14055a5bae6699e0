#!/usr/bin/env python
"""Robustness to a sparser view graph: the mapper on copies of a database with a random
fraction of its verified pairs removed.

    python scripts/benchmarks/pair_removal.py                          # the three Strecha scenes
    python scripts/benchmarks/pair_removal.py --fractions 0.3 0.5 --seeds 24 --csv out.csv
    python scripts/benchmarks/pair_removal.py --scenes entry-P10 --fractions 0.3 --seeds 12

For every scene, fraction and seed a COPY of ``../shared/data/strecha/<scene>/database.db`` loses
that fraction of its ``two_view_geometries`` rows (seeded), the mapper runs on it, and the model
is compared with the ground truth.  Each run ends one of four ways:

* ``right``: a model (exit 0) with every image registered, the median relative rotation error
  below 1 degree and the largest below 5 degrees (no misplaced camera);
* ``incomplete``: a right model (exit 0) that lacks some images (they are reported as not placed);
* ``flagged``: no model written as a success — the mapper failed verification or found nothing
  it could trust, and said so (a non-zero exit on the command line);
* ``WRONG``: a model that is wrong, written with exit 0 — the outcome that must never happen.

The input database is never modified.  Prints one line per run that is not right and one
summary per scene and fraction (outcomes, median and largest time, median rotation error).
"""

from __future__ import annotations

import argparse
import csv
import logging
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

from gpsfm_colmap.controllers.mapper import reconstruct
from gpsfm_colmap.errors import UnverifiedModelError, UserError
from gpsfm_colmap.evaluation import compare_to_ground_truth
from gpsfm_colmap.io.database import copy_database
from gpsfm_colmap.log import logger
from _common import SHARED_DATA

DATA = SHARED_DATA / "strecha"
SCENES = ["fountain-P11", "Herz-Jesus-P8", "entry-P10"]


def thinned_copy(src: Path, dst_dir: Path, fraction: float, seed: int) -> tuple[Path, int]:
    """A copy of ``src`` without ``fraction`` of its verified pairs; (path, pairs kept)."""
    dst = copy_database(src, dst_dir / "database.db")
    con = sqlite3.connect(dst)
    try:
        ids = [r[0] for r in con.execute("SELECT pair_id FROM two_view_geometries "
                                         "WHERE rows > 0 ORDER BY pair_id")]
        drop = np.random.default_rng(seed).random(len(ids)) < fraction
        con.executemany("DELETE FROM two_view_geometries WHERE pair_id = ?",
                        [(p,) for p, d in zip(ids, drop) if d])
        con.commit()
    finally:
        con.close()
    return dst, int((~drop).sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=SCENES)
    ap.add_argument("--fractions", nargs="+", type=float, default=[0.3])
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--first_seed", type=int, default=0)
    ap.add_argument("--csv", type=Path, default=None)
    args = ap.parse_args(argv)
    logger.setLevel(logging.ERROR)
    pycolmap.logging.minloglevel = 2
    rows = []
    for scene in args.scenes:
        src = DATA / scene / "database.db"
        if not src.exists():
            print(f"{scene}: {src} not found (../shared beside the clone)", file=sys.stderr)
            return 2
        gt = pycolmap.Reconstruction(str(DATA / scene / "gt"))
        for fraction in args.fractions:
            outcomes, times, rot = {"right": 0, "incomplete": 0, "flagged": 0, "WRONG": 0}, [], []
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                with tempfile.TemporaryDirectory() as tmp:
                    db, kept = thinned_copy(src, Path(tmp), fraction, seed)
                    t0 = time.perf_counter()
                    try:
                        models = reconstruct(db)
                        why = ""
                    except (UnverifiedModelError, UserError) as e:  # a non-zero exit
                        models, why = {}, str(e)
                    dt = time.perf_counter() - t0
                acc = compare_to_ground_truth(models[0], gt) if models else {}
                accurate = bool(models) and acc["rot_median_deg"] < 1.0 and \
                    acc["rot_max_deg"] < 5.0
                good = accurate and acc["registered"] == gt.num_reg_images()
                outcome = ("flagged" if not models else "right" if good else
                           "incomplete" if accurate else "WRONG")
                outcomes[outcome] += 1
                times.append(dt)
                rot.append(acc.get("rot_median_deg", np.nan))
                row = dict(scene=scene, fraction=fraction, seed=seed, pairs=kept,
                           success=int(good), outcome=outcome, seconds=round(dt, 3),
                           registered=acc.get("registered", 0),
                           rot_median_deg=acc.get("rot_median_deg", np.nan),
                           rot_max_deg=acc.get("rot_max_deg", np.nan))
                rows.append(row)
                if not good:
                    print(f"  {outcome}: {scene} fraction {fraction} seed {seed}: {kept} pairs, "
                          f"{row['registered']:.0f}/{gt.num_reg_images()} registered, rotation "
                          f"median {row['rot_median_deg']:.3g} max {row['rot_max_deg']:.3g} deg"
                          f"{' (' + why[:300] + ')' if why else ''}")
            print(f"{scene:14s} fraction {fraction:.2f}: " + ", ".join(
                f"{n} {k}" for k, n in outcomes.items()) + f" of {args.seeds}; time median "
                  f"{np.median(times):.2f} s (max {np.max(times):.2f}), rotation median "
                  f"{np.nanmedian(rot):.4f} deg")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
