"""Compiled kernels (numba) for the hot loops numpy cannot batch without Python overhead.

Why numba: the projective BA's reduced camera system is a sum over every pair of observations of
one track (about a million at 200 images), grouped by camera pair.  numpy does each group with
one GEMM, but at thousands of camera pairs the Python loop over groups, the gathers and the
temporaries cost more than the arithmetic (0.5-0.8 s an iteration at 200 images).  The kernel
does the same sums in one compiled pass, cameras spread over threads, with no
temporaries; the linearisation, the Schur right-hand side and the back-substitution are
compiled passes over the observations too (the whole BA 2-2.8x faster than with the sums
alone on the paper's datasets).  numba installs from PyPI wheels (Linux,
macOS, Windows; CPython 3.10-3.13), so the README's one command still needs no compiler; it
is imported lazily and every kernel has the numpy path as a fallback (``GPSFM_NO_NUMBA=1``
forces it; the tests compare the two).

Layout: this module holds the runtime (:func:`available`, the threads, the compile
announcement) and the public functions the estimators call, which prepare the arrays and hold
the numpy fallbacks; the compiled functions live in one submodule per caller, imported (with
numba) only when the compiled route is used: :mod:`.projective_ba` (projective_ba.py),
:mod:`.admm` (admm.py), :mod:`.efns` (efns_compiled.py: EFNS, whose docstring has why and
how), and :mod:`.linalg`, the Jacobi eigen-solver that ADMM and EFNS share.  Every compiled
function is a module-level ``numba.njit`` with ``cache=True``: numba compiles each on its
first call and keeps it in its on-disk cache, keyed by its own source file (an edit of one
submodule recompiles that submodule's functions, but not their cached callers in another
submodule: :mod:`.linalg` says what to do after editing it).  They are not closures: numba's
cache keys a closure on its pickled cells, and a cell holding a dispatcher pickles with a
per-process id, which made every process recompile.

Threads: :func:`set_num_threads` (the mapper's ``--num_threads``) sets numba's pool; the
camera-pair kernel gives each camera its own output rows, and the observation passes split the
tracks into a fixed number of chunks whose per-camera sums are added in chunk order, so no
result depends on the thread count (tested bit for bit).  The EFNS pass is serial and releases
the GIL: efns_compiled.py runs blocks of pairs on Python threads.

Rounding, the same in every process: the kernels are compiled without ``fastmath`` (strict
IEEE), but for one leaf of EFNS (:mod:`.efns`'s ``_efns_x_matrix``, which calls nothing).  With
``contract`` (FMA) on every kernel, a process that compiled them ran other machine code than
one that loaded them from numba's cache, on the same inputs: 2 of castle-P30's first 60 F's
differed by 5e-13, the projective BA's output differed, and so did the first run's model after
installing from the later runs' (a helper — or a parallel loop's body, compiled as its own
function — runs as compiled alone in the first process, as optimised again inside its caller
from the cache, and FMA contraction depends on which).  The cost, measured on this
project's 2-core machine: EFNS at 154 matches a pair 0.456 → 0.58 ms with strict IEEE
everywhere; with reassociation kept in that one leaf 0.513-0.518 ms against 0.495-0.499 with
the old flags in the same run; the projective BA's seconds unchanged (House 0.095 / 0.082 s,
Park Gate 1.31 / 1.32 s).
``tests/test_kernels.py::test_compiled_and_cached_kernels_agree`` compiles them in a fresh
cache and compares.
"""

from __future__ import annotations

import importlib
import os
import threading
import time

import numpy as np

from ...log import logger

__all__ = ["available", "zlib_after_pycolmap", "set_num_threads", "get_num_threads",
           "camera_pair_blocks", "linearize_blocks", "schur_reduce", "schur_back_substitute",
           "triplet_admm", "rank6_step", "efns_prepare", "efns_outputs", "efns_solve",
           "efns_fields", "compile_seconds", "use_numpy_routes", "cache_is_warm", "cache_dir"]

_numba = None
#: The compiled submodules imported so far (name -> module), and what a first compile of each
#: is announced as.
_modules: dict = {}
_WHAT = {"projective_ba": "the projective BA's kernels", "admm": "the ADMM projections",
         "efns": "the EFNS kernels"}


