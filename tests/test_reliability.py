"""Reliability (issue 6): bad input, damaged content, several scenes, signals, locks, degenerate
geometry.

Every case asserts the exit code, the one-line message, the input's sha256 and the output
folder's state: complete models ``OUT/<k>`` (pycolmap reads them) or none, and never a
``.tmp-*`` / ``.old-*`` folder or a traceback.  User errors run the CLI in a subprocess; damaged
content runs ``gpsfm_colmap.cli.main`` in-process (the same code path, without the ~1 s start).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap import cli
from gpsfm_colmap.controllers.demo import make_demo_database
from gpsfm_colmap.io.database import read_database
from conftest import sha256, shared_path
from synthetic import look_at

MAXID = 2147483647
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


# -- helpers ----------------------------------------------------------------------------------
def pid_of(i: int, j: int) -> int:
    return i * MAXID + j


def single_file(path: Path) -> Path:
    """Fold a WAL database into one rollback-journal file (so copies and hashes are whole)."""
    con = sqlite3.connect(path)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.execute("PRAGMA journal_mode=DELETE")
    con.close()
    return path


def variant(base: Path, dst: Path, *sql: tuple) -> Path:
    """A copy of ``base`` with SQL statements ``(sql, params)`` or callables ``f(con)`` applied."""
    shutil.copyfile(base, dst)
    con = sqlite3.connect(dst)
    for s in sql:
        if callable(s):
            s(con)
        else:
            con.execute(*s) if isinstance(s, tuple) else con.execute(s)
    con.commit()
    con.close()
    return single_file(dst)


def run_cli(*args, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gpsfm_colmap", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def run_main(capsys, *args) -> tuple[int, str]:
    """``cli.main`` in-process; returns (exit code, stderr)."""
    capsys.readouterr()
    try:
        code = cli.main([str(a) for a in args])
    except SystemExit as e:  # argparse
        code = int(e.code or 0)
    return code, capsys.readouterr().err


def message_lines(stderr: str) -> list[str]:
    """The CLI's own lines (our log lines start with '[HH:MM:SS', glog's with 'W20261212 ')."""
    return [ln for ln in stderr.strip().splitlines()
            if ln and not ln.startswith("[") and not re.match(r"[IWEF]\d{8} ", ln)]


def check_output_folder(out: Path, existed_before: bool = False) -> list[pycolmap.Reconstruction]:
    """No temporary folder; every OUT/<k> complete; returns the models (largest first)."""
    if not out.exists():
        return []
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if n.startswith((".tmp-", ".old-"))], names
    models = []
    for k in range(len([n for n in names if n.isdigit()])):
        d = out / str(k)
        assert d.is_dir(), (names, k)  # models are numbered 0..K-1 without a gap
        assert all((d / f).exists() for f in ("cameras.bin", "images.bin", "points3D.bin")), d
        rec = pycolmap.Reconstruction(str(d))
        assert rec.num_reg_images() >= 3
        models.append(rec)
    sizes = [m.num_reg_images() for m in models]
    assert sizes == sorted(sizes, reverse=True), sizes
    return models


def assert_outcome(code: int, stderr: str, expect_code: int, message: str | None,
                   db: Path | None, sha: str | None, out: Path | None,
                   out_existed: bool = False) -> list[pycolmap.Reconstruction]:
    assert code == expect_code, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = message_lines(stderr)
    if expect_code != 0:
        assert len(lines) == 1, stderr[-3000:]
        assert lines[0].startswith("gpsfm-colmap "), lines
    if message is not None:
        text = lines[0] if expect_code != 0 else stderr
        assert re.search(message, text, re.IGNORECASE | re.DOTALL), (message, stderr[-3000:])
    if db is not None and sha is not None:
        assert sha256(db) == sha
    models: list = []
    if out is not None:
        models = check_output_folder(out)
        if expect_code != 0 and not out_existed:
            assert not out.exists(), sorted(out.iterdir())
    return models


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """8 images, 300 points, 1 px noise, 10 % wrong matches: the database the cases edit."""
    d = tmp_path_factory.mktemp("base")
    make_demo_database(d / "base.db", num_images=8, num_points=300, seed=1)
    return single_file(d / "base.db")


# -- 1. user errors (CLI in a subprocess) ---------------------------------------------------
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


# -- 2. damaged or odd content: reconstruct what can be, say what was left out ----------------
def _F_of(con, pid):
    return np.frombuffer(con.execute("SELECT F FROM two_view_geometries WHERE pair_id=?",
                                     (pid,)).fetchone()[0], np.float64).reshape(3, 3)


def _copy_pair(con, src_pid, dst_pid, reverse=False):
    rows, cols, data, config, F = con.execute(
        "SELECT rows, cols, data, config, F FROM two_view_geometries WHERE pair_id=?",
        (src_pid,)).fetchone()
    if reverse:
        data = np.frombuffer(data, np.uint32).reshape(-1, 2)[:, ::-1].copy().tobytes()
        F = np.frombuffer(F, np.float64).reshape(3, 3).T.copy().tobytes()
    con.execute("INSERT INTO two_view_geometries (pair_id, rows, cols, data, config, F) "
                "VALUES (?, ?, ?, ?, ?, ?)", (dst_pid, rows, cols, data, config, F))


def _bad_matches(con):
    pid = pid_of(1, 2)
    m = np.frombuffer(con.execute("SELECT data FROM two_view_geometries WHERE pair_id=?",
                                  (pid,)).fetchone()[0], np.uint32).reshape(-1, 2).copy()
    m[:5, 1] = 10**6
    con.execute("UPDATE two_view_geometries SET data=? WHERE pair_id=?", (m.tobytes(), pid))


def _nan_keypoints(con):
    rows, cols, data = con.execute("SELECT rows, cols, data FROM keypoints WHERE image_id=5"
                                   ).fetchone()
    kp = np.frombuffer(data, np.float32).reshape(rows, cols).copy()
    kp[:10, 0] = np.nan
    kp[10:20, 1] = 1e30
    con.execute("UPDATE keypoints SET data=? WHERE image_id=5", (kp.tobytes(),))


DAMAGED = {
    # case: (edits, expected log text, registered images)
    "non-finite F": ([("UPDATE two_view_geometries SET F=? WHERE pair_id=?",
                       (np.full(9, np.inf).tobytes(), pid_of(1, 2)))], r"non-finite F: 1", 8),
    "rank-1 F": ([("UPDATE two_view_geometries SET F=? WHERE pair_id=?",
                   (np.outer([1.0, 2, 3], [3.0, 1, 2]).tobytes(), pid_of(1, 2)))],
                 r"rank-deficient F: 1", 8),
    "F blob of 5 bytes": ([("UPDATE two_view_geometries SET F=? WHERE pair_id=?",
                            (b"12345", pid_of(2, 3)))], r"damaged F: 1", 8),
    "keypoint blob wrong size": ([("UPDATE keypoints SET data=? WHERE image_id=3",
                                   (b"\0" * 13,))],
                                 r"keypoint blob of the wrong size: 1.*frame000002.png: it has "
                                 r"no usable keypoints", 7),
    "image without keypoints": (["DELETE FROM keypoints WHERE image_id=4"],
                                r"without usable keypoints are left out: "
                                r"camera000001_frame000003.png", 7),
    "match index out of range": ([_bad_matches], r"match index out of range: 5", 8),
    "match blob wrong size": ([("UPDATE two_view_geometries SET data=? WHERE pair_id=?",
                                (b"\1" * 10, pid_of(1, 3)))], r"match blob of the wrong size: 1",
                              8),
    "match blob NULL": ([("UPDATE two_view_geometries SET data=NULL WHERE pair_id=?",
                          (pid_of(1, 4),))], r"match blob of the wrong size: 1", 8),
    "damaged keypoints": ([_nan_keypoints], r"damaged keypoints \(not finite or far outside "
                                            r"the image\): 20", 8),
    "unknown camera model": (["UPDATE cameras SET model=99"],
                             r"unknown camera model id 99; using SIMPLE_RADIAL", 8),
    "camera principal point outside": ([("UPDATE cameras SET params=?",
                                         (np.array([1228.8, 5120.0, 384, 0]).tobytes(),))],
                                       r"SIMPLE_RADIAL parameters are implausible", 8),
    "camera params damaged": ([("UPDATE cameras SET params=?", (b"\0" * 12,))],
                              r"SIMPLE_RADIAL parameters are damaged", 8),
    "image with a missing camera": ([("INSERT INTO images (image_id, name, camera_id) "
                                      "VALUES (40, 'ghost.png', 42)")],
                                    r"image whose camera is missing: 1", 8),
    "pair of an image with itself": ([lambda c: _copy_pair(c, pid_of(2, 3), pid_of(2, 2))],
                                     r"pair of an image with itself: 1", 8),
    "pair with a missing image": ([lambda c: _copy_pair(c, pid_of(2, 3), pid_of(2, 99))],
                                  r"image not in the database: 1", 8),
    "duplicate pair, reverse pair_id": ([lambda c: _copy_pair(c, pid_of(2, 3), pid_of(3, 2),
                                                              reverse=True)],
                                        r"duplicate pair: 1", 8),
}


@pytest.mark.parametrize("case", list(DAMAGED))
def test_damaged_content(base, tmp_path, capsys, case):
    edits, message, n_reg = DAMAGED[case]
    db = variant(base, tmp_path / "db.db", *edits)
    sha = sha256(db)
    out = tmp_path / "out"
    code, err = run_main(capsys, "mapper", "--database_path", db, "--output_path", out)
    models = assert_outcome(code, err, 0, message, db, sha, out)
    assert len(models) == 1 and models[0].num_reg_images() == n_reg, err[-2000:]
    if case == "unknown camera model":
        assert {c.model.name for c in models[0].cameras.values()} == {"SIMPLE_RADIAL"}


def test_reverse_order_pair_is_put_right(base, tmp_path, capsys):
    """A pair stored under id2 * M + id1 (matches and F of the other order) reads as (id1, id2)."""
    def move(con):
        _copy_pair(con, pid_of(2, 3), pid_of(3, 2), reverse=True)
        con.execute("DELETE FROM two_view_geometries WHERE pair_id=?", (pid_of(2, 3),))

    db = variant(base, tmp_path / "db.db", move)
    ref = {p.pair_id: p for p in read_database(base).pairs}
    data = read_database(db)
    assert data.problems["pair stored in reverse order (image_id1 > image_id2)"] == 1
    p = next(p for p in data.pairs if p.pair_id == pid_of(2, 3))
    np.testing.assert_array_equal(p.F, ref[pid_of(2, 3)].F)
    np.testing.assert_array_equal(p.matches, ref[pid_of(2, 3)].matches)
    sha = sha256(db)
    code, err = run_main(capsys, "mapper", "--database_path", db, "--output_path",
                         tmp_path / "out")
    models = assert_outcome(code, err, 0, r"pair stored in reverse order", db, sha,
                            tmp_path / "out")
    assert models[0].num_reg_images() == 8


def _sanitized(db: Path, dst: Path):
    """(the reader's data, the private copy written from it); the user's file unchanged."""
    from gpsfm_colmap.io.database import write_sanitized_copy

    sha = sha256(db)
    data = read_database(db)
    copy = write_sanitized_copy(data, dst)
    assert sha256(db) == sha
    return data, copy


def test_sanitized_copy_is_readable_by_colmap(base, tmp_path):
    """COLMAP's C++ reader (CHECK failures on bad blob sizes) gets only what our reader kept."""
    db = variant(base, tmp_path / "db.db",
                 ("UPDATE two_view_geometries SET F=? WHERE pair_id=?", (b"12345", pid_of(2, 3))),
                 ("UPDATE two_view_geometries SET data=? WHERE pair_id=?",
                  (b"\1" * 10, pid_of(1, 3))),
                 ("UPDATE keypoints SET data=? WHERE image_id=3", (b"\0" * 13,)),
                 "UPDATE cameras SET model=99",
                 ("INSERT INTO images (image_id, name, camera_id) VALUES (40, 'ghost.png', 42)"),
                 lambda c: _copy_pair(c, pid_of(4, 5), pid_of(5, 4), reverse=True))
    data, copy = _sanitized(db, tmp_path / "copy.db")
    cdb = pycolmap.Database.open(str(copy))
    try:
        assert {c.model.name for c in cdb.read_all_cameras()} == {"SIMPLE_RADIAL"}
        assert sorted(im.image_id for im in cdb.read_all_images()) == list(range(1, 9))
        pair_ids, geoms = cdb.read_two_view_geometries()
        assert sorted(int(p) for p in pair_ids) == sorted(p.pair_id for p in data.pairs)
        for image_id, xy in data.keypoints.items():
            assert cdb.num_keypoints_for_image(image_id) == len(xy)
        opts = pycolmap.DatabaseCacheOptions()
        cache = pycolmap.DatabaseCache.create(cdb, opts)
        assert cache.correspondence_graph.num_image_pairs() == len(data.pairs)
    finally:
        cdb.close()


def test_sanitized_copy_leaves_descriptors_and_raw_matches_behind(base, tmp_path):
    """The private copy is built from what the reader holds: a database with 128-byte
    descriptors for every keypoint and raw matches for every pair gives a copy without either
    (neither is read), with the user's rigs and frames, and far smaller than the user's file."""
    db = tmp_path / "db.db"
    shutil.copyfile(base, db)
    con = sqlite3.connect(db)
    assert con.execute("SELECT COUNT(*) FROM descriptors").fetchone()[0] == 8
    con.execute("UPDATE descriptors SET cols=128, data=zeroblob(20 * 128 * rows)")  # 20× SIFT
    con.execute("DELETE FROM matches")
    con.execute("INSERT INTO matches (pair_id, rows, cols, data) SELECT pair_id, rows, 2, "
                "zeroblob(200 * length(data)) FROM two_view_geometries")
    con.commit()
    con.close()
    data, copy = _sanitized(db, tmp_path / "copy.db")
    assert copy.stat().st_size < 0.1 * db.stat().st_size
    con = sqlite3.connect(copy)
    try:
        assert con.execute("SELECT COUNT(*) FROM descriptors").fetchone() == (0,)
        assert con.execute("SELECT COUNT(*) FROM matches").fetchone() == (0,)
        src = sqlite3.connect(db)
        for table in ("rigs", "frames", "frame_data", "cameras", "images"):
            q = f"SELECT COUNT(*) FROM {table}"
            assert con.execute(q).fetchone() == src.execute(q).fetchone(), table
        src.close()
    finally:
        con.close()
    cdb = pycolmap.Database.open(str(copy))
    try:
        cache = pycolmap.DatabaseCache.create(cdb, pycolmap.DatabaseCacheOptions())
        assert cache.correspondence_graph.num_image_pairs() == len(data.pairs)
        assert cdb.num_keypoints() == sum(len(x) for x in data.keypoints.values())
    finally:
        cdb.close()


@pytest.mark.parametrize("extra", [
    ["CREATE TABLE log (v UNIQUE)", "INSERT INTO log VALUES (1)",
     "CREATE TRIGGER t AFTER INSERT ON cameras BEGIN INSERT INTO log VALUES (1); END"],
    ["CREATE VIRTUAL TABLE f USING fts5(x)", "INSERT INTO f VALUES ('a')"],
    ['CREATE TABLE "we""ird" (a, b GENERATED ALWAYS AS (a + 1))',
     'INSERT INTO "we""ird" (a) VALUES (1)'],
], ids=["trigger", "virtual table", "odd name, generated column"])
def test_sanitized_copy_of_an_odd_schema(base, tmp_path, extra):
    """Objects COLMAP never makes (a user's or another tool's) do not stop the private copy."""
    db = variant(base, tmp_path / "db.db", *extra)
    data, copy = _sanitized(db, tmp_path / "copy.db")
    cdb = pycolmap.Database.open(str(copy))
    try:
        assert cdb.num_images() == 8
        pair_ids, _ = cdb.read_two_view_geometries()
        assert sorted(int(p) for p in pair_ids) == sorted(p.pair_id for p in data.pairs)
    finally:
        cdb.close()


def test_inspect_reports_damage(base, tmp_path, capsys):
    db = variant(base, tmp_path / "db.db", "UPDATE cameras SET model=99",
                 "DELETE FROM keypoints WHERE image_id=4")
    sha = sha256(db)
    capsys.readouterr()
    assert cli.main(["inspect", "--database_path", str(db)]) == 0
    captured = capsys.readouterr()
    assert "camera with unknown model: 1" in captured.out
    assert "Traceback" not in captured.err
    assert sha256(db) == sha


# -- 3. several scenes in one database ------------------------------------------------------
def test_two_scenes_two_models_largest_first(tmp_path):
    a, b, c = tmp_path / "a.db", tmp_path / "b.db", tmp_path / "c.db"
    make_demo_database(a, num_images=5, num_points=300, seed=2)
    make_demo_database(b, num_images=8, num_points=300, seed=1)
    single_file(a)
    single_file(b)
    con = sqlite3.connect(a)  # image names are unique in a database
    con.execute("UPDATE images SET name='small_' || name")
    con.commit()
    con.close()
    da, db_, dc = (pycolmap.Database.open(str(p)) for p in (a, b, c))
    try:
        pycolmap.Database.merge(da, db_, dc)  # a's images get ids 1..5, b's 6..13
    finally:
        for d in (da, db_, dc):
            d.close()
    single_file(c)
    sha = sha256(c)
    out = tmp_path / "out"
    r = run_cli("mapper", "--database_path", c, "--output_path", out)
    models = assert_outcome(r.returncode, r.stderr, 0, r"2 view-graph component\(s\): 8 5", c,
                            sha, out)
    assert [m.num_reg_images() for m in models] == [8, 5]
    assert all(im.name.startswith("small_") for im in models[1].images.values())
    assert not any(im.name.startswith("small_") for im in models[0].images.values())


# -- 4. interruption and locks ----------------------------------------------------------------
def _interrupt_at(db: Path, out: Path, trigger: str, sig: int,
                  tmpdir: Path) -> tuple[int, str, float]:
    """Start the mapper (temporary files in ``tmpdir``), send ``sig`` when a stderr line
    contains ``trigger``."""
    tmpdir.mkdir()
    p = subprocess.Popen([sys.executable, "-m", "gpsfm_colmap", "mapper", "--database_path",
                          str(db), "--output_path", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "TMPDIR": str(tmpdir)})
    lines = []
    sent = None
    try:
        assert p.stderr is not None
        for line in p.stderr:
            lines.append(line)
            if sent is None and trigger in line:
                p.send_signal(sig)
                sent = time.monotonic()
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert sent is not None, f"stage {trigger!r} never logged:\n{''.join(lines)[-2000:]}"
    return p.returncode, "".join(lines), time.monotonic() - sent


SIGNAL_CASES = [
    (signal.SIGTERM, "read database ..."),
    (signal.SIGINT, "EFNS fundamental matrices ..."),
    (signal.SIGTERM, "] ba ..."),  # projective bundle adjustment
    (signal.SIGINT, "metric refinement ..."),
    (signal.SIGTERM, "Summary:"),  # just before the models are written
]


@pytest.mark.parametrize("sig, trigger", SIGNAL_CASES,
                         ids=[f"{s.name}@{t.strip('] .')}" for s, t in SIGNAL_CASES])
def test_signal_at_each_stage(tmp_path, sig, trigger):
    db = shared_path("strecha", "fountain-P11", "database.db")
    wal = db.with_name(db.name + "-wal")
    before = (sha256(db), sha256(wal) if wal.exists() else None)
    out = tmp_path / "out"
    code, err, latency = _interrupt_at(db, out, trigger, sig, tmp_path / "tmp")
    assert (sha256(db), sha256(wal) if wal.exists() else None) == before
    assert latency < 20, latency
    assert "Traceback" not in err, err[-3000:]
    models = check_output_folder(out)
    assert list((tmp_path / "tmp").iterdir()) == []  # the sanitized copy etc. are gone
    lines = message_lines(err)
    if code == 0:  # the signal came after the last model was in place
        assert trigger == "Summary:" and len(models) == 1
        return
    assert code == 128 + sig, err[-2000:]
    assert len(lines) == 1, err[-2000:]
    word = "interrupted" if sig == signal.SIGINT else "terminated by SIGTERM"
    assert word in lines[0] and "database was not changed" in lines[0], lines
    if trigger != "Summary:":
        assert not out.exists() or not any(out.iterdir())
    else:
        assert len(models) in (0, 1)  # complete or absent, whichever side of the write


def test_signal_during_write_is_held_until_models_are_complete(tmp_path, monkeypatch):
    from gpsfm_colmap.io import model_writer

    recs = []
    for _ in range(2):
        rec = pycolmap.Reconstruction()
        rec.add_camera(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 100, 64, 48))
        recs.append(rec)
    calls = []

    original = pycolmap.Reconstruction.write_binary

    def write_and_interrupt(self, path):
        calls.append(path)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C in the middle of model 0
            time.sleep(0.05)
        original(self, path)

    monkeypatch.setattr(pycolmap.Reconstruction, "write_binary", write_and_interrupt)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(KeyboardInterrupt):
        model_writer.write_models(recs, out)
    assert len(calls) == 2  # both models were finished before the interrupt was acted on
    assert sorted(p.name for p in out.iterdir()) == ["0", "1"]


