#!/usr/bin/env python
"""EFNS timing: the numpy route against the compiled (numba) route, in one run.

Random two-view pairs like the mapper's input: focal ~1000 px, 1920×1080 images, 1 px Gaussian
noise, ~10 % wrong matches 2-4 px off their epipolar line (inside a matcher's 4 px band), the
start F an 8-point estimate (the mapper starts from COLMAP's F); the mapper's options
``EFNSOptions(init="given", outlier_sigmas=3.0, max_drop_rounds=1)``.  Both routes solve the same
pairs on one thread (``num_threads=1``, numba's pool at 1); the JIT is warmed up first and its
time (compile or cache load) reported apart.  Prints ms per pair of each route, their ratio and
the largest difference of the two routes' F (sign-aligned) and costs.

Usage: python scripts/benchmarks/bench_efns.py [--pairs 200] [--matches 400] [--repeat 3] [--seed 0]
       [--profile numpy|numba]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from gpsfm_colmap.estimators import kernels
from gpsfm_colmap.estimators.efns import EFNSOptions, efns_fundamental_batch
from gpsfm_colmap.estimators.reference import eight_point

#: The mapper's EFNS options (gpsfm_colmap/controllers/mapper.py).
MAPPER_OPTIONS = EFNSOptions(init="given", outlier_sigmas=3.0, max_drop_rounds=1)


def _rotation(rng: np.random.Generator, angle: float) -> np.ndarray:
    a = rng.normal(size=3)
    a *= angle / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.linalg.norm(a)
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


def make_pair(rng: np.random.Generator, n: int, focal: float = 1000.0,
              size: tuple[int, int] = (1920, 1080), sigma: float = 1.0,
              outliers: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One random pair: x1, x2 (n, 2) pixels (noisy, ``outliers`` of them 2-4 px off their
    epipolar line) and the true F (3, 3), x2ᵀ F x1 = 0, unit norm."""
    w, h = size
    f = focal * rng.uniform(0.8, 1.2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    # points in front of camera 1, inside its frame
    z = rng.uniform(4, 12, n)
    px = np.c_[rng.uniform(0, w, n), rng.uniform(0, h, n)]
    X = np.c_[(px - K[:2, 2]) / f * z[:, None], z]
    R = _rotation(rng, rng.uniform(0.05, 0.3))
    C2 = rng.normal(size=3) * np.array([1.0, 0.3, 0.5])
    t = -R @ C2
    p1, p2 = X @ K.T, (X @ R.T + t) @ K.T
    x1, x2 = p1[:, :2] / p1[:, 2:], p2[:, :2] / p2[:, 2:]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ tx @ R @ Ki
    F /= np.linalg.norm(F)
    x1 = x1 + rng.normal(0, sigma, x1.shape)
    x2 = x2 + rng.normal(0, sigma, x2.shape)
    bad = rng.random(n) < outliers
    line = np.c_[x1, np.ones(n)] @ F.T
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    step = rng.uniform(2.0, 4.0, bad.sum()) * rng.choice([-1, 1], bad.sum())
    x2[bad] += normal[bad] * step[:, None]
    return x1, x2, F


def make_pairs(pairs: int, matches: int, seed: int = 0, spread: float = 0.0):
    """``pairs`` random pairs of ``matches`` correspondences (± ``spread`` relative): lists of
    x1s, x2s (N, 2) and the 8-point start F (3, 3) of each."""
    rng = np.random.default_rng(seed)
    x1s, x2s, F0s = [], [], []
    for _ in range(pairs):
        n = int(round(matches * rng.uniform(1 - spread, 1 + spread)))
        x1, x2, _ = make_pair(rng, n)
        x1s.append(x1)
        x2s.append(x2)
        F0s.append(eight_point(x1, x2))
    return x1s, x2s, F0s


def run(x1s, x2s, F0s, numba: bool, options: EFNSOptions = MAPPER_OPTIONS):
    """One EFNS batch on the numba route (``numba``) or the numpy one (GPSFM_NO_NUMBA)."""
    saved = os.environ.get("GPSFM_NO_NUMBA")
    if numba:
        os.environ.pop("GPSFM_NO_NUMBA", None)
    else:
        os.environ["GPSFM_NO_NUMBA"] = "1"
    try:
        return efns_fundamental_batch(x1s, x2s, F_inits=F0s, options=options)
    finally:
        if saved is None:
            os.environ.pop("GPSFM_NO_NUMBA", None)
        else:
            os.environ["GPSFM_NO_NUMBA"] = saved


def _best_time(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--matches", type=int, default=400)
    ap.add_argument("--spread", type=float, default=0.0,
                    help="relative spread of the match counts (0.25: 300-500 for 400)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per route (best is shown)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", choices=["numpy", "numba"],
                    help="print a cProfile of one run of this route instead")
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.matches < 8:
        print("error: --pairs >= 1 and --matches >= 8", file=sys.stderr)
        return 2
    have_numba = kernels.available()
    if have_numba:
        kernels.set_num_threads(1)
    x1s, x2s, F0s = make_pairs(args.pairs, args.matches, args.seed, args.spread)
    print(f"{args.pairs} pairs x {args.matches} matches (spread {args.spread}), "
          f"mapper options, one thread; numba {'on' if have_numba else 'UNAVAILABLE'}")

    if args.profile:
        import cProfile
        import pstats

        if args.profile == "numba" and have_numba:
            run(x1s[:2], x2s[:2], F0s[:2], True)   # compile outside the profile
        prof = cProfile.Profile()
        prof.enable()
        run(x1s, x2s, F0s, args.profile == "numba")
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
        return 0

    if have_numba:   # JIT: compile, or load numba's on-disk cache
        t0 = time.perf_counter()
        run(x1s[:1], x2s[:1], F0s[:1], True)
        print(f"numba warm-up (compile or cache load): {time.perf_counter() - t0:.2f} s")
    run(x1s[:2], x2s[:2], F0s[:2], False)   # numpy's first-call costs out of the timing

    t_np = _best_time(lambda: run(x1s, x2s, F0s, False), args.repeat)
    print(f"numpy route: {1e3 * t_np / args.pairs:8.3f} ms/pair")
    if not have_numba:
        return 0
    t_nb = _best_time(lambda: run(x1s, x2s, F0s, True), args.repeat)
    print(f"numba route: {1e3 * t_nb / args.pairs:8.3f} ms/pair   "
          f"(numpy / numba = {t_np / t_nb:.1f}x)")

    # same answers?
    Fa, ia = run(x1s, x2s, F0s, False)
    Fb, ib = run(x1s, x2s, F0s, True)
    dF = max(min(np.linalg.norm(a - b), np.linalg.norm(a + b)) for a, b in zip(Fa, Fb))
    dc = max(abs(a.cost_px2 - b.cost_px2) / max(a.cost_px2, 1e-300) for a, b in zip(ia, ib))
    counts = sum((a.outer_rounds, a.inner_iterations) != (b.outer_rounds, b.inner_iterations)
                 for a, b in zip(ia, ib))
    status = sum(a.status != b.status for a, b in zip(ia, ib))
    masks = sum(not np.array_equal(a.inlier_mask, b.inlier_mask) for a, b in zip(ia, ib))
    print(f"max |F_numpy - F_numba| = {dF:.2e} (sign-aligned), max relative cost difference "
          f"= {dc:.2e}; pairs with other iteration counts {counts}, statuses {status}, inlier "
          f"masks {masks} (of {len(ia)}; counts follow the rounding on slow fits)")
    n_conv = sum(i.converged for i in ib)
    print(f"converged {n_conv}/{len(ib)}, mean inner iterations "
          f"{np.mean([i.inner_iterations for i in ib]):.1f}, mean outer rounds "
          f"{np.mean([i.outer_rounds for i in ib]):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