def zlib_after_pycolmap() -> bool:
    """True when Python's ``zlib`` module was first imported after pycolmap's extension.

    pycolmap's 4.2 Linux wheels export zlib's symbols from their extension (``deflate``,
    ``deflateReset``, ...), which also loads the system's ``libz.so.1``: that library's own
    calls then bind to the extension's copies, so a ``zlib`` module loaded afterwards aborts
    the process on its first stream (``import pycolmap, zlib; zlib.compress(b"x" * 400)``:
    "free(): invalid pointer"; docs/limits.md).  The order of ``sys.modules`` (insertion
    order) tells.
    """
    import sys

    names = list(sys.modules)
    if "pycolmap._core" not in sys.modules:
        return False
    return "zlib" not in sys.modules or names.index("zlib") > names.index("pycolmap._core")


#: The child that mangles for :func:`_mangle_in_a_child`: zlib in a process without pycolmap.
_MANGLE_CHILD = (
    "import base64, json, sys, zlib\n"
    "a = json.load(sys.stdin)\n"
    "c = zlib.compressobj(zdict=base64.b64decode(a['zdict']), level=zlib.Z_BEST_COMPRESSION,"
    " **a['config'])\n"
    "out = c.compress(a['summary'].encode()) + c.flush()\n"
    "sys.stdout.write(base64.b64encode(out).decode())\n")


def _mangle_in_a_child(numba) -> bool:
    """numba's one use of zlib made safe in a process where pycolmap broke it
    (:func:`zlib_after_pycolmap`): the name a compile gives each set of compiler flags
    (``TargetConfig.get_mangle_string``, zlib-compressed) computed by a Python child
    process that never loads pycolmap — the same bytes, so the kernels in numba's on-disk
    cache are the same ones as in any other process — and kept per flag set (a run's
    kernels use a handful).  Loading a kernel from the cache does not mangle.  False when
    the child cannot run (the numpy routes are then used)."""
    import base64
    import json
    import subprocess
    import sys

    from numba.core import targetconfig

    names: dict = {}

    def get_mangle_string(self) -> str:
        key = (type(self), self.summary())
        if key not in names:
            args = dict(zdict=base64.b64encode(self._make_compression_dictionary()).decode(),
                        config=dict(self._ZLIB_CONFIG), summary=key[1])
            out = subprocess.run([sys.executable, "-I", "-S", "-c", _MANGLE_CHILD],
                                 input=json.dumps(args), capture_output=True, text=True,
                                 timeout=60, check=True)
            names[key] = out.stdout
        return names[key]

    try:
        probe = get_mangle_string(numba.core.compiler.Flags())
    except (OSError, subprocess.SubprocessError) as e:
        logger.warning("pycolmap was imported before gpsfm_colmap, which breaks Python's zlib "
                       "in this process, and no child process could stand in for it (%s); "
                       "the slower numpy routes are used", e)
        return False
    if not probe:
        return False
    targetconfig.TargetConfig.get_mangle_string = get_mangle_string
    logger.debug("pycolmap was imported first: numba's names are mangled in a child process")
    return True


def available() -> bool:
    """True when numba imports (and ``GPSFM_NO_NUMBA`` is not set).  After a ``pycolmap``
    import that broke zlib (:func:`zlib_after_pycolmap`), numba's one use of zlib is made
    safe first (:func:`_mangle_in_a_child`)."""
    global _numba
    if os.environ.get("GPSFM_NO_NUMBA"):
        return False
    if _numba is None:
        # numba's OpenMP threads spin after each parallel region, against the BLAS threads of
        # the next factorization (the 98-image survey's BA: linearisation + Cholesky 51 ms,
        # 38 ms passive); a user's own setting is kept.  (Process-wide: an OpenMP runtime
        # loaded later — pycolmap's, imported after this — waits passively too.)
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        try:
            import numba
            import numba.core.compiler

            _numba = numba
        except Exception as e:  # pragma: no cover - numba is a dependency
            logger.debug("numba unavailable (%s); numpy fallbacks are used", e)
            _numba = False
        if _numba and zlib_after_pycolmap() and not _mangle_in_a_child(_numba):
            _numba = False
        if _numba:
            _listen_to_compiles(_numba)
    return bool(_numba)


