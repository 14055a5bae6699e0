"""Damaged or odd content in a database: what can be used is reconstructed, what was left out
is counted and named, and the private copy pycolmap's code reads holds only what our reader kept.

The mapper runs in-process (``gpsfm_colmap.cli.main``, the command line's code path) on edited
copies of one demo database; every run exits 0 with one complete model, names what it left out,
and leaves the input's sha256 as it was.
"""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap import cli
from gpsfm_colmap.io.database import read_database
from cli_outcomes import assert_outcome, run_main
from conftest import pid_of, sha256, variant


# -- damaged blobs, cameras and pairs: reconstruct what can be, say what was left out -------------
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


# -- the private copy pycolmap reads: only what our reader kept -----------------------------------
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
