"""Mistakes a user can make stop the command before it runs: a missing, damaged or foreign
database, an unusable output folder, a bad option value, a missing optional package.

Every case exits 2 with one line naming the problem (and what to do), leaves the input's sha256
as it was and leaves no output folder behind (or the user's own, untouched).  The CLI runs in a
subprocess (``python -m gpsfm_colmap``), as a user runs it, except where a module is hidden.
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gpsfm_colmap.cli import main
from cli_outcomes import assert_outcome, exit_code, mapper_args, run_cli
from conftest import make_synthetic_database, pid_of, sha256, variant

IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


# -- the database: missing, not a file, not SQLite, not COLMAP's, nothing to map ------------------
def _bad_inputs(tmp_path):
    (tmp_path / "empty.db").write_bytes(b"")
    (tmp_path / "text.db").write_text("not a database at all, just some text")
    con = sqlite3.connect(tmp_path / "other.db")
    con.execute("CREATE TABLE foo (x)")
    con.commit()
    con.close()
    src = tmp_path / "good.db"
    make_synthetic_database(src, num_images=5, num_points=40)
    blob = src.read_bytes()
    (tmp_path / "truncated.db").write_bytes(blob[: len(blob) // 3])
    (tmp_path / "head.db").write_bytes(blob[:50])
    return {
        "missing": (tmp_path / "missing.db", "does not exist"),
        "directory": (tmp_path, "directory"),
        "empty": (tmp_path / "empty.db", "empty"),
        "not sqlite": (tmp_path / "text.db", "not an SQLite file"),
        "not colmap": (tmp_path / "other.db", "not a COLMAP database"),
        "truncated": (tmp_path / "truncated.db", ""),
        "truncated header": (tmp_path / "head.db", "truncated"),
    }


def test_bad_inputs_exit_2_with_one_line(tmp_path):
    for case, (path, message) in _bad_inputs(tmp_path).items():
        r = run_cli("inspect", "--database_path", path)
        assert r.returncode == 2, (case, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1, (case, r.stderr)
        assert "Traceback" not in r.stderr
        assert message in lines[0], (case, lines[0])


def _user_error_cases(base: Path, d: Path) -> dict[str, tuple[list, str, Path | None]]:
    (d / "empty.db").write_bytes(b"")
    (d / "text.db").write_text("not a database at all, just some text\n")
    con = sqlite3.connect(d / "other.db")
    con.execute("CREATE TABLE foo (x)")
    con.commit()
    con.close()
    blob = base.read_bytes()
    (d / "half.db").write_bytes(blob[: len(blob) // 2])
    (d / "head.db").write_bytes(blob[:60])
    (d / "a_file").write_text("x")
    (d / "models").mkdir()
    (d / "models" / "0").mkdir()
    (d / "models" / "0" / "keep.txt").write_text("mine")
    two = variant(base, d / "two.db", "DELETE FROM images WHERE image_id > 2")
    keep = ",".join(str(pid_of(i, i + 1)) for i in (1, 3, 5, 7))
    pairs_of_two = variant(base, d / "pairs2.db",
                           f"DELETE FROM two_view_geometries WHERE pair_id NOT IN ({keep})")
    nan_F = np.full(9, np.nan).tobytes()
    all_bad = variant(base, d / "allbad.db", ("UPDATE two_view_geometries SET F=?", (nan_F,)))
    no_column = variant(base, d / "nocolumn.db",
                        "ALTER TABLE cameras DROP COLUMN prior_focal_length")
    os.mkfifo(d / "fifo")
    cases = {
        "missing": ([d / "missing.db"], r"does not exist", None),
        "name too long": ([d / ("y" * 300)], r"Cannot use the database path .*too long", None),
        "directory": ([d], r"is a directory", None),
        "fifo": ([d / "fifo"], r"is not a regular file", None),
        "device": ([Path(os.devnull)], r"is not a regular file", None),
        "missing column": ([no_column], r"cannot be read: no such column: prior_focal_length",
                           no_column),
        "not sqlite": ([d / "text.db"], r"not an SQLite file", d / "text.db"),
        "empty": ([d / "empty.db"], r"empty \(0 bytes\)", d / "empty.db"),
        "truncated": ([d / "half.db"], r"damaged|truncated|cannot be read", d / "half.db"),
        "truncated header": ([d / "head.db"], r"truncated", d / "head.db"),
        "sqlite, not colmap": ([d / "other.db"], r"not a COLMAP database", d / "other.db"),
        "no images": ([variant(base, d / "noimg.db", "DELETE FROM images")],
                      r"has no images; run colmap feature_extractor", None),
        "no keypoints": ([variant(base, d / "nokp.db", "DELETE FROM keypoints")],
                         r"no keypoints", None),
        "no verified pairs": ([variant(base, d / "nopairs.db", "DELETE FROM two_view_geometries")],
                              r"no verified image pairs; run a colmap matcher", None),
        "two images": ([two], r"No view-graph component has 3 or more images", two),
        "components of 2": ([pairs_of_two], r"No view-graph component has 3 or more images",
                            pairs_of_two),
        "no usable pair": ([all_bad], r"None of the 28 verified pairs can be used.*non-finite F",
                           all_bad),
    }
    return {k: (v[0], v[1], v[2] or base) for k, v in cases.items()}


def test_user_errors_exit_2_with_one_line(base, tmp_path):
    cases = _user_error_cases(base, tmp_path)
    out = tmp_path / "out"
    # all cases at once (each is a fresh interpreter; two at a time on two cores)
    procs = {}
    shas = {}
    for name, (_, _, db) in cases.items():
        shas[name] = sha256(db) if db.is_file() else None
    names = list(cases)
    results = {}
    for k in range(0, len(names), 2):
        for name in names[k:k + 2]:
            procs[name] = subprocess.Popen(
                [sys.executable, "-m", "gpsfm_colmap", "mapper", "--database_path",
                 str(cases[name][0][0]), "--output_path", str(out / name.replace(" ", "_")),
                 "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for name in names[k:k + 2]:
            o, e = procs[name].communicate(timeout=120)
            results[name] = (procs[name].returncode, e)
    for name, (code, err) in results.items():
        _, message, db = cases[name]
        assert_outcome(code, err, 2, message, db, shas[name], out / name.replace(" ", "_"))
        assert len(err.strip().splitlines()) == 1, (name, err)  # --quiet: nothing else


# -- the output folder and the options ------------------------------------------------------------
@pytest.mark.parametrize("case, extra, message", [
    ("output is a file", [], r"is a file; give a folder"),
    ("output under a file", [], r"Cannot create the output folder .*Not a directory"),
    ("output name too long", [], r"Cannot use the output path .*too long"),
    ("existing model", [], r"already holds models \(0\); choose another --output_path or pass"),
    ("min_num_inliers 3", ["--min_num_inliers", "3"], r"min_num_inliers must be at least 7"),
    ("min_model_size 2", ["--min_model_size", "2"], r"min_model_size must be at least 3"),
    ("seed -1", ["--seed", "-1"], r"seed must be between"),
    ("lock timeout -1", ["--database_lock_timeout", "-1"], r"database_lock_timeout"),
    ("not an int", ["--min_num_inliers", "many"], r"invalid int value: 'many'"),
])
def test_output_and_option_errors(base, tmp_path, case, extra, message):
    out = {
        "output is a file": tmp_path / "a_file",
        "output under a file": tmp_path / "a_file" / "sub",
        "output name too long": tmp_path / ("x" * 300),
        "existing model": tmp_path / "models",
    }.get(case, tmp_path / "out")
    (tmp_path / "a_file").write_text("x")
    if case == "existing model":
        (out / "0").mkdir(parents=True)
        (out / "0" / "keep.txt").write_text("mine")
    existed = case in ("output is a file", "existing model")
    sha = sha256(base)
    r = run_cli("mapper", "--database_path", base, "--output_path", out, "--quiet", *extra)
    assert_outcome(r.returncode, r.stderr, 2, message, base, sha,
                   None if case in ("output is a file", "output name too long", "existing model")
                   else out,
                   out_existed=existed)
    if case == "existing model":
        assert (out / "0" / "keep.txt").read_text() == "mine"
    assert (tmp_path / "a_file").read_text() == "x"


@pytest.mark.skipif(IS_ROOT, reason="running as root: permission bits do not stop root, so a "
                                    "read-only folder cannot be made here (the writer probes with "
                                    "a real mkdir, which catches read-only mounts as root too)")
def test_read_only_output_folder(base, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        r = run_cli("mapper", "--database_path", base, "--output_path", ro / "out", "--quiet")
        assert_outcome(r.returncode, r.stderr, 2, r"Cannot create the output folder", base,
                       sha256(base), None)
        r = run_cli("mapper", "--database_path", base, "--output_path", ro, "--quiet")
        assert_outcome(r.returncode, r.stderr, 2, r"not writable", base, sha256(base), None)
    finally:
        ro.chmod(0o755)


def test_unwritable_output_under_proc(base, tmp_path):
    """A folder that cannot be created even by root (procfs refuses new entries)."""
    if not Path("/proc/self").is_dir():
        pytest.skip("no /proc on this system")
    r = run_cli("mapper", "--database_path", base, "--output_path", "/proc/gpsfm-colmap-test/out",
                "--quiet")
    assert_outcome(r.returncode, r.stderr, 2, r"Cannot create the output folder", base,
                   sha256(base), None)


# -- a missing matplotlib is found before anything runs -------------------------------------------
def test_missing_matplotlib_fails_before_the_run(synthetic_db, tmp_path, monkeypatch, capsys):
    from gpsfm_colmap.controllers import mapper

    db, _ = synthetic_db
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)  # any import of it raises ImportError

    def no_run(*args, **kwargs):
        raise AssertionError("the mapper ran although the report cannot be written")

    monkeypatch.setattr(mapper, "run_mapper", no_run)
    out, report = tmp_path / "sparse", tmp_path / "report"
    rc = main(mapper_args(db, out, "--report_path", str(report)))
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "matplotlib" in lines[0] and "pip install" in lines[0], err
    assert not out.exists() and not report.exists()


# -- what a COLMAP user expects of the command line -----------------------------------------------
def test_a_missing_image_folder_is_refused(base, tmp_path):
    """``colmap mapper`` refuses an --image_path that does not exist; so does ours, before it
    runs (not a model with every point black)."""
    out, sha = tmp_path / "out", sha256(base)
    r = run_cli(*mapper_args(base, out, "--image_path", tmp_path / "no_such_folder"))
    assert_outcome(r.returncode, r.stderr, 2, r"Image path .*no_such_folder is not a folder",
                   base, sha, out)


def test_a_refused_run_leaves_the_output_folder_as_it_was(base, tmp_path):
    """A folder that already holds a model: refused, and its entries and modification time
    are as they were (no probe written into it first)."""
    out = tmp_path / "models"
    (out / "0").mkdir(parents=True)
    (out / "0" / "keep.txt").write_text("mine")
    os.utime(out, ns=(1_000_000_000, 1_000_000_000))
    before = (sorted(p.name for p in out.iterdir()), out.stat().st_mtime_ns)
    r = run_cli(*mapper_args(base, out))
    assert r.returncode == 2 and "already holds models" in r.stderr
    assert (sorted(p.name for p in out.iterdir()), out.stat().st_mtime_ns) == before


def test_a_mistyped_command_is_named(capsys):
    code = exit_code(["maper", "--database_path", "x.db", "--output_path", "out"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.strip() == ("gpsfm-colmap: error: unknown command 'maper' (did you mean mapper?); "
                           "the commands: inspect, view_graph_check, mapper, demo")


def test_inspect_says_what_to_run_first(base, tmp_path):
    """``inspect`` shows a database that no matcher has run on, and gives the mapper's hint."""
    db = variant(base, tmp_path / "nopairs.db", "DELETE FROM two_view_geometries")
    r = run_cli("inspect", "--database_path", db)
    assert r.returncode == 0, r.stderr
    assert "Verified pairs: 0" in r.stdout
    assert ("Nothing to map: Database " in r.stdout
            and "has no verified image pairs; run a colmap matcher" in r.stdout)
