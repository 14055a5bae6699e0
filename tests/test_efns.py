"""EFNS fundamental matrices: exactness, optimality (Gold-Standard), robustness, convention."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gpsfm_colmap.estimators import efns_numpy, kernels
from gpsfm_colmap.estimators.efns import (
    EFNSOptions,
    efns_fundamental,
    efns_fundamental_batch,
    gold_standard_cost,
    optimal_correction,
)
from gpsfm_colmap.estimators.reference import eight_point, gold_standard_refine, taubin_fundamental
from conftest import shared_path


def skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def rotation(rng: np.random.Generator, angle: float) -> np.ndarray:
    a = rng.normal(size=3)
    a *= angle / np.linalg.norm(a)
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(a).as_matrix()


def two_view_scene(rng: np.random.Generator, n: int = 120, f: float = 1200.0,
                   size: tuple[int, int] = (600, 600)):
    """Random two-view scene in pixels (origin top-left), true F with x2ᵀ F x1 = 0."""
    w, h = size
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    X = np.c_[rng.uniform(-1, 1, (n, 2)) * 1.2, rng.uniform(4, 7, n)]
    R = rotation(rng, rng.uniform(0.05, 0.25))
    C2 = np.r_[rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)]
    t = -R @ C2
    p1 = X @ K.T
    p2 = (X @ R.T + t) @ K.T
    x1, x2 = p1[:, :2] / p1[:, 2:], p2[:, :2] / p2[:, 2:]
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ skew(t) @ R @ Kinv
    return x1, x2, F / np.linalg.norm(F)


def sign_dist(A: np.ndarray, B: np.ndarray) -> float:
    return min(np.linalg.norm(A - B), np.linalg.norm(A + B))


def test_noise_free_exact():
    rng = np.random.default_rng(1)
    for _ in range(5):
        x1, x2, Ft = two_view_scene(rng)
        for init in ("taubin", "ls"):
            F, info = efns_fundamental(x1, x2, options=EFNSOptions(init=init))
            assert info.converged and info.status == "ok"
            assert sign_dist(F, Ft) < 1e-10
            assert info.rms_px < 1e-8
            assert abs(np.linalg.norm(F) - 1) < 1e-14
            s = np.linalg.svd(F, compute_uv=False)
            assert s[2] < 1e-14 * s[0]


@pytest.mark.parametrize("sigma", [0.5, 1.0, 2.0])
def test_noisy_is_gold_standard_optimum(sigma):
    rng = np.random.default_rng(int(sigma * 10))
    for _ in range(2):
        x1, x2, Ft = two_view_scene(rng)
        y1 = x1 + rng.normal(0, sigma, x1.shape)
        y2 = x2 + rng.normal(0, sigma, x2.shape)
        F, info = efns_fundamental(y1, y2)
        assert info.converged
        c = gold_standard_cost(F, y1, y2)
        assert abs(c - info.cost_px2) < 1e-9 * c
        assert np.isclose(info.rms_px, np.sqrt(c / len(y1)))
        # no larger than the linear methods, Sampson-only (FNS) and the truth
        F_sampson, _ = efns_fundamental(y1, y2, options=EFNSOptions(ml=False))
        for G in (eight_point(y1, y2), taubin_fundamental(y1, y2), F_sampson, Ft):
            assert c <= gold_standard_cost(G, y1, y2) * (1 + 1e-12)
        # a Gold-Standard bundle adjustment (scipy, P2 = [M|e] + 3D points) gains nothing
        _, c_ref = gold_standard_refine(F, y1, y2)
        assert (c - c_ref) / c < 1e-6
        s = np.linalg.svd(F, compute_uv=False)
        assert s[2] < 1e-14 * s[0]


def test_steps_and_inits_agree():
    rng = np.random.default_rng(7)
    x1, x2, Ft = two_view_scene(rng, n=80)
    y1 = x1 + rng.normal(0, 1.0, x1.shape)
    y2 = x2 + rng.normal(0, 1.0, x2.shape)
    F0, i0 = efns_fundamental(y1, y2)
    for opts, F_init in [
        (EFNSOptions(step="midpoint"), None),
        (EFNSOptions(init="ls"), None),
        (EFNSOptions(init="given"), eight_point(y1, y2)),
        (EFNSOptions(center=False), None),
    ]:
        F, info = efns_fundamental(y1, y2, F_init=F_init, options=opts)
        assert info.converged
        assert sign_dist(F, F0) < 1e-7
        assert abs(info.cost_px2 - i0.cost_px2) < 1e-9 * i0.cost_px2


def test_batch_matches_single_and_uneven_sizes():
    rng = np.random.default_rng(3)
    xs1, xs2 = [], []
    for n in (9, 30, 120, 400, 35, 120):
        x1, x2, _ = two_view_scene(rng, n=n)
        xs1.append(x1 + rng.normal(0, 0.7, x1.shape))
        xs2.append(x2 + rng.normal(0, 0.7, x2.shape))
    Fb, infos = efns_fundamental_batch(xs1, xs2, options=EFNSOptions(max_chunk_points=500))
    assert Fb.shape == (6, 3, 3)
    for k in range(6):
        F, info = efns_fundamental(xs1[k], xs2[k])
        assert infos[k].converged and infos[k].n_used == len(xs1[k])
        assert sign_dist(Fb[k], F) < 1e-8
        assert np.isclose(infos[k].cost_px2, info.cost_px2, rtol=1e-9)


def test_degenerate_input_never_nan():
    rng = np.random.default_rng(4)
    x1, x2, Ft = two_view_scene(rng, n=50)
    bad = x1.copy()
    bad[3] = np.nan
    cases = [(x1[:5], x2[:5]), (bad, x2), (np.zeros((50, 2)), x2), (x1, x2[:40])]
    for a, b in cases:
        F, info = efns_fundamental(a, b, F_init=Ft)
        assert not info.converged and info.status == "degenerate"
        assert np.allclose(F, Ft)
        F, info = efns_fundamental(a, b)
        assert not info.converged and np.all(np.isfinite(F))
    # a batch with degenerate and good pairs: the good ones are unaffected
    Fb, infos = efns_fundamental_batch([x1[:5], x1], [x2[:5], x2], F_inits=[Ft, None])
    assert [i.converged for i in infos] == [False, True]
    assert np.all(np.isfinite(Fb)) and sign_dist(Fb[1], Ft) < 1e-10
    # all points on a line through the origin of image 1: never NaN, reported
    line = np.c_[np.linspace(0, 500, 50), np.linspace(0, 300, 50)]
    F, info = efns_fundamental(line, x2, F_init=Ft)
    assert np.all(np.isfinite(F))


def test_outlier_dropping():
    rng = np.random.default_rng(5)
    x1, x2, Ft = two_view_scene(rng, n=150)
    y1 = x1 + rng.normal(0, 0.5, x1.shape)
    y2 = x2 + rng.normal(0, 0.5, x2.shape)
    out = rng.choice(150, 8, replace=False)
    y2[out] += rng.uniform(15, 40, (8, 2)) * rng.choice([-1, 1], (8, 2))
    F_all, i_all = efns_fundamental(y1, y2)
    F_rob, i_rob = efns_fundamental(y1, y2, options=EFNSOptions(outlier_threshold_px=3.0))
    assert i_rob.converged and i_rob.n_dropped >= 8 and i_rob.n_dropped <= 12
    assert not i_rob.inlier_mask[out].any()
    assert i_rob.n_used == i_rob.inlier_mask.sum() == 150 - i_rob.n_dropped
    assert sign_dist(F_rob, Ft) < sign_dist(F_all, Ft)
    assert i_rob.rms_px < 1.0 < i_all.rms_px


def test_optimal_correction_satisfies_constraint():
    rng = np.random.default_rng(6)
    x1, x2, Ft = two_view_scene(rng, n=60)
    y1 = x1 + rng.normal(0, 2.0, x1.shape)
    y2 = x2 + rng.normal(0, 2.0, x2.shape)
    h1, h2 = optimal_correction(Ft, y1, y2)
    r = np.sum(np.c_[h2, np.ones(60)] @ Ft * np.c_[h1, np.ones(60)], axis=1)
    # relative to the algebraic residual of the raw data
    r0 = np.sum(np.c_[y2, np.ones(60)] @ Ft * np.c_[y1, np.ones(60)], axis=1)
    assert np.max(np.abs(r)) < 1e-12 * np.max(np.abs(r0))
    # the corrected points are closer than the truth (they are the optimum for Ft)
    assert np.sum((h1 - y1) ** 2 + (h2 - y2) ** 2) <= np.sum((x1 - y1) ** 2 + (x2 - y2) ** 2)


def _read_fountain_pairs(db: Path, max_pairs: int = 6):
    """Pairs (x1, x2, F, config) through the package's read-only database reader."""
    from gpsfm_colmap.io.database import read_database

    data = read_database(db)
    out = []
    for p in data.usable_pairs:
        if p.F is None or p.num_inliers < 15:
            continue
        x1 = data.keypoints[p.image_id1][p.matches[:, 0]]
        x2 = data.keypoints[p.image_id2][p.matches[:, 1]]
        out.append((x1, x2, p.F, p.config))
        if len(out) >= max_pairs:
            break
    return out


