"""The compiled kernels give the same numbers whether a process compiled them or loaded them
from numba's on-disk cache (the first run after installing against the later ones)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from gpsfm_colmap.estimators import kernels

# Fits EFNS on noisy pairs with wrong matches, runs a projective BA and both ADMMs, one
# thread, and prints
# an md5 of every output.  (Run in a fresh interpreter: numba compiles or loads a kernel once
# per process.)
_SCRIPT = r"""
import hashlib, sys
import numpy as np
import gpsfm_colmap
from scipy.spatial.transform import Rotation
from gpsfm_colmap.estimators import kernels
from gpsfm_colmap.estimators.efns import EFNSOptions, efns_fundamental_batch
from gpsfm_colmap.estimators.admm import ADMMOptions, admm_rank6, triplet_consistency
from gpsfm_colmap.estimators.projective_ba import ProjectiveBAOptions, projective_bundle_adjustment
sys.path.insert(0, sys.argv[1])
from test_admm import scene
from test_projective_ba import _perturb, _scene

assert kernels.available()
kernels.set_num_threads(1)
h = lambda a: hashlib.md5(np.ascontiguousarray(a).tobytes()).hexdigest()
rng = np.random.default_rng(7)
x1s, x2s = [], []
for q in range(80):   # two views of a random scene, 1 px noise, 15 % wrong matches
    n = int(rng.integers(60, 400))
    X = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(4, 7, n)]
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.2).as_matrix()
    t = rng.normal(size=3) * np.r_[1.0, 0.3, 0.3]
    K = np.array([[1000.0, 0, 400], [0, 1000.0, 300], [0, 0, 1]])
    p1, p2 = X @ K.T, (X @ R.T + t) @ K.T
    x1 = p1[:, :2] / p1[:, 2:] + rng.normal(size=(n, 2))
    x2 = p2[:, :2] / p2[:, 2:] + rng.normal(size=(n, 2))
    bad = rng.random(n) < 0.15
    x2[bad] = rng.uniform(0, 800, (bad.sum(), 2))
    x1s.append(x1); x2s.append(x2)
F, info = efns_fundamental_batch(x1s, x2s, options=EFNSOptions(num_threads=1))
print("efns", h(np.stack(F)))
P, X, view, track, xy, _, _ = _scene(n=12, m=400, sigma=2e-3, seed=1, outliers=0.05)
P0, X0 = _perturb(P, X, 0.02)
P1, X1, binfo = projective_bundle_adjustment(P0, X0, view, track, xy, ProjectiveBAOptions())
print("ba", h(P1), h(X1), binfo.iterations)
nv, triplets = scene(12, 3, noise=1e-2)
r = admm_rank6(nv.blocks, nv.triplet_edges(triplets), ADMMOptions(max_iterations=400))
c, B = triplet_consistency(nv.triplet_matrices(triplets), 60, return_matrices=True)
print("admm", h(r.F), r.iterations, h(c), h(B))
"""


@pytest.mark.skipif(not kernels.available(), reason="numba is not available (numpy routes)")
def test_compiled_and_cached_kernels_agree(tmp_path):
    """Two processes on one fresh numba cache: the first compiles every EFNS, BA and ADMM
    kernel, the second loads them.  With ``fastmath`` ``contract`` on the kernels this failed
    (the compiled and the cached machine code differed; the kernels package docstring,
    "Rounding")."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("GPSFM_NO_NUMBA", None)
    tests = str(Path(__file__).parent)

    def run() -> str:
        r = subprocess.run([sys.executable, "-c", _SCRIPT, tests], env=env, capture_output=True,
                           text=True, timeout=900)
        assert r.returncode == 0, r.stderr[-3000:]
        return r.stdout

    compiled = run()
    assert list((tmp_path / "cache").rglob("*.nbi")), "numba wrote no cache"
    loaded = run()
    assert all(k in compiled for k in ("efns", "ba", "admm"))
    assert compiled == loaded


def test_a_first_demo_compiles_in_the_background(tmp_path):
    """On a fresh numba cache the demo runs the numpy routes at once while a detached child
    fills the cache (no compile counted in its figure); once the child is done the cache is
    warm and the next demo loads the kernels (nothing compiled, nothing in the background)."""
    import time

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("GPSFM_NO_NUMBA", None)
    env.pop("GPSFM_COMPILE", None)

    def demo() -> subprocess.CompletedProcess:
        r = subprocess.run([sys.executable, "-m", "gpsfm_colmap", "demo", "--num_images", "12",
                            "--output_path", str(tmp_path / "out")], env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        return r

    def warm() -> bool:
        r = subprocess.run([sys.executable, "-c", "from gpsfm_colmap.estimators.kernels "
                            "import cache_is_warm; print(cache_is_warm())"], env=env,
                           capture_output=True, text=True, timeout=120, check=True)
        return r.stdout.strip() == "True"

    assert not warm()
    first = demo()
    assert "a background process compiles them" in first.stderr
    assert "compiling" not in first.stdout  # (its figure has no compile in it)
    assert "demo: registered 12/12" in first.stdout
    lock = tmp_path / "cache" / "gpsfm_warm.lock"
    deadline = time.monotonic() + 900
    while lock.exists() and time.monotonic() < deadline:
        time.sleep(2)
    assert not lock.exists(), (tmp_path / "cache" / "gpsfm_warm.log").read_text()[-3000:]
    assert warm(), (tmp_path / "cache" / "gpsfm_warm.log").read_text()[-3000:]
    second = demo()
    assert "background" not in second.stderr and "compiling" not in second.stderr, \
        second.stderr[-2000:]
    assert "compiling" not in second.stdout
