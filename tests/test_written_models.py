"""The models the mapper writes, as COLMAP's mappers write theirs: one complete ``OUT/<k>`` per
view-graph component, largest first; folders that follow the umask; normalised as COLMAP
normalises (``projective_cameras.txt`` still describing the same images)."""

from __future__ import annotations

import os
import sqlite3

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap.controllers.demo import make_demo_database
from cli_outcomes import assert_outcome, run_cli
from conftest import sha256, single_file


# -- several scenes in one database: one model each, largest first --------------------------------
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


# -- model folders follow the umask, as COLMAP's do -----------------------------------------------
@pytest.mark.parametrize("umask, mode", [(0o022, 0o755), (0o007, 0o770)])
def test_model_folders_follow_the_umask(tmp_path, umask, mode):
    from gpsfm_colmap.io.model_writer import write_models

    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 100, 64, 48))
    old = os.umask(umask)
    try:
        out = tmp_path / "out"
        out.mkdir()
        write_models([rec], out)
    finally:
        os.umask(old)
    assert (out / "0").stat().st_mode & 0o777 == mode


# -- models normalised as COLMAP's mappers normalise theirs ---------------------------------------
def _homography_residual(P: list[np.ndarray], M: list[np.ndarray]) -> float:
    """Smallest relative residual of P_i H = λ_i M_i over one 4x4 H and scales λ_i."""
    n = len(P)
    A = np.zeros((12 * n, 16 + n))
    for i, (p, m) in enumerate(zip(P, M)):
        A[12 * i:12 * i + 12, :16] = np.kron(p / np.linalg.norm(p), np.eye(4))
        A[12 * i:12 * i + 12, 16 + i] = -(m / np.linalg.norm(m)).ravel()
    s = np.linalg.svd(A, compute_uv=False)
    return float(s[-1] / s[0])


def test_models_are_normalised_like_colmaps(synthetic_db, tmp_path):
    from gpsfm_colmap.controllers.mapper import MapperOptions, reconstruct

    db, _ = synthetic_db
    out = tmp_path / "sparse"
    models = reconstruct(db, output_path=out, options=MapperOptions(write_projective=True))
    assert models
    for k, rec in models.items():
        written = pycolmap.Reconstruction(str(out / str(k)))
        for model in (rec, written):
            again = pycolmap.Reconstruction(model)
            sim = again.normalize()  # pycolmap's defaults: what COLMAP's mappers apply
            assert abs(sim.scale - 1.0) < 1e-6, sim
            assert np.linalg.norm(sim.translation) < 1e-6, sim
        centres = np.array([written.image(i).projection_center()
                            for i in written.reg_image_ids()])
        assert 5 < np.ptp(centres, axis=0).max() < 20
        # projective_cameras.txt still describes the model's images: one 4x4 homography
        # takes its cameras to the model's K [R | t]
        P, M = [], []
        for line in (out / str(k) / "projective_cameras.txt").read_text().splitlines():
            if line.startswith("#"):
                continue
            name, *values = line.split()
            P.append(np.array(values, dtype=float).reshape(3, 4))
            image = written.find_image_with_name(name)
            cam = written.camera(image.camera_id)
            M.append(cam.calibration_matrix() @ image.cam_from_world().matrix())
        assert len(P) == written.num_reg_images()
        assert _homography_residual(P, M) < 1e-2
