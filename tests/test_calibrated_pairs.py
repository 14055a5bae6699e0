"""Near-planar pairs' F from their essential matrix once the cameras are known
(estimators.calibrated_pairs, controllers.component.calibrated_problem), and the calibration
taken from the database's focal-length priors (controllers.partitioned.prior_calibration)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap.estimators.calibrated_pairs import CalibratedPairsOptions, calibrated_fundamental


def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = _skew(axis)
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _near_planar_pair(seed: int, n: int = 400, relief: float = 0.01):
    """Two oblique views of points on a plane with ``relief`` (relative to the distance) of
    height: x1, x2 (n, 2) pixels with 1 px noise, the pycolmap camera, the true F
    (x2ᵀ F x1 = 0)."""
    rng = np.random.default_rng(seed)
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=1200, height=900,
                          params=[1000.0, 600.0, 450.0])
    K = cam.calibration_matrix()
    X = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(-relief, relief, n) * 10 + 10.0]
    R1, t1 = _rotation([1, 0.2, 0], 0.15), np.zeros(3)
    R2 = _rotation([0.3, 1, 0.1], 0.12) @ R1
    t2 = np.array([-1.5, 0.2, 0.1])
    x = [(X @ R.T + t) @ K.T for R, t in ((R1, t1), (R2, t2))]
    x1, x2 = (p[:, :2] / p[:, 2:] + rng.normal(0, 1.0, (n, 2)) for p in x)
    R, t = R2 @ R1.T, t2 - R2 @ R1.T @ t1
    F = np.linalg.inv(K).T @ _skew(t) @ R @ np.linalg.inv(K)
    return x1, x2, cam, F / np.linalg.norm(F)


def _epipole_error(F, F_true, K):
    """Angle (degrees) between the right epipoles' viewing rays."""
    def ray(F):
        e = np.linalg.svd(F)[2][-1]
        r = np.linalg.solve(K, e)
        return r / np.linalg.norm(r)
    return np.degrees(np.arccos(min(1.0, abs(ray(F) @ ray(F_true)))))


def test_a_near_planar_pair_gets_its_epipole_from_the_essential_matrix():
    """On near-planar points the 7/8-point F's epipole is far off; the one from E is not."""
    from_E, from_F = [], []
    for seed in range(8):
        x1, x2, cam, F_true = _near_planar_pair(seed)
        K = cam.calibration_matrix()
        F = calibrated_fundamental(x1, x2, cam, cam, seed=seed)
        assert F is not None and np.isclose(np.linalg.norm(F), 1.0)
        h1, h2 = np.c_[x1, np.ones(len(x1))], np.c_[x2, np.ones(len(x2))]
        Fx1, Ftx2 = h1 @ F.T, h2 @ F
        sampson = np.einsum("ij,ij->i", h2, Fx1) ** 2 / (
            Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)
        assert np.sqrt(np.median(sampson)) < 1.5   # fits the matches (1 px noise)
        from_E.append(_epipole_error(F, F_true, K))
        ransac = pycolmap.RANSACOptions()
        ransac.max_error = 4.0
        ransac.random_seed = seed
        r = pycolmap.estimate_fundamental_matrix(x1, x2, ransac)
        from_F.append(_epipole_error(np.asarray(r["F"]), F_true, K))
    assert np.median(from_E) < 2.0
    assert np.median(from_F) > 3 * np.median(from_E)


def test_too_few_or_mismatched_points_give_none():
    x1, x2, cam, _ = _near_planar_pair(0, n=40)
    assert calibrated_fundamental(x1[:4], x2[:4], cam, cam) is None
    assert calibrated_fundamental(x1, x2[:20], cam, cam) is None
    rng = np.random.default_rng(1)  # unrelated points: no E keeps half of them
    assert calibrated_fundamental(rng.uniform(0, 900, (200, 2)), rng.uniform(0, 900, (200, 2)),
                                  cam, cam, CalibratedPairsOptions(max_error_px=1.0)) is None


@pytest.fixture(scope="module")
def survey_front(tmp_path_factory):
    """A 30-image survey of near-planar terrain (a third of its pairs planar) read by the
    mapper's front end, with its truth."""
    from gpsfm_colmap.controllers.front_end import run_front_end, select_components
    from gpsfm_colmap.controllers.mapper import MapperOptions
    from gpsfm_colmap.controllers.plan import RunPlan
    from gpsfm_colmap.evaluation.survey import SurveyConfig, make_survey
    from gpsfm_colmap.log import StageTimer

    d = tmp_path_factory.mktemp("survey")
    make_survey(SurveyConfig(n_images=30, seed=1, descriptors=False), d / "database.db",
                d / "gt", log=None)
    options = RunPlan.resolve(MapperOptions(num_threads=1)).options
    front = run_front_end(d / "database.db", options, StageTimer())
    comps, _ = select_components(front.graph, front.data, options)
    return front, front.graph.subgraph(comps[0]), options, pycolmap.Reconstruction(d / "gt")


