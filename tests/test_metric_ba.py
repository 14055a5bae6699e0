"""Metric refinement with pycolmap: building the reconstruction, BA, filtering, track completion."""

from __future__ import annotations

import shutil
import types
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap.estimators.metric_ba import (
    MetricBAOptions,
    build_reconstruction,
    metric_refinement,
)
from gpsfm_colmap.estimators.self_calibration import self_calibrate
from conftest import sha256, shared_path

NOISE_PX = 0.5


# ---------------------------------------------------------------------------------------------
# a synthetic database + truth, and the lead's reader's data structures as stand-ins


def make_scene(tmp_path: Path, n_images=15, n_points=300, per_image=False, seed=0,
               model=pycolmap.CameraModelId.SIMPLE_RADIAL, params=(1280.0, 512.0, 384.0, 0.05)):
    pycolmap.set_random_seed(seed)
    db_path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(db_path))
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = n_images if per_image else 1
    o.num_frames_per_rig = 1 if per_image else n_images
    o.num_cameras_per_rig = 1
    o.num_points3D = n_points
    o.camera_model_id = model
    o.camera_params = list(params)
    o.inlier_match_ratio = 0.9
    truth = pycolmap.synthesize_dataset(o, db)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = NOISE_PX
    pycolmap.synthesize_noise(noise, truth, db)
    w, h = 1024, 768
    cameras = {}
    for c in db.read_all_cameras():
        # what COLMAP writes without EXIF: focal 1.2·max(w, h), distortion 0, no prior
        p = np.array(c.params, dtype=float)
        p[list(c.focal_length_idxs())] = 1.2 * max(w, h)
        p[list(c.extra_params_idxs())] = 0.0
        cameras[c.camera_id] = types.SimpleNamespace(
            camera_id=c.camera_id, model=c.model.name, width=c.width, height=c.height,
            params=p, has_prior_focal_length=False)
    images = {i.image_id: types.SimpleNamespace(image_id=i.image_id, name=i.name,
                                                camera_id=i.camera_id)
              for i in db.read_all_images()}
    keypoints = {i: db.read_keypoints(i)[:, :2].astype(np.float64) for i in images}
    db.close()
    return db_path, truth, cameras, images, keypoints


def truth_arrays(truth):
    ids = np.array(sorted(truth.reg_image_ids()))
    K, R, t = [], [], []
    for i in ids:
        im = truth.images[i]
        T = im.cam_from_world()
        K.append(truth.cameras[im.camera_id].calibration_matrix())
        R.append(T.rotation.matrix())
        t.append(T.translation)
    pids = sorted(truth.points3D)
    X = np.array([truth.points3D[p].xyz for p in pids])
    oi, op, ot = [], [], []
    for j, p in enumerate(pids):
        for el in truth.points3D[p].track.elements:
            oi.append(el.image_id), op.append(el.point2D_idx), ot.append(j)
    return ids, np.array(K), np.array(R), np.array(t), X, np.array(oi), np.array(op), np.array(ot)


def rotation_error_deg(rec, truth):
    """Max over images of the rotation error after the best global rotation alignment."""
    ids = sorted(truth.reg_image_ids())
    Re = np.array([rec.image(i).cam_from_world().rotation.matrix() for i in ids])
    Rt = np.array([truth.image(i).cam_from_world().rotation.matrix() for i in ids])
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", Re, Rt))
    Ra = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    E = Re @ Ra @ np.swapaxes(Rt, 1, 2)
    return float(np.degrees(np.arccos(np.clip((np.trace(E, axis1=1, axis2=2) - 1) / 2, -1,
                                              1))).max())


# ---------------------------------------------------------------------------------------------


