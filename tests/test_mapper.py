"""The mapper end to end: synthetic scenes with ground truth, the Strecha databases, images."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap.controllers.demo import make_demo_database
from gpsfm_colmap.controllers.mapper import MapperOptions, reconstruct
from gpsfm_colmap.errors import UserError
from gpsfm_colmap.evaluation import compare_to_ground_truth
from conftest import STRECHA, sha256, shared_path


@pytest.fixture(scope="module")
def demo_scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    truth = make_demo_database(d / "database.db", num_images=12, num_points=800, seed=3)
    return d / "database.db", truth


def test_synthetic_scene_within_tight_bounds(demo_scene, tmp_path):
    db, truth = demo_scene
    before = sha256(db)
    models = reconstruct(db, output_path=tmp_path / "sparse")
    assert sha256(db) == before
    assert len(models) == 1
    acc = compare_to_ground_truth(models[0], truth)
    assert acc["registered"] == 12
    assert acc["rot_median_deg"] < 0.2
    assert acc["focal_median_rel"] < 0.01  # the database's guess was 20 % off (1228.8 vs 1280)
    assert acc["reproj_px"] < 1.5  # 1 px noise per coordinate
    # written, complete, readable by pycolmap with the database's ids and names
    back = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    assert back.num_reg_images() == 12
    assert {im.name for im in back.images.values()} == {im.name for im in truth.images.values()}
    assert back.num_points3D() == models[0].num_points3D()
    assert not any(p.name.startswith(".") for p in (tmp_path / "sparse").iterdir())


def test_same_input_same_model(demo_scene):
    db, _ = demo_scene
    a = reconstruct(db)[0]
    b = reconstruct(db)[0]
    assert a.num_points3D() == b.num_points3D()
    for image_id in a.reg_image_ids():
        np.testing.assert_allclose(
            a.image(image_id).cam_from_world().matrix(),
            b.image(image_id).cam_from_world().matrix(), atol=1e-9)


def test_one_seed_writes_identical_models(demo_scene, tmp_path):
    """--seed reaches every random choice (pycolmap's RANSAC and triangulator): two runs with
    one seed write byte-identical models."""
    db, _ = demo_scene
    for k in (1, 2):
        opts = MapperOptions(seed=7, binary=True)
        reconstruct(db, output_path=tmp_path / f"run{k}", options=opts)
        assert opts.metric_ba.random_seed == 0  # the caller's options are not changed
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (tmp_path / "run1" / "0" / name).read_bytes() == \
            (tmp_path / "run2" / "0" / name).read_bytes()


def test_existing_models_are_not_overwritten(demo_scene, tmp_path):
    db, _ = demo_scene
    (tmp_path / "0").mkdir()
    (tmp_path / "0" / "keep.txt").write_text("mine")
    with pytest.raises(UserError, match="already holds models"):
        reconstruct(db, output_path=tmp_path)
    assert (tmp_path / "0" / "keep.txt").read_text() == "mine"


@pytest.mark.parametrize("scene", STRECHA)
def test_strecha_reconstructs_fully(scene, tmp_path):
    db = shared_path("strecha", scene, "database.db")
    gt = pycolmap.Reconstruction(str(shared_path("strecha", scene, "gt")))
    before = sha256(db)
    models = reconstruct(db, output_path=tmp_path)
    assert sha256(db) == before
    assert len(models) == 1
    acc = compare_to_ground_truth(models[0], gt)
    assert acc["registered"] == gt.num_reg_images()
    assert acc["focal_median_rel"] < 0.005
    assert acc["rot_median_deg"] < 0.5
    assert models[0].compute_mean_reprojection_error() < 0.5


def test_from_images_end_to_end(tmp_path):
    images = shared_path("fountain-small", "images")
    db = tmp_path / "database.db"
    pycolmap.extract_features(db, images)
    pycolmap.match_exhaustive(db)
    models = reconstruct(db, image_path=images, output_path=tmp_path / "sparse")
    assert models[0].num_reg_images() == 11
    assert models[0].compute_mean_reprojection_error() < 1.0
    # coloured from the images
    colours = np.array([p.color for p in models[0].points3D.values()])
    assert colours.std() > 0


def test_cli_mapper_and_colmap_reads_model(demo_scene, tmp_path):
    db, _ = demo_scene
    r = subprocess.run([sys.executable, "-m", "gpsfm_colmap", "mapper", "--database_path", db,
                        "--output_path", tmp_path / "out"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert "Summary:" in r.stderr
    assert (tmp_path / "out" / "0" / "images.bin").exists()
    colmap = shutil.which("colmap")
    if colmap is None:
        pytest.skip("COLMAP's CLI is not installed (apt-get install colmap)")
    r = subprocess.run([colmap, "model_analyzer", "--path", tmp_path / "out" / "0"],
                       capture_output=True, text=True, timeout=120,
                       env={"QT_QPA_PLATFORM": "offscreen", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert "Registered images: 12" in (r.stdout + r.stderr)


def test_image_in_no_triplet_is_placed_by_absolute_pose(tmp_path):
    """Herz-Jesus-P8 with the last image matched to its neighbour only: no triplet reaches it,
    so the projective core cannot place it; the mapper places it afterwards by absolute pose
    on the model's points (as an incremental mapper registers its next image)."""
    import sqlite3

    from gpsfm_colmap.io.database import copy_database, pair_id_from_image_ids

    src = shared_path("strecha", "Herz-Jesus-P8", "database.db")
    gt = pycolmap.Reconstruction(str(shared_path("strecha", "Herz-Jesus-P8", "gt")))
    db = copy_database(src, tmp_path / "database.db")
    con = sqlite3.connect(db)
    last = max(r[0] for r in con.execute("SELECT image_id FROM images"))
    keep = pair_id_from_image_ids(last - 1, last)
    others = [pair_id_from_image_ids(i, last) for i in range(1, last - 1)]
    con.executemany("DELETE FROM two_view_geometries WHERE pair_id = ?", [(p,) for p in others])
    con.commit()
    assert con.execute("SELECT COUNT(*) FROM two_view_geometries WHERE pair_id = ?",
                       (keep,)).fetchone()[0] == 1
    con.close()
    models = reconstruct(db, output_path=tmp_path / "sparse")
    rec = models[0]
    assert rec.exists_image(last) and rec.image(last).has_pose
    assert rec.image(last).num_points3D >= 100
    acc = compare_to_ground_truth(rec, gt)
    assert acc["registered"] == gt.num_reg_images()
    assert acc["rot_max_deg"] < 1.0


def test_num_threads_reaches_the_stages_without_touching_the_callers_options():
    from gpsfm_colmap.controllers.plan import RunPlan
    from gpsfm_colmap.estimators import kernels

    opts = MapperOptions(num_threads=2, seed=7)
    plan = RunPlan.resolve(opts)
    used = plan.options
    assert used.metric_ba.num_threads == 2
    assert used.view_graph_cleaning.num_threads == 2
    assert used.metric_ba.random_seed == 7
    assert used.efns.num_threads == (2 if kernels.available() else opts.efns.num_threads)
    assert plan.with_threads(1).options.metric_ba.num_threads == 1  # a worker's share
    fresh = MapperOptions()
    assert opts.efns.num_threads == fresh.efns.num_threads
    assert opts.metric_ba.num_threads == fresh.metric_ba.num_threads
    assert opts.metric_ba.random_seed == fresh.metric_ba.random_seed
    kernels.set_num_threads(-1)
