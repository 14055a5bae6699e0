"""The principal point: freed where the images tell it (a likelihood-ratio test on the core
tracks), kept at COLMAP's default where they do not, never moved from a calibration."""

from __future__ import annotations

import dataclasses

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
    assert m.principal_points is not None and m.principal_points.free
    assert m.principal_points.statistic > 3 * m.principal_points.threshold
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
    assert m.principal_points is not None and not m.principal_points.free
    assert m.principal_points.statistic < m.principal_points.threshold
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
    assert m.principal_points is not None and m.principal_points.free
    (g,) = {(c.principal_point_x, c.principal_point_y) for c in gt.cameras.values()}
    # the ground truth's lies 23 px from the centre (1536, 1024)
    assert np.linalg.norm(_pp(m.reconstruction) - g) < 6.0
    acc = compare_to_ground_truth(m.reconstruction, gt)
    assert acc["rot_median_deg"] < 0.06  # 0.094° with the principal point at the centre


def _two_camera_model(tmp_path):
    """A noise-free pycolmap scene of two cameras (rigs) with both principal points pushed
    5 px off and camera 2's focal length 2 % off: a BA that frees them pulls them back."""
    from conftest import make_synthetic_database

    rec = make_synthetic_database(tmp_path / "s.db", num_images=6, num_points=300,
                                  num_rigs=2, sensor_from_rig_translation_stddev=0.0,
                                  sensor_from_rig_rotation_stddev=0.0)
    truth = {c: np.array(cam.params) for c, cam in rec.cameras.items()}
    for c, cam in rec.cameras.items():
        cam.principal_point_x += 5.0
        cam.principal_point_y -= 5.0
        if c == 2:
            cam.params = np.array(cam.params) * np.where(
                np.isin(np.arange(len(cam.params)), cam.focal_length_idxs()), 1.02, 1.0)
    return rec, truth


def test_bundle_adjust_holds_what_it_is_told(tmp_path):
    from gpsfm_colmap.estimators.metric_ba import MetricBAOptions, bundle_adjust

    rec, truth = _two_camera_model(tmp_path)
    assert sorted(rec.cameras) == [1, 2]
    start = {c: np.array(cam.params) for c, cam in rec.cameras.items()}
    o = MetricBAOptions(refine_principal_point=True, refine_extra_params=False, loss="trivial")
    # a principal point of an untested camera must not move: pycolmap frees all or none
    a = pycolmap.Reconstruction(rec)
    bundle_adjust(a, dataclasses.replace(o, principal_point_camera_ids=(1,)))
    for c in (1, 2):
        np.testing.assert_array_equal(_pp_of(a, c), _pp_of_params(a, c, start[c]))
    # camera 2 held entirely (its errors stay); camera 1's principal point free, pulled back
    # from 7.1 px off to within half of that
    b = pycolmap.Reconstruction(rec)
    bundle_adjust(b, dataclasses.replace(o, principal_point_camera_ids=(1, 2)),
                  constant_camera_ids=(2,))
    np.testing.assert_array_equal(np.array(b.cameras[2].params), start[2])
    before = np.linalg.norm(_pp_of_params(b, 1, start[1]) - _pp_of_params(b, 1, truth[1]))
    after = np.linalg.norm(_pp_of(b, 1) - _pp_of_params(b, 1, truth[1]))
    assert after < 0.5 * before


def _pp_of(rec, c):
    cam = rec.cameras[c]
    return np.array([cam.principal_point_x, cam.principal_point_y])


def _pp_of_params(rec, c, params):
    return np.asarray(params)[list(rec.cameras[c].principal_point_idxs())]


def _points(rec) -> np.ndarray:
    return np.array([rec.points3D[i].xyz for i in sorted(rec.points3D)])


def _recording(monkeypatch, caps=None):
    """metric_ba.bundle_adjust recording each call's options, its start and end (the points
    and the principal points) and its result; ``caps`` {k: n}: the k-th call (0-based) stops
    after n iterations."""
    from gpsfm_colmap.estimators import metric_ba

    real = metric_ba.bundle_adjust
    calls = []

    def record(rec, options=None, **kw):
        start = dict(xyz=_points(rec), pp={c: _pp_of(rec, c) for c in rec.cameras})
        if caps and len(calls) in caps:
            options = dataclasses.replace(options, max_num_iterations=caps[len(calls)])
        out = real(rec, options, **kw)
        end = dict(xyz=_points(rec), pp={c: _pp_of(rec, c) for c in rec.cameras})
        calls.append(dict(options=options, start=start, end=end, out=out))
        return out

    monkeypatch.setattr(metric_ba, "bundle_adjust", record)
    return calls