def test_build_reconstruction_matches_database_and_round_trips(tmp_path):
    db_path, truth, cameras, images, keypoints = make_scene(tmp_path, n_images=8, n_points=100)
    ids, K, R, t, X, oi, op, ot = truth_arrays(truth)
    X = X.copy()
    X[5] = np.nan  # a track without a point is skipped
    rec = build_reconstruction(cameras, images, keypoints, ids, K, R, t, X, oi, op, ot)
    assert rec.num_cameras() == len(cameras) and rec.num_reg_images() == len(ids)
    assert rec.num_points3D() == len(X) - 1
    assert not rec.exists_point3D(6) and rec.exists_point3D(1) and rec.exists_point3D(len(X))
    for i in ids:
        im = rec.image(int(i))
        assert im.name == images[i].name and im.camera_id == images[i].camera_id
        assert im.num_points2D() == len(keypoints[i])  # all keypoints, database indices
        np.testing.assert_allclose(im.points2D[7].xy, keypoints[i][7])
    cam = rec.camera(1)
    assert cam.model_name == "SIMPLE_RADIAL"
    assert cam.params[0] == pytest.approx(1280.0) and cam.params[3] == 0.0
    assert (cam.principal_point_x, cam.principal_point_y) == (512.0, 384.0)
    # point j+1 sees exactly the truth's track of point j; errors at the noise level (the truth
    # has distortion 0.05 and the build has none, so only near the image centre it is exact)
    pids = sorted(truth.points3D)
    el = sorted((e.image_id, e.point2D_idx) for e in rec.point3D(1).track.elements)
    assert el == sorted((e.image_id, e.point2D_idx) for e in truth.points3D[pids[0]].track.elements)
    out = tmp_path / "model"
    out.mkdir()
    rec.write(str(out))
    back = pycolmap.Reconstruction(str(out))
    assert sorted(back.reg_image_ids()) == sorted(ids.tolist())
    assert back.point3D_ids() == rec.point3D_ids()
    assert {i: back.image(i).name for i in back.reg_image_ids()} == {
        int(i): images[i].name for i in ids}
    assert back.compute_num_observations() == rec.compute_num_observations()


def test_build_reconstruction_duplicates_and_pinhole(tmp_path):
    db_path, truth, cameras, images, keypoints = make_scene(
        tmp_path, n_images=5, n_points=50, model=pycolmap.CameraModelId.PINHOLE,
        params=(1300.0, 1300.0, 500.0, 380.0))
    ids, K, R, t, X, oi, op, ot = truth_arrays(truth)
    K = K.copy()
    K[:, 0, 0] *= 1.01  # fx ≠ fy after self-calibration noise: the camera gets the mean
    # track 0 also claims track 1's keypoint in image oi[0]: the wrong observation must lose
    # both the (track 0, image) duplicate and the keypoint conflict
    first1 = np.flatnonzero((ot == 1) & (oi == oi[0]))[0]
    oi2 = np.append(oi, oi[0])
    op2 = np.append(op, op[first1])
    ot2 = np.append(ot, 0)
    rec = build_reconstruction(cameras, images, keypoints, ids, K, R, t, X, oi2, op2, ot2)
    assert rec.camera(1).model_name == "PINHOLE"
    f = rec.camera(1).params[:2]
    assert f[0] == f[1] == pytest.approx(1300 * 1.005)
    assert rec.camera(1).params[2] == 500.0
    track0 = [(e.image_id, e.point2D_idx) for e in rec.point3D(1).track.elements]
    assert (oi[0], op[first1]) not in track0 and (oi[0], op[0]) in track0
    track1 = [(e.image_id, e.point2D_idx) for e in rec.point3D(2).track.elements]
    assert (oi[0], op[first1]) in track1
    assert rec.is_valid() if hasattr(rec, "is_valid") else True


