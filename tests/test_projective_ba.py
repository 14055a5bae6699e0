"""Projective bundle adjustment (gpsfm_colmap.estimators.projective_ba)."""

from __future__ import annotations

import numpy as np
import pytest

from gpsfm_colmap.estimators import projective_ba as pba
from gpsfm_colmap.estimators.linalg import normalize_rows
from gpsfm_colmap.estimators.projective_ba import (
    ProjectiveBAOptions,
    projective_bundle_adjustment,
)
from conftest import shared_path
from synthetic import normal_height, random_unit_intrinsics, ring_cameras


def _scene(n=10, m=300, sigma=1e-3, seed=0, vis=0.6, at_infinity=0, outliers=0.0):
    """Cameras on an arc around unit-scale points, in a random projective frame.

    Returns P (n,3,4), X (m,4), view, track, xy (noisy), xy_clean, outlier mask.
    """
    rng = np.random.default_rng(seed)
    P = ring_cameras(n, rng, span=0.8 * np.pi, K=random_unit_intrinsics(), height=normal_height)
    X = np.hstack([rng.normal(size=(m, 3)), np.ones((m, 1))])
    if at_infinity:
        d = rng.normal(size=(at_infinity, 3)) * 0.2 + np.array([-0.5, -1.0, 0.0])
        X[:at_infinity] = np.hstack([d, np.zeros((at_infinity, 1))])
    V = rng.random((n, m)) < vis
    V[:3, V.sum(0) < 3] = True
    view, track = np.nonzero(V)
    uvw = np.einsum("kij,kj->ki", P[view], X[track])
    xy_clean = uvw[:, :2] / uvw[:, 2:]
    xy = xy_clean + sigma * rng.normal(size=xy_clean.shape)
    out = rng.random(len(xy)) < outliers
    xy[out] += rng.uniform(0.3, 1.0, size=(out.sum(), 2)) * rng.choice([-1, 1], size=(out.sum(), 2))
    # a random projective frame (keeps depths' signs consistent: det > 0 and mild)
    H = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    P = P @ H
    X = np.linalg.solve(H, X.T).T
    return P, X, view, track, xy, xy_clean, out


def _perturb(P, X, scale, seed=1):
    rng = np.random.default_rng(seed)
    Pn = P / np.linalg.norm(P.reshape(len(P), -1), axis=1)[:, None, None]
    Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
    return (Pn + scale * rng.normal(size=P.shape) / np.sqrt(12),
            Xn + scale * rng.normal(size=X.shape) / 2)


def _cost(P, X, view, track, xy, loss="huber", delta=0.1):
    uvw = np.einsum("kij,kj->ki", P[view], X[track])
    r = uvw[:, :2] / uvw[:, 2:] - xy
    rho, _ = pba.robust_loss(np.sum(r * r, axis=1), delta, loss)
    return 0.5 * rho.sum()


@pytest.mark.parametrize("solver", [dict(dense_camera_limit=4000),  # dense Cholesky
                                    dict(dense_camera_limit=0),  # sparse LU
                                    dict(dense_camera_limit=0, cg_min_views=1,
                                         cg_tolerance=1e-13)])  # block-Jacobi CG