def test_convention_against_colmap_fountain():
    db = shared_path("strecha", "fountain-P11", "database.db")
    pairs = _read_fountain_pairs(db)
    assert pairs
    Fb, infos = efns_fundamental_batch(
        [p[0] for p in pairs], [p[1] for p in pairs], F_inits=[p[2] for p in pairs],
        options=EFNSOptions(init="given"),
    )
    for (x1, x2, Fc, _), F, info in zip(pairs, Fb, infos):
        assert info.converged
        # COLMAP's F and ours both satisfy x2ᵀ F x1 = 0 on the inliers (sub-pixel) ...
        assert info.rms_px < 1.5 and info.rms_px_init < 1.5
        # ... and the swapped convention does not fit at all
        assert np.sqrt(gold_standard_cost(F.T, x1, x2) / len(x1)) > 10 * info.rms_px
        # EFNS lowers COLMAP's Gold-Standard cost and stays close to its F (same sign)
        assert info.rms_px <= info.rms_px_init
        assert np.sum(F * Fc / np.linalg.norm(Fc)) > 0.9


def _gs_directional_derivatives(F, y1, y2, T, h=1e-5):
    """Central differences of the Gold-Standard cost along tangent directions T (k, 3, 3) of
    the normalised F (pixel = H x̄)."""
    H = np.array([[600, 0, 300], [0, 600, 300], [0, 0, 1.0]])
    Hi = np.linalg.inv(H)
    Fn = H.T @ F @ H
    Fn /= np.linalg.norm(Fn)
    return np.array([
        (gold_standard_cost(Hi.T @ (Fn + h * t) @ Hi, y1, y2)
         - gold_standard_cost(Hi.T @ (Fn - h * t) @ Hi, y1, y2)) / (2 * h)
        for t in T
    ])