def test_metric_refinement_recovers_truth(tmp_path):
    """Perturbed truth (focal +3 %, 0.3° rotations, 2 cm positions and points, distortion 0,
    20 % of observations left out) → BA + completion against a copy of the database."""
    db_path, truth, cameras, images, keypoints = make_scene(tmp_path)
    ids, K, R, t, X, oi, op, ot = truth_arrays(truth)
    rng = np.random.default_rng(0)
    K = K.copy()
    K[:, :2, :2] *= 1.03
    R = np.array([pycolmap.Rotation3d(rng.normal(scale=np.radians(0.3), size=3)).matrix() @ r
                  for r in R])
    t = t + rng.normal(scale=0.02, size=t.shape)
    X = X + rng.normal(scale=0.02, size=X.shape)
    keep = rng.random(len(oi)) > 0.2
    rec = build_reconstruction(cameras, images, keypoints, ids, K, R, t, X,
                               oi[keep], op[keep], ot[keep])
    assert rec.compute_mean_reprojection_error() > 5.0
    digest = sha256(db_path)
    copy = tmp_path / "copy.db"
    shutil.copy(db_path, copy)
    info = metric_refinement(rec, MetricBAOptions(), str(copy))
    assert sha256(db_path) == digest

    f = rec.camera(1).params[0]
    assert abs(f / 1280.0 - 1) < 0.005
    assert rec.camera(1).params[3] == pytest.approx(0.05, abs=0.01)
    err = info["final"]["mean_reprojection_error"]
    truth.update_point_3d_errors()
    assert err <= truth.compute_mean_reprojection_error() + 0.05  # at the noise level
    assert 0.3 < err < 0.8
    assert rotation_error_deg(rec, truth) < 0.05
    # the left-out observations came back
    assert info["final"]["num_observations"] > 0.97 * len(oi)
    assert info["final"]["num_observations"] > info["initial"]["num_observations"]
    assert info["rounds"][0]["ba"].final_cost < info["rounds"][0]["ba"].initial_cost
    out = tmp_path / "model"
    out.mkdir()
    rec.write(str(out))
    back = pycolmap.Reconstruction(str(out))
    assert sorted(back.reg_image_ids()) == sorted(ids.tolist())
    assert back.num_points3D() == rec.num_points3D()
    assert back.camera(1).params[0] == pytest.approx(f)


def test_metric_refinement_filters_outliers_without_database(tmp_path):
    db_path, truth, cameras, images, keypoints = make_scene(tmp_path, n_images=10, n_points=200)
    ids, K, R, t, X, oi, op, ot = truth_arrays(truth)
    rng = np.random.default_rng(1)
    # 3 % of observations point at a wrong keypoint (a gross outlier)
    bad = rng.random(len(op)) < 0.03
    op = op.copy()
    op[bad] = (op[bad] + 37) % np.array([len(keypoints[i]) for i in oi[bad]])
    rec = build_reconstruction(cameras, images, keypoints, ids, K * [[[1.02], [1.02], [1]]],
                               R, t, X, oi, op, ot)
    info = metric_refinement(rec, MetricBAOptions(num_rounds=2))
    assert sum(r["filtered_observations"] for r in info["rounds"]) > 0
    kept = {(e.image_id, e.point2D_idx, pid) for pid, p in rec.points3D.items()
            for e in p.track.elements}
    n_bad_left = sum((int(i), int(p), int(j) + 1) in kept
                     for i, p, j in zip(oi[bad], op[bad], ot[bad]))
    assert n_bad_left <= 0.02 * bad.sum()
    assert len(kept) > 0.9 * len(oi)
    assert info["final"]["mean_reprojection_error"] < 0.8
    assert abs(rec.camera(1).params[0] / 1280 - 1) < 0.005


