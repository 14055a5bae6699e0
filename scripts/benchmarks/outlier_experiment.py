"""Outlier experiment: a growing fraction of corrupted verified pairs vs. the reconstruction.

For each scene (a synthetic pycolmap scene of ~20 images with known truth, and fountain-P11 with
its ground truth in ../shared/data/strecha/fountain-P11/gt) and each fraction of pairs, a COPY
of the database gets that fraction of its verified pairs corrupted, then the mapper runs on it
and the result is compared with the ground truth (registered images, relative rotation error
over all pairs of images: median and max).  Corruption modes:

* ``F``        the pair's F replaced by a random but plausible one (a random relative pose);
               the inlier matches are left alone, so they disagree with the new F;
* ``matches``  the pair's inlier matches re-paired at random (F left alone);
* ``both``     a random plausible F *and* matches consistent with it (each keypoint of the
               first image paired with the keypoint of the second closest to its epipolar line,
               kept within 2 px): a wrong pair that looks right, like a repeated-texture mismatch.

The pair filter excludes pairs whose matches disagree with their own F (``PairFilterOptions.
min_consistent_fraction``, gpsfm_colmap.processors.pair_filter), which catches ``F`` and
``matches``; ``--no_reader_check`` turns that off to show what the global stage (triplet
consistency pruning, robust BA) does alone.  ``both`` is never caught by the filter.

    python scripts/benchmarks/outlier_experiment.py                      # both scenes, all modes
    python scripts/benchmarks/outlier_experiment.py --scenes synthetic --csv out.csv
    python scripts/benchmarks/outlier_experiment.py --fractions 0 0.1 0.3 --modes both

"Breaks" = no model, fewer than 90 % of the images registered, a median rotation error above
2 degrees, or a maximum above 10 degrees (a camera badly misplaced).  ``exit`` is the status the
command line would give: 0 a model written as a success, 2 no model, 3 the model failed
verification (not written).  "WRONG WITH EXIT 0" marks a model with a rotation error above
5 degrees written as a success — the outcome verification exists to prevent.  The database given is
never modified (only copies are corrupted).
"""

from __future__ import annotations

import argparse
import csv
import logging
import shutil
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import SHARED_DATA

FOUNTAIN = SHARED_DATA / "strecha" / "fountain-P11"
MAXID = 2147483647
FRACTIONS = [0.0, 0.05, 0.1, 0.2, 0.3, 0.5]


def _single_file_copy(src: Path, dst: Path) -> Path:
    from gpsfm_colmap.io.database import copy_database

    copy_database(src, dst)
    con = sqlite3.connect(dst)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.execute("PRAGMA journal_mode=DELETE")
    con.close()
    return dst


