#!/usr/bin/env python
"""A Python user's script (``import pycolmap`` first) against the command line, on one database.

    python scripts/benchmarks/import_order.py                       # ../shared's fountain-P11
    python scripts/benchmarks/import_order.py DB --repeats 3

pycolmap's wheels break a ``zlib`` module imported after them (docs/limits.md), which numba
uses when it compiles.  This runs, each in a child process of its own, one after the other
and ``--repeats`` times: ``gpsfm-colmap mapper`` (``python -m gpsfm_colmap``), and the script
``import pycolmap; import gpsfm_colmap; gpsfm_colmap.reconstruct(DB, output_path=...)``, which
also prints whether the compiled kernels were used.  Each on its own copy of the database,
with the mapper's defaults (all cores); the kernels are compiled (or cached) by a warm-up run
first.  Printed: the wall time of every run, the medians and their ratio.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

from _common import SHARED_DATA, run_child

SCRIPT = r"""
import sys
import pycolmap
import gpsfm_colmap
from gpsfm_colmap.estimators import kernels
gpsfm_colmap.reconstruct(sys.argv[1], output_path=sys.argv[2])
print("COMPILED", kernels.zlib_after_pycolmap(), kernels.available())
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("database", nargs="?", type=Path,
                    default=SHARED_DATA / "strecha" / "fountain-P11" / "database.db")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if not args.database.is_file():
        print(f"error: {args.database} is absent", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="import_order_") as tmp:
        tmp = Path(tmp)
        runs = {"cli": [], "script": []}
        compiled = []
        for k in range(args.repeats + 1):  # (the first: a warm-up, not counted)
            for name in runs:
                work = tmp / f"{name}{k}"
                work.mkdir()
                db = work / "database.db"
                shutil.copyfile(args.database, db)
                cmd = ([sys.executable, "-m", "gpsfm_colmap", "mapper", "--database_path",
                        str(db), "--output_path", str(work / "sparse"), "--log_level",
                        "warning"] if name == "cli" else
                       [sys.executable, "-c", SCRIPT, str(db), str(work / "sparse")])
                r = run_child(cmd, work / "log.txt", timeout_s=1800)
                text = (work / "log.txt").read_text(errors="replace")
                if r["exit"] != 0:
                    print(f"{name} run {k} failed (exit {r['exit']}):\n{text[-2000:]}",
                          file=sys.stderr)
                    return 1
                if name == "script":
                    compiled.append(next(ln for ln in text.splitlines()
                                         if ln.startswith("COMPILED")))
                if k > 0:
                    runs[name].append(r["seconds"])
                print(f"{name} run {k}{' (warm-up)' if k == 0 else ''}: {r['seconds']:.2f} s",
                      file=sys.stderr, flush=True)
    med = {name: statistics.median(t) for name, t in runs.items()}
    print(f"database: {args.database}")
    for name, t in runs.items():
        print(f"{name}: median {med[name]:.2f} s of {', '.join(f'{x:.2f}' for x in t)}")
    print(f"script / cli: {med['script'] / med['cli']:.2f}")
    print("the script's kernels (pycolmap imported first, compiled kernels used): "
          + "; ".join(c.split(maxsplit=1)[1] for c in compiled))
    return 0


if __name__ == "__main__":
    sys.exit(main())