def test_self_calibration_then_metric_refinement(tmp_path):
    """The chain of this stage: projective cameras (truth · random H, DLT-noisy) and points →
    self_calibrate → build_reconstruction → metric_refinement → focal within 0.5 %."""
    db_path, truth, cameras, images, keypoints = make_scene(
        tmp_path, n_images=12, n_points=250, per_image=True, seed=3,
        model=pycolmap.CameraModelId.SIMPLE_PINHOLE, params=(1500.0, 512.0, 384.0))
    ids, K, R, t, X, oi, op, ot = truth_arrays(truth)
    rng = np.random.default_rng(2)
    H0 = rng.normal(size=(4, 4))
    P = K @ np.concatenate([R, t[:, :, None]], axis=2) @ H0
    P = P * (1 + 1e-3 * rng.normal(size=P.shape))  # small perturbation of the cameras
    Xp = np.hstack([X, np.ones((len(X), 1))]) @ np.linalg.inv(H0).T
    sizes = np.array([[1024, 768]] * len(ids), float)
    cam_index = np.array([sorted(cameras).index(images[i].camera_id) for i in ids])
    row = {int(i): k for k, i in enumerate(ids)}
    sc = self_calibrate(P, Xp, None, sizes, cam_index, None,
                        obs_image_index=np.array([row[i] for i in oi]), obs_point_index=ot)
    assert sc.info["cheirality_fraction"] == 1.0
    rec = build_reconstruction(cameras, images, keypoints, ids, sc.K, sc.R, sc.t, sc.X,
                               oi, op, ot)
    info = metric_refinement(rec, MetricBAOptions(num_rounds=2))
    f = np.array([rec.camera(c).params[0] for c in sorted(cameras)])
    # per-image focal lengths from 12 images at 0.5 px noise are only known to ~0.3 %: compare
    # with the optimum the same refinement reaches from the truth, and loosely with the truth
    rec_truth = build_reconstruction(cameras, images, keypoints, ids, K, R, t, X, oi, op, ot)
    metric_refinement(rec_truth, MetricBAOptions(num_rounds=2))
    f_opt = np.array([rec_truth.camera(c).params[0] for c in sorted(cameras)])
    np.testing.assert_allclose(f, f_opt, rtol=1e-4)
    assert np.max(np.abs(f / 1500.0 - 1)) < 0.01
    assert info["final"]["mean_reprojection_error"] < 0.8
    assert rotation_error_deg(rec, truth) < 0.1
    assert info["final"]["num_points3D"] > 0.95 * len(X)


def test_invalid_inputs(tmp_path):
    db_path, truth, cameras, images, keypoints = make_scene(tmp_path, n_images=4, n_points=30)
    ids, K, R, t, X, oi, op, ot = truth_arrays(truth)
    with pytest.raises(ValueError):
        build_reconstruction(cameras, images, keypoints, ids, K[:2], R, t, X, oi, op, ot)
    rec = build_reconstruction(cameras, images, keypoints, ids, K, R, t, X, oi[:0], op[:0],
                               ot[:0])
    with pytest.raises(ValueError):
        metric_refinement(rec)
    rec = build_reconstruction(cameras, images, keypoints, ids, K, R, t, X, oi, op, ot)
    with pytest.raises(ValueError):
        metric_refinement(rec, MetricBAOptions(loss="nope"))


# ---------------------------------------------------------------------------------------------
# real data: Strecha Herz-Jesus-P8 (SIFT matches of the shared database, ground-truth poses)