def test_ml_is_stationary_and_sampson_is_not():
    """The ML solution is a stationary point of the exact Gold-Standard cost on the rank-2
    manifold; the Sampson (FNS-only) solution and the 8-point one are not."""
    rng = np.random.default_rng(2)
    x1, x2, _ = two_view_scene(rng)
    y1 = x1 + rng.normal(0, 2, x1.shape)
    y2 = x2 + rng.normal(0, 2, x2.shape)
    F_ml, info = efns_fundamental(y1, y2)
    F_s, info_s = efns_fundamental(y1, y2, options=EFNSOptions(ml=False))
    assert info.outer_rounds >= 2 and info_s.outer_rounds == 1
    H = np.array([[600, 0, 300], [0, 600, 300], [0, 0, 1.0]])
    u = (H.T @ F_ml @ H).ravel()
    u /= np.linalg.norm(u)
    Fu = u.reshape(3, 3)
    ud = np.stack([np.cross(Fu[1], Fu[2]), np.cross(Fu[2], Fu[0]), np.cross(Fu[0], Fu[1])]).ravel()
    ud /= np.linalg.norm(ud)
    T = rng.normal(size=(6, 9))
    T -= np.outer(T @ u, u) + np.outer(T @ ud, ud)
    T = (T / np.linalg.norm(T, axis=1, keepdims=True)).reshape(-1, 3, 3)
    d_ml = np.abs(_gs_directional_derivatives(F_ml, y1, y2, T)).max()
    d_s = np.abs(_gs_directional_derivatives(F_s, y1, y2, T)).max()
    d_8 = np.abs(_gs_directional_derivatives(eight_point(y1, y2), y1, y2, T)).max()
    assert d_ml < 1e-3 * d_s < 1e-3 * d_8
    assert info.cost_px2 < info_s.cost_px2


