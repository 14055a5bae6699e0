"""The principal point: freed where the images tell it (a likelihood-ratio test on the core
tracks), kept at COLMAP's default where they do not, never moved from a calibration."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap.controllers.demo import make_demo_database
from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper
from gpsfm_colmap.evaluation import compare_to_ground_truth
from conftest import shared_path


def _run(db, **metric_ba):
    options = MapperOptions()
    for k, v in metric_ba.items():
        setattr(options.metric_ba, k, v)
    result = run_mapper(db, options)
    assert len(result.models) == 1
    return result.models[0]


def _pp(rec) -> np.ndarray:
    (cam,) = rec.cameras.values()
    return np.array([cam.principal_point_x, cam.principal_point_y])


def test_an_off_centre_principal_point_is_found(tmp_path):
    db = tmp_path / "db.db"
    truth = make_demo_database(db, num_images=8, seed=0, principal_point_offset=(20, -15))
    m = _run(db)
    assert m.principal_points is not None and m.principal_points["free"]
    assert m.principal_points["statistic"] > 3 * m.principal_points["threshold"]
    assert np.linalg.norm(_pp(m.reconstruction) - [532, 369]) < 3.0
    rot = compare_to_ground_truth(m.reconstruction, truth)["rot_median_deg"]
    fixed = _run(db, principal_point_min_images=0)
    assert fixed.principal_points is None
    np.testing.assert_array_equal(_pp(fixed.reconstruction), [512, 384])
    rot_fixed = compare_to_ground_truth(fixed.reconstruction, truth)["rot_median_deg"]
    # 25 px at a focal of 1280 px turn every camera by ~1°, which the fixed run keeps
    assert rot < 0.2 < 0.5 < rot_fixed


@pytest.mark.parametrize("seed", [0, 1])
def test_a_centred_principal_point_stays_where_it_is(tmp_path, seed):
    db = tmp_path / "db.db"
    make_demo_database(db, num_images=8, seed=seed)
    m = _run(db)
    assert m.principal_points is not None and not m.principal_points["free"]
    assert m.principal_points["statistic"] < m.principal_points["threshold"]
    np.testing.assert_array_equal(_pp(m.reconstruction), [512, 384])


def test_a_calibrated_principal_point_is_not_moved(tmp_path):
    db = tmp_path / "db.db"
    make_demo_database(db, num_images=8, seed=0, principal_point_offset=(20, -15))
    pdb = pycolmap.Database.open(str(db))
    try:
        (cam,) = pdb.read_all_cameras()
        cam.params = [cam.params[0], 530.0, 370.0, 0.0]  # a calibration, close to the truth
        pdb.update_camera(cam)
    finally:
        pdb.close()
    m = _run(db)
    assert m.principal_points is None  # not tested: the database gives it
    np.testing.assert_array_equal(_pp(m.reconstruction), [530, 370])


def test_too_few_images_of_a_camera_keep_theirs(tmp_path):
    db = tmp_path / "db.db"
    make_demo_database(db, num_images=8, seed=0, principal_point_offset=(20, -15))
    m = _run(db, principal_point_min_images=9)
    assert m.principal_points is None
    np.testing.assert_array_equal(_pp(m.reconstruction), [512, 384])


def test_herz_jesus_principal_point_near_the_ground_truth():
    db = shared_path("strecha", "Herz-Jesus-P8", "database.db")
    gt = pycolmap.Reconstruction(str(db.parent / "gt"))
    m = _run(db)
    assert m.principal_points["free"]
    (g,) = {(c.principal_point_x, c.principal_point_y) for c in gt.cameras.values()}
    # the ground truth's lies 23 px from the centre (1536, 1024)
    assert np.linalg.norm(_pp(m.reconstruction) - g) < 6.0
    acc = compare_to_ground_truth(m.reconstruction, gt)
    assert acc["rot_median_deg"] < 0.06  # 0.094° with the principal point at the centre