def test_strecha_self_calibration_and_metric_refinement(tmp_path):
    """gt poses + the database's matches → tracks; projective cameras gt·H → self-calibration
    with the database's camera (SIMPLE_RADIAL, default focal 3686 px, principal point at the
    centre although the truth's is 16 px off) → metric refinement: focal within 0.5 % of the
    truth's (fx + fy) / 2, reprojection error ≤ 0.5 px, the user's database untouched."""
    scene = shared_path("strecha", "Herz-Jesus-P8")
    shared_path("strecha", "Herz-Jesus-P8", "database.db")  # skips unless both are there
    shared_path("strecha", "Herz-Jesus-P8", "gt", "cameras.txt")
    from gpsfm_colmap.estimators.reference import triangulate_from_database

    digest = sha256(scene / "database.db")
    copy = tmp_path / "copy.db"
    shutil.copy(scene / "database.db", copy)
    db = pycolmap.Database.open(str(copy))
    cameras = {c.camera_id: types.SimpleNamespace(
        camera_id=c.camera_id, model=c.model.name, width=c.width, height=c.height,
        params=np.array(c.params), has_prior_focal_length=c.has_prior_focal_length)
        for c in db.read_all_cameras()}
    images = {i.image_id: types.SimpleNamespace(image_id=i.image_id, name=i.name,
                                                camera_id=i.camera_id)
              for i in db.read_all_images()}
    keypoints = {i: db.read_keypoints(i)[:, :2].astype(np.float64) for i in images}
    db.close()
    assert len(cameras) == 1 and cameras[1].params[0] == pytest.approx(1.2 * 3072)

    gt = pycolmap.Reconstruction(str(scene / "gt"))
    by_name = {im.name: im for im in gt.images.values()}
    ids = np.array(sorted(images))
    K = np.array([gt.cameras[by_name[images[i].name].camera_id].calibration_matrix()
                  for i in ids])
    T = [by_name[images[i].name].cam_from_world() for i in ids]
    R = np.array([x.rotation.matrix() for x in T])
    t = np.array([x.translation for x in T])
    empty = np.zeros(0, dtype=int)
    tracks = build_reconstruction(cameras, images, keypoints, ids, K, R, t, np.zeros((0, 3)),
                                  empty, empty, empty)
    triangulate_from_database(tracks, str(copy))
    pycolmap.ObservationManager(tracks).filter_all_points3D(4.0, 1.5)
    pids = sorted(tracks.points3D)
    assert len(pids) > 3000
    X = np.array([tracks.points3D[p].xyz for p in pids])
    obs = np.array([(e.image_id, e.point2D_idx, j) for j, p in enumerate(pids)
                    for e in tracks.points3D[p].track.elements])
    oi, op, ot = obs.T

    rng = np.random.default_rng(0)
    H0 = rng.normal(size=(4, 4))
    P = K @ np.concatenate([R, t[:, :, None]], axis=2) @ H0
    Xp = np.hstack([X, np.ones((len(X), 1))]) @ np.linalg.inv(H0).T
    row = {int(i): k for k, i in enumerate(ids)}
    sizes = np.array([[3072.0, 2048.0]] * len(ids))
    pp = np.array([cameras[1].params[1:3]] * len(ids))
    sc = self_calibrate(P, Xp, pp, sizes, np.zeros(len(ids), int), np.array([np.nan]),
                        obs_image_index=np.array([row[i] for i in oi]), obs_point_index=ot)
    f_true = 0.5 * (2759.48 + 2764.16)
    assert abs(sc.focal[0] / f_true - 1) < 0.02

    rec = build_reconstruction(cameras, images, keypoints, ids, sc.K, sc.R, sc.t, sc.X,
                               oi, op, ot)
    copy2 = tmp_path / "copy2.db"
    shutil.copy(scene / "database.db", copy2)
    info = metric_refinement(rec, MetricBAOptions(), str(copy2))
    assert rec.num_reg_images() == len(ids)
    assert abs(rec.camera(1).params[0] / f_true - 1) < 0.005
    assert info["final"]["mean_reprojection_error"] <= 0.5
    assert sha256(scene / "database.db") == digest


def test_image_with_too_few_observations_is_deregistered(tmp_path):
    db_path, truth, cameras, images, keypoints = make_scene(tmp_path, n_images=8, n_points=100)
    ids, K, R, t, X, oi, op, ot = truth_arrays(truth)
    keep = (oi != ids[3]) | (ot < 5)  # image ids[3] keeps only 5 observations
    rec = build_reconstruction(cameras, images, keypoints, ids, K, R, t, X,
                               oi[keep], op[keep], ot[keep])
    info = metric_refinement(rec)
    assert info["deregistered_image_ids"] == [int(ids[3])]
    assert rec.num_reg_images() == len(ids) - 1 and not rec.image(int(ids[3])).has_pose
    assert info["final"]["mean_reprojection_error"] < 0.8
    out = tmp_path / "model"
    out.mkdir()
    rec.write(str(out))
    assert pycolmap.Reconstruction(str(out)).num_reg_images() == len(ids) - 1
