"""The read-only database reader against an independent reading (pycolmap on a temporary copy)."""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pytest

from gpsfm_colmap.errors import UserError
from gpsfm_colmap.io.database import ReadOptions, read_database
from conftest import STRECHA, make_synthetic_database, sha256, shared_path


def _pycolmap_reading(path):
    import pycolmap

    db = pycolmap.Database.open(str(path))
    try:
        kps = {im.image_id: db.read_keypoints(im.image_id)[:, :2] for im in db.read_all_images()}
        pair_ids, tvgs = db.read_two_view_geometries()
        geoms = {}
        for pid, g in zip(pair_ids, tvgs):
            geoms[tuple(pycolmap.pair_id_to_image_pair(pid))] = (g.config, g.F, g.inlier_matches)
    finally:
        db.close()
    return kps, geoms


def _cross_check(path, tmp_path):
    before = sha256(path)
    data = read_database(path, ReadOptions(min_num_inliers=1, exclude_configs=()))
    assert sha256(path) == before
    copy = tmp_path / "copy.db"
    shutil.copyfile(path, copy)
    kps, geoms = _pycolmap_reading(copy)
    assert set(data.keypoints) == {i for i, k in kps.items() if len(k)}
    for image_id, xy in data.keypoints.items():
        np.testing.assert_array_equal(xy, kps[image_id].astype(np.float64))
    assert {(p.image_id1, p.image_id2) for p in data.pairs} == {
        k for k, g in geoms.items() if len(g[2])
    }
    for p in data.pairs:
        config, F, matches = geoms[(p.image_id1, p.image_id2)]
        assert p.config == int(config)
        np.testing.assert_array_equal(p.F, F)
        np.testing.assert_array_equal(p.matches, matches)
    return data


@pytest.mark.parametrize("scene", STRECHA)
def test_reader_matches_pycolmap_on_colmap38_database(scene, tmp_path):
    path = shared_path("strecha", scene, "database.db")
    data = _cross_check(path, tmp_path)
    assert data.schema == "3.x"
    assert len(data.cameras) == 1 and data.cameras[1].model == "SIMPLE_RADIAL"


def test_reader_matches_pycolmap_on_4x_database(tmp_path):
    path = tmp_path / "syn.db"
    make_synthetic_database(path, num_images=7, num_points=80)
    data = _cross_check(path, tmp_path)
    assert data.schema == "4.x"
    assert len(data.images) == 7
    assert len(data.pairs) == 21  # exhaustive matching of 7 images


def test_fountain_F_convention_sampson_below_1px():
    """x2ᵀ F x1 = 0 for (image_id1, image_id2): the median Sampson error of each pair's inliers."""
    data = read_database(shared_path("strecha", "fountain-P11", "database.db"))
    assert len(data.images) == 11 and data.num_verified_pairs == 55
    for p in data.pairs:
        x1 = np.c_[data.keypoints[p.image_id1][p.matches[:, 0]], np.ones(p.num_inliers)]
        x2 = np.c_[data.keypoints[p.image_id2][p.matches[:, 1]], np.ones(p.num_inliers)]
        Fx1, Ftx2 = x1 @ p.F.T, x2 @ p.F
        num = np.einsum("ij,ij->i", x2, Fx1) ** 2
        den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
        assert np.median(np.sqrt(num / den)) < 1.0, (p.image_id1, p.image_id2)
        # the transposed convention is far off: the test can fail
        Fx1t, Ftx2t = x1 @ p.F, x2 @ p.F.T
        num_t = np.einsum("ij,ij->i", x2, Fx1t) ** 2
        den_t = Fx1t[:, 0] ** 2 + Fx1t[:, 1] ** 2 + Ftx2t[:, 0] ** 2 + Ftx2t[:, 1] ** 2
        assert np.median(np.sqrt(num_t / den_t)) > 1.0