def test_bad_given_init_and_planar_scene():
    rng = np.random.default_rng(0)
    f = 1200.0
    K = np.array([[f, 0, 300], [0, f, 300], [0, 0, 1.0]])
    X = np.c_[rng.uniform(-1, 1, (100, 2)), np.full(100, 5.0)]  # one plane: F not unique
    R = rotation(rng, 0.1)
    t = np.array([1, 0.1, 0.2])
    p1, p2 = X @ K.T, (X @ R.T + t) @ K.T
    x1, x2 = p1[:, :2] / p1[:, 2:], p2[:, :2] / p2[:, 2:]
    # noise-free plane: every F = [e']ₓH fits; EFNS may not settle, but must say so, never NaN
    F, info = efns_fundamental(x1, x2)
    assert np.all(np.isfinite(F)) and info.rms_px < 1e-6
    assert info.converged == (info.status == "ok")
    # noisy plane, started from a random F: recovered (retry from Taubin), cost <= Taubin-start.
    # Whether EFNS also settles within max_inner here depends on rounding (the plane leaves X
    # two near-null directions): the numpy route converges on these exact bits but not on 11 of
    # 11 copies perturbed by 1e-13 px, the compiled route on 3 of 12; so only say-so is asked.
    y1 = x1 + rng.normal(0, 0.5, x1.shape)
    y2 = x2 + rng.normal(0, 0.5, x2.shape)
    F_bad = rng.normal(size=(3, 3))
    F, info = efns_fundamental(y1, y2, F_init=F_bad, options=EFNSOptions(init="given"))
    F_t, info_t = efns_fundamental(y1, y2)
    assert info.rms_px < 1.0 < info.rms_px_init
    assert info.converged == (info.status == "ok")
    assert info.cost_px2 <= info_t.cost_px2 * (1 + 1e-9)


def _band_outliers(rng, x1, x2, F, frac=0.1, lo=2.0, hi=4.0):
    """Move ``frac`` of the second-image points 2-4 px off their epipolar line: wrong matches
    that a matcher's 4 px epipolar band lets through (repeated structure)."""
    x2 = x2.copy()
    bad = rng.random(len(x1)) < frac
    line = np.c_[x1, np.ones(len(x1))] @ F.T          # epipolar lines in image 2
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    step = rng.uniform(lo, hi, bad.sum()) * rng.choice([-1, 1], bad.sum())
    x2[bad] += normal[bad] * step[:, None]
    return x2, bad


def test_adaptive_outlier_dropping_removes_band_outliers():
    """3 sigma-hat (robust, per pair) drops wrong matches inside a 4 px band, keeps inliers, and
    brings F closer to the truth than the fit on everything."""
    rng = np.random.default_rng(7)
    err_all, err_drop = [], []
    for _ in range(6):
        x1, x2, Ft = two_view_scene(rng, n=400)
        x1n = x1 + rng.normal(scale=0.3, size=x1.shape)
        x2n, bad = _band_outliers(rng, x1, x2 + rng.normal(scale=0.3, size=x2.shape), Ft)
        F0, _ = efns_fundamental(x1n, x2n, options=EFNSOptions())
        F1, info = efns_fundamental(x1n, x2n, options=EFNSOptions(outlier_sigmas=3.0,
                                                                  max_drop_rounds=1))
        assert info.converged
        assert info.threshold_px is not None and 0.5 <= info.threshold_px < 2.0
        dropped = ~info.inlier_mask
        assert dropped[bad].mean() >= 0.85         # the wrong matches go
        assert dropped[~bad].mean() <= 0.02        # the right ones stay
        err_all.append(sign_dist(F0, Ft))
        err_drop.append(sign_dist(F1, Ft))
    assert np.mean(err_drop) < 0.5 * np.mean(err_all)


