"""Verification of a model against its verified pairs: right models pass, misplaced, twisted
and folded cameras fail, and the mapper never returns or writes a failed model as a success."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap.controllers.demo import make_demo_database
from gpsfm_colmap.controllers.mapper import MapperOptions, reconstruct
from gpsfm_colmap.errors import UnverifiedModelError
from gpsfm_colmap.estimators.metric_ba import MetricBAOptions
from gpsfm_colmap.evaluation import compare_to_ground_truth
from gpsfm_colmap.io.database import read_database, write_sanitized_copy
from gpsfm_colmap.processors.model_repair import verify_and_repair
from gpsfm_colmap.processors.verification import VerificationOptions, verified_images, verify_model
from conftest import sha256


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("verify")
    truth = make_demo_database(d / "database.db", num_images=12, num_points=800, seed=5)
    return d / "database.db", truth, read_database(d / "database.db")


def _copy(rec):
    return pycolmap.Reconstruction(rec)


def _set_pose(rec, image_id, R, t):
    im = rec.image(image_id)
    rec.frame(im.frame_id).set_cam_from_world(
        im.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R), np.asarray(t, float)))


def _pose(rec, image_id):
    p = rec.image(image_id).cam_from_world()
    return p.rotation.matrix(), np.asarray(p.translation)


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)
                                / np.linalg.norm(axis)).as_matrix()


def test_true_model_passes(scene):
    _, truth, data = scene
    v = verify_model(truth, data.pairs, data.keypoints)
    assert v.passed
    assert v.model_agreement > 0.95
    assert not v.disagreeing_pairs
    assert not v.misfit_image_ids
    assert len(v.images) == truth.num_reg_images()
    # the true cameras explain each image's pairs as well as the pairs' own F's do
    assert max(im.misfit_ratio for im in v.images.values()) < 1.2


def test_misplaced_camera_fails_and_is_named(scene):
    _, truth, data = scene
    rec = _copy(truth)
    bad = sorted(rec.reg_image_ids())[3]
    R, t = _pose(rec, bad)
    _set_pose(rec, bad, _rot([0, 1, 0], 25) @ R, t)
    v = verify_model(rec, data.pairs, data.keypoints)
    assert not v.passed
    assert v.failed_image_ids == [bad]
    assert v.model_supported  # the rest of the model is right: the image is to be re-placed
    assert data.images[bad].name in v.describe({i: im.name for i, im in data.images.items()})


def test_twisted_camera_fails_on_cheirality(scene):
    """Turned 180° about the baseline with one neighbour: its epipolar geometry still holds,
    only the points behind it show the error."""
    _, truth, data = scene
    rec = _copy(truth)
    ids = sorted(rec.reg_image_ids())
    a, b = ids[0], ids[1]
    Ra, ta = _pose(rec, a)
    Rb, tb = _pose(rec, b)
    ca, cb = -Ra.T @ ta, -Rb.T @ tb
    # rotate camera b by 180° about the baseline (in the world frame) through its own centre
    Rw = _rot(cb - ca, 180)
    Rb2 = Rb @ Rw.T
    _set_pose(rec, b, Rb2, -Rb2 @ cb)
    v = verify_model(rec, [p for p in data.pairs if {p.image_id1, p.image_id2} == {a, b}],
                     data.keypoints, VerificationOptions(min_pair_matches=1))
    (check,) = v.pairs
    assert check.epipolar_agreement > 0.9   # F is satisfied ...
    assert check.agreement < 0.1            # ... but the points lie behind a camera
    assert check.twisted
    full = verify_model(rec, data.pairs, data.keypoints)
    assert b in full.failed_image_ids


def test_folded_half_fails(scene):
    """Half of the cameras turned rigidly about the model's centre: each half is consistent on
    its own, the pairs across the fold disagree, the smaller half fails."""
    _, truth, data = scene
    rec = _copy(truth)
    ids = sorted(rec.reg_image_ids())
    centres = np.array([rec.image(i).projection_center() for i in ids])
    c0 = centres.mean(axis=0)
    fold = ids[:5]
    Rf = _rot([1, 0, 0], 40)
    for i in fold:
        R, t = _pose(rec, i)
        c = -R.T @ t
        c_new = Rf @ (c - c0) + c0
        R_new = R @ Rf.T
        _set_pose(rec, i, R_new, -R_new @ c_new)
    v = verify_model(rec, data.pairs, data.keypoints)
    assert not v.passed
    assert set(v.failed_image_ids) == set(fold)


def test_model_wrong_everywhere_is_not_supported(scene):
    _, truth, data = scene
    rec = _copy(truth)
    rng = np.random.default_rng(0)
    for i in rec.reg_image_ids():
        R, t = _pose(rec, i)
        _set_pose(rec, i, _rot(rng.normal(size=3), 60) @ R, t + rng.normal(size=3))
    v = verify_model(rec, data.pairs, data.keypoints)
    assert not v.model_supported
    assert v.model_agreement < 0.5


def test_verified_images_need_linked_triplets():
    # two triangles sharing an edge, and a third one linked to them by one vertex only
    edges = [(1, 2), (2, 3), (1, 3), (3, 4), (2, 4), (4, 5), (5, 6), (4, 6)]
    assert verified_images(edges) == {1, 2, 3, 4}
    assert verified_images([(1, 2), (2, 3)]) == set()


def test_misplaced_image_is_placed_again(scene, tmp_path):
    db, truth, data = scene
    rec = reconstruct(db)[0]
    bad = sorted(rec.reg_image_ids())[5]
    R, t = _pose(rec, bad)
    _set_pose(rec, bad, _rot([0, 0, 1], 30) @ R, t)
    assert compare_to_ground_truth(rec, truth)["rot_max_deg"] > 20
    copy = write_sanitized_copy(data, tmp_path / "database.db")
    stage = verify_and_repair(rec, data.pairs, data, np.array(sorted(data.images)), copy,
                              MetricBAOptions(), MapperOptions().verification,
                              MapperOptions().register_min_inliers)
    assert not stage.first.passed and stage.first.failed_image_ids == [bad]
    assert stage.replaced_image_ids == [bad]
    assert stage.passed
    acc = compare_to_ground_truth(rec, truth)
    assert acc["registered"] == 12
    assert acc["rot_max_deg"] < 1.0


def test_failed_model_is_not_written_and_exits_3(scene, tmp_path):
    db, _, _ = scene
    before = sha256(db)
    # a threshold no match can meet: every pair disagrees with the model
    strict = MapperOptions(verification=VerificationOptions(max_epipolar_error_px=1e-9))
    with pytest.raises(UnverifiedModelError, match="failed verification") as err:
        reconstruct(db, output_path=tmp_path / "a", options=strict)
    assert not any((tmp_path / "a").iterdir())
    # nothing returned as a success; the failed model's images are reported as not placed
    assert err.value.models == {}
    (m,) = err.value.result.models
    assert not m.written
    assert all(err.value.result.unplaced[i] == "its model failed verification and was not "
               "written" for i in m.reconstruction.reg_image_ids())
    from gpsfm_colmap.report import images_not_placed

    assert set(images_not_placed(err.value.result)) >= set(m.reconstruction.reg_image_ids())
    cmd = [sys.executable, "-m", "gpsfm_colmap", "mapper", "--database_path", str(db),
           "--output_path", str(tmp_path / "b"), "--verify_max_epipolar_error", "1e-9"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 3, r.stderr[-2000:]
    assert "failed verification" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "b" / "0").exists()
    r = subprocess.run(cmd[:-2] + ["--output_path", str(tmp_path / "c"),
                                   "--verify_max_epipolar_error", "1e-9",
                                   "--write_unverified", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 3, r.stderr[-2000:]
    assert pycolmap.Reconstruction(str(tmp_path / "c" / "0")).num_reg_images() == 12
    assert sha256(db) == before


def test_strong_pair_that_disagrees_fails_the_model(scene):
    """A pair as strong as its images' best whose matches the model misses by a few pixels
    fails the model (a bent model: the pair is right, the cameras are not); the same pair with
    wrong matches (far from every epipolar line: the pair is wrong, not the model) does not,
    and neither does a weak pair that disagrees."""
    import dataclasses

    _, truth, data = scene
    rng = np.random.default_rng(0)
    p0 = max(data.pairs, key=lambda p: p.num_inliers)
    a, b = p0.image_id1, p0.image_id2
    n_b = len(data.keypoints[b])
    # image b's keypoints twice: the second copy shifted by 12 px in x and y, seen only by p0
    kp = dict(data.keypoints)
    kp[b] = np.concatenate([data.keypoints[b], data.keypoints[b] + 12.0])

    def check(matches):
        pairs = [dataclasses.replace(p, matches=matches.astype(np.uint32)) if p is p0 else p
                 for p in data.pairs]
        return verify_model(truth, pairs, kp)

    bent = check(np.c_[p0.matches[:, 0], p0.matches[:, 1] + n_b])
    assert not bent.passed and not bent.failed_image_ids
    assert [(c.image_id1, c.image_id2) for c in bent.strong_disagreeing_pairs] == [(a, b)]
    assert {a, b} <= set(bent.suspect_image_ids)
    wrong = check(np.c_[p0.matches[:, 0], rng.integers(0, n_b, p0.num_inliers)])
    assert wrong.passed and not wrong.strong_disagreeing_pairs
    weak = check(np.c_[p0.matches[:20, 0], p0.matches[:20, 1] + n_b])
    assert weak.passed and len(weak.disagreeing_pairs) == 1


def _rolled(rec, image_id, deg):
    """``rec`` with ``image_id`` turned by ``deg`` about its optical axis."""
    R, t = _pose(rec, image_id)
    _set_pose(rec, image_id, _rot([0, 0, 1], deg) @ R, t)
    return rec


def test_bent_image_is_misfit(scene):
    """An image turned by 2° keeps every pair within the epipolar threshold (no pair
    disagrees, it is in verified triplets) but the model explains its pairs several times worse
    than the pairs' own F's: misfit, a suspect, and the model does not pass.  At 1° it is
    within the tolerance."""
    _, truth, data = scene
    bad = sorted(truth.reg_image_ids())[5]
    names = {i: im.name for i, im in data.images.items()}
    v = verify_model(_rolled(_copy(truth), bad, 2.0), data.pairs, data.keypoints)
    assert not v.failed_image_ids and v.images[bad].disagreement == 0.0
    assert v.misfit_image_ids == [bad]
    assert v.images[bad].misfit_ratio > 2.5
    assert not v.passed and v.model_supported
    assert bad in v.suspect_image_ids
    assert names[bad] in v.describe(names) and "bent" in v.describe(names)
    assert verify_model(_rolled(_copy(truth), bad, 1.0), data.pairs, data.keypoints).passed


def test_misfit_needs_the_pairs_own_F(scene):
    """Without the pairs' F's there is nothing to compare with: no image is misfit."""
    import dataclasses

    _, truth, data = scene
    bad = sorted(truth.reg_image_ids())[5]
    pairs = [dataclasses.replace(p, F=None) for p in data.pairs]
    v = verify_model(_rolled(_copy(truth), bad, 2.0), pairs, data.keypoints)
    assert not v.misfit_image_ids
    assert np.isnan(v.images[bad].misfit_ratio)


def test_misfit_image_is_placed_again(scene, tmp_path):
    db, truth, data = scene
    rec = reconstruct(db)[0]
    bad = sorted(rec.reg_image_ids())[5]
    _rolled(rec, bad, 2.0)
    copy = write_sanitized_copy(data, tmp_path / "database.db")
    stage = verify_and_repair(rec, data.pairs, data, np.array(sorted(data.images)), copy,
                              MetricBAOptions(), MapperOptions().verification,
                              MapperOptions().register_min_inliers)
    assert stage.first.misfit_image_ids == [bad] and not stage.first.failed_image_ids
    # (its neighbours in strong pairs it bends are suspects too, and placed again with it)
    assert bad in stage.replaced_image_ids
    assert set(stage.replaced_image_ids) == set(stage.first.suspect_image_ids)
    assert stage.passed
    acc = compare_to_ground_truth(rec, truth)
    assert acc["registered"] == 12
    assert acc["rot_max_deg"] < 0.5


def test_castle_with_repair_is_right_or_flagged():
    """castle-P30 with the projective repair on and one thread (deterministic): the repair
    bends three consecutive images (0020–0022, 2–16° off) that the verification's per-image
    triplet and agreement tests pass at 96 %; the misfit test must catch them.  The mapper
    either returns a model whose every image is within 2° of the truth, or flags it."""
    from conftest import shared_path

    db = shared_path("strecha", "castle-P30", "database.db")
    gt = pycolmap.Reconstruction(str(shared_path("strecha", "castle-P30", "gt")))
    before = sha256(db)
    options = MapperOptions(num_threads=1)
    options.projective.repair_max_error_px = 3.0
    try:
        models, flagged = reconstruct(db, options=options), False
    except UnverifiedModelError as e:
        models, flagged = e.models, True   # (the models that passed, if any)
    assert sha256(db) == before
    assert flagged or models
    for rec in models.values():
        acc = compare_to_ground_truth(rec, gt)
        assert acc["rot_max_deg"] < 2.0, acc