def test_exclusions_are_counted_by_reason(tmp_path):
    path = tmp_path / "syn.db"
    make_synthetic_database(path, num_images=6, num_points=60)
    con = sqlite3.connect(path)
    pids = [r[0] for r in con.execute("SELECT pair_id FROM two_view_geometries ORDER BY pair_id")]
    con.execute("UPDATE two_view_geometries SET config=1 WHERE pair_id=?", (pids[0],))
    con.execute("UPDATE two_view_geometries SET F=NULL WHERE pair_id=?", (pids[1],))
    nan_F = np.full(9, np.nan).tobytes()
    con.execute("UPDATE two_view_geometries SET F=? WHERE pair_id=?", (nan_F, pids[2]))
    con.execute("UPDATE two_view_geometries SET F=? WHERE pair_id=?",
                (np.zeros(9).tobytes(), pids[3]))
    con.execute("UPDATE two_view_geometries SET config=7 WHERE pair_id=?", (pids[4],))
    con.commit()
    con.close()
    data = read_database(path, ReadOptions(min_num_inliers=1000))
    assert data.excluded["config degenerate"] == 1
    assert data.excluded["config watermark"] == 1
    assert data.excluded["missing F"] == 1
    assert data.excluded["non-finite F"] == 1
    assert data.excluded["rank-deficient F"] == 1
    assert data.excluded["fewer than 1000 inliers"] == len(pids) - 5
    assert data.pairs == []
    data = read_database(path)
    assert len(data.pairs) == len(pids) - 5


def test_damaged_blobs_are_skipped_and_counted(tmp_path):
    path = tmp_path / "syn.db"
    make_synthetic_database(path, num_images=5, num_points=60)
    con = sqlite3.connect(path)
    con.execute("UPDATE keypoints SET data=? WHERE image_id=1", (b"\x00" * 7,))
    pid = con.execute("SELECT pair_id FROM two_view_geometries WHERE pair_id > 3 * 2147483647 "
                      "ORDER BY pair_id LIMIT 1").fetchone()[0]
    rows = con.execute("SELECT rows FROM two_view_geometries WHERE pair_id=?", (pid,)).fetchone()[0]
    bad = np.zeros((rows, 2), np.uint32)
    bad[:, 0] = np.arange(rows)
    bad[0] = [10**6, 0]
    con.execute("UPDATE two_view_geometries SET data=? WHERE pair_id=?", (bad.tobytes(), pid))
    con.commit()
    con.close()
    # the rewritten matches (k, 0) are geometrically wrong: the reader does not check them
    # against F (processors.pair_filter does, and is not run here)
    data = read_database(path)
    assert 1 not in data.keypoints
    assert data.problems["keypoint blob of the wrong size"] == 1
    assert data.problems["match index out of range"] == 1
    assert data.excluded["image without keypoints"] == 4  # every pair of image 1
    p = next(p for p in data.pairs if p.pair_id == pid)
    assert p.num_inliers == rows - 1


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d: d / "missing.db", "does not exist"),
        (lambda d: d, "is a directory"),
        (lambda d: _write(d / "empty.db", b""), "empty"),
        (lambda d: _write(d / "text.db", b"hello, this is not a database"), "not an SQLite file"),
    ],
)
def test_bad_paths_raise_user_error(tmp_path, make, message):
    with pytest.raises(UserError, match=message):
        read_database(make(tmp_path))


def test_sqlite_but_not_colmap(tmp_path):
    path = tmp_path / "other.db"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE foo (x)")
    con.commit()
    con.close()
    with pytest.raises(UserError, match="not a COLMAP database"):
        read_database(path)


def test_truncated_database(tmp_path):
    src = shared_path("strecha", "Herz-Jesus-P8", "database.db")
    blob = src.read_bytes()
    for n, name in [(4096, "a.db"), (len(blob) // 2, "b.db")]:
        path = tmp_path / name
        path.write_bytes(blob[:n])
        with pytest.raises(UserError):
            read_database(path)