def use_numpy_routes() -> None:
    """The numpy routes for the rest of this process (one route a process: a run's model
    does not depend on when a kernel became available): what a run does while a background
    process fills numba's cache (controllers.warm_kernels).  Call it before the first
    kernel; :func:`available` is False from here on."""
    global _numba
    _numba = False


def cache_dir():
    """numba's cache folder for these kernels (``NUMBA_CACHE_DIR``, else this package's
    ``__pycache__``: with NUMBA_CACHE_DIR set numba caches there and only there).  A guess of
    numba's own locator, used only to tell a warm cache (the announcement, the background
    compile), never to read or write numba's own files."""
    from pathlib import Path

    user = os.environ.get("NUMBA_CACHE_DIR")
    return Path(user) if user else Path(__file__).parent / "__pycache__"


def _stems(name: str) -> list[str]:
    """The compiled functions of submodule ``name`` as ``submodule.function``."""
    return [f"{name}.{f}" for f in importlib.import_module(f"{__name__}.{name}").__all__]


def _has_index(d, stem: str) -> bool:
    return d.is_dir() and any(d.rglob(f"{stem}-*.nbi"))


def cache_is_warm() -> bool:
    """Every kernel has an entry in numba's on-disk cache (an entry a changed source
    invalidates is recompiled on first use, as without one)."""
    d = cache_dir()
    return all(_has_index(d, stem) for name in _WHAT for stem in _stems(name))


def _announce_compile(stems, what: str) -> None:
    """Say so, once a process, when numba is about to compile ``what`` rather than load it from
    its on-disk cache: the first run after installing spends up to a minute there, which a
    user would otherwise take for a hang.  ``stems``: the compiled functions as
    ``submodule.function`` (numba's index file of one is ``submodule.function-LINE.pyXY.nbi``);
    announced when one of them has none (:func:`cache_dir`; :func:`compile_seconds`
    measures what it cost)."""
    d = cache_dir()
    if all(_has_index(d, stem) for stem in stems):
        return
    if _announced:
        logger.debug("compiling %s with numba", what)
        return
    _announced.append(what)
    logger.info("compiling %s with numba (once after installing: up to a minute or two for "
                "all of the kernels; later runs load them from numba's cache)", what)


#: What was announced (the first compile of a process is; the others go to DEBUG).
_announced: list[str] = []
#: One submodule imported (and its compile announced) at a time: the view-graph cleaning
#: calls the ADMM kernels from several threads at once.
_modules_lock = threading.Lock()


def _module(name: str):
    """The compiled submodule ``name`` (imported, with numba, on first use; its functions
    compile, or load from numba's cache, on their first call); a compile from scratch is
    announced."""
    mod = _modules.get(name)
    if mod is None:
        with _modules_lock:
            mod = _modules.get(name)
            if mod is None:
                mod = importlib.import_module(f"{__name__}.{name}")
                _announce_compile([f"{name}.{f}" for f in mod.__all__], _WHAT[name])
                _modules[name] = mod
    return mod


