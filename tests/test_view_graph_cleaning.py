"""View-graph cleaning (processors/view_graph_cleaning.py) and ``gpsfm-colmap view_graph_check``."""

from __future__ import annotations

import dataclasses
import shutil
import sqlite3

import numpy as np
import pytest

from gpsfm_colmap.cli import main
from gpsfm_colmap.controllers.view_graph_check import run_view_graph_check
from gpsfm_colmap.errors import UserError
from gpsfm_colmap.io.database import read_database
from gpsfm_colmap.processors.view_graph_cleaning import ViewGraphCleaningOptions, clean_view_graph
from conftest import make_synthetic_database, sha256, shared_path

MAXID = 2147483647


def _corrupt(db, pair_ids, seed=0):
    """Replace the F of each pair by a random one and its matches by keypoints along the new
    epipolar lines: a wrong pair that agrees with its own matches (outlier_experiment "both"),
    of 30 to 60 matches."""
    rng = np.random.default_rng(seed)
    con = sqlite3.connect(db)
    try:
        w, h = con.execute("SELECT width, height FROM cameras LIMIT 1").fetchone()

        def kp(i):
            r, c, blob = con.execute("SELECT rows, cols, data FROM keypoints WHERE image_id=?",
                                     (i,)).fetchone()
            return np.frombuffer(blob, np.float32).reshape(r, c)[:, :2].astype(np.float64)

        for pid in pair_ids:
            r, blob = con.execute("SELECT rows, data FROM two_view_geometries WHERE pair_id=?",
                                  (pid,)).fetchone()
            id1, id2 = divmod(int(pid), MAXID)
            m = np.frombuffer(blob, np.uint32).reshape(r, 2)
            f = 1.2 * max(w, h)
            K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
            a = rng.normal(size=3) * 0.3
            t = rng.normal(size=3)
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            th = np.linalg.norm(a)
            ax = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) / th
            R = np.eye(3) + np.sin(th) * ax + (1 - np.cos(th)) * ax @ ax
            F = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
            x1, x2 = kp(id1), kp(id2)
            lines = np.c_[x1[m[:, 0]], np.ones(r)] @ F.T
            lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
            d = np.abs(lines @ np.c_[x2, np.ones(len(x2))].T)
            best = np.argmin(d, axis=1)
            ok = d[np.arange(r), best] < 2.0
            # 30 to 60 matches: the size of castle-P30's wrong pairs (15 to 86 inliers)
            near = np.argsort(d[np.arange(r), best])
            ok[near[60:]] = False
            ok[near[:30]] = True
            mm = np.stack([m[ok, 0], best[ok]], 1).astype(np.uint32)
            con.execute("UPDATE two_view_geometries SET rows=?, data=?, F=? WHERE pair_id=?",
                        (len(mm), mm.tobytes(), F.tobytes(), pid))
        con.commit()
    finally:
        con.close()


@pytest.fixture(scope="module")
def corrupted_db(tmp_path_factory):
    path = tmp_path_factory.mktemp("vgc") / "corrupted.db"
    make_synthetic_database(path, num_images=10, num_points=300, seed=3)
    con = sqlite3.connect(path)
    pids = [r[0] for r in con.execute(
        "SELECT pair_id FROM two_view_geometries WHERE rows > 0 ORDER BY pair_id")]
    con.close()
    rng = np.random.default_rng(1)
    wrong = sorted(int(p) for p in rng.choice(pids, size=3, replace=False))
    _corrupt(path, wrong)
    return path, {divmod(p, MAXID) for p in wrong}


def test_finds_wrong_self_consistent_pairs(corrupted_db):
    path, wrong = corrupted_db
    data = read_database(path)
    res = clean_view_graph(data.pairs, data.keypoints)
    found = {(s.image_id1, s.image_id2) for s in res.suspects}
    assert found == wrong
    assert len(res.kept) == len(data.pairs) - len(wrong)
    assert all(0 <= s.score < 0.5 and s.reason for s in res.suspects)