def _lock(path: Path) -> sqlite3.Connection:
    con = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    con.execute("BEGIN EXCLUSIVE")
    return con


def test_locked_database_gives_up_with_a_message(base, tmp_path):
    db = tmp_path / "locked.db"
    shutil.copyfile(base, db)
    sha = sha256(db)
    con = _lock(db)
    try:
        t0 = time.monotonic()
        r = run_cli("mapper", "--database_path", db, "--output_path", tmp_path / "out",
                    "--database_lock_timeout", "2", timeout=60)
        dt = time.monotonic() - t0
    finally:
        con.execute("ROLLBACK")
        con.close()
    assert_outcome(r.returncode, r.stderr, 2, r"stayed locked by another program for 2 s; wait "
                   r"until COLMAP has finished", db, sha, tmp_path / "out")
    assert "waiting for the database lock" in r.stderr
    assert 2.0 <= dt < 30, dt


def test_locked_database_is_read_once_released(base, tmp_path):
    db = tmp_path / "locked.db"
    shutil.copyfile(base, db)
    sha = sha256(db)
    con = _lock(db)
    timer = threading.Timer(2.5, lambda: (con.execute("ROLLBACK"), con.close()))
    timer.start()
    try:
        r = run_cli("mapper", "--database_path", db, "--output_path", tmp_path / "out",
                    "--database_lock_timeout", "30", timeout=90)
    finally:
        timer.join()
    models = assert_outcome(r.returncode, r.stderr, 0, r"waiting for the database lock.*"
                            r"lock released", db, sha, tmp_path / "out")
    assert models[0].num_reg_images() == 8