def test_max_points_fits_a_subset_and_tests_all():
    rng = np.random.default_rng(8)
    x1, x2, Ft = two_view_scene(rng, n=3000)
    x1n = x1 + rng.normal(scale=0.3, size=x1.shape)
    x2n, bad = _band_outliers(rng, x1, x2 + rng.normal(scale=0.3, size=x2.shape), Ft)
    opts = EFNSOptions(outlier_sigmas=3.0, max_drop_rounds=1)
    F_full, info_full = efns_fundamental_batch([x1n], [x2n], options=opts)
    F_sub, info_sub = efns_fundamental_batch(
        [x1n], [x2n], options=EFNSOptions(**{**opts.__dict__, "max_points": 500}))
    mask = info_sub[0].inlier_mask
    assert mask.shape == (3000,)                   # over every correspondence
    assert (~mask)[bad].mean() >= 0.85 and (~mask)[~bad].mean() <= 0.02
    assert info_sub[0].n_used <= 500 < info_full[0].n_used   # the fit used the subset
    # a 500-point ML fit is close to the 3000-point one (both far closer than the noise level)
    assert sign_dist(F_sub[0], F_full[0]) < 5 * sign_dist(F_full[0], Ft) + 1e-6


def test_threads_give_the_same_estimates():
    """EFNS over several threads (a chunk each) returns exactly what one thread returns."""
    rng = np.random.default_rng(7)
    xs1, xs2 = [], []
    for n in (30, 60, 120, 200, 45, 90, 300, 25):
        x1, x2, _ = two_view_scene(rng, n=n)
        xs1.append(x1 + rng.normal(0, 0.5, x1.shape))
        xs2.append(x2 + rng.normal(0, 0.5, x2.shape))
    F1, i1 = efns_fundamental_batch(xs1, xs2, options=EFNSOptions(max_chunk_points=400))
    F2, i2 = efns_fundamental_batch(xs1, xs2, options=EFNSOptions(max_chunk_points=400,
                                                                  num_threads=2))
    np.testing.assert_array_equal(F1, F2)
    assert [a.cost_px2 for a in i1] == [b.cost_px2 for b in i2]



def test_numpy_route_keeps_blas_on_one_thread(monkeypatch):
    """The numpy route's (9, 9) stacks run with OpenBLAS on one thread, with one EFNS thread as
    with several: OpenBLAS's own threads only spin on them, and beside a busy core (the
    first run's background compile) that made the demo's EFNS 6x slower (4.7 s → 29.6 s)."""
    from gpsfm_colmap.estimators.linalg import BLASThreads, _openblas_thread_controls

    controls = _openblas_thread_controls()
    if not controls:
        pytest.skip("no OpenBLAS thread control in this process")
    seen: list[int] = []
    eigh = np.linalg.eigh

    def counting_eigh(a):
        seen.append(int(controls[0][0]()))
        return eigh(a)

    monkeypatch.setattr(efns_numpy.np.linalg, "eigh", counting_eigh)
    rng = np.random.default_rng(3)
    pairs = [two_view_scene(rng, n=n) for n in (40, 80)]
    xs1 = [x1 + rng.normal(0, 0.5, x1.shape) for x1, _, _ in pairs]
    xs2 = [x2 + rng.normal(0, 0.5, x2.shape) for _, x2, _ in pairs]
    for threads in (1, 2):
        seen.clear()
        with BLASThreads(2):
            efns_numpy.solve_numpy(xs1, xs2, [None, None], EFNSOptions(num_threads=threads))
            after = int(controls[0][0]())
        assert seen and set(seen) == {1}, (threads, set(seen))
        assert after == 2   # restored after the solve

# ---------------------------------------------------------------------------------------------
# the compiled (numba) route against the numpy route (the reference)

needs_numba = pytest.mark.skipif(not kernels.available(), reason="numba not available")