def test_clean_scene_has_no_suspect(tmp_path):
    path = tmp_path / "clean.db"
    make_synthetic_database(path, num_images=8, num_points=200, seed=5)
    data = read_database(path)
    res = clean_view_graph(data.pairs, data.keypoints)
    assert res.suspects == [] and len(res.kept) == len(data.pairs)
    assert res.num_judged == len(data.pairs)


def test_never_disconnects(corrupted_db):
    """A suspect that is an image's only pair is kept (and said so)."""
    path, wrong = corrupted_db
    data = read_database(path)
    a, b = sorted(wrong)[0]
    # leave image b only its wrong pair with a
    pairs = [p for p in data.pairs if b not in (p.image_id1, p.image_id2)
             or {p.image_id1, p.image_id2} == {a, b}]
    res = clean_view_graph(pairs, data.keypoints)
    kept = {(p.image_id1, p.image_id2) for p in res.kept}
    assert (a, b) in kept
    assert all((s.image_id1, s.image_id2) != (a, b) for s in res.suspects)


def test_cli_writes_copy_never_input(corrupted_db, tmp_path, capsys):
    path, wrong = corrupted_db
    src = tmp_path / "in.db"
    shutil.copyfile(path, src)
    before = sha256(src)
    out = tmp_path / "clean.db"
    assert main(["view_graph_check", "--database_path", str(src),
                 "--output_database_path", str(out), "--quiet"]) == 0
    assert sha256(src) == before
    printed = capsys.readouterr().out
    assert f"{len(wrong)} suspect pair(s)" in printed
    con = sqlite3.connect(out)
    q = "SELECT pair_id FROM two_view_geometries"
    left = {divmod(int(r[0]), MAXID) for r in con.execute(q)}
    n_matches = con.execute("SELECT COUNT(*) FROM matches").fetchone()[0]
    con.close()
    con = sqlite3.connect(src)
    orig = {divmod(int(r[0]), MAXID) for r in con.execute(q)}
    n_matches0 = con.execute("SELECT COUNT(*) FROM matches").fetchone()[0]
    con.close()
    assert left == orig - wrong and n_matches == n_matches0
    # the copy reads, and the cleaning finds nothing more in it
    assert run_view_graph_check(out).suspects == []


def test_cli_refuses_output_equal_input(corrupted_db, tmp_path, capsys):
    path, _ = corrupted_db
    src = tmp_path / "in.db"
    shutil.copyfile(path, src)
    before = sha256(src)
    alias = tmp_path / "sub" / ".." / "in.db"
    (tmp_path / "sub").mkdir()
    assert main(["view_graph_check", "--database_path", str(src),
                 "--output_database_path", str(alias)]) == 2
    err = capsys.readouterr().err
    assert "is the input database" in err and err.count("\n") == 1
    assert sha256(src) == before
    with pytest.raises(UserError):
        run_view_graph_check(src, src)


def _strecha(scene):
    return read_database(shared_path("strecha", scene, "database.db"))


@pytest.mark.parametrize("scene", ["fountain-P11"])
def test_no_false_positive_on_fountain(scene):
    data = _strecha(scene)
    res = clean_view_graph(data.pairs, data.keypoints)
    assert res.suspects == []


def test_castle_finds_wrong_pairs():
    """castle-P30: every removed pair is wrong by the ground truth (these pairs' matches agree
    with the true relative pose less than half the time), and a floor on how many."""
    data = _strecha("castle-P30")
    gt = shared_path("strecha", "castle-P30", "gt")
    import pycolmap

    from gpsfm_colmap.processors.verification import VerificationOptions, pair_agreement

    rec = pycolmap.Reconstruction(str(gt))
    name2rec = {rec.image(i).name: i for i in rec.images}
    idmap = {i: name2rec[im.name] for i, im in data.images.items() if im.name in name2rec}
    res = clean_view_graph(data.pairs, data.keypoints)
    removed = [p for p in data.pairs
               if (p.image_id1, p.image_id2) in {(s.image_id1, s.image_id2) for s in res.suspects}]
    moved = [dataclasses.replace(p, image_id1=idmap[p.image_id1], image_id2=idmap[p.image_id2])
             for p in removed]
    kp = {idmap[i]: k for i, k in data.keypoints.items() if i in idmap}
    checks = pair_agreement(rec, moved, kp, VerificationOptions(min_pair_matches=0))
    wrong = sum(c.agreement < 0.5 for c in checks)
    assert len(removed) >= 40
    assert wrong >= len(removed) - 2