# -- 5. degenerate geometry ------------------------------------------------------------------
def _look_at(c: np.ndarray, target: np.ndarray) -> np.ndarray:
    return look_at(c, target, up=(0.0, 1.0, 0.0))  # rows: camera axes in world coordinates


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def crafted_database(base: Path, dst: Path, R: list, C: list, X: np.ndarray,
                     config: dict | None = None, noise_px: float = 0.5, seed: int = 0) -> Path:
    """Replace the 8 base images' keypoints and geometries with our own cameras and points.

    One SIMPLE_PINHOLE camera (f 1000, 1024x768); keypoint k of every image is point k (NaN-free:
    points behind a camera or outside its image are simply not matched); F from the true poses.
    ``config`` maps (i, j) to a COLMAP config (default 3, uncalibrated).
    """
    rng = np.random.default_rng(seed)
    K = np.array([[1000.0, 0, 512], [0, 1000.0, 384], [0, 0, 1]])
    n = len(R)
    assert n == 8
    xs, vis = [], []
    for Ri, Ci in zip(R, C):
        Xc = (X - Ci) @ Ri.T
        x = Xc @ K.T
        x = x[:, :2] / x[:, 2:3]
        x += rng.normal(0, noise_px, x.shape)
        inside = (Xc[:, 2] > 0.1) & (x[:, 0] > 0) & (x[:, 0] < 1024) & (x[:, 1] > 0) & \
            (x[:, 1] < 768)
        xs.append(np.where(inside[:, None], x, 0.0))
        vis.append(inside)

    def edit(con):
        con.execute("UPDATE cameras SET model=0, width=1024, height=768, params=?, "
                    "prior_focal_length=0", (np.array([1000.0, 512, 384]).tobytes(),))
        con.execute("DELETE FROM two_view_geometries")
        con.execute("DELETE FROM matches")
        for i in range(n):
            con.execute("UPDATE keypoints SET rows=?, cols=2, data=? WHERE image_id=?",
                        (len(X), xs[i].astype(np.float32).tobytes(), i + 1))
        Kinv = np.linalg.inv(K)
        for i in range(n):
            for j in range(i + 1, n):
                both = np.flatnonzero(vis[i] & vis[j])
                if both.size < 15:
                    continue
                Rij = R[j] @ R[i].T
                tij = R[j] @ (C[i] - C[j])
                F = Kinv.T @ _skew(tij) @ Rij @ Kinv  # x_j^T F x_i = 0
                m = np.stack([both, both], axis=1).astype(np.uint32)
                cfg = (config or {}).get((i, j), 3)
                con.execute("INSERT INTO two_view_geometries (pair_id, rows, cols, data, config,"
                            " F) VALUES (?, ?, 2, ?, ?, ?)",
                            (pid_of(i + 1, j + 1), len(m), m.tobytes(), cfg, F.tobytes()))

    return variant(base, dst, edit)