#: Option sets the two routes are compared on (the mapper's first), with the least share of
#: pairs whose numpy answer is reproducible (:func:`_numpy_spread`) and whether the iteration
#: counts must agree too.  Without centring (the last) the fits are ill-conditioned: many are
#: not reproducible, and on the others the last EFNS step lands within the eigen-solvers' own
#: error of the tolerance 1e-10 (LAPACK's in numpy, Jacobi's in the kernel), so one iteration
#: more or less is rounding there.
ROUTE_CASES = {
    "mapper": (EFNSOptions(init="given", outlier_sigmas=3.0, max_drop_rounds=1), 0.6, True),
    "taubin_all_points": (EFNSOptions(), 0.6, True),
    "fixed_threshold": (EFNSOptions(outlier_threshold_px=3.0), 0.6, True),
    "sampson_midpoint": (EFNSOptions(ml=False, step="midpoint", outlier_sigmas=3.0,
                                     max_drop_rounds=2), 0.6, True),
    "ls_subset": (EFNSOptions(init="ls", center=False, outlier_sigmas=2.5, max_points=150),
                  0.3, False),
}


def _pairs_with_outliers(seed: int, n_pairs: int = 14):
    """Noisy pairs (0.7 px) of 40-400 matches, ~10 % wrong matches 2-4 px off their epipolar
    line and a few 15-40 px off, with 8-point starts; plus a degenerate pair (5 points) and
    one with a NaN."""
    rng = np.random.default_rng(seed)
    xs1, xs2, F0 = [], [], []
    for _ in range(n_pairs):
        x1, x2, Ft = two_view_scene(rng, n=int(rng.integers(40, 400)))
        y1 = x1 + rng.normal(0, 0.7, x1.shape)
        y2, _ = _band_outliers(rng, x1, x2 + rng.normal(0, 0.7, x2.shape), Ft)
        gross = rng.choice(len(y2), 3, replace=False)
        y2[gross] += rng.uniform(15, 40, (3, 2)) * rng.choice([-1, 1], (3, 2))
        xs1.append(y1)
        xs2.append(y2)
        F0.append(eight_point(y1, y2))
    bad = xs1[0].copy()
    bad[2] = np.nan
    return xs1 + [xs1[1][:5], bad], xs2 + [xs2[1][:5], xs2[0]], F0 + [F0[1], F0[0]]


def _run(monkeypatch, numpy_route: bool, xs1, xs2, F0, opts):
    if numpy_route:
        monkeypatch.setenv("GPSFM_NO_NUMBA", "1")
    else:
        monkeypatch.delenv("GPSFM_NO_NUMBA", raising=False)
    try:
        return efns_fundamental_batch(xs1, xs2, F_inits=F0, options=opts)
    finally:
        monkeypatch.delenv("GPSFM_NO_NUMBA", raising=False)


def _counts(info) -> tuple:
    return info.outer_rounds, info.inner_iterations, info.status


#: The input change (px) of :func:`_numpy_spread`: far below any real noise, and enough to
#: flip the iteration count of a pair whose count follows the rounding (with two copies of
#: 1e-13 px one such pair passed as reproducible; four copies of either size catch all in 16
#: seeds × 5 option sets).
PERTURB_PX = 1e-11


def _numpy_spread(monkeypatch, xs1, xs2, F0, opts, Fa, infos):
    """How reproducible each pair's numpy-route answer is: four copies of the input perturbed by
    ``PERTURB_PX``.  Returns ``stable`` (K,) — converged with the same iteration counts and status
    every time (the others, slow ill-conditioned fits of hundreds of iterations or none
    settling, follow the rounding of every sum, which no other summation order reproduces) —
    and the largest change of F (sign-aligned), of the cost and of the threshold (relative)."""
    stable = np.array([i.converged for i in infos])
    dF, dc, dt = (np.zeros(len(infos)) for _ in range(3))
    for seed in range(4):
        rng = np.random.default_rng(seed)
        Fc, ic = _run(monkeypatch, True, [x + rng.normal(0, PERTURB_PX, x.shape) for x in xs1],
                      xs2, F0, opts)
        for k, (a, c) in enumerate(zip(infos, ic)):
            stable[k] &= _counts(a) == _counts(c)
            if stable[k]:
                dF[k] = max(dF[k], sign_dist(Fa[k], Fc[k]))
                dc[k] = max(dc[k], abs(c.cost_px2 / a.cost_px2 - 1))
                if a.threshold_px is not None:
                    dt[k] = max(dt[k], abs(c.threshold_px / a.threshold_px - 1))
    return stable, dF, dc, dt