def test_gradient_and_step_match_dense_normal_equations(solver):
    """Analytic gradient vs finite differences, and the Schur-complement LM step vs a dense
    solve of the same damped normal equations (cameras: ambient vec(P) + scale penalty c·ppᵀ;
    points: tangent space)."""
    P, X, view, track, xy, _, _ = _scene(n=5, m=40, sigma=1e-2, seed=2)
    P, X = _perturb(P, X, 0.01)
    opts = ProjectiveBAOptions(loss="trivial", **solver)
    n = len(P)
    Pn = normalize_rows(P.reshape(n, 12)).reshape(n, 3, 4)
    Xn = normalize_rows(X)
    st = pba._build_structure(n, Xn, view, track, xy, None)
    Xl = Xn[st.tracks]
    lin = pba._linearize(Pn, Xl, st, opts)

    def resid(theta):
        dc, dp = theta[: n * 12].reshape(n, 3, 4), theta[n * 12:].reshape(-1, 3)
        Xt = Xl + np.einsum("mit,mt->mi", lin.C, dp)
        uvw = np.einsum("kij,kj->ki", (Pn + dc)[st.view], Xt[st.track])
        return (uvw[:, :2] / uvw[:, 2:] - st.xy).ravel()

    N, h = n * 12 + len(Xl) * 3, 1e-6
    E = np.eye(N)
    J = np.stack([(resid(h * E[i]) - resid(-h * E[i])) / (2 * h) for i in range(N)], axis=1)
    g = J.T @ resid(np.zeros(N))
    np.testing.assert_allclose(np.r_[lin.g_c.ravel(), lin.g_p.ravel()], g,
                               atol=1e-7 * np.abs(g).max())
    H = J.T @ J
    for i in range(n):
        Hii = H[12 * i:12 * i + 12, 12 * i:12 * i + 12]
        np.testing.assert_allclose(lin.U[i], Hii, atol=1e-6 * np.abs(H).max())
    lam = 1e-3
    A = H + lam * np.diag(np.clip(np.diag(H), 1e-6, None))
    for i in range(n):
        A[12 * i:12 * i + 12, 12 * i:12 * i + 12] += lin.c[i] * np.outer(lin.p[i], lin.p[i])
    d = np.linalg.solve(A, -g)
    dc, dp, _, pred = pba._solve(lin, Pn, Xl, st, lam, opts)
    np.testing.assert_allclose(np.r_[dc.ravel(), dp.ravel()], d, atol=1e-6 * np.abs(d).max())
    np.testing.assert_allclose(pred, -(g @ d + 0.5 * d @ H @ d), rtol=1e-6)