def _arc(n: int, radius: float = 20.0, span_deg: float = 70.0):
    ang = np.radians(np.linspace(-span_deg / 2, span_deg / 2, n))
    C = [np.array([radius * np.sin(a), 2.0 * np.cos(3 * a), -radius * np.cos(a)]) for a in ang]
    return [_look_at(c, np.zeros(3)) for c in C], C


def _points(rng, n=400, planar=False):
    X = rng.uniform(-5, 5, (n, 3))
    if planar:
        X[:, 2] = 0.0
    return X


def _degenerate_scene(name: str):
    rng = np.random.default_rng(7)
    if name.startswith("forward-moving"):
        d = np.array([0.0, 0.0, 1.0]) if "along" in name else np.array([0.3, 0.1, 1.0])
        d /= np.linalg.norm(d)
        C = [np.array([0.0, 0.0, -40.0]) + 3.0 * k * d for k in range(8)]
        R = [np.eye(3)] * 8
        X = rng.uniform([-12, -9, 0], [12, 9, 20], (600, 3))
        return R, C, X, None
    if name == "three collinear centres among general ones":
        R, C = _arc(8)
        C[1] = C[0] + 0.5 * (C[2] - C[0])  # images 1, 2, 3: centres on one line
        R[1] = _look_at(C[1], np.zeros(3))
        return R, C, _points(rng), None
    if name == "pure rotation pair":
        R, C = _arc(8)
        C[7] = C[0].copy()  # image 8 shares image 1's centre, turned by a few degrees
        R[7] = _look_at(C[7], np.array([1.5, 0.5, 0.0]))
        return R, C, _points(rng), {(0, 7): 5}  # COLMAP calls such a pair panoramic
    if name == "planar scene":
        R, C = _arc(8)
        return R, C, _points(rng, planar=True), None
    raise KeyError(name)


