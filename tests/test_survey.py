"""The synthetic aerial survey generator (gpsfm_colmap.evaluation.survey) writes a database a
matcher would."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gpsfm_colmap.evaluation.survey import SurveyConfig, make_survey, simulate


@pytest.mark.parametrize("strip", [False, True])
def test_tiny_survey_database(tmp_path: Path, strip: bool) -> None:
    import pycolmap

    from gpsfm_colmap.io.database import read_database

    cfg = SurveyConfig(n_images=8, strip=strip, seed=3, points_per_image=600)  # grid: 2 x 4
    db = tmp_path / "database.db"
    stats = make_survey(cfg, db, log=None)
    assert stats["images"] == 8
    data = read_database(db)
    assert data.schema == "4.x"
    assert len(data.images) == stats["images"]
    assert len(data.keypoints) == stats["images"]
    assert len(data.pairs) == stats["verified_pairs"] >= stats["images"]
    assert all(p.config in (3, 6) for p in data.pairs)
    # the verified inliers are (nearly all) true correspondences, and most of them survive
    assert stats["inlier_precision"] > 0.97
    assert stats["inlier_recall"] > 0.9
    sv = simulate(cfg)  # deterministic: the same keypoints as in the database
    names = [data.images[i].name for i in sorted(data.images)]
    assert names == sv.names
    for p in data.pairs[:5]:
        i, j = p.image_id1 - 1, p.image_id2 - 1
        np.testing.assert_allclose(data.keypoints[p.image_id1], sv.keypoints[i], atol=1e-3)
        a = sv.point_of_kp[i][p.matches[:, 0]]
        b = sv.point_of_kp[j][p.matches[:, 1]]
        assert np.mean((a == b) & (a >= 0)) > 0.95
        x1 = np.column_stack([sv.keypoints[i][p.matches[:, 0]], np.ones(p.num_inliers)])
        x2 = np.column_stack([sv.keypoints[j][p.matches[:, 1]], np.ones(p.num_inliers)])
        assert np.median(np.abs(np.einsum("ki,ij,kj->k", x2, p.F, x1))
                         / np.linalg.norm((p.F @ x1.T)[:2], axis=0)) < 2.0  # x2ᵀ F x1 = 0
    gt = pycolmap.Reconstruction(str(tmp_path / "gt"))
    assert gt.num_reg_images() == stats["images"]
    assert {im.name for im in gt.images.values()} == set(names)
    # the truth reprojects onto the keypoints (1 px noise)
    im = gt.image(1)
    k = np.nonzero(sv.point_of_kp[0] >= 0)[0]
    uv = gt.camera(im.camera_id).img_from_cam(
        np.array([im.cam_from_world() * x for x in sv.points[sv.point_of_kp[0][k]]]))
    assert np.sqrt(np.mean((uv - sv.keypoints[0][k]) ** 2)) < 1.5