class _CompileTimer:
    """numba's "numba:compile" events (a dispatcher compiling, not loading from the cache),
    timed from the outermost start to its end (a kernel's compile compiles its callees
    inside it; numba compiles one at a time, under its compiler lock)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._depth = 0
        self._t0 = 0.0

    def on_start(self, event) -> None:
        if self._depth == 0:
            self._t0 = time.perf_counter()
        self._depth += 1

    def on_end(self, event) -> None:
        self._depth -= 1
        if self._depth == 0:
            self.seconds += time.perf_counter() - self._t0



_compile_timer = _CompileTimer()


def compile_seconds() -> float:
    """Seconds this process has spent compiling kernels with numba (0 when every kernel came
    from numba's cache, or numba is not used): a first run after installing reports it apart
    from the stages' times."""
    return _compile_timer.seconds


def _listen_to_compiles(numba) -> None:
    from numba.core import event

    class Listener(event.Listener):
        def on_start(self, e):
            _compile_timer.on_start(e)

        def on_end(self, e):
            _compile_timer.on_end(e)

    event.register("numba:compile", Listener())


def set_num_threads(n: int) -> int:
    """Threads of the compiled kernels: ``n`` > 0, or all cores for n ≤ 0; returns the count."""
    count = os.cpu_count() or 1
    n = count if n is None or n <= 0 else int(n)
    if available():
        n = max(1, min(n, _numba.config.NUMBA_NUM_THREADS))
        _numba.set_num_threads(n)
    return n


def get_num_threads() -> int:
    return _numba.get_num_threads() if available() else 1


# ---------------------------------------------------------------------------------------------
# The projective BA (projective_ba.py): the reduced camera system and the per-observation
# passes (compiled: .projective_ba).


#: Chunks of the per-observation sums of the linearisation and the Schur terms (fixed, not the
#: thread count, so that the sums do not depend on it): at most this many, of at least
#: ``_OBS_PER_CHUNK`` observations.
_MAX_CHUNKS = 16
_OBS_PER_CHUNK = 20_000


def camera_pair_blocks(Qt: np.ndarray, QhT: np.ndarray, XXt: np.ndarray, pair_a: np.ndarray,
                       pair_b: np.ndarray, pair_j: np.ndarray, pair_key: np.ndarray, q: int,
                       cam_start: np.ndarray, cam_key_start: np.ndarray,
                       key_order: np.ndarray | None = None) -> np.ndarray:
    """Σ over the observation pairs of each camera pair of (Q̂_a V⁻¹ Q̂_bᵀ) ⊗ (X_j X_jᵀ).

    Args:
        Qt: (k, 3, 3) Q̂_o V_j⁻¹ per observation; QhT: (k, 3, 3) Q̂_oᵀ.
        XXt: (m, 16) X_j X_jᵀ per point (row-major 4×4).
        pair_a, pair_b, pair_j: (p,) the observations and the point of each pair, sorted by
            the camera of a, then in track order; pair_key: (p,) the camera pair of each, in
            [0, q), camera pairs sorted (i, k) with i the camera of a; cam_start: (n+1,)
            the pair range of each camera (of a); cam_key_start: (n+1,) the range of camera
            pairs (i, ·) of each camera i; key_order:
            (p,) the pairs sorted by pair_key (stable), for the numpy route (computed here
            when not given: pass it to sort once per problem, not per call).

    Returns:
        (q, 12, 12) blocks, rows and columns ordered as vec(P) row-major (3 rows × 4).

    The compiled kernel gives each camera its own pairs (their blocks are its rows: no shared
    buffers, no write conflicts) and walks them in track order, so that what one pair reads
    lies beside what the last one read.  Walking the pairs grouped by camera pair instead (the
    previous kernel) gathered three scattered rows per pair: 2.7× slower on De Guerre (584k
    pairs, 630 camera pairs: 138 → 51 ms with two threads).
    """
    if available():
        fn = _module("projective_ba").camera_pair_kernel
        n = len(cam_start) - 1
        # cameras dealt alternately from both ends: a camera's pairs are those to cameras after
        # it, so the first ones have more (threads take contiguous ranges of this order)
        cam_order = np.empty(n, np.int64)
        cam_order[0::2] = np.arange((n + 1) // 2)
        cam_order[1::2] = np.arange(n - 1, (n + 1) // 2 - 1, -1)
        out = np.zeros((q, 12, 12))
        fn(np.ascontiguousarray(Qt), np.ascontiguousarray(QhT), np.ascontiguousarray(XXt),
           pair_a.astype(np.int64, copy=False), pair_b.astype(np.int64, copy=False),
           pair_j.astype(np.int64, copy=False), pair_key.astype(np.int64, copy=False),
           cam_start.astype(np.int64, copy=False), cam_key_start.astype(np.int64, copy=False),
           cam_order, out)
        return out
    # numpy: one GEMM (9 × p)(p × 16) per camera pair, over the pairs grouped by camera pair
    order = np.argsort(pair_key, kind="stable") if key_order is None else key_order
    key_start = np.searchsorted(pair_key[order], np.arange(q + 1))
    pa, pb, pj = pair_a[order], pair_b[order], pair_j[order]
    R = np.zeros((q, 9, 16))
    for t in range(q):
        s0, s1 = key_start[t], key_start[t + 1]
        M = np.matmul(Qt.take(pa[s0:s1], axis=0), QhT.take(pb[s0:s1], axis=0))
        np.dot(M.reshape(-1, 9).T, XXt.take(pj[s0:s1], axis=0), out=R[t])
    return R.reshape(q, 3, 3, 4, 4).transpose(0, 1, 3, 2, 4).reshape(q, 12, 12)



def linearize_blocks(P: np.ndarray, X: np.ndarray, C: np.ndarray, view: np.ndarray,
                     track: np.ndarray, e: np.ndarray, r: np.ndarray, w: np.ndarray,
                     omega: np.ndarray, track_start: np.ndarray):
    """The projective BA's per-observation sums in one compiled pass (projective_ba._linearize
    has the same in numpy, the fallback, and the notation): observations sorted by track.

    Args:
        P: (n, 3, 4) cameras; X: (m, 4) points; C: (m, 4, 3) their tangent bases.
        view, track: (k,) of each observation; e: (k, 2) projections (x̂, ŷ); r: (k, 2)
            residuals; w: (k,) safe depths; omega: (k,) IRLS weights; track_start: (m,).

    Returns:
        V (m, 3, 3), g_p (m, 3), Q̂ (k, 3, 3), T (n, 4, 16) (the four distinct coefficients
        of each camera's diagonal block times vec(X Xᵀ), summed), g_c (n, 12); or None when
        numba is unavailable.

    numpy spent ~80 ms on these at De Guerre's 106k observations, in (k, 2, 4) temporaries,
    batched 2×4 @ 4×3 products and a sparse product; here each observation is read once.
    Tracks are split into a fixed number of chunks (not the thread count), each with its own
    per-camera sums, added in chunk order: the result does not depend on the threads.
    """
    if not available():
        return None
    fn = _module("projective_ba").linearize_kernel
    n, m, k = len(P), len(X), len(view)
    n_chunks = int(max(1, min(_MAX_CHUNKS, k // _OBS_PER_CHUNK)))
    V = np.empty((m, 3, 3))
    g_p = np.empty((m, 3))
    Qh = np.empty((k, 3, 3))
    T_buf = np.zeros((n_chunks, n, 4, 16))
    gc_buf = np.zeros((n_chunks, n, 12))
    fn(np.ascontiguousarray(P, dtype=float), np.ascontiguousarray(X, dtype=float),
       np.ascontiguousarray(C, dtype=float), view.astype(np.int64, copy=False),
       track.astype(np.int64, copy=False), np.ascontiguousarray(e), np.ascontiguousarray(r),
       np.ascontiguousarray(w), np.ascontiguousarray(omega, dtype=float),
       track_start.astype(np.int64, copy=False), n_chunks, V, g_p, Qh, T_buf, gc_buf)
    # (chunk order, as the pair sums: a cumulative sum's last row)
    T = T_buf[0].copy()
    g_c = gc_buf[0].copy()
    for c in range(1, n_chunks):
        T += T_buf[c]
        g_c += gc_buf[c]
    return V, g_p, Qh, T, g_c



def schur_reduce(Qh: np.ndarray, Vinv: np.ndarray, g_p: np.ndarray, X: np.ndarray,
                 view: np.ndarray, track_start: np.ndarray, n_views: int):
    """Q̂_o V_j⁻¹ (k, 3, 3) and the reduced right-hand side's Σ_o W_o V⁻¹ g_p (n, 12), W_o z =
    X_j ⊗ (Q̂_o z), in one compiled pass over the observations (sorted by track); None without
    numba.  Per-camera sums in a fixed number of chunks, added in order (thread-independent).
    """
    if not available():
        return None
    fn = _module("projective_ba").schur_reduce_kernel
    k = len(view)
    n_chunks = int(max(1, min(_MAX_CHUNKS, k // _OBS_PER_CHUNK)))
    Qt = np.empty((k, 3, 3))
    h_buf = np.zeros((n_chunks, n_views, 12))
    fn(np.ascontiguousarray(Qh), np.ascontiguousarray(Vinv), np.ascontiguousarray(g_p),
       np.ascontiguousarray(X, dtype=float), view.astype(np.int64, copy=False),
       track_start.astype(np.int64, copy=False), n_chunks, Qt, h_buf)
    h = h_buf[0].copy()
    for c in range(1, n_chunks):
        h += h_buf[c]
    return Qt, h


def schur_back_substitute(Qh: np.ndarray, Vinv: np.ndarray, g_p: np.ndarray, X: np.ndarray,
                          dP: np.ndarray, view: np.ndarray, track_start: np.ndarray):
    """The points' step δ_p = V⁻¹(−g_p − Σ_o Q̂_oᵀ (ΔP_i X_j)) (m, 3), compiled; None without
    numba."""
    if not available():
        return None
    fn = _module("projective_ba").schur_back_kernel
    dp = np.empty((len(X), 3))
    fn(np.ascontiguousarray(Qh), np.ascontiguousarray(Vinv), np.ascontiguousarray(g_p),
       np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(dP, dtype=float),
       view.astype(np.int64, copy=False), track_start.astype(np.int64, copy=False), dp)
    return dp



# ---------------------------------------------------------------------------------------------
# ADMM (admm.py): the rank-6 projection of every triplet matrix, eqs. (9)-(10) (compiled: .admm).


def triplet_admm(T_hat: np.ndarray, iterations: int, alpha: float, tol: float,
                 min_iterations: int, cold_every: int):
    """admm.triplet_consistency compiled: each triplet's own ADMM in one pass (no batch to
    gather from and scatter to each iteration), its rank-6 projections by warm Jacobi sweeps.
    Returns (c (m,), B (m, 9, 9)); None without numba."""
    if not available():
        return None
    fn = _module("admm").triplet_admm_kernel
    T_hat = np.ascontiguousarray(T_hat, dtype=np.float64)
    c = np.empty(len(T_hat))
    B = np.empty_like(T_hat)
    fn(T_hat, int(iterations), float(alpha), float(tol), int(min_iterations),
       int(cold_every), c, B)
    return c, B


def rank6_step(T: np.ndarray, Gamma: np.ndarray, V: np.ndarray, warm: bool, B: np.ndarray
               ) -> np.ndarray | None:
    """One ADMM projection and multiplier update over the triplets, compiled: B_k = the
    nearest rank-6 matrix of T_k − Γ_k (its three eigenvalues of smallest |λ| removed), then
    Γ_k += B_k − T_k; all (m, 9, 9), B and Γ written in place.  The eigenvectors V (m, 9, 9)
    are kept from one call to the next (``warm``: V holds the last iteration's): warm Jacobi
    sweeps instead of a LAPACK call per 9×9 matrix, the numpy route's largest cost on small
    problems (House: 969 iterations).  Returns sums (m, 2): ‖B_k − T_k‖², ‖T_k‖²; None
    without numba."""
    if not available():
        return None
    fn = _module("admm").rank6_step_kernel
    sums = np.empty((len(T), 2))
    fn(T, Gamma, V, bool(warm), B, sums)
    return sums



# ---------------------------------------------------------------------------------------------
# EFNS (efns_compiled.py): each pair fitted alone (compiled: .efns).


def efns_prepare(x1: np.ndarray, x2: np.ndarray, start: np.ndarray, G: np.ndarray,
                 has_g: np.ndarray, f0: float, center: bool, need_moments: bool) -> dict:
    """Normalise K pairs for :func:`efns_solve` (efns_numpy._normalised_inputs' numeric part).

    Args:
        x1, x2: (P, 2) pixel points of all pairs, pair q in rows ``start[q]:start[q+1]``.
        start: (K+1,) row offsets; G: (K, 3, 3) given F (pixels, x2ᵀ F x1 = 0) where has_g (K,).
        need_moments: also return M = Σ ξξᵀ and N_T = Σ V0[ξ] (for the Taubin / LS starts).

    Returns:
        dict of ``y1, y2`` (P, 2) normalised points x̄ = (x − c)/f0; ``centers`` (K, 4) c1, c2;
        ``valid`` (K,) bool (all finite, non-vanishing spread); ``ug`` (K, 9) unit vec(H2ᵀ G H1)
        (NaN without a given F); ``M``, ``NT`` (K, 9, 9) or None.
    """
    prepare = _module("efns").prepare_kernel
    K = len(start) - 1
    out = {"y1": np.empty_like(x1), "y2": np.empty_like(x2), "centers": np.empty((K, 4)),
           "valid": np.zeros(K, np.bool_), "ug": np.full((K, 9), np.nan)}
    M = np.zeros((K if need_moments else 0, 9, 9))   # written only when need_moments
    NT = np.zeros_like(M)
    prepare(x1, x2, start.astype(np.int64, copy=False), bool(center), float(f0),
            np.ascontiguousarray(G, dtype=float), np.ascontiguousarray(has_g, dtype=np.bool_),
            bool(need_moments), out["y1"], out["y2"], out["centers"], out["valid"], out["ug"],
            M, NT)
    out["M"], out["NT"] = (M, NT) if need_moments else (None, None)
    return out


def efns_outputs(K: int, P: int) -> dict:
    """Output arrays of :func:`efns_solve` for K pairs of P points in all."""
    return {"F": np.zeros((K, 3, 3)), "ints": np.zeros((K, 3), np.int64),
            "flags": np.zeros((K, 3), np.bool_), "costs": np.full((K, 3), np.nan),
            "keep": np.zeros(P, np.bool_)}


def efns_solve(y1: np.ndarray, y2: np.ndarray, start: np.ndarray, valid: np.ndarray,
               u0: np.ndarray, ug: np.ndarray, has_g: np.ndarray, centers: np.ndarray, *,
               f0: float, ml: bool, max_outer: int, midpoint: bool, relax_below: float,
               max_inner: int, tol: float, tol_outer: float, dropping: bool,
               max_drop_rounds: int, sigmas: float, min_thr: float, hi_thr: float,
               out: dict | None = None, rows: tuple[int, int] | None = None) -> dict:
    """The whole EFNS fit of each valid pair (efns_numpy._solve_chunk for one pair): EFNS + optimal
    corrections, outlier dropping, rank 2, Gold-Standard costs, F in pixels.  Releases the
    GIL: calls on disjoint ``rows`` may run on several threads at once.

    Args:
        y1, y2: (P, 2) normalised points, pair q in rows ``start[q]:start[q+1]``; valid (K,).
        u0: (K, 9) starts; ug (K, 9) the given F (normalised, unit) where has_g (K,);
        centers: (K, 4) c1, c2 of x̄ = (x − c)/f0.  Options as in :class:`~..efns.EFNSOptions`
        (thresholds ``min_thr``, ``hi_thr`` in normalised units, ``sigmas`` 0 = off).
        out: :func:`efns_outputs` to write into (new ones when None); rows: (lo, hi), only
            pairs lo..hi-1 (all when None).

    Returns:
        ``out`` with the views ``F`` (K, 3, 3) unit, pixels, before sign alignment;
        ``outer``, ``inner``, ``n_used`` (K,) int; ``ok``, ``inner_ok``, ``finite`` (K,)
        bool; ``cost``, ``cost_init`` (K,) px² (NaN without a given F); ``thr2`` (K,) squared
        threshold (normalised; NaN without dropping); ``keep`` (P,) bool, the points used.
    """
    solve = _module("efns").solve_kernel
    K = len(start) - 1
    lo, hi = (0, K) if rows is None else rows
    if out is None:
        out = efns_outputs(K, len(y1))
    F, ints, flg, costs = out["F"], out["ints"], out["flags"], out["costs"]
    solve(y1, y2, start.astype(np.int64, copy=False), np.ascontiguousarray(valid, np.bool_),
          np.ascontiguousarray(u0, dtype=float), np.ascontiguousarray(ug, dtype=float),
          np.ascontiguousarray(has_g, np.bool_), np.ascontiguousarray(centers, dtype=float),
          float(f0), bool(ml), int(max_outer), bool(midpoint), float(relax_below),
          int(max_inner), float(tol), float(tol_outer), bool(dropping), int(max_drop_rounds),
          float(sigmas), float(min_thr), float(hi_thr), int(lo), int(hi), F, ints, flg, costs,
          out["keep"])
    return out


def efns_fields(out: dict) -> dict:
    """:func:`efns_solve`'s outputs by name (views): F, outer, inner, n_used, ok, inner_ok,
    finite, cost, cost_init, thr2, keep."""
    ints, flg, costs = out["ints"], out["flags"], out["costs"]
    return {"F": out["F"], "outer": ints[:, 0], "inner": ints[:, 1], "n_used": ints[:, 2],
            "ok": flg[:, 0], "inner_ok": flg[:, 1], "finite": flg[:, 2], "cost": costs[:, 0],
            "cost_init": costs[:, 1], "thr2": costs[:, 2], "keep": out["keep"]}