def _random_F(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """F of a random relative pose for a camera of focal 1.2·max(w, h): plausible but wrong."""
    from scipy.spatial.transform import Rotation

    f = 1.2 * max(w, h)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    R = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    t = rng.normal(0, 1, 3)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ tx @ R @ Ki
    return F / np.linalg.norm(F)


def _keypoints(con: sqlite3.Connection, image_id: int) -> np.ndarray:
    rows, cols, blob = con.execute("SELECT rows, cols, data FROM keypoints WHERE image_id=?",
                                   (image_id,)).fetchone()
    return np.frombuffer(blob, np.float32).reshape(rows, cols)[:, :2].astype(np.float64)


def corrupt_pairs(db: Path, fraction: float, mode: str, rng: np.random.Generator) -> int:
    """Corrupt ``round(fraction · pairs)`` random verified pairs of ``db`` in place."""
    con = sqlite3.connect(db)
    try:
        w, h = con.execute("SELECT width, height FROM cameras LIMIT 1").fetchone()
        rows = con.execute("SELECT pair_id, rows, data FROM two_view_geometries WHERE rows > 0 "
                           "ORDER BY pair_id").fetchall()
        n = int(round(fraction * len(rows)))
        for idx in rng.choice(len(rows), size=n, replace=False):
            pid, r, blob = rows[int(idx)]
            id1, id2 = divmod(int(pid), MAXID)
            m = np.frombuffer(blob, np.uint32).reshape(r, 2).copy()
            F = None
            if mode in ("F", "both"):
                F = _random_F(rng, w, h)
            if mode == "matches":
                m[:, 1] = rng.permutation(m[:, 1])
            elif mode == "both":
                x1, x2 = _keypoints(con, id1), _keypoints(con, id2)
                lines = np.c_[x1[m[:, 0]], np.ones(r)] @ F.T  # epipolar lines in image 2
                lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
                d = np.abs(lines @ np.c_[x2, np.ones(len(x2))].T)  # (r, N2)
                best = np.argmin(d, axis=1)
                ok = d[np.arange(r), best] < 2.0
                if ok.sum() < 15:  # keep at least COLMAP's minimum of inliers
                    ok[np.argsort(d[np.arange(r), best])[:15]] = True
                m = np.stack([m[ok, 0], best[ok]], axis=1).astype(np.uint32)
            con.execute("UPDATE two_view_geometries SET rows=?, data=?" +
                        (", F=?" if F is not None else "") + " WHERE pair_id=?",
                        (len(m), m.tobytes(), *([F.tobytes()] if F is not None else []), pid))
        con.commit()
    finally:
        con.close()
    return n


def _run(db: Path, truth, reader_check: bool, seed: int) -> dict:
    from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper
    from gpsfm_colmap.errors import UserError
    from gpsfm_colmap.evaluation import compare_to_ground_truth

    opts = MapperOptions(seed=seed)
    if not reader_check:
        opts.pair_filter.min_consistent_fraction = 0.0
    t0 = time.perf_counter()
    try:
        result = run_mapper(db, opts)
    except Exception as e:  # UserError (nothing usable) or a failure of the pipeline
        kind = "" if isinstance(e, UserError) else f"{type(e).__name__}: "
        return {"registered": 0, "models": 0, "rot_median_deg": float("nan"),
                "rot_max_deg": float("nan"), "seconds": time.perf_counter() - t0,
                "exit": 2 if isinstance(e, UserError) else 1, "note": (kind + str(e))[:90]}
    seconds = time.perf_counter() - t0
    if not result.models:
        return {"registered": 0, "models": 0, "rot_median_deg": float("nan"),
                "rot_max_deg": float("nan"), "seconds": seconds, "exit": 2, "note": "no model"}
    m = result.models[0]
    acc = compare_to_ground_truth(m.reconstruction, truth)
    excluded = sum(v for k, v in result.data.excluded.items() if "disagree" in k)
    notes = [f"{excluded} pairs excluded by the pair filter"] if excluded else []
    if result.cleaning is not None and result.cleaning.suspects:
        notes.append(f"{len(result.cleaning.suspects)} {result.cleaning.action} by the "
                     "view-graph cleaning")
    if m.verification is not None and (m.verification.replaced_image_ids or
                                       m.verification.removed_image_ids):
        notes.append(f"verification re-placed {len(m.verification.replaced_image_ids)}, "
                     f"removed {len(m.verification.removed_image_ids)}")
    if not m.verified:
        notes.append("failed verification")
    # the CLI's exit status: 3 when the model failed verification (it is then not written)
    return {"registered": int(acc["registered"]), "models": len(result.models),
            "rot_median_deg": float(acc["rot_median_deg"]),
            "rot_max_deg": float(acc["rot_max_deg"]), "seconds": seconds,
            "exit": 0 if m.verified else 3, "note": "; ".join(notes)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["synthetic", "fountain"],
                    choices=["synthetic", "fountain"])
    ap.add_argument("--fractions", nargs="+", type=float, default=FRACTIONS)
    ap.add_argument("--modes", nargs="+", default=["F", "matches", "both"],
                    choices=["F", "matches", "both"])
    ap.add_argument("--no_reader_check", action="store_true",
                    help="do not exclude pairs whose matches disagree with their F")
    ap.add_argument("--num_images", type=int, default=20, help="synthetic scene size")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=1,
                    help="random corruptions per fraction (a scene breaks at the first fraction "
                         "where any trial breaks)")
    ap.add_argument("--csv", default=None, help="also write the table here")
    args = ap.parse_args(argv)

    logging.getLogger("gpsfm_colmap").setLevel(logging.ERROR)
    import warnings

    import pycolmap

    warnings.simplefilter("ignore", RuntimeWarning)

    from gpsfm_colmap.controllers.demo import make_demo_database

    tmp = Path(tempfile.mkdtemp(prefix="gpsfm_outliers_"))
    rows = []
    try:
        scenes = {}
        if "synthetic" in args.scenes:
            base = tmp / "synthetic.db"
            truth = make_demo_database(base, num_images=args.num_images, num_points=1000,
                                       seed=args.seed)
            scenes["synthetic"] = (_single_file_copy(base, tmp / "synthetic1.db"), truth)
        if "fountain" in args.scenes:
            if not (FOUNTAIN / "database.db").exists():
                print(f"fountain-P11 skipped: {FOUNTAIN} is absent", file=sys.stderr)
            else:
                scenes["fountain-P11"] = (
                    _single_file_copy(FOUNTAIN / "database.db", tmp / "fountain.db"),
                    pycolmap.Reconstruction(str(FOUNTAIN / "gt")))
        header = (f"{'scene':13s} {'mode':8s} {'frac':>5s} {'try':>3s} {'pairs':>5s} {'reg':>7s} "
                  f"{'rot med':>8s} {'rot max':>8s} {'time':>6s} {'exit':>4s}  note")
        print(header)
        print("-" * len(header))
        silent_wrong = 0
        for scene, (base, truth) in scenes.items():
            n_images = truth.num_reg_images()
            for mode in args.modes:
                broke_at = None
                for frac in args.fractions:
                    for trial in range(args.trials if frac > 0 else 1):
                        rng = np.random.default_rng(
                            [args.seed, int(round(frac * 1000)), trial, len(mode)])
                        db = _single_file_copy(base, tmp / "work.db")
                        n = corrupt_pairs(db, frac, mode, rng)
                        r = _run(db, truth, not args.no_reader_check, args.seed)
                        broken = (r["registered"] < 0.9 * n_images or
                                  not np.isfinite(r["rot_median_deg"]) or
                                  r["rot_median_deg"] > 2.0 or r["rot_max_deg"] > 10.0)
                        if broken and broke_at is None:
                            broke_at = frac
                        # a wrong model (rotation max > 5°) with exit 0: never acceptable
                        silent = r["exit"] == 0 and not (r["rot_max_deg"] <= 5.0)
                        silent_wrong += silent
                        row = dict(scene=scene, mode=mode, fraction=frac, trial=trial,
                                   corrupted_pairs=n, images=n_images, **r, broken=broken,
                                   wrong_with_exit_0=silent)
                        rows.append(row)
                        print(f"{scene:13s} {mode:8s} {frac:5.2f} {trial:3d} {n:5d} "
                              f"{r['registered']:3d}/{n_images:<3d} {r['rot_median_deg']:8.3f} "
                              f"{r['rot_max_deg']:8.3f} {r['seconds']:6.1f} {r['exit']:4d}  "
                              f"{'WRONG WITH EXIT 0 ' if silent else ''}"
                              f"{'BROKEN ' if broken else ''}{r['note']}", flush=True)
                print(f"{scene:13s} {mode:8s} breaks at fraction: "
                      f"{broke_at if broke_at is not None else '> ' + str(max(args.fractions))}")
        print(f"wrong models with exit 0: {silent_wrong}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["scene"])
            wr.writeheader()
            wr.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