@pytest.mark.parametrize("loss", ["trivial", "huber", "cauchy"])
def test_reaches_ground_truth_cost_level(loss):
    P, X, view, track, xy, _, _ = _scene(n=12, m=400, sigma=2e-3, seed=1)
    P0, X0 = _perturb(P, X, 0.02)
    gt_cost = _cost(P, X, view, track, xy, loss)
    start_cost = _cost(P0, X0, view, track, xy, loss)
    P1, X1, info = projective_bundle_adjustment(P0, X0, view, track, xy,
                                                ProjectiveBAOptions(loss=loss))
    assert info.converged and info.initial_cost == pytest.approx(start_cost, rel=1e-9)
    assert info.final_cost == pytest.approx(_cost(P1, X1, view, track, xy, loss), rel=1e-9)
    assert info.final_cost < 1e-2 * start_cost
    # at or below the cost of the true scene (a feasible point), and not absurdly below it:
    # the expected minimum is ≈ (1 − dof / #residuals) of it
    assert 0.7 * gt_cost < info.final_cost <= gt_cost * (1 + 1e-6)
    assert np.all(np.diff(info.cost_history[: info.accepted_iterations]) < 0)
    np.testing.assert_allclose(info.residuals, _resid(P1, X1, view, track, xy), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(P1.reshape(len(P1), -1), axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(X1, axis=1), 1.0)


def _resid(P, X, view, track, xy):
    uvw = np.einsum("kij,kj->ki", P[view], X[track])
    return uvw[:, :2] / uvw[:, 2:] - xy


def test_huber_is_robust_to_gross_outliers():
    sigma = 1e-3
    P, X, view, track, xy, xy_clean, out = _scene(n=10, m=400, sigma=sigma, seed=4, outliers=0.03)
    assert out.sum() > 50
    P0, X0 = _perturb(P, X, 0.01)
    errs = {}
    for loss in ["huber", "trivial"]:
        P1, X1, info = projective_bundle_adjustment(
            P0, X0, view, track, xy, ProjectiveBAOptions(loss=loss, huber_delta=5 * sigma))
        err = np.linalg.norm(_resid(P1, X1, view, track, xy_clean), axis=1)
        errs[loss] = np.sqrt(np.mean(err[~out] ** 2))
    # Huber: the model reprojects near the clean points; plain least squares is dragged away.
    assert errs["huber"] < 1.5 * sigma
    assert errs["trivial"] > 3 * errs["huber"]


def test_cauchy_ignores_gross_outliers_better_than_huber():
    """A redescending loss (the mapper's default): an outlier's weight falls as δ²/r², so the
    fit on the inliers is at least as good as Huber's, which still gives outliers a constant
    pull."""
    sigma = 1e-3
    P, X, view, track, xy, xy_clean, out = _scene(n=10, m=400, sigma=sigma, seed=5, outliers=0.08)
    P0, X0 = _perturb(P, X, 0.01)
    errs = {}
    for loss in ["huber", "cauchy"]:
        P1, X1, info = projective_bundle_adjustment(
            P0, X0, view, track, xy, ProjectiveBAOptions(loss=loss, huber_delta=3 * sigma))
        assert info.converged
        err = np.linalg.norm(_resid(P1, X1, view, track, xy_clean), axis=1)
        errs[loss] = np.sqrt(np.mean(err[~out] ** 2))
    assert errs["cauchy"] < 1.3 * sigma
    assert errs["cauchy"] <= errs["huber"]
    rho, drho = pba.robust_loss(np.array([0.0, 1.0, 100.0]), 1.0, "cauchy")
    np.testing.assert_allclose(rho, np.log1p([0.0, 1.0, 100.0]))
    np.testing.assert_allclose(drho, 1 / (1 + np.array([0.0, 1.0, 100.0])))


def test_per_image_huber_delta():
    """δ per image (e.g. 0.1 px in each image's normalised units) equals a scalar when all alike,
    and a tiny δ in one image down-weights that image's residuals."""
    P, X, view, track, xy, _, _ = _scene(n=6, m=150, sigma=2e-3, seed=11)
    P0, X0 = _perturb(P, X, 0.01)
    opts_s = ProjectiveBAOptions(huber_delta=3e-3, retriangulate=False)
    opts_a = ProjectiveBAOptions(huber_delta=np.full(len(P), 3e-3), retriangulate=False)
    _, _, info_s = projective_bundle_adjustment(P0, X0, view, track, xy, opts_s)
    _, _, info_a = projective_bundle_adjustment(P0, X0, view, track, xy, opts_a)
    assert info_a.final_cost == pytest.approx(info_s.final_cost, rel=1e-12)
    d = np.full(len(P), 3e-3)
    d[0] = 1e-5
    _, _, info_d = projective_bundle_adjustment(
        P0, X0, view, track, xy, ProjectiveBAOptions(huber_delta=d, retriangulate=False))
    s = np.sum(info_d.residuals**2, axis=1)
    rho, _ = pba.robust_loss(s, d[view], "huber")
    assert info_d.final_cost == pytest.approx(0.5 * rho.sum(), rel=1e-9)
    assert info_d.final_cost < info_s.final_cost


def test_gauge_random_homography_gives_same_reprojection():
    P, X, view, track, xy, _, _ = _scene(n=8, m=300, sigma=2e-3, seed=5)
    P0, X0 = _perturb(P, X, 0.01)
    P1, X1, info1 = projective_bundle_adjustment(P0, X0, view, track, xy)
    rng = np.random.default_rng(7)
    H = np.eye(4) + 0.5 * rng.normal(size=(4, 4))
    P2, X2, info2 = projective_bundle_adjustment(P0 @ H, np.linalg.solve(H, X0.T).T, view, track,
                                                 xy)
    assert info2.initial_cost == pytest.approx(info1.initial_cost, rel=1e-8)
    assert info2.final_cost == pytest.approx(info1.final_cost, rel=1e-4)
    np.testing.assert_allclose(info2.residuals, info1.residuals, atol=1e-5)


def test_points_at_infinity():
    sigma = 1e-3
    P, X, view, track, xy, xy_clean, _ = _scene(n=10, m=200, sigma=sigma, seed=6, at_infinity=40)
    P0, X0 = _perturb(P, X, 0.01)
    gt_cost = _cost(P, X, view, track, xy)
    opts = ProjectiveBAOptions(function_tolerance=1e-8, refine_iterations=20)
    P1, X1, info = projective_bundle_adjustment(P0, X0, view, track, xy, opts)
    assert np.all(np.isfinite(X1)) and np.all(np.isfinite(P1))
    assert info.final_cost <= gt_cost * (1 + 1e-6)
    err = np.linalg.norm(_resid(P1, X1, view, track, xy_clean), axis=1)
    assert np.sqrt(np.mean(err**2)) < sigma
    # the points at infinity stay (near) the plane at infinity of the input frame
    assert np.max(1 - np.abs(np.einsum("ij,ij->i", X1[:40], X[:40]))
                  / np.linalg.norm(X[:40], axis=1)) < 1e-3


@pytest.mark.parametrize("mode", ["freeze", "reject"])
def test_depth_flip_modes_keep_depth_signs(mode):
    """A point perturbed next to a camera's principal plane: with "freeze" / "reject" no
    projective depth changes sign here (with "allow" this scene flips one; "freeze" would still
    allow flips caused by camera moves)."""
    P, X, view, track, xy, _, _ = _scene(n=10, m=200, sigma=1e-3, seed=6, at_infinity=40)
    P0, X0 = _perturb(P, X, 0.01)
    w0 = np.einsum("ki,ki->k", P0[view, 2], X0[track])
    signs = {}
    for m in (mode, "allow"):
        P1, X1, info = projective_bundle_adjustment(
            P0, X0, view, track, xy, ProjectiveBAOptions(depth_flips=m, retriangulate=False))
        # (the LM moves each P_i, X_j continuously on its sphere: raw signs are comparable)
        signs[m] = np.sign(np.einsum("ki,ki->k", P1[view, 2], X1[track]))
        assert np.isfinite(info.final_cost) and info.final_cost < info.initial_cost
    flips = {m: np.count_nonzero(np.sign(w0) != sg) for m, sg in signs.items()}
    assert flips[mode] == 0
    assert flips["allow"] > 0
    with pytest.raises(ValueError):
        projective_bundle_adjustment(P0, X0, view, track, xy, ProjectiveBAOptions(depth_flips="x"))


def test_nan_points_masks_and_retriangulation():
    P, X, view, track, xy, _, _ = _scene(n=8, m=200, sigma=1e-3, seed=8)
    P0, X0 = _perturb(P, X, 0.005)
    X0[:10] = np.nan  # not triangulated: left out, then filled by the re-triangulation
    mask = np.ones(len(view), bool)
    bad = np.flatnonzero(track == 20)[:1]
    xy_bad = xy.copy()
    xy_bad[bad] += 10.0  # a masked-out gross outlier
    mask[bad] = False
    P1, X1, info = projective_bundle_adjustment(P0, X0, view, track, xy_bad, obs_mask=mask)
    assert np.all(np.isfinite(X1)) and info.n_retriangulated >= 10
    r = np.linalg.norm(info.residuals, axis=1)
    assert r[bad][0] > 5.0 and np.sqrt(np.mean(r[mask] ** 2)) < 2e-3
    # without re-triangulation the NaN tracks stay NaN and are ignored
    P2, X2, info2 = projective_bundle_adjustment(
        P0, X0, view, track, xy_bad, ProjectiveBAOptions(retriangulate=False), obs_mask=mask)
    assert np.all(np.isnan(X2[:10])) and np.all(np.isfinite(X2[10:]))
    assert np.all(np.isnan(info2.residuals[track < 10]))
    assert info2.n_observations_used == int(mask.sum() - np.sum(track[mask] < 10))


def test_zero_depth_observation_gives_no_nan():
    P, X, view, track, xy, _, _ = _scene(n=6, m=100, sigma=1e-3, seed=9)
    P0, X0 = _perturb(P, X, 0.005)
    # put point 0 exactly on the principal plane of the camera of its first observation
    o = np.flatnonzero(track == 0)[0]
    p3 = P0[view[o], 2]
    X0[0] -= p3 * (p3 @ X0[0]) / (p3 @ p3)
    assert abs(P0[view[o], 2] @ X0[0]) < 1e-12
    P1, X1, info = projective_bundle_adjustment(P0, X0, view, track, xy)
    assert np.isfinite(info.final_cost) and np.all(np.isfinite(P1)) and np.all(np.isfinite(X1))
    assert np.all(np.isfinite(info.cost_history))
    assert info.final_cost < info.initial_cost


def _load_olsson(path):
    """Tracks of an Olsson .mat file, normalised per image.

    Returns (n, view, track, xy, sd (n,), n_tracks).
    """
    import scipy.io

    M = scipy.io.loadmat(path)["M"]
    n = M.shape[0] // 2
    x, y = M[0::2], M[1::2]
    seen = (x != 0) | (y != 0)
    view, track = np.nonzero(seen)
    xy = np.stack([x[seen], y[seen]], axis=1).astype(float)
    cnt = np.bincount(view, minlength=n)
    mu = np.stack([np.bincount(view, w, n) for w in xy.T], 1) / cnt[:, None]
    xy -= mu[view]
    sd = np.sqrt(np.bincount(view, np.sum(xy**2, 1), n) / cnt / 2)
    xy /= sd[view, None]
    return n, view, track, xy, sd, M.shape[1]


def test_shared_olsson_house_runs():
    """Real tracks (House, 672 points × 10 views): BA from a rough start lowers the cost."""
    path = shared_path("olsson", "House.mat")
    n, view, track, xy, sd, n_tracks = _load_olsson(path)
    from gpsfm_colmap.estimators.reference import incremental_projective_start

    P0, X0 = incremental_projective_start(n, view, track, xy, n_tracks)
    P1, X1, info = projective_bundle_adjustment(P0, X0, view, track, xy)
    assert np.all(np.isfinite(P1)) and info.final_cost < info.initial_cost
    r_px = np.linalg.norm(info.residuals, axis=1) * sd[view]
    # the paper's GPSfM reaches 0.34 px mean on House
    assert np.mean(r_px) < 0.5, np.mean(r_px)
    print(f"House: {info.iterations} iterations, mean {np.mean(r_px):.4f} px, {info.seconds:.3f} s")


def test_degenerate_inputs_do_not_crash():
    rng = np.random.default_rng(0)
    P, X = rng.normal(size=(3, 3, 4)), rng.normal(size=(5, 4))
    view, track, xy = np.array([0, 1, 2]), np.array([0, 0, 1]), rng.normal(size=(3, 2))
    # every observation masked out: nothing to adjust, inputs back (normalised)
    P1, X1, info = projective_bundle_adjustment(P, X, view, track, xy, obs_mask=np.zeros(3, bool))
    assert info.iterations == 0 and info.n_observations_used == 0 and \
        info.termination == "no_observations"
    np.testing.assert_allclose(X1, X / np.linalg.norm(X, axis=1, keepdims=True))
    # no tracks at all
    _, X2, info2 = projective_bundle_adjustment(P, np.zeros((0, 4)), np.zeros(0, int),
                                                np.zeros(0, int), np.zeros((0, 2)))
    assert X2.shape == (0, 4) and info2.residuals.shape == (0, 2)
    # all-zero point rows count as "no point" (left out, NaN unless re-triangulated)
    _, X3, _ = projective_bundle_adjustment(P, np.zeros((5, 4)), view, track, xy,
                                            ProjectiveBAOptions(retriangulate=False))
    assert np.all(np.isnan(X3))


def test_tangent_bases_orthonormal_complements():
    p = np.random.default_rng(3).normal(size=(50, 12))
    p[:2] = 0.0
    p[0, 0], p[1, 0] = 1.0, -1.0  # the Householder sign switch
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    B = pba.tangent_bases(p)
    assert B.shape == (50, 12, 11)
    assert np.abs(np.einsum("kia,ki->ka", B, p)).max() < 1e-14
    np.testing.assert_allclose(np.einsum("kia,kib->kab", B, B),
                               np.broadcast_to(np.eye(11), (50, 11, 11)), atol=1e-14)


def test_compiled_camera_blocks_match_numpy(monkeypatch):
    """The numba kernel of the reduced camera system gives numpy's blocks (same sums), and a
    whole BA run gives the same cameras with either path and with 1 or 2 threads."""
    from gpsfm_colmap.estimators import kernels

    if not kernels.available():
        pytest.skip("numba is not installed")
    P, X, view, track, xy, _, _ = _scene(n=8, m=120, sigma=1e-3, seed=4)
    P, X = _perturb(P, X, 0.01)
    n = len(P)
    Pn = normalize_rows(P.reshape(n, 12)).reshape(n, 3, 4)
    Xn = normalize_rows(X)
    st = pba._build_structure(n, Xn, view, track, xy, None)
    lin = pba._linearize(Pn, Xn[st.tracks], st, ProjectiveBAOptions())
    Vinv = pba._inv_sym3(lin.V)
    Qt = np.matmul(lin.Qh, Vinv[st.track])
    args = (Qt, lin.QhT, lin.XXt, st.pair_a, st.pair_b, st.pair_j, st.pair_key, len(st.key_i),
            st.pair_cam_start, st.key_cam_start)
    compiled = kernels.camera_pair_blocks(*args)
    monkeypatch.setenv("GPSFM_NO_NUMBA", "1")
    reference = kernels.camera_pair_blocks(*args)
    assert compiled.shape == (len(st.key_i), 12, 12)
    np.testing.assert_allclose(compiled, reference, rtol=1e-10,
                               atol=1e-12 * np.abs(reference).max())
    P_np, _, info_np = projective_bundle_adjustment(P, X, view, track, xy)
    monkeypatch.delenv("GPSFM_NO_NUMBA")
    results = []
    for threads in (1, 2):
        kernels.set_num_threads(threads)
        results.append(projective_bundle_adjustment(P, X, view, track, xy))
    kernels.set_num_threads(-1)
    for P_nb, _, info_nb in results:
        assert info_nb.iterations == info_np.iterations
        np.testing.assert_allclose(info_nb.final_cost, info_np.final_cost, rtol=1e-9)
        np.testing.assert_allclose(np.abs(np.sum(P_nb * P_np, axis=(1, 2))), 1.0, atol=1e-9)


def test_compiled_linearization_matches_numpy_in_chunks(monkeypatch):
    """The compiled linearisation and camera-pair sums, split into several chunks, equal the
    numpy route, and are the same bits with one thread and with two; tracks with two
    observations in one image (their pairs both ways) included."""
    from gpsfm_colmap.estimators import kernels

    if not kernels.available():
        pytest.skip("numba is not installed")
    if kernels._numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here: one thread against two tells nothing")
    P, X, view, track, xy, _, _ = _scene(n=8, m=120, sigma=1e-2, seed=5)
    P, X = _perturb(P, X, 0.01)
    dup = np.arange(0, len(view), 7)  # a second observation in the same image, 0.5 px off
    view, track = np.r_[view, view[dup]], np.r_[track, track[dup]]
    xy = np.r_[xy, xy[dup] + 0.5 * np.abs(xy[dup]).mean() / 500.0]
    n = len(P)
    Pn = normalize_rows(P.reshape(n, 12)).reshape(n, 3, 4)
    Xn = normalize_rows(X)
    st = pba._build_structure(n, Xn, view, track, xy, None)
    Xl = Xn[st.tracks]
    opts = ProjectiveBAOptions(loss="huber")
    monkeypatch.setattr(kernels, "_OBS_PER_CHUNK", 50)  # ~20 chunks, not one
    runs = []
    for threads in (1, 2):
        kernels.set_num_threads(threads)
        lin = pba._linearize(Pn, Xl, st, opts)
        Qt = np.matmul(lin.Qh, pba._inv_sym3(lin.V)[st.track])
        runs.append((lin, kernels.camera_pair_blocks(Qt, lin.QhT, lin.XXt, st.pair_a,
                                                     st.pair_b, st.pair_j, st.pair_key,
                                                     len(st.key_i), st.pair_cam_start,
                                                     st.key_cam_start),
                     pba._solve(lin, Pn, Xl, st, 1e-3, opts)))
    kernels.set_num_threads(-1)
    monkeypatch.setenv("GPSFM_NO_NUMBA", "1")
    ref = pba._linearize(Pn, Xl, st, opts)
    Qt = np.matmul(ref.Qh, pba._inv_sym3(ref.V)[st.track])
    ref_blocks = kernels.camera_pair_blocks(Qt, ref.QhT, ref.XXt, st.pair_a, st.pair_b,
                                            st.pair_j, st.pair_key, len(st.key_i),
                                            st.pair_cam_start, st.key_cam_start)
    for name in ("V", "g_p", "Qh", "U", "g_c", "c"):
        a, b = getattr(runs[0][0], name), getattr(ref, name)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(b).max(), err_msg=name)
        assert np.array_equal(a, getattr(runs[1][0], name)), name  # thread count: same bits
    np.testing.assert_allclose(runs[0][1], ref_blocks, rtol=1e-10,
                               atol=1e-12 * np.abs(ref_blocks).max())
    assert np.array_equal(runs[0][1], runs[1][1])
    ref_step = pba._solve(ref, Pn, Xl, st, 1e-3, opts)  # Schur terms and back-substitution
    for a, b, c in zip(runs[0][2][:2], runs[1][2][:2], ref_step[:2]):
        np.testing.assert_allclose(a, c, rtol=1e-8, atol=1e-10 * np.abs(c).max())
        assert np.array_equal(a, b)


