#!/usr/bin/env python
"""Reproduce GPSfM's Table 1 on Olsson-format .mat files.

    python scripts/benchmarks/paper_table.py FILE.mat [FILE.mat ...] [--csv OUT.csv] [--sigma]
    python scripts/benchmarks/paper_table.py FILE.mat ... --huber-px 0.1    # the paper's loss

Each file holds ``M`` (2n × N: rows 2i, 2i+1 are the x, y pixel coordinates of the tracks in image
i, 0 = not seen), ``FN`` (3n × 3n measured n-view fundamental matrix, x_iᵀ F_ij x_j = 0, zero
blocks where unmeasured) and ``pointMatchesInliers`` (inlier counts, row i / column j > i).  The
script runs the projective core (cover + ADMM + cameras + triangulation + BA; file loading not
timed) and prints ``dataset,images,points,reproj_px,seconds`` — mean reprojection error in pixels
over every observation after BA, wall seconds of the core — with the paper's GPSfM numbers and the
best other method's beside them when the file stem (underscores as spaces) is a row of
``paper_table1.csv`` (looked up beside the first file, then in ../shared/data/olsson).  ``--csv``
writes exactly the five columns.  ``--sigma`` adds the final mean σ7/σ6 and the time per stage.

Before the table the first file runs once untimed (``--no-warmup``: not): numba loads its
compiled kernels from its disk cache in the first call of a process (~0.5 s, once; the first
run after installing compiles them, up to a minute), which is not the method's time.  The
warm-up's seconds are printed as a ``#`` line, so the cold figure is on record too.
``--repeat N`` runs each file N times and reports the fastest (the least disturbed by other
work on the machine; every run gives the same reconstruction), with the median in a ``#`` line.
"""

from __future__ import annotations

import argparse
import csv
import logging
import sys
from pathlib import Path

import numpy as np

from gpsfm_colmap.controllers.projective import ProjectiveOptions, projective_reconstruction
from gpsfm_colmap.errors import UserError
from gpsfm_colmap.evaluation.olsson import load_olsson
from gpsfm_colmap.log import logger
from _common import SHARED_DATA

COLUMNS = ["dataset", "images", "points", "reproj_px", "seconds"]
OTHERS = ["ppsfm", "sengupta", "varpro"]


def paper_rows(files: list[Path]) -> dict[str, dict[str, str]]:
    """Rows of paper_table1.csv by dataset name (empty when the table is not found)."""
    cands = [f.parent / "paper_table1.csv" for f in files[:1]]
    cands.append(SHARED_DATA / "olsson" / "paper_table1.csv")
    for c in cands:
        if c.exists():
            with open(c, newline="") as fh:
                return {r["dataset"]: r for r in csv.DictReader(fh)}
    return {}


def _num(s: str | None) -> float:
    try:
        return float(s) if s not in (None, "") else float("nan")
    except ValueError:
        return float("nan")


def _run(data: dict, options: ProjectiveOptions):
    """The projective core on one loaded file (what the seconds column times)."""
    return projective_reconstruction(data["F_hat"], data["weights"], data["obs_view"],
                                     data["obs_track"], data["obs_xy"], data["n_views"],
                                     options=options)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", type=Path, help="Olsson-format .mat files")
    ap.add_argument("--csv", type=Path, help="write dataset,images,points,reproj_px,seconds")
    ap.add_argument("--sigma", action="store_true", help="also print σ7/σ6 and stage times")
    ap.add_argument("--cost", action="store_true",
                    help="also print the projective BA's final cost (10 digits), e.g. to compare "
                         "the compiled kernels with GPSFM_NO_NUMBA=1")
    ap.add_argument("--huber-px", type=float, nargs="+", default=None,
                    help="Huber threshold(s) of the projective BA in pixels (default: "
                         f"{ProjectiveOptions().loss_scale_px}); several run a continuation; "
                         "0.1 is the paper's own loss")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs per file; the fastest is reported (default 1)")
    ap.add_argument("--no-warmup", action="store_true",
                    help="time the first file cold (numba's kernels loaded within its seconds)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        for f in args.files:
            if not f.is_file():
                raise UserError(f"{f} does not exist")
        table = paper_rows(args.files)
        rows = []
        head = ("dataset,images,points,reproj_px,seconds,paper_gpsfm_px,paper_gpsfm_s,"
                "best_other_px,best_other_s,best_other")
        if args.sigma:
            head += ",sigma_ratio,admm_iterations,cover_s,admm_s,cameras_s,triangulation_s,ba_s"
        if args.cost:
            head += ",ba_final_cost,ba_iterations"
        options = ProjectiveOptions()
        if args.huber_px is not None:
            options.loss_scale_px = tuple(args.huber_px)
        for k, f in enumerate(args.files):
            data = load_olsson(f)
            if k == 0 and not args.no_warmup:
                cold = _run(data, options)
                print(f"# warm-up, untimed: {f.stem} cold {cold.times['total']:.2f} s (numba "
                      "loads its kernels once per process)", flush=True)
            if k == 0:
                print(head, flush=True)
            name = f.stem.replace("_", " ")
            runs = [_run(data, options) for _ in range(max(1, args.repeat))]
            res = min(runs, key=lambda r: r.times["total"])
            if len(runs) > 1:
                print(f"# {name}: {len(runs)} runs, median "
                      f"{np.median([r.times['total'] for r in runs]):.2f} s", flush=True)
            e = res.obs_residual_px
            n_used = int(np.isfinite(e).sum())
            if n_used < len(e):
                logger.warning("%s: %d of %d observations have no residual (unplaced views or "
                               "untriangulated tracks)", name, len(e) - n_used, len(e))
            row = dict(dataset=name, images=data["n_views"], points=data["n_tracks"],
                       reproj_px=res.mean_reprojection_error_px, seconds=res.times["total"])
            rows.append(row)
            p = table.get(name, {})
            others = [(_num(p.get(f"{k}_err_px")), _num(p.get(f"{k}_s")), k) for k in OTHERS]
            others = [o for o in others if np.isfinite(o[0])]
            best = min(others) if others else (float("nan"), float("nan"), "")
            line = (f"{name},{row['images']},{row['points']},{row['reproj_px']:.4f},"
                    f"{row['seconds']:.2f},{_num(p.get('gpsfm_err_px')):.4f},"
                    f"{_num(p.get('gpsfm_s')):.2f},{best[0]:.4f},{best[1]:.2f},{best[2]}")
            if args.sigma:
                t = res.times
                line += (f",{res.triplet_sigma_ratio.mean():.2e},{res.admm_iterations},"
                         + ",".join(f"{t.get(k, 0.0):.3f}" for k in
                                    ("cover", "admm", "cameras", "triangulation", "ba")))
            if args.cost:
                line += f",{res.ba_final_cost:.10g},{res.ba_iterations}"
            print(line, flush=True)
        if args.csv:
            with open(args.csv, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=COLUMNS)
                w.writeheader()
                for r in rows:
                    w.writerow({**r, "reproj_px": f"{r['reproj_px']:.4f}",
                                "seconds": f"{r['seconds']:.3f}"})
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
