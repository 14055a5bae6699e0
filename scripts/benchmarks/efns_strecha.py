#!/usr/bin/env python
"""EFNS on real view graphs: refine every usable pair of COLMAP databases (read-only).

For each database (default: ../shared/data/strecha/*/database.db): the usable pairs with a
stored F and >= 15 inliers are refined in one batched call; prints the total and per-pair time
(and the same pairs one call at a time, as a ratio), and for how many pairs EFNS lowered the
Gold-Standard (optimal-correction) error of COLMAP's stored F, recomputed here for both F.

Usage: python scripts/benchmarks/efns_strecha.py [DB ...] [--init given|taubin|ls] [--csv OUT]
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from gpsfm_colmap.errors import UserError
from gpsfm_colmap.estimators.efns import (
    EFNSOptions,
    efns_fundamental,
    efns_fundamental_batch,
    gold_standard_cost,
)
from gpsfm_colmap.io.database import CONFIG_NAMES, read_database
from _common import SHARED_DATA

DEFAULT_DBS = sorted((SHARED_DATA / "strecha").glob("*/database.db"))


def refine_database(path: Path, opts: EFNSOptions, single: bool) -> tuple[dict, list[dict]]:
    db = read_database(path)
    pairs = [p for p in db.usable_pairs if p.F is not None and p.num_inliers >= 15]
    x1s = [db.keypoints[p.image_id1][p.matches[:, 0]] for p in pairs]
    x2s = [db.keypoints[p.image_id2][p.matches[:, 1]] for p in pairs]
    t0 = time.perf_counter()
    Fs, infos = efns_fundamental_batch(x1s, x2s, F_inits=[p.F for p in pairs], options=opts)
    t_batch = time.perf_counter() - t0
    t_single = float("nan")
    if single:
        t0 = time.perf_counter()
        for a, b, p in zip(x1s, x2s, pairs):
            efns_fundamental(a, b, F_init=p.F, options=opts)
        t_single = time.perf_counter() - t0
    rows = []
    for p, a, b, F, info in zip(pairs, x1s, x2s, Fs, infos):
        m = info.inlier_mask
        c_col = gold_standard_cost(p.F, a[m], b[m])
        c_efns = gold_standard_cost(F, a[m], b[m])
        n = int(m.sum())
        rows.append({
            "image_id1": p.image_id1, "image_id2": p.image_id2,
            "config": CONFIG_NAMES.get(p.config, str(p.config)), "n": len(a), "n_used": n,
            "rms_colmap_px": np.sqrt(c_col / n), "rms_efns_px": np.sqrt(c_efns / n),
            "rel_gain": (c_col - c_efns) / c_col, "converged": info.converged,
            "status": info.status, "outer": info.outer_rounds, "inner": info.inner_iterations,
        })
    lowered = sum(r["rel_gain"] > 0 for r in rows)

    def median(key: str) -> float:
        return float(np.median([r[key] for r in rows])) if rows else float("nan")

    summary = {
        "database": str(path), "pairs": len(pairs), "points": int(sum(len(a) for a in x1s)),
        "time_s": t_batch, "ms_per_pair": 1e3 * t_batch / max(len(pairs), 1),
        "single_over_batch": t_single / t_batch if single else float("nan"),
        "converged": sum(r["converged"] for r in rows), "lowered": lowered,
        "median_rms_colmap": median("rms_colmap_px"),
        "median_rms_efns": median("rms_efns_px"),
        "median_rel_gain": median("rel_gain"),
        "not_lowered": [(r["image_id1"], r["image_id2"], r["config"], r["status"], r["rel_gain"])
                        for r in rows if r["rel_gain"] <= 0],
    }
    return summary, rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("databases", nargs="*", type=Path, default=DEFAULT_DBS)
    ap.add_argument("--init", default="given", choices=["given", "taubin", "ls"],
                    help="EFNS start: COLMAP's stored F (default), Taubin or least squares")
    ap.add_argument("--outlier-threshold-px", type=float, default=None)
    ap.add_argument("--no-single", action="store_true", help="skip the one-pair-at-a-time timing")
    ap.add_argument("--csv", type=Path, help="per-pair table")
    args = ap.parse_args(argv)
    if not args.databases:
        print("error: no database given and none under ../shared/data/strecha", file=sys.stderr)
        return 2
    opts = EFNSOptions(init=args.init, outlier_threshold_px=args.outlier_threshold_px)
    all_rows = []
    print(f"{'database':22s} {'pairs':>5s} {'points':>7s} {'total s':>7s} {'ms/pair':>7s} "
          f"{'1-by-1/batch':>12s} {'conv':>5s} {'lowered':>7s} {'rms COLMAP':>10s} "
          f"{'rms EFNS':>8s} {'med gain':>8s}")
    for path in args.databases:
        try:
            s, rows = refine_database(path, opts, not args.no_single)
        except UserError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        name = Path(s["database"]).parent.name
        print(f"{name:22s} {s['pairs']:5d} {s['points']:7d} {s['time_s']:7.2f} "
              f"{s['ms_per_pair']:7.1f} {s['single_over_batch']:12.2f} {s['converged']:5d} "
              f"{s['lowered']:4d}/{s['pairs']:<3d} {s['median_rms_colmap']:10.4f} "
              f"{s['median_rms_efns']:8.4f} {s['median_rel_gain']:8.2%}", flush=True)
        for nl in s["not_lowered"]:
            print(f"   not lowered: pair {nl[0]}-{nl[1]} ({nl[2]}, {nl[3]}, gain {nl[4]:.2e})")
        all_rows += [{"database": name, **r} for r in rows]
    if args.csv and all_rows:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(all_rows[0]))
            w.writeheader()
            for r in all_rows:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