def test_a_first_compile_is_announced(tmp_path, monkeypatch, caplog):
    """The first run after installing compiles the kernels (up to a minute or two): said, not
    silent, and said once a process (the other submodules' compiles at DEBUG); a kernel in
    numba's cache is not announced."""
    import logging

    from gpsfm_colmap.estimators import kernels

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(kernels, "_announced", [])
    with caplog.at_level(logging.INFO, logger="gpsfm_colmap"):
        kernels._announce_compile(["no_such.kernel"], "a kernel")
    assert caplog.text.count("compiling a kernel with numba") == 1
    caplog.clear()
    (tmp_path / "no_such.kernel-1.py311.nbi").write_bytes(b"")
    with caplog.at_level(logging.DEBUG, logger="gpsfm_colmap"):
        kernels._announce_compile(["no_such.kernel"], "a kernel")
    assert "compiling" not in caplog.text
    with caplog.at_level(logging.INFO, logger="gpsfm_colmap"):   # one of two not cached
        kernels._announce_compile(["no_such.kernel", "no_such.other"], "another kernel")
    assert "compiling" not in caplog.text  # (announced once already)
    with caplog.at_level(logging.DEBUG, logger="gpsfm_colmap"):
        kernels._announce_compile(["no_such.kernel", "no_such.other"], "another kernel")
    assert "compiling another kernel with numba" in caplog.text