def test_only_the_planar_pairs_take_the_calibrated_f(survey_front):
    """``calibrated_problem`` replaces the F of the planar pairs only, in the paper's
    convention (x_iᵀ F_ij x_j = 0), and the new F's epipoles are nearer the truth's."""
    from gpsfm_colmap.controllers.component import calibrated_problem, component_problem
    from gpsfm_colmap.controllers.finish import ComponentInputs

    front, graph, options, gt = survey_front
    inputs = ComponentInputs(front.data, front.tracks, front.F, front.down_weighted, None)
    problem = component_problem(inputs, graph, options)
    cam_id = next(iter(front.data.cameras))
    true_params = np.array(gt.cameras[next(iter(gt.cameras))].params)
    rebuilt = calibrated_problem(problem, graph, inputs, {cam_id: true_params},
                                 CalibratedPairsOptions())
    assert rebuilt is not None and rebuilt.F_hat is not problem.F_hat
    index = {int(i): k for k, i in enumerate(problem.image_ids)}
    by_name = {im.name: im for im in gt.images.values()}
    K = gt.cameras[next(iter(gt.cameras))].calibration_matrix()
    changed = err_old = err_new = 0
    for p in graph.pairs:
        key = (index[p.image_id1], index[p.image_id2])
        old, new = problem.F_hat[key], rebuilt.F_hat[key]
        if p.config not in (4, 6):
            assert new is old
            continue
        changed += 1
        assert np.isclose(np.linalg.norm(new), np.linalg.norm(old)) and np.sum(new * old) > 0
        m = p.matches.astype(int)
        xi = np.c_[front.data.keypoints[p.image_id1][m[:, 0]], np.ones(len(m))]
        xj = np.c_[front.data.keypoints[p.image_id2][m[:, 1]], np.ones(len(m))]
        # x_iᵀ F_ij x_j = 0 with i the pair's first image: small algebraic residuals
        r = np.abs(np.einsum("ki,ij,kj->k", xi, new / np.linalg.norm(new), xj))
        assert np.median(r) < 0.05 * np.median(np.abs(np.einsum(
            "ki,ij,kj->k", xi, new / np.linalg.norm(new), xj[::-1])))
        a = by_name[front.data.images[p.image_id1].name].cam_from_world()
        b = by_name[front.data.images[p.image_id2].name].cam_from_world()
        rel = b * a.inverse()   # cam2_from_cam1
        F_true = np.linalg.inv(K).T @ _skew(rel.translation) @ rel.rotation.matrix() \
            @ np.linalg.inv(K)
        err_old += _epipole_error(old.T, F_true, K)   # (COLMAP's convention: x2ᵀ F x1)
        err_new += _epipole_error(new.T, F_true, K)
    assert changed >= 10
    assert err_new < 0.5 * err_old


def test_no_calibration_for_a_camera_changes_nothing(survey_front):
    from gpsfm_colmap.controllers.component import calibrated_problem, component_problem
    from gpsfm_colmap.controllers.finish import ComponentInputs

    front, graph, options, _ = survey_front
    inputs = ComponentInputs(front.data, front.tracks, front.F, front.down_weighted, None)
    problem = component_problem(inputs, graph, options)
    assert calibrated_problem(problem, graph, inputs, {999: np.array([1000.0, 600, 450, 0])},
                              CalibratedPairsOptions()) is None


def test_focal_priors_calibrate_every_cluster_the_first_too(tmp_path):
    """With a focal-length prior on the camera, the priors are the component's calibration
    before any cluster runs: every cluster, the first too, is upgraded with them and holds
    them; the merged model refines them."""
    from gpsfm_colmap.controllers.demo import make_demo_database
    from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper
    from gpsfm_colmap.evaluation import compare_to_ground_truth
    from gpsfm_colmap.processors.partition import PartitionOptions

    truth = make_demo_database(tmp_path / "database.db", num_images=24, seed=0)
    prior = np.array([1280.0 * 1.01, 512.0, 384.0, 0.0])
    db = pycolmap.Database.open(str(tmp_path / "database.db"))
    try:
        for cam in db.read_all_cameras():
            cam.params, cam.has_prior_focal_length = prior, True
            db.update_camera(cam)
    finally:
        db.close()
    options = MapperOptions(cluster_workers=1, num_threads=1, partition=PartitionOptions(
        leaf_max_num_images=8, image_overlap=6))
    result = run_mapper(tmp_path / "database.db", options)
    (m,) = result.models
    assert len(m.clusters) == 3 and all(c is not None for c in m.clusters)
    for c in m.clusters:
        assert c.self_calibration is None
        assert c.upgrade.candidates[0].method.startswith("known calibration")
        for cam in c.reconstruction.cameras.values():
            assert np.array_equal(cam.params, prior)
    assert "self-calibration" not in result.cluster_times
    merged = np.array(next(iter(m.reconstruction.cameras.values())).params)
    assert not np.array_equal(merged, prior)   # refined once, on the merged model
    acc = compare_to_ground_truth(m.reconstruction, truth)
    assert acc["registered"] == 24 and acc["rot_median_deg"] < 0.2
    assert acc["focal_median_rel"] < 0.005     # nearer the truth than the 1 % prior