def test_the_fixed_bundle_adjustment_starts_from_the_free_optimum(tmp_path, monkeypatch):
    """The ratio needs two optima.  From a start off both (the points moved), the free BA
    runs first; the fixed one starts where it ended, the principal point put back, so it is
    next to its own optimum: a fixed BA run first from such a start can stop on a slope that
    the free BA then descends, principal point or not (the 98-image survey once freed a
    centred principal point 11 px off that way)."""
    from gpsfm_colmap.estimators import metric_ba

    db = tmp_path / "db.db"
    make_demo_database(db, num_images=8, seed=0)
    rec = pycolmap.Reconstruction(_run(db).reconstruction)
    rng = np.random.default_rng(0)
    for point in rec.points3D.values():
        point.xyz = point.xyz + rng.normal(0.0, 0.05, 3)
    cam_ids = list(rec.cameras)
    centre = {c: _pp_of(rec, c) for c in cam_ids}
    calls = _recording(monkeypatch)
    res, after = metric_ba.check_principal_points(rec, cam_ids, metric_ba.MetricBAOptions())
    assert len(calls) == 2 and res.converged
    free, fixed = calls
    assert free["options"].refine_principal_point and not fixed["options"].refine_principal_point
    assert any(np.linalg.norm(free["end"]["pp"][c] - centre[c]) > 1e-3 for c in cam_ids)
    assert np.abs(free["end"]["xyz"] - free["start"]["xyz"]).max() > 1e-3
    np.testing.assert_array_equal(fixed["start"]["xyz"], free["end"]["xyz"])
    for c in cam_ids:
        np.testing.assert_array_equal(fixed["start"]["pp"][c], centre[c])
        np.testing.assert_array_equal(fixed["end"]["pp"][c], centre[c])
    assert res.final_cost == free["out"].final_cost
    assert res.initial_cost == fixed["out"].final_cost
    for c in cam_ids:  # the estimate (the refinement's start when freed) is the free BA's
        np.testing.assert_array_equal(res.principal_point[c], free["end"]["pp"][c])
        assert res.shift_px[c] == pytest.approx(
            np.linalg.norm(free["end"]["pp"][c] - centre[c]))
        np.testing.assert_array_equal(_pp_of(after, c), free["end"]["pp"][c])
    assert not res.free and res.statistic < res.threshold


def test_no_test_without_converged_bundle_adjustments(tmp_path, monkeypatch):
    """An off-centre principal point that the test frees (test_an_off_centre_principal_point
    _is_found) stays fixed when the free BA has not converged within the cap: without an
    optimum there is nothing to compare (the aerial surveys' BAs creep along a valley for
    75-200 iterations), and no second BA is run; nor when the fixed BA after it has not."""
    from gpsfm_colmap.estimators import metric_ba

    db = tmp_path / "db.db"
    make_demo_database(db, num_images=8, seed=0, principal_point_offset=(20, -15))
    rec = pycolmap.Reconstruction(_run(db, principal_point_min_images=0).reconstruction)
    cam_ids = list(rec.cameras)
    uncapped, _ = metric_ba.check_principal_points(rec, cam_ids, metric_ba.MetricBAOptions())
    assert uncapped.converged and uncapped.free
    calls = _recording(monkeypatch)
    res, _ = metric_ba.check_principal_points(
        rec, cam_ids, metric_ba.MetricBAOptions(principal_point_test_max_iterations=1))
    assert len(calls) == 1 and calls[0]["out"].termination == "NO_CONVERGENCE"
    assert not res.converged and not res.free and res.statistic == 0.0
    assert np.isnan(res.initial_cost)  # no fixed BA, no C0
    monkeypatch.undo()
    # the fixed BA (from the free optimum) cut short: C0 is not an optimum either
    calls = _recording(monkeypatch, caps={1: 1})
    res, _ = metric_ba.check_principal_points(rec, cam_ids, metric_ba.MetricBAOptions())
    assert len(calls) == 2 and calls[1]["out"].termination == "NO_CONVERGENCE"
    assert not res.converged and not res.free and res.statistic == 0.0


def test_the_test_needs_an_iteration():
    from gpsfm_colmap.errors import UserError

    options = MapperOptions()
    options.metric_ba.principal_point_test_max_iterations = 0
    with pytest.raises(UserError, match="principal_point_test_max_iterations must be at least"):
        options.validate()
