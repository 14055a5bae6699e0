#!/usr/bin/env python
"""Time and memory of the projective core's stages against the survey size (issue #14, item 5).

    python scripts/benchmarks/projective_scale.py --images 100 200 500 1000 \
        --csv projective_scale.csv
    python scripts/benchmarks/projective_scale.py --images 1000 --keep work/   # keep the databases

For each N a synthetic aerial survey of about N images is generated
(``gpsfm_colmap.evaluation.survey``, no descriptor blobs: they are never read), then ONE CHILD
PROCESS per N (``_common.run_child``, its output to ``projective_scale.log`` beside the survey's
database) runs what the mapper runs before the projective core — read, pair filter, EFNS,
conflict-aware tracks, the view graph, the core tracks (``core_tracks_per_image``) — and the
projective core: triplet cover, ADMM, cameras, triangulation, and the projective BA cut to
``--ba_iterations`` Levenberg–Marquardt iterations per stage (its time per iteration is what
grows; a full BA at 1000 images is a matter for the mapper's benchmark,
``survey_benchmark.py``).  The view-graph cleaning is off (``--clean`` turns it on and times it
too).  Per N: images, verified pairs, triplets (candidates / in the cover), ADMM iterations,
seconds of each stage, BA seconds per iteration, the child's peak resident memory (measured by
``/usr/bin/time``), and the growth exponent of each stage between successive N (log t / log N).
Our mapper's defaults otherwise (all cores unless ``--threads``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from _common import run_child

STAGES = ["read", "cleaning", "efns", "tracks", "cover", "admm", "cameras", "triangulation",
          "ba"]


def child(db: str, ba_iterations: int, clean: bool, threads: int,
          cg_tolerance: float | None = None) -> dict:
    """The stages up to and through the projective core, on ``db`` (run in its own process):
    the mapper's own front end (controllers.front_end) under its run plan, then the projective
    stage on the largest component."""
    import dataclasses

    import numpy as np

    from gpsfm_colmap.controllers.component import component_problem, projective_stage
    from gpsfm_colmap.controllers.finish import ComponentInputs
    from gpsfm_colmap.controllers.front_end import run_front_end
    from gpsfm_colmap.controllers.options import MapperOptions
    from gpsfm_colmap.controllers.plan import RunPlan, seed_pycolmap
    from gpsfm_colmap.log import StageTimer

    plan = RunPlan.resolve(MapperOptions(num_threads=threads, clean_view_graph=clean))
    options = plan.options
    seed_pycolmap(options.seed)
    timer = StageTimer()
    front = run_front_end(db, options, timer)
    names = {"read database": "read", "view-graph cleaning": "cleaning",
             "EFNS fundamental matrices": "efns", "tracks and view graph": "tracks"}
    t = {names[k]: v for k, v in timer.times.items()}
    data, pairs = front.data, front.pairs
    t0 = time.perf_counter()
    comp = max(front.graph.components(), key=lambda c: c.size)
    inputs = ComponentInputs(data, front.tracks, front.F, front.down_weighted, None)
    problem = component_problem(inputs, front.graph.subgraph(comp), options)
    t["tracks"] += time.perf_counter() - t0
    ba = options.projective.ba
    if ba_iterations > 0:
        ba = dataclasses.replace(ba, max_iterations=ba_iterations)
    if cg_tolerance is not None:
        ba = dataclasses.replace(ba, cg_tolerance=cg_tolerance)
    proj = projective_stage(problem, dataclasses.replace(options.projective, ba=ba))
    for k in ("cover", "admm", "cameras", "triangulation", "ba"):
        t[k] = float(proj.times.get(k, 0.0))
    ba_its = sum(int(s.get("iterations", 0)) for s in (proj.ba_stages or []))
    return dict(images=len(data.images), component=int(comp.size), pairs=len(pairs),
                observations=int(problem.core_obs.size if hasattr(problem.core_obs, "size")
                                 else len(problem.core_obs)),
                triplets=int(len(proj.triplets)), admm_iterations=int(proj.admm_iterations),
                ba_iterations=ba_its, ba_s_per_iteration=t["ba"] / max(ba_its, 1),
                registered=int(np.sum(proj.registered)), seconds=t,
                ba_final_cost=float(proj.ba_final_cost),
                median_error_px=float(np.nanmedian(proj.obs_residual_px)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, nargs="+", default=[100, 200, 500, 1000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ba_iterations", type=int, default=3,
                    help="Levenberg-Marquardt iterations per projective BA stage (0: the "
                         "mapper's own limit, a full BA)")
    ap.add_argument("--cg_tolerance", type=float, default=None,
                    help="relative residual of the conjugate gradients (default: the mapper's)")
    ap.add_argument("--clean", action="store_true", help="run and time the view-graph cleaning")
    ap.add_argument("--threads", type=int, default=-1)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="processes that verify the survey's pairs")
    ap.add_argument("--keep", type=Path, default=None)
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--child", nargs=5, metavar=("DB", "BA_ITS", "CLEAN", "THREADS", "CG_TOL"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        db, its, clean, threads, cg = args.child
        import pycolmap

        pycolmap.logging.minloglevel = 2
        print("RESULT " + json.dumps(child(db, int(its), clean == "1", int(threads),
                                           None if cg == "-" else float(cg))))
        return 0

    from gpsfm_colmap.evaluation.survey import SurveyConfig, make_survey

    root = args.keep or Path(tempfile.mkdtemp(prefix="projective_scale_"))
    rows = []
    for n in args.images:
        work = root / f"grid_N{n}_s{args.seed}"
        db = work / "database.db"
        if not db.exists():
            work.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            make_survey(SurveyConfig(n_images=n, seed=args.seed, descriptors=False), db,
                        work / "gt", log=lambda s: print(s, file=sys.stderr, flush=True),
                        jobs=args.jobs)
            print(f"[N={n}] survey made in {time.perf_counter() - t0:.1f} s", file=sys.stderr,
                  flush=True)
        cmd = [sys.executable, __file__, "--child", str(db), str(args.ba_iterations),
               "1" if args.clean else "0", str(args.threads),
               "-" if args.cg_tolerance is None else str(args.cg_tolerance)]
        log = work / "projective_scale.log"
        run = run_child(cmd, log)
        text = log.read_text(errors="replace")
        line = next((x for x in text.splitlines() if x.startswith("RESULT ")), None)
        if run["exit"] != 0 or line is None:
            print(f"[N={n}] child failed (exit {run['exit']}):\n{text[-3000:]}",
                  file=sys.stderr)
            continue
        r = json.loads(line[7:])
        r["wall"] = run["seconds"]
        r["peak_mb"] = run["maxrss_MB"]
        rows.append(r)
        print(f"[N={r['images']}] " + ", ".join(f"{k} {v:.2f} s" for k, v in
                                                r["seconds"].items())
              + f"; {r['triplets']} triplets, {r['admm_iterations']} ADMM iterations, BA "
              f"{r['ba_iterations']} iterations, {r['ba_s_per_iteration']:.2f} s/iteration, "
              f"final cost {r['ba_final_cost']:.6g}, median error {r['median_error_px']:.3f} "
              f"px, peak {r['peak_mb']:.0f} MB",
              file=sys.stderr, flush=True)
    cols = [s for s in STAGES if any(s in r["seconds"] for r in rows)]
    print("| N | pairs | core obs | triplets | ADMM its | " + " | ".join(cols)
          + " | BA s/it | peak MB |")
    print("|" + "---|" * (7 + len(cols)))
    for r in rows:
        print(f"| {r['images']} | {r['pairs']} | {r['observations']} | {r['triplets']} | "
              f"{r['admm_iterations']} | " + " | ".join(f"{r['seconds'].get(c, 0):.2f}"
                                                       for c in cols)
              + f" | {r['ba_s_per_iteration']:.3f} | {r['peak_mb']:.0f} |")
    for a, b in zip(rows, rows[1:]):
        ln = math.log(b["images"] / a["images"])
        parts = []
        for c in cols + ["ba_s_per_iteration"]:
            ta = a["seconds"].get(c) if c in a["seconds"] else a.get(c)
            tb = b["seconds"].get(c) if c in b["seconds"] else b.get(c)
            if ta and tb and ta > 0.01 and tb > 0.01:
                parts.append(f"{c} {math.log(tb / ta) / ln:.2f}")
        print(f"growth exponent {a['images']} -> {b['images']}: " + ", ".join(parts))
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["images", "pairs", "core_observations", "triplets", "admm_iterations"]
                       + [f"{c}_s" for c in cols] + ["ba_s_per_iteration", "peak_mb"])
            for r in rows:
                w.writerow([r["images"], r["pairs"], r["observations"], r["triplets"],
                            r["admm_iterations"]]
                           + [f"{r['seconds'].get(c, 0):.3f}" for c in cols]
                           + [f"{r['ba_s_per_iteration']:.4f}", f"{r['peak_mb']:.0f}"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
