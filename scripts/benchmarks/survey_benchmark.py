#!/usr/bin/env python
"""gpsfm-colmap against pycolmap's incremental and global mappers on synthetic aerial surveys.

    python scripts/benchmarks/survey_benchmark.py --images 50 100 200 --csv survey.csv
    python scripts/benchmarks/survey_benchmark.py --strip --images 30 --csv strip.csv --keep work/
    python scripts/benchmarks/survey_benchmark.py --images 1000 --mappers ours --dask_workers 2

For each N: a survey of ~N images is generated (gpsfm_colmap.evaluation.survey: terrain with
relief and buildings, oblique cameras on serpentine flight lines, or with ``--strip`` one
straight line with 1.5 m of jitter; keypoints with 1 px noise and clutter, raw matches with 10 %
wrong ones, F-RANSAC verified pairs, descriptors) into a new COLMAP database, with its ground
truth in ``gt/``.  Then each mapper runs in its own child process (_common.run_child), one at a
time, on its own copy of the database: ``gpsfm-colmap mapper`` (the CLI, as a user runs it),
``pycolmap.incremental_mapping`` and ``pycolmap.global_mapping`` (_common.pycolmap_mapper).  Per
mapper: wall time of the child, peak memory (that child's maximum resident set, from
/usr/bin/time), exit code, registered images of the largest model, and its accuracy against the
truth (gpsfm_colmap.evaluation.compare_to_ground_truth: relative rotation error over all pairs,
camera-centre error after a similarity alignment, in metres).  Our mapper's time per stage is
parsed from its summary line on stderr.  With ``--dask_workers N`` ours runs its clusters on a
Dask scheduler and N single-threaded workers started for it on 127.0.0.1 (_common.DaskWorkers;
as root each with a /tmp of its own, seeing none of the driver's files); the workers' peak
memory and the data sent to each (from the mapper's log) are reported with it.

The table goes to stdout, one CSV row per N to ``--csv``.  Children's logs are kept under
``--keep DIR`` (with the databases, truth and models); without it everything is temporary.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from gpsfm_colmap.evaluation.survey import SurveyConfig, make_survey
from _common import DaskWorkers, pycolmap_mapper_command, run_child

MAPPERS = ("ours", "incremental", "global")


def _has_cli_flag(flag: str) -> bool:
    try:
        r = subprocess.run([sys.executable, "-m", "gpsfm_colmap", "mapper", "--help"],
                           capture_output=True, text=True, timeout=120)
        return flag in r.stdout
    except Exception:
        return False


def load_models(out: Path) -> list:
    import pycolmap

    recs = []
    for d in sorted(out.glob("*")):
        if d.is_dir() and ((d / "images.bin").exists() or (d / "images.txt").exists()):
            try:
                recs.append(pycolmap.Reconstruction(str(d)))
            except Exception:
                pass
    return recs


_STAGE_RE = re.compile(r"time per stage: (.*)$", re.M)


def parse_stage_times(text: str) -> dict[str, float]:
    m = _STAGE_RE.findall(text)
    if not m:
        return {}
    out = {}
    for part in m[-1].split(", "):
        mm = re.match(r"(.+?) ([0-9.]+) s\s*$", part.strip())
        if mm:
            out[mm.group(1)] = float(mm.group(2))
    return out


def run_mapper(name: str, db: Path, work: Path, gt, n_images: int, args, env) -> dict:
    from gpsfm_colmap.evaluation import compare_to_ground_truth
    from gpsfm_colmap.io.database import copy_database

    d = work / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    db_copy = copy_database(db, d / "database.db")
    images = d / "images"
    images.mkdir()
    out = d / "sparse"
    if name == "ours":
        cmd = [sys.executable, "-m", "gpsfm_colmap", "mapper", "--database_path", str(db_copy),
               "--image_path", str(images), "--output_path", str(out)]
        if args.threads and args._ours_threads_flag:
            cmd += ["--num_threads", str(args.threads)]
        cmd += list(args.ours_args)
    else:
        out.mkdir()
        cmd = pycolmap_mapper_command(name, db_copy, images, out, args.threads or 0)
    log = d / "log.txt"
    workers = None
    if name == "ours" and args.dask_workers:
        workers = DaskWorkers(d / "dask", args.dask_workers)
        cmd += ["--scheduler_address", workers.address]
    try:
        r = run_child(cmd, log, args.timeout, env)
    finally:
        if workers is not None:
            workers.close()
    text = log.read_text(errors="replace")
    if workers is not None:
        r["worker_maxrss_MB"] = workers.peak_MB
        r["workers_isolated"] = workers.isolated
        sent = re.search(r"([0-9.]+) MB of data sent to each", text)
        r["job_MB_per_worker"] = float(sent.group(1)) if sent else np.nan
    r["mapper"] = name
    m = re.search(r"MAPPER_SECONDS ([0-9.]+)", text)
    stages = parse_stage_times(text) if name == "ours" else {}
    r["stages"] = stages
    r["inner_seconds"] = float(m.group(1)) if m else stages.get("total", np.nan)
    recs = load_models(out) if out.exists() else []
    r["models"] = len(recs)
    best = max(recs, key=lambda rec: rec.num_reg_images()) if recs else None
    r["registered"] = best.num_reg_images() if best else 0
    for k in ("rot_median_deg", "rot_max_deg", "pos_median", "pos_max", "focal_median_rel"):
        r[k] = np.nan
    if best is not None:
        acc = compare_to_ground_truth(best, gt, num_images=n_images)
        for k in ("rot_median_deg", "rot_max_deg", "pos_median", "pos_max", "focal_median_rel",
                  "reproj_px"):
            r[k] = acc[k]
    if r["exit"] != 0:
        tail = [ln for ln in text.strip().splitlines() if ln.strip()][-1:] or [""]
        r["error"] = tail[0][-200:]
    if not args.keep:
        for p in (db_copy, d / "database.db-wal", d / "database.db-shm"):
            if p.exists():
                p.unlink()
    return r


def _fmt(v, nd=4) -> str:
    if v is None:
        return ""
    if isinstance(v, str):
        return v
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    if np.isnan(v):
        return "nan"
    return f"{v:.{nd}g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, nargs="+", default=[50], help="survey sizes N")
    ap.add_argument("--strip", action="store_true", help="one straight flight line (corridor)")
    ap.add_argument("--seed", type=int, nargs="+", default=[0],
                    help="survey seed(s); every N runs on a survey of each (with several, the "
                         "medians over the surveys of our ratios to the incremental mapper "
                         "are printed too: rounding alone moves one survey's medians 3-5 %%)")
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep databases, truth, models and logs under this folder")
    ap.add_argument("--mappers", nargs="+", default=list(MAPPERS), choices=MAPPERS)
    ap.add_argument("--threads", type=int, default=0,
                    help="threads for every mapper (0: each library's default); also sets "
                         "OMP/OPENBLAS/MKL_NUM_THREADS for the children")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per mapper run")
    ap.add_argument("--dask_workers", type=int, default=0,
                    help="run ours's clusters on a Dask scheduler and this many workers "
                         "started for it on 127.0.0.1")
    ap.add_argument("--tilt", dest="tilt_direction", default=None,
                    choices=["forward", "side", "mix", "nadir"],
                    help="tilt direction (default: forward on a grid, side on a strip)")
    ap.add_argument("--tilt_deg", type=float, default=None)
    ap.add_argument("--altitude", type=float, default=None)
    ap.add_argument("--points_per_image", type=int, default=None)
    ap.add_argument("--focal_prior", action="store_true",
                    help="database camera with an EXIF-like focal (1 %% off) and the prior flag")
    ap.add_argument("--priors", action="store_true",
                    help="--focal_prior, and the pairs verified as COLMAP's matchers verify "
                         "cameras with a prior (config CALIBRATED: E, F and the relative pose, "
                         "from pycolmap.estimate_calibrated_two_view_geometry), as GLOMAP needs "
                         "them; every mapper runs on them")
    ap.add_argument("--no_descriptors", action="store_true",
                    help="leave the descriptors table empty (a smaller database)")
    ap.add_argument("--no_planar_check", action="store_true",
                    help="every verified pair config 3 (no homography test for config 6)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="processes for the generator's per-pair RANSAC")
    ap.add_argument("--ours_args", nargs=argparse.REMAINDER, default=[],
                    help="extra flags for gpsfm-colmap mapper (must come last)")
    args = ap.parse_args(argv)
    if any(n < 3 for n in args.images):
        ap.error("--images: every N must be at least 3")

    import pycolmap

    if "global" in args.mappers and not hasattr(pycolmap, "global_mapping"):
        print("pycolmap has no global_mapping; skipping it", file=sys.stderr)
        args.mappers = [m for m in args.mappers if m != "global"]
    args._ours_threads_flag = "ours" in args.mappers and args.threads and \
        _has_cli_flag("--num_threads")
    env = dict(os.environ)
    if args.threads:
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[k] = str(args.threads)

    tmp = None
    if args.keep:
        root = args.keep
        root.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="survey_bench_")
        root = Path(tmp.name)
    rows, all_results = [], []
    try:
        for seed, n in ((s, n) for s in args.seed for n in args.images):
            tag = f"{'strip' if args.strip else 'grid'}_N{n}_s{seed}" + (
                "_priors" if args.priors else "")
            work = root / tag
            if work.exists():
                shutil.rmtree(work)
            work.mkdir(parents=True)
            cfg = SurveyConfig(n_images=n, strip=args.strip, seed=seed,
                               focal_prior=args.focal_prior or args.priors,
                               calibrated_pairs=args.priors,
                               descriptors=not args.no_descriptors,
                               planar_check=not args.no_planar_check)
            for k in ("tilt_direction", "tilt_deg", "altitude", "points_per_image"):
                if getattr(args, k) is not None:
                    setattr(cfg, k, getattr(args, k))
            db = work / "database.db"
            stats = make_survey(cfg, db, work / "gt",
                                log=lambda s: print(s, file=sys.stderr, flush=True),
                                jobs=args.jobs)
            gt = pycolmap.Reconstruction(str(work / "gt"))
            res = {}
            for name in args.mappers:
                print(f"[N={stats['images']}] running {name} ...", file=sys.stderr, flush=True)
                res[name] = run_mapper(name, db, work, gt, stats["images"], args, env)
                r = res[name]
                print(f"[N={stats['images']}] {name}: exit {r['exit']}, {r['seconds']:.1f} s, "
                      f"{r['registered']}/{stats['images']} registered, rot median "
                      f"{_fmt(r['rot_median_deg'])} max {_fmt(r['rot_max_deg'])} deg, pos "
                      f"median {_fmt(r['pos_median'])} max {_fmt(r['pos_max'])} m"
                      + (f"  [{r['error']}]" if r.get("error") else ""),
                      file=sys.stderr, flush=True)
                if "worker_maxrss_MB" in r:
                    print(f"[N={stats['images']}] {name}: driver peak {r['maxrss_MB']:.0f} MB, "
                          "workers' peaks " + ", ".join(f"{v:.0f}" for v in
                                                        r["worker_maxrss_MB"])
                          + f" MB, {_fmt(r['job_MB_per_worker'])} MB of data sent to each"
                          + ("" if r["workers_isolated"] else " (workers not isolated)"),
                          file=sys.stderr, flush=True)
            rows.append(_csv_row(cfg, stats, res))
            all_results.append({"stats": stats, "results": res, "seed": seed})
            if args.keep:
                (work / "results.json").write_text(json.dumps(
                    {"stats": stats, "results": res}, indent=1, default=float))
    finally:
        if tmp is not None:
            tmp.cleanup()
    _print_table(all_results, args.strip)
    if args.csv:
        cols = list(dict.fromkeys(k for r in rows for k in r))
        with open(args.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for r in rows:
                w.writerow([_fmt(r.get(c), 6) for c in cols])
        print(f"wrote {args.csv}", file=sys.stderr)
    return 0


def _csv_row(cfg: SurveyConfig, stats: dict, res: dict) -> dict:
    row = {"N": stats["images"], "layout": "strip" if cfg.strip else "grid",
           "lines": stats["lines"], "per_line": stats["per_line"], "seed": cfg.seed,
           "tilt": cfg.tilt_mode(), "pairs": stats["verified_pairs"],
           "matched_pairs": stats["matched_pairs"], "planar_pairs": stats["planar_pairs"],
           "observations": stats["observations"], "points3D": stats["points3D"],
           "keypoints": stats["keypoints"], "inliers": stats["inliers"],
           "inlier_precision": stats["inlier_precision"], "db_MB": stats["db_MB"],
           "gen_seconds": stats["gen_seconds"]}
    for name, r in res.items():
        row[f"{name}_s"] = r["seconds"]
    inc = res.get("incremental", {}).get("seconds")
    if "ours" in res:
        row["ours_over_incremental"] = res["ours"]["seconds"] / inc if inc else np.nan
    if "global" in res:
        row["global_over_incremental"] = res["global"]["seconds"] / inc if inc else np.nan
    if "ours" in res:
        row["ours_exit"] = res["ours"]["exit"]
        st = res["ours"]["stages"]
        row["ours_stages"] = "; ".join(f"{k}={v:.2f}" for k, v in st.items())
        for k, v in st.items():
            row["ours_t_" + re.sub(r"[^a-z0-9]+", "_", k.lower()).strip("_")] = v
    for name, r in res.items():
        row[f"{name}_registered"] = r["registered"]
        row[f"{name}_models"] = r["models"]
        row[f"{name}_rot_median_deg"] = r["rot_median_deg"]
        row[f"{name}_rot_max_deg"] = r["rot_max_deg"]
        row[f"{name}_pos_median_m"] = r["pos_median"]
        row[f"{name}_pos_max_m"] = r["pos_max"]
        row[f"{name}_focal_rel"] = r["focal_median_rel"]
        row[f"{name}_maxrss_MB"] = r["maxrss_MB"]
        if name != "ours":
            row[f"{name}_exit"] = r["exit"]
        elif "worker_maxrss_MB" in r:
            row["ours_worker_maxrss_MB"] = " ".join(f"{v:.0f}" for v in r["worker_maxrss_MB"])
            row["ours_job_MB_per_worker"] = r["job_MB_per_worker"]
    return row


def _print_table(all_results: list, strip: bool) -> None:
    hdr = ["N", "seed", "pairs", "obs", "mapper", "exit", "seconds", "ratio", "reg", "rot_med",
           "rot_max", "pos_med", "pos_max", "peak_MB"]
    lines = [hdr]
    for item in all_results:
        st, res = item["stats"], item["results"]
        inc = res.get("incremental", {}).get("seconds")
        for name, r in res.items():
            lines.append([str(st["images"]), str(item.get("seed", "")), str(st["verified_pairs"]),
                          str(st["observations"]),
                          name, str(r["exit"]), f"{r['seconds']:.1f}",
                          f"{r['seconds'] / inc:.2f}" if inc else "nan",
                          f"{r['registered']}/{st['images']}", _fmt(r["rot_median_deg"], 3),
                          _fmt(r["rot_max_deg"], 3), _fmt(r["pos_median"], 3),
                          _fmt(r["pos_max"], 3), f"{r['maxrss_MB']:.0f}"])
    widths = [max(len(r[i]) for r in lines) for i in range(len(hdr))]
    print(f"# synthetic {'strip' if strip else 'grid'} survey; rotation errors in degrees "
          "(relative, all pairs), positions in metres (after a similarity alignment); ratio = "
          "time / incremental's")
    for r in lines:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths)))
    for item in all_results:
        ours = item["results"].get("ours")
        if ours and ours["stages"]:
            print(f"# N={item['stats']['images']} seed {item.get('seed')} ours per stage: "
                  + ", ".join(f"{k} {v:.1f} s" for k, v in ours["stages"].items()))
    _print_over_surveys(all_results)


def _print_over_surveys(all_results: list) -> None:
    """Per N surveyed with several seeds: the median (min-max) over the surveys of our time,
    rotation and position medians over the incremental mapper's."""
    by_n: dict[int, list] = {}
    for item in all_results:
        res = item["results"]
        if "ours" in res and "incremental" in res:
            by_n.setdefault(item["stats"]["images"], []).append(res)
    for n, runs in by_n.items():
        if len(runs) < 2:
            continue
        parts = []
        for label, key in (("time", "seconds"), ("rotation", "rot_median_deg"),
                           ("position", "pos_median")):
            q = np.array([r["ours"][key] / r["incremental"][key] for r in runs], float)
            parts.append(f"{label} {np.nanmedian(q):.2f}x ({np.nanmin(q):.2f}-{np.nanmax(q):.2f})")
        print(f"# N={n} over {len(runs)} surveys, ours / incremental: " + ", ".join(parts))


if __name__ == "__main__":
    sys.exit(main())
