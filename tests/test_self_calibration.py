"""Self-calibration (projective → metric) on synthetic scenes with known truth and on Strecha gt."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap.estimators.self_calibration import (
    SelfCalibrationOptions,
    decompose_cameras,
    rq3,
    self_calibrate,
)
from conftest import shared_path

# ---------------------------------------------------------------------------------------------
# helpers


def synthetic_scene(n_images=12, per_image=False, focals=None, n_points=200, seed=0):
    """True K (n,3,3), R (n,3,3), t (n,3), X (m,3), camera_index (n,), sizes (n,2) from
    pycolmap.synthesize_dataset (SIMPLE_PINHOLE 1024×768, f = 1280 unless ``focals`` is given,
    one focal per camera)."""
    pycolmap.set_random_seed(seed)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = n_images if per_image else 1
    o.num_frames_per_rig = 1 if per_image else n_images
    o.num_cameras_per_rig = 1
    o.num_points3D = n_points
    o.camera_model_id = pycolmap.CameraModelId.SIMPLE_PINHOLE
    o.camera_params = [1280.0, 512.0, 384.0]
    rec = pycolmap.synthesize_dataset(o)
    cam_ids = sorted(rec.cameras)
    K, R, t, cam, sizes = [], [], [], [], []
    for image_id in sorted(rec.images):
        im = rec.images[image_id]
        c = rec.cameras[im.camera_id]
        Ki = c.calibration_matrix().copy()
        ci = cam_ids.index(im.camera_id)
        if focals is not None:
            Ki[0, 0] = Ki[1, 1] = focals[ci]
        T = im.cam_from_world().matrix()
        K.append(Ki), R.append(T[:, :3]), t.append(T[:, 3]), cam.append(ci)
        sizes.append((c.width, c.height))
    X = np.array([p.xyz for p in rec.points3D.values()])
    return (np.array(K), np.array(R), np.array(t), X, np.array(cam), np.array(sizes, float))


def cameras(K, R, t):
    return K @ np.concatenate([R, t[:, :, None]], axis=2)


def homogeneous(X):
    return np.hstack([X, np.ones((len(X), 1))])


def dlt_resection(X, x):
    """Projective camera (3, 4) from homogeneous points X (m, 4) and pixels x (m, 2) (DLT with
    Hartley normalisation of the image points)."""
    mu = x.mean(axis=0)
    s = np.sqrt(2) / np.mean(np.linalg.norm(x - mu, axis=1))
    T = np.array([[s, 0, -s * mu[0]], [0, s, -s * mu[1]], [0, 0, 1]])
    xn = (x - mu) * s
    Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
    A = np.zeros((2 * len(X), 12))
    A[0::2, 4:8] = -Xn
    A[0::2, 8:] = xn[:, 1:2] * Xn
    A[1::2, 0:4] = Xn
    A[1::2, 8:] = -xn[:, 0:1] * Xn
    P = np.linalg.svd(A)[2][-1].reshape(3, 4)
    return np.linalg.solve(T, P)


def rotation_errors_deg(R_est, R_true):
    """Per-image rotation error (degrees) after the best global rotation alignment."""
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", R_est, R_true))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    Ra = U @ D @ Vt  # R_est_i Ra ≈ R_true_i
    E = R_est @ Ra @ np.swapaxes(R_true, 1, 2)
    cos = np.clip((np.trace(E, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(cos))


def similarity_residual(A, B):
    """Relative RMS residual of the best similarity mapping points A (n,3) onto B (n,3)."""
    a, b = A - A.mean(0), B - B.mean(0)
    U, S, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    Rs = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum(a**2)
    return np.sqrt(np.mean(np.sum((s * a @ Rs.T - b) ** 2, axis=1)) / np.mean(np.sum(b**2, 1)))


def random_homography(rng):
    return rng.normal(size=(4, 4))


def depths(R, t, X):
    """(n, m) depth of every point in every camera."""
    return np.einsum("nj,mj->nm", R[:, 2, :], X) + t[:, 2:3]


# ---------------------------------------------------------------------------------------------
# unit tests of the helpers


def test_rq3_reconstructs_and_is_upper_triangular():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(20, 3, 3))
    K, R = rq3(M)
    np.testing.assert_allclose(K @ R, M, atol=1e-12)
    assert np.all(np.abs(np.tril(K, -1)) < 1e-12)
    assert np.all(np.diagonal(K, axis1=1, axis2=2) > 0)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)


def test_decompose_cameras_recovers_truth_up_to_scale_and_sign():
    K, R, t, X, cam, sizes = synthetic_scene(n_images=6)
    scale = np.array([1, -2, 3, -0.5, 7, -1.0])[:, None, None]
    Kd, Rd, td = decompose_cameras(cameras(K, R, t) * scale)
    np.testing.assert_allclose(Kd, K, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(Rd, R, atol=1e-10)
    np.testing.assert_allclose(td, t, atol=1e-10)
    assert np.all(np.linalg.det(Rd) > 0)


# ---------------------------------------------------------------------------------------------
# noise-free: exact recovery


@pytest.mark.parametrize("per_image", [False, True], ids=["shared_camera", "per_image_cameras"])
def test_noise_free_exact(per_image):
    rng = np.random.default_rng(7)
    n = 12
    focals = rng.uniform(700, 2600, n) if per_image else None
    K, R, t, Xw, cam, sizes = synthetic_scene(n_images=n, per_image=per_image, focals=focals)
    Ptrue = cameras(K, R, t)
    H0 = random_homography(rng)
    P, X = Ptrue @ H0, homogeneous(Xw) @ np.linalg.inv(H0).T
    res = self_calibrate(P, X, None, sizes, cam, None)

    f_true = np.array([K[cam == c][0, 0, 0] for c in range(cam.max() + 1)])
    assert res.focal.shape == f_true.shape
    np.testing.assert_allclose(res.focal, f_true, rtol=1e-6)
    np.testing.assert_allclose(res.K[:, 0, 0], K[:, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(res.K[:, :2, 2], K[:, :2, 2], atol=1e-3)
    assert np.max(rotation_errors_deg(res.R, R)) < 0.1
    assert np.allclose(np.linalg.det(res.R), 1.0)
    # all points in front of all cameras, metric points a similarity of the truth
    assert np.all(depths(res.R, res.t, res.X) > 0)
    assert similarity_residual(res.X, Xw) < 1e-6
    centres = -np.einsum("nji,nj->ni", res.R, res.t)
    centres_true = -np.einsum("nji,nj->ni", R, t)
    assert similarity_residual(centres, centres_true) < 1e-6
    # the output is consistent: K [R | t] X reprojects where P X did
    x_in = X @ P.transpose(0, 2, 1)
    x_out = homogeneous(res.X) @ cameras(res.K, res.R, res.t).transpose(0, 2, 1)
    np.testing.assert_allclose(x_out[..., :2] / x_out[..., 2:], x_in[..., :2] / x_in[..., 2:],
                               atol=1e-6)
    # H does what it says
    Pm = P @ res.H
    np.testing.assert_allclose(decompose_cameras(Pm)[1], res.R, atol=1e-12)
    assert res.info["cheirality_fraction"] == 1.0
    assert res.info["ok"] and res.info["residual_rms"] < 1e-8


def test_reflection_and_gauge():
    """A homography with a reflection (negative determinant) is undone; gauge fixed."""
    rng = np.random.default_rng(3)
    K, R, t, Xw, cam, sizes = synthetic_scene(n_images=10, seed=3)
    H0 = random_homography(rng)
    if np.linalg.det(H0) > 0:
        H0[:, 0] *= -1
    P = cameras(K, R, t) @ H0
    X = -(homogeneous(Xw) @ np.linalg.inv(H0).T)  # negated homogeneous points: same points
    res = self_calibrate(P, X, None, sizes, cam, None)
    assert np.all(depths(res.R, res.t, res.X) > 0)
    assert np.max(rotation_errors_deg(res.R, R)) < 0.1
    centres = -np.einsum("nji,nj->ni", res.R, res.t)
    np.testing.assert_allclose(centres.mean(axis=0), 0, atol=1e-9)
    assert np.median(np.linalg.norm(centres, axis=1)) == pytest.approx(1.0)


def test_nan_and_points_at_infinity():
    rng = np.random.default_rng(4)
    K, R, t, Xw, cam, sizes = synthetic_scene(n_images=10, seed=4)
    H0 = random_homography(rng)
    X = homogeneous(Xw)
    X[3] = np.nan
    X[5] = [1.0, 2.0, 0.5, 0.0]  # a point at infinity (in the true frame)
    res = self_calibrate(cameras(K, R, t) @ H0, X @ np.linalg.inv(H0).T, None, sizes, cam)
    assert np.all(np.isnan(res.X[[3, 5]]))
    assert np.isfinite(np.delete(res.X, [3, 5], axis=0)).all()
    np.testing.assert_allclose(res.focal, [1280.0], rtol=1e-6)


def test_inconsistent_projective_input_is_flagged():
    """Cameras that are no projective reconstruction of one scene: ``info["ok"]`` is False."""
    rng = np.random.default_rng(9)
    K, R, t, Xw, cam, sizes = synthetic_scene(n_images=10, seed=9)
    P = cameras(K, R, t) @ random_homography(rng)
    P[5:] = P[5:] @ random_homography(rng)  # half of them in another projective frame
    res = self_calibrate(P, homogeneous(Xw), None, sizes, cam)
    assert not res.info["ok"]
    assert res.info["residual_rms"] > 0.05 or res.info["cheirality_fraction"] < 0.9
    # the caller gets other upgrades to test on the images: distinct refinements, then one
    # unrefined upgrade per fallback focal length, most plausible first
    alt = res.info["alternatives"]
    fixed = [a for a in alt if a.info["method"].startswith("fixed_focal")]
    assert len(fixed) == len(SelfCalibrationOptions().fallback_focals)
    f0 = sizes[0].max()
    np.testing.assert_allclose([a.focal[0] / f0 for a in fixed],
                               SelfCalibrationOptions().fallback_focals, rtol=1e-6)
    for a in alt:
        assert a.K.shape == (10, 3, 3) and np.isfinite(a.R).all()
    # with a real focal prior (EXIF) its own fixed-focal upgrade comes first
    res = self_calibrate(P, homogeneous(Xw), None, sizes, cam, focal_prior=np.array([1234.0]))
    assert not res.info["ok"]
    fixed = [a for a in res.info["alternatives"] if a.info["method"].startswith("fixed_focal")]
    assert len(fixed) == len(SelfCalibrationOptions().fallback_focals) + 1
    np.testing.assert_allclose(fixed[0].focal[0], 1234.0, rtol=1e-6)


def test_invalid_input():
    with pytest.raises(ValueError):
        self_calibrate(np.zeros((3, 3, 3)), np.zeros((5, 4)), None, np.ones((3, 2)))
    with pytest.raises(ValueError):
        self_calibrate(np.zeros((1, 3, 4)), np.zeros((5, 4)), None, np.ones((1, 2)))
    with pytest.raises(ValueError):
        self_calibrate(np.zeros((3, 3, 4)), np.zeros((5, 4)), None, np.ones((3, 2)),
                       np.zeros(3, int), np.ones(2))


# ---------------------------------------------------------------------------------------------
# noisy projective cameras: DLT resection from 0.5 px noisy projections


@pytest.mark.parametrize("per_image", [False, True], ids=["shared_camera", "per_image_cameras"])
def test_noisy_cameras(per_image):
    rng = np.random.default_rng(11)
    n = 15
    focals = rng.uniform(800, 2400, n) if per_image else None
    K, R, t, Xw, cam, sizes = synthetic_scene(n_images=n, per_image=per_image, focals=focals,
                                              n_points=300, seed=5)
    Ptrue = cameras(K, R, t)
    H0 = random_homography(rng)
    Xh = homogeneous(Xw)
    X = Xh @ np.linalg.inv(H0).T
    P = []
    for Pi in Ptrue:
        x = Xh @ Pi.T
        x = x[:, :2] / x[:, 2:]
        P.append(dlt_resection(X, x + rng.normal(scale=0.5, size=x.shape)))
    res = self_calibrate(np.array(P), X, None, sizes, cam, None)
    f_true = np.array([K[cam == c][0, 0, 0] for c in range(cam.max() + 1)])
    assert np.max(np.abs(res.focal / f_true - 1)) < 0.01
    assert np.max(rotation_errors_deg(res.R, R)) < 1.0
    assert np.mean(depths(res.R, res.t, res.X) > 0) == 1.0


@pytest.mark.parametrize("per_image", [False, True], ids=["shared_camera", "per_image_cameras"])
def test_far_off_default_focal_and_weak_prior(per_image):
    """True focal 2600 px on a 1024-px image (COLMAP's default guess would be 1229 px): the data
    wins; a (wrong by 10 %) real prior only pulls weakly, a strong one visibly."""
    rng = np.random.default_rng(5)
    n = 12
    K, R, t, Xw, cam, sizes = synthetic_scene(n_images=n, per_image=per_image,
                                              focals=[2600.0] * n, seed=6)
    n_cam = cam.max() + 1
    H0 = random_homography(rng)
    P, X = cameras(K, R, t) @ H0, homogeneous(Xw) @ np.linalg.inv(H0).T
    res = self_calibrate(P, X, None, sizes, cam, np.full(n_cam, np.nan))
    np.testing.assert_allclose(res.focal, 2600.0, rtol=1e-6)
    prior = np.full(n_cam, 2860.0)
    res_prior = self_calibrate(P, X, None, sizes, cam, prior)
    assert np.max(np.abs(res_prior.focal / 2600.0 - 1)) < 0.01
    strong = SelfCalibrationOptions(prior_weight=100.0)
    res_strong = self_calibrate(P, X, None, sizes, cam, prior, strong)
    assert np.min(res_strong.focal - res_prior.focal) > 10


# ---------------------------------------------------------------------------------------------
# Strecha ground truth (3072×2048, fx 2759.48, fy 2764.16, pp off-centre by ~16 px)


@pytest.mark.parametrize("scene", ["fountain-P11", "Herz-Jesus-P8", "entry-P10"])
def test_strecha_ground_truth(scene):
    gt = shared_path("strecha", scene, "gt", "cameras.txt").parent
    rec = pycolmap.Reconstruction(str(gt))
    ids = sorted(rec.images)
    rng = np.random.default_rng(len(ids))
    P, sizes, centres, dirs, R = [], [], [], [], []
    for i in ids:
        im = rec.images[i]
        c = rec.cameras[im.camera_id]
        P.append(c.calibration_matrix() @ im.cam_from_world().matrix())
        R.append(im.cam_from_world().rotation.matrix())
        sizes.append((c.width, c.height))
        centres.append(im.projection_center())
        dirs.append(im.viewing_direction())
    # the gt has no points: put some in front of each camera, 5-15 m away
    Xw = np.concatenate([c + d * rng.uniform(5, 15, (30, 1)) + rng.normal(size=(30, 3))
                         for c, d in zip(centres, dirs)])
    H0 = random_homography(rng)
    res = self_calibrate(np.array(P) @ H0, homogeneous(Xw) @ np.linalg.inv(H0).T,
                         None, np.array(sizes, float), np.zeros(len(ids), int), None)
    f_true = 0.5 * (2759.48 + 2764.16)
    # principal point assumed at the image centre though it is ~16 px off, aspect 1.0017
    assert abs(res.focal[0] / f_true - 1) < 0.005
    assert np.max(rotation_errors_deg(res.R, np.array(R))) < 0.5


def test_observations_choose_reference_and_keep_order():
    """With observations the most observed image is the reference; outputs stay in input order."""
    rng = np.random.default_rng(8)
    n = 10
    focals = rng.uniform(800, 2000, n)
    K, R, t, Xw, cam, sizes = synthetic_scene(n_images=n, per_image=True, focals=focals, seed=8)
    H0 = random_homography(rng)
    P, X = cameras(K, R, t) @ H0, homogeneous(Xw) @ np.linalg.inv(H0).T
    m = len(Xw)
    ii, jj = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    keep = (rng.random(ii.shape) < 0.6) | (ii == 6)  # image 6 sees every point
    res = self_calibrate(P, X, None, sizes, cam, None,
                         obs_image_index=ii[keep], obs_point_index=jj[keep])
    assert res.info["reference_image_index"] == 6
    np.testing.assert_allclose(res.focal, focals, rtol=1e-6)
    np.testing.assert_allclose(res.K[:, 0, 0], focals, rtol=1e-6)
    assert np.max(rotation_errors_deg(res.R, R)) < 0.1
    assert res.info["cheirality_fraction"] == 1.0


@pytest.mark.parametrize("per_image", [False, True], ids=["shared_camera", "per_image_cameras"])
def test_batched_jacobian_is_scipys_forward_difference(per_image, monkeypatch):
    """The refinement's Jacobian (every perturbed θ in one batched residual call) is the one
    ``least_squares(jac="2-point")`` computes, bit for bit, and so is every refinement's
    result; the batched residuals equal the single ones."""
    from scipy.optimize import least_squares
    from scipy.optimize._numdiff import approx_derivative

    from gpsfm_colmap.estimators import self_calibration as sc

    rng = np.random.default_rng(3)
    n = 12
    focals = rng.uniform(800, 2400, n) if per_image else None
    K, R, t, Xw, cam, sizes = synthetic_scene(n_images=n, per_image=per_image, focals=focals,
                                              n_points=200, seed=2)
    Xh = homogeneous(Xw)
    X = Xh @ np.linalg.inv(random_homography(rng)).T
    P = []
    for Pi in cameras(K, R, t):
        x = Xh @ Pi.T
        P.append(dlt_resection(X, x[:, :2] / x[:, 2:] + rng.normal(scale=0.5, size=(len(x), 2))))
    calls = []

    def recording(fun, x0, **kw):
        calls.append(fun.__self__)
        out = least_squares(fun, x0, **kw)
        assert kw["jac"] == fun.__self__.jacobian
        plain = least_squares(fun, x0, **dict(kw, jac="2-point"))
        assert np.array_equal(out.x, plain.x) and out.nfev == plain.nfev
        for theta in (x0, out.x):
            f0 = fun(theta)
            assert np.array_equal(fun.__self__.jacobian(theta),
                                  approx_derivative(fun, theta, method="2-point", f0=f0))
            assert np.array_equal(fun(np.stack([theta, 2 * theta]))[0], f0)
        return out

    monkeypatch.setattr(sc, "least_squares", recording)
    self_calibrate(np.array(P), X, None, sizes, cam, None)
    # (a single-image camera's focal is its image's, not a parameter: 8 either way)
    assert calls and calls[0].n_params == 8
    assert (calls[0].single_image >= 0).sum() == (n - 1 if per_image else 0)


# ---------------------------------------------------------------------------------------------
# the log line


def test_self_calibration_log_names_every_camera():
    from gpsfm_colmap.estimators.self_calibration import _focal_text, start_text

    assert _focal_text(np.array([1280.84])) == "focal length 1280.8 px (one camera)"
    text = _focal_text(np.array([1000.0, 1100.0, np.nan, 1200.0]))
    assert text == "focal length per camera (3 cameras): 1000.0, 1100.0, 1200.0 px"
    assert "10 cameras" in _focal_text(np.linspace(800, 1900, 10))
    assert start_text("focal_grid:1339px") == "a focal-length guess of 1339 px"