@needs_numba
@pytest.mark.parametrize("case", list(ROUTE_CASES))
def test_compiled_route_matches_numpy(monkeypatch, case):
    """Both routes: the same iteration counts, statuses and inlier masks, and F, costs and
    thresholds as close as the numpy route is to itself under a ``PERTURB_PX`` change of the
    input (and to 1e-9 at least), on every pair whose numpy answer is reproducible (most);
    degenerate pairs alike."""
    opts, min_stable, same_counts = ROUTE_CASES[case]
    xs1, xs2, F0 = _pairs_with_outliers(11)
    Fa, ia = _run(monkeypatch, True, xs1, xs2, F0, opts)
    Fb, ib = _run(monkeypatch, False, xs1, xs2, F0, opts)
    stable, dF, dc, dt = _numpy_spread(monkeypatch, xs1, xs2, F0, opts, Fa, ia)
    assert stable.sum() >= min_stable * len(stable)
    assert np.all(np.isfinite(Fb))
    for k, (a, b) in enumerate(zip(ia, ib)):
        if a.status == "degenerate":
            assert b.status == "degenerate" and a.n_used == b.n_used
            np.testing.assert_allclose(Fb[k], Fa[k], rtol=0, atol=1e-15)   # the unit F_init
            np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)
        if not stable[k]:
            continue
        assert b.status == a.status and b.converged, k
        if same_counts:
            assert _counts(a) == _counts(b), k
        assert a.n_used == b.n_used and a.n_dropped == b.n_dropped, k
        np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)
        assert (a.threshold_px is None) == (b.threshold_px is None), k
        if a.threshold_px is not None:
            assert b.threshold_px == pytest.approx(a.threshold_px, rel=max(1e-9, 10 * dt[k]))
        assert b.cost_px2 == pytest.approx(a.cost_px2, rel=max(1e-9, 10 * dc[k]))
        assert b.rms_px_init == pytest.approx(a.rms_px_init, rel=1e-9)
        assert sign_dist(Fa[k], Fb[k]) < max(1e-9, 10 * dF[k]), k
        assert np.sum(Fa[k] * Fb[k]) > 0, k


@needs_numba
def test_compiled_route_threads_give_the_same_estimates():
    """The compiled route over 1, 2 or 3 threads (blocks of pairs): identical answers."""
    xs1, xs2, F0 = _pairs_with_outliers(12, n_pairs=10)
    opts = ROUTE_CASES["mapper"][0]
    F1, i1 = efns_fundamental_batch(xs1, xs2, F_inits=F0, options=opts)
    for threads in (2, 3):
        F2, i2 = efns_fundamental_batch(
            xs1, xs2, F_inits=F0,
            options=EFNSOptions(**{**opts.__dict__, "num_threads": threads}))
        np.testing.assert_array_equal(F1, F2)
        for a, b in zip(i1, i2):
            assert _counts(a) == _counts(b)
            np.testing.assert_equal([a.cost_px2, a.rms_px_init], [b.cost_px2, b.rms_px_init])
            np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)


@needs_numba
def test_compiled_route_is_the_default(monkeypatch):
    """With numba available the numpy route is not used (GPSFM_NO_NUMBA=1 selects it)."""
    def fail(*args):
        raise AssertionError("numpy route used")

    monkeypatch.setattr(efns_numpy, "solve_numpy", fail)
    rng = np.random.default_rng(2)
    x1, x2, Ft = two_view_scene(rng, n=60)
    F, info = efns_fundamental(x1, x2)
    assert info.converged and sign_dist(F, Ft) < 1e-10
    monkeypatch.setenv("GPSFM_NO_NUMBA", "1")
    with pytest.raises(AssertionError, match="numpy route"):
        efns_fundamental(x1, x2)