DEGENERATE = {
    # name: (allowed exit codes, least images placed when the exit code is 0)
    "forward-moving along the optical axis": ((2,), 0),
    "forward-moving, oblique": ((2,), 0),
    "three collinear centres among general ones": ((0,), 7),
    "pure rotation pair": ((0,), 7),
    "planar scene": ((0, 2), 0),
}


@pytest.mark.parametrize("name", list(DEGENERATE))
def test_degenerate_geometry(base, tmp_path, capsys, name):
    R, C, X, config = _degenerate_scene(name)
    db = crafted_database(base, tmp_path / "db.db", R, C, X, config)
    sha = sha256(db)
    out = tmp_path / "out"
    code, err = run_main(capsys, "mapper", "--database_path", db, "--output_path", out)
    codes, least = DEGENERATE[name]
    assert code in codes, err[-3000:]
    models = assert_outcome(code, err, code, None, db, sha, out)
    placed = {im.name for m in models for im in m.images.values() if im.has_pose}
    names = {f"camera000001_frame{k:06d}.png" for k in range(8)}
    if code == 0:
        assert len(placed) >= least, err[-3000:]
        # every image that is in no model is named, with its reason, in the summary
        for n in names - placed:
            assert re.search(re.escape(n) + r": \S", err), (n, err[-3000:])
    else:
        assert "No model could be reconstructed" in message_lines(err)[0]
        if name.startswith("forward-moving"):
            assert "camera centres collinear (forward-moving sequence)" in err
            assert "lie on one line" in err


def test_inspect_into_a_closed_pipe(base):
    """`gpsfm-colmap inspect ... | head -1`: the reader went away; no traceback, exit 0."""
    p = subprocess.Popen([sys.executable, "-m", "gpsfm_colmap", "inspect", "--database_path",
                          str(base)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()  # before the child prints anything
    err = p.stderr.read().decode()
    p.wait(timeout=60)
    assert p.returncode == 0, err
    assert "Traceback" not in err and "internal error" not in err, err