@pytest.mark.parametrize("remove", [False, True])
def test_mapper_judges_them_before_the_reconstruction(corrupted_db, tmp_path, remove):
    """The cleaning's suspects are wrong pairs only; the mapper down-weights them (default:
    they stay in the pairs, for tracks and BA) or removes them (the pair filter drops those
    whose matches stray from their own F, the cleaning the rest, and nothing else); the model
    passes verification, and the report's view-graph figure shows the suspects."""
    pytest.importorskip("matplotlib")
    from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper
    from gpsfm_colmap.report import write_report

    path, wrong = corrupted_db
    result = run_mapper(path, MapperOptions(remove_suspect_pairs=remove))
    suspects = {(s.image_id1, s.image_id2) for s in result.cleaning.suspects}
    assert suspects and suspects <= wrong
    kept = {(p.image_id1, p.image_id2) for p in result.data.pairs}
    if remove:
        assert not kept & wrong
        assert len(result.data.pairs) == 45 - len(wrong)
    else:
        assert suspects <= kept
    assert result.models and result.models[0].verified
    write_report(result, tmp_path / "report")
    html = (tmp_path / "report" / "report.html").read_text()
    action = "removed" if remove else "down-weighted"
    assert f"the {len(suspects)} pair(s) the view-graph cleaning {action}" in html


def test_triplet_jacobian_is_exact():
    """The LM's Jacobian (Sampson distances by F, F by the cameras) against central
    differences of the residuals."""
    from gpsfm_colmap.processors import view_graph_cleaning as vgc

    rng = np.random.default_rng(0)
    m, K = 6, 9
    theta = rng.normal(size=(m, 24))
    Xa = [np.concatenate([rng.normal(size=(m, K, 2)), np.ones((m, K, 1))], 2) for _ in range(3)]
    Xb = [np.concatenate([rng.normal(size=(m, K, 2)), np.ones((m, K, 1))], 2) for _ in range(3)]
    px = rng.uniform(100, 200, size=(m, 3))
    r, J = vgc._residuals_and_jacobian(theta, Xa, Xb, px)
    assert np.array_equal(r, vgc._residuals(theta, Xa, Xb, px))
    h = 1e-6
    Jn = np.stack([(vgc._residuals(theta + h * e, Xa, Xb, px)
                    - vgc._residuals(theta - h * e, Xa, Xb, px)) / (2 * h)
                   for e in np.eye(24)], axis=2)
    assert np.abs(J - Jn).max() < 1e-6 * np.abs(Jn).max()


def test_threads_do_not_change_the_result(corrupted_db):
    path, _ = corrupted_db
    data = read_database(path)
    one = clean_view_graph(data.pairs, data.keypoints, options=ViewGraphCleaningOptions(
        num_threads=1))
    from gpsfm_colmap.processors import view_graph_cleaning as vgc

    chunk, vgc._CHUNK = vgc._CHUNK, 7   # several chunks on two threads
    try:
        two = clean_view_graph(data.pairs, data.keypoints, options=ViewGraphCleaningOptions(
            num_threads=2))
    finally:
        vgc._CHUNK = chunk
    assert one.scores == two.scores and one.num_triplets > 7
    assert [(s.image_id1, s.image_id2) for s in one.suspects] == \
        [(s.image_id1, s.image_id2) for s in two.suspects]