def test_compile_time_is_measured_apart():
    """What numba spends compiling (not loading from its cache) is counted, so that a first
    run's summary and the demo report it apart from the mapper's own time."""
    from gpsfm_colmap.estimators import kernels

    if not kernels.available():
        pytest.skip("numba is not installed (or GPSFM_NO_NUMBA is set)")
    import numba

    before = kernels.compile_seconds()
    f = numba.njit(lambda x: x * 3.0 - 1.0)  # (not cached: compiled now)
    assert f(2.0) == 5.0
    spent = kernels.compile_seconds() - before
    assert 0.0 < spent < 60.0
    assert f(4.0) == 11.0 and kernels.compile_seconds() - before == spent  # compiled once


@pytest.mark.parametrize("first", ["gpsfm_colmap", "pycolmap"])
def test_compiled_kernels_are_used_whichever_is_imported_first(first, tmp_path):
    """pycolmap's wheels break a zlib module imported after them (docs/limits.md), and numba
    compresses the names of what it compiles with zlib: after ``import pycolmap`` first the
    kernels are used all the same, and numba compiles without aborting the process (a fresh
    function, in a fresh cache; in a child process, where an abort is an exit code)."""
    import os
    import subprocess
    import sys

    from gpsfm_colmap.estimators import kernels

    if not kernels.available():
        pytest.skip("numba is not installed (or GPSFM_NO_NUMBA is set)")
    code = (f"import {first}, gpsfm_colmap, pycolmap\n"
            "from gpsfm_colmap.estimators import kernels\n"
            "print(kernels.zlib_after_pycolmap(), kernels.available())\n"
            "import numba\n"
            "print(numba.njit(lambda x: 2 * x + 1)(20))\n")
    # (no coverage hooks in the child: they would import zlib before anything else)
    env = {k: v for k, v in os.environ.items() if not k.startswith("COV_")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == [str(first == "pycolmap"), "True", "41"]
    assert "numpy routes" not in out.stderr


@pytest.mark.parametrize("user", [None, "ACTIVE"])
def test_openmp_threads_wait_passively_unless_the_user_says(user):
    """numba's OpenMP threads spinning after a kernel slowed the next BLAS factorization
    (docs/performance.md): passive waiting is set before numba loads, a user's setting is kept."""
    import os
    import subprocess
    import sys

    from gpsfm_colmap.estimators import kernels

    if not kernels.available():
        pytest.skip("numba is not installed (or GPSFM_NO_NUMBA is set)")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if user:
        env["OMP_WAIT_POLICY"] = user
    code = ("import os\nfrom gpsfm_colmap.estimators import kernels\nkernels.available()\n"
            "print(os.environ.get('OMP_WAIT_POLICY'))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True, env=env)
    assert out.stdout.strip() == (user or "PASSIVE")
