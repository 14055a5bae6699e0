"""Compiled kernels (numba) for the hot loops numpy cannot batch without Python overhead.

Why numba: the projective BA's reduced camera system is a sum over every pair of observations of
one track (about a million at 200 images), grouped by camera pair.  numpy does each group with
one GEMM, but at thousands of camera pairs the Python loop over groups, the gathers and the
temporaries cost more than the arithmetic (0.5-0.8 s an iteration at 200 images).  The kernel
below does the same sums in one compiled pass, cameras spread over threads, with no
temporaries; the linearisation, the Schur right-hand side and the back-substitution are
compiled passes over the observations too (the whole BA 2-2.8x faster than with the sums
alone on the paper's datasets, docs/scale.md).  numba installs from PyPI wheels (Linux,
macOS, Windows; CPython 3.10-3.13), so the README's one command still needs no compiler; it
is imported lazily and every kernel has the numpy path as a fallback (``GPSFM_NO_NUMBA=1``
forces it; the tests compare the two).

Threads: :func:`set_num_threads` (the mapper's ``--num_threads``) sets numba's pool; the
camera-pair kernel gives each camera its own output rows, and the observation passes split the
tracks into a fixed number of chunks whose per-camera sums are added in chunk order, so no
result depends on the thread count (tested bit for bit).

EFNS (:mod:`.efns`, whose docstring has the profile): the batched numpy route stacks ξ* and
the four Jacobian columns of every point into Z (K, 5N, 9) and pays, per EFNS iteration of a
chunk, for (K, 5N)-sized temporaries, a (K, 9, 5N) @ (K, 5N, 9) product, a dozen small numpy
calls and the working-set gathers; its optimal corrections step the whole chunk until the
slowest pair settles; and the Python around it costs 0.1-0.5 ms a pair in numpy calls on 3×3
arrays.  :func:`efns_solve` fits each pair start to finish (EFNS + corrections + outlier
dropping + rank 2 + costs) in one compiled pass with no Z: X = M − L is summed from ξ* (9, N)
and the points in register-blocked passes, point arrays are (2, N) so the per-point loops
vectorise, and the 9×9 eigen-problem is solved by Jacobi rotations warm-started from the last
eigenvectors (numba's LAPACK ``eigh`` call alone costs ~15-20 µs, more than the rest of an
iteration).  It is serial and releases the GIL; efns.py runs blocks of pairs on threads.
The first compile takes ~40-70 s (numba re-optimises every linked helper in each caller);
the helpers are module globals so that numba's on-disk cache can key them (a closure cell
holding a dispatcher pickles with a per-process id, which made every process recompile).

Rounding, the same in every process: the kernels are compiled without ``fastmath`` (strict
IEEE), but for one leaf of EFNS (``_efns_x_matrix``, which calls nothing).  With ``contract``
(FMA) on every kernel, a process that compiled them ran other machine code than one that
loaded them from numba's cache, on the same inputs: 2 of castle-P30's first 60 F's differed
by 5e-13, the projective BA's output differed, and so did the first run's model after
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

import os

import numpy as np

from ..log import logger

__all__ = ["available", "zlib_after_pycolmap", "set_num_threads", "get_num_threads",
           "camera_pair_blocks", "linearize_blocks", "schur_reduce", "schur_back_substitute",
           "efns_prepare", "efns_outputs", "efns_solve", "efns_fields"]

_numba = None
_kernels: dict = {}


def zlib_after_pycolmap() -> bool:
    """True when Python's ``zlib`` module was first imported after pycolmap's extension.

    pycolmap's 4.2 Linux wheels carry their own zlib, and a ``zlib`` module loaded after them
    frees memory it does not own: ``import pycolmap, zlib; zlib.compressobj()...flush()``
    aborts the process ("double free or corruption").  numba compresses every function's
    mangled name with ``zlib`` when it compiles or looks up a kernel, so in such a process
    the first kernel call can abort it.  ``gpsfm_colmap/__init__.py`` imports ``zlib`` first,
    so only a script that imports pycolmap before gpsfm_colmap (and zlib) meets this; the
    order of ``sys.modules`` (insertion order) tells.
    """
    import sys

    names = list(sys.modules)
    if "pycolmap._core" not in sys.modules:
        return False
    return "zlib" not in sys.modules or names.index("zlib") > names.index("pycolmap._core")


def available() -> bool:
    """True when numba imports (and ``GPSFM_NO_NUMBA`` is not set), and calling it cannot
    abort the process (:func:`zlib_after_pycolmap`)."""
    global _numba
    if os.environ.get("GPSFM_NO_NUMBA"):
        return False
    if _numba is None:
        if zlib_after_pycolmap():
            logger.warning(
                "pycolmap was imported before gpsfm_colmap (and Python's zlib), which makes "
                "numba's compiled kernels unsafe in this process (pycolmap's bundled zlib); "
                "the slower numpy routes are used.  Import gpsfm_colmap first to avoid this.")
            _numba = False
            return False
        # numba's OpenMP threads spin after each parallel region, against the BLAS threads of
        # the next factorization (the 98-image survey's BA: linearisation + Cholesky 51 ms,
        # 38 ms passive); a user's own setting is kept.  (Process-wide: an OpenMP runtime
        # loaded later — pycolmap's, imported after this — waits passively too.)
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        try:
            import numba

            _numba = numba
        except Exception as e:  # pragma: no cover - numba is a dependency
            logger.debug("numba unavailable (%s); numpy fallbacks are used", e)
            _numba = False
    return bool(_numba)


def _announce_compile(stem: str, what: str) -> None:
    """Say so when numba is about to compile ``what`` rather than load it from its on-disk
    cache: the first run after installing spends up to a minute there, which a user would
    otherwise take for a hang.  (A guess of numba's own cache locator — ``NUMBA_CACHE_DIR``,
    else the package's ``__pycache__`` — used for this one log line only.)"""
    from pathlib import Path

    # (with NUMBA_CACHE_DIR set, numba caches there and only there)
    user = os.environ.get("NUMBA_CACHE_DIR")
    dirs = [Path(user)] if user else [Path(__file__).parent / "__pycache__"]
    if not any(any(d.rglob(f"kernels.{stem}.*.nbi")) for d in dirs if d.is_dir()):
        logger.info("compiling %s with numba (once after installing, up to a minute; later "
                    "runs load them from numba's cache)", what)


def _kernel(name: str, compile_fn, what: str):
    """The compiled kernel(s) ``name``, compiled (or loaded from numba's cache) on first use;
    a compile from scratch is announced (``what``)."""
    fn = _kernels.get(name)
    if fn is None:
        _announce_compile(compile_fn.__name__, what)
        fn = _kernels[name] = compile_fn()
    return fn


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


def _compile_camera_pair_blocks():
    nb = _numba

    @nb.njit(parallel=True, cache=True, nogil=True)
    def kernel(Qt, QhT, XXt, pair_a, pair_b, pair_j, pair_key, cam_start, cam_key_start,
               cam_order, out):  # pragma: no cover
        # Each camera i sums the pairs whose first observation is in it (their camera pairs
        # (i, k) are its own rows of the output, keys cam_key_start[i]..: no two threads
        # write the same block, and the order of the sums is fixed, whatever the thread
        # count); its pairs are in track order, so what one pair reads lies just after what
        # the last one read.  The sums go to a buffer of the camera's own blocks (9 × 16,
        # contiguous: vectorised), then into the output's layout.
        n = cam_start.shape[0] - 1
        for u in nb.prange(n):
            i = cam_order[u]
            k0 = cam_key_start[i]
            acc = np.zeros((cam_key_start[i + 1] - k0, 144))
            for p in range(cam_start[i], cam_start[i + 1]):
                a = pair_a[p]
                b = pair_b[p]
                j = pair_j[p]
                row = acc[pair_key[p] - k0]
                for r in range(3):
                    q0 = Qt[a, r, 0]
                    q1 = Qt[a, r, 1]
                    q2 = Qt[a, r, 2]
                    for cc in range(3):
                        m = q0 * QhT[b, 0, cc] + q1 * QhT[b, 1, cc] + q2 * QhT[b, 2, cc]
                        base = 16 * (3 * r + cc)
                        for uv in range(16):
                            row[base + uv] += m * XXt[j, uv]
            # (9 = r c, 16 = u v) -> rows 4 r + u, columns 4 c + v of vec(P) row-major
            for t in range(acc.shape[0]):
                for r in range(3):
                    for cc in range(3):
                        for uu in range(4):
                            for v in range(4):
                                out[k0 + t, 4 * r + uu, 4 * cc + v] = \
                                    acc[t, 16 * (3 * r + cc) + 4 * uu + v]

    return kernel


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
        fn = _kernel("camera_pair_blocks", _compile_camera_pair_blocks,
                     "the projective BA's kernel")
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


def _compile_linearize_blocks():
    nb = _numba

    @nb.njit(parallel=True, cache=True, nogil=True)
    def kernel(P, X, C, view, track, e, r, w, omega, track_start, n_chunks, V, g_p, Qh,
               T_buf, gc_buf):  # pragma: no cover
        m = track_start.shape[0]
        k = view.shape[0]
        for c in nb.prange(n_chunks):
            t0 = m * c // n_chunks
            t1 = m * (c + 1) // n_chunks
            T = T_buf[c]
            gc = gc_buf[c]
            JX = np.empty((2, 4))
            Jp = np.empty((2, 3))
            for j in range(t0, t1):
                o1 = track_start[j + 1] if j + 1 < m else k
                for a in range(3):
                    g_p[j, a] = 0.0
                    for b in range(3):
                        V[j, a, b] = 0.0
                for o in range(track_start[j], o1):
                    i = view[o]
                    xh = e[o, 0]
                    yh = e[o, 1]
                    wo = w[o]
                    om = omega[o]
                    for b in range(4):
                        JX[0, b] = (P[i, 0, b] - xh * P[i, 2, b]) / wo
                        JX[1, b] = (P[i, 1, b] - yh * P[i, 2, b]) / wo
                    for a in range(2):
                        for t in range(3):
                            Jp[a, t] = (JX[a, 0] * C[j, 0, t] + JX[a, 1] * C[j, 1, t]
                                        + JX[a, 2] * C[j, 2, t] + JX[a, 3] * C[j, 3, t])
                    for a in range(3):
                        wa0 = Jp[0, a] * om
                        wa1 = Jp[1, a] * om
                        for b in range(3):
                            V[j, a, b] += wa0 * Jp[0, b] + wa1 * Jp[1, b]
                        g_p[j, a] += wa0 * r[o, 0] + wa1 * r[o, 1]
                        Qh[o, 0, a] = wa0 / wo
                        Qh[o, 1, a] = wa1 / wo
                        Qh[o, 2, a] = -(xh * wa0 + yh * wa1) / wo
                    cw = om / (wo * wo)
                    c0 = cw
                    c1 = -cw * xh
                    c2 = -cw * yh
                    c3 = cw * (xh * xh + yh * yh)
                    for u in range(4):
                        xu = X[j, u]
                        for v in range(4):
                            xx = xu * X[j, v]
                            T[i, 0, 4 * u + v] += c0 * xx
                            T[i, 1, 4 * u + v] += c1 * xx
                            T[i, 2, 4 * u + v] += c2 * xx
                            T[i, 3, 4 * u + v] += c3 * xx
                    s = om / wo
                    g0 = s * r[o, 0]
                    g1 = s * r[o, 1]
                    g2 = -(xh * g0 + yh * g1)
                    for b in range(4):
                        gc[i, b] += g0 * X[j, b]
                        gc[i, 4 + b] += g1 * X[j, b]
                        gc[i, 8 + b] += g2 * X[j, b]

    return kernel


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
    fn = _kernel("linearize_blocks", _compile_linearize_blocks,
                 "the projective BA's linearisation")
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


def _compile_schur_terms():
    nb = _numba

    @nb.njit(parallel=True, cache=True, nogil=True)
    def reduce_kernel(Qh, Vinv, g_p, X, view, track_start, n_chunks, Qt, h_buf
                      ):  # pragma: no cover
        m = track_start.shape[0]
        k = view.shape[0]
        for c in nb.prange(n_chunks):
            h = h_buf[c]
            for j in range(m * c // n_chunks, m * (c + 1) // n_chunks):
                o1 = track_start[j + 1] if j + 1 < m else k
                for o in range(track_start[j], o1):
                    i = view[o]
                    for a in range(3):
                        za = 0.0
                        for b in range(3):
                            t = (Qh[o, a, 0] * Vinv[j, 0, b] + Qh[o, a, 1] * Vinv[j, 1, b]
                                 + Qh[o, a, 2] * Vinv[j, 2, b])
                            Qt[o, a, b] = t
                            za += t * g_p[j, b]
                        for u in range(4):
                            h[i, 4 * a + u] += za * X[j, u]

    @nb.njit(parallel=True, cache=True, nogil=True)
    def back_kernel(Qh, Vinv, g_p, X, dP, view, track_start, dp):  # pragma: no cover
        m = track_start.shape[0]
        k = view.shape[0]
        for j in nb.prange(m):
            o1 = track_start[j + 1] if j + 1 < m else k
            w0 = 0.0
            w1 = 0.0
            w2 = 0.0
            for o in range(track_start[j], o1):
                i = view[o]
                y0 = dP[i, 0, 0] * X[j, 0] + dP[i, 0, 1] * X[j, 1] + dP[i, 0, 2] * X[j, 2] \
                    + dP[i, 0, 3] * X[j, 3]
                y1 = dP[i, 1, 0] * X[j, 0] + dP[i, 1, 1] * X[j, 1] + dP[i, 1, 2] * X[j, 2] \
                    + dP[i, 1, 3] * X[j, 3]
                y2 = dP[i, 2, 0] * X[j, 0] + dP[i, 2, 1] * X[j, 1] + dP[i, 2, 2] * X[j, 2] \
                    + dP[i, 2, 3] * X[j, 3]
                w0 += Qh[o, 0, 0] * y0 + Qh[o, 1, 0] * y1 + Qh[o, 2, 0] * y2
                w1 += Qh[o, 0, 1] * y0 + Qh[o, 1, 1] * y1 + Qh[o, 2, 1] * y2
                w2 += Qh[o, 0, 2] * y0 + Qh[o, 1, 2] * y1 + Qh[o, 2, 2] * y2
            b0 = -g_p[j, 0] - w0
            b1 = -g_p[j, 1] - w1
            b2 = -g_p[j, 2] - w2
            for a in range(3):
                dp[j, a] = Vinv[j, a, 0] * b0 + Vinv[j, a, 1] * b1 + Vinv[j, a, 2] * b2

    return reduce_kernel, back_kernel


def _schur_kernels():
    return _kernel("schur_terms", _compile_schur_terms, "the projective BA's Schur terms")


def schur_reduce(Qh: np.ndarray, Vinv: np.ndarray, g_p: np.ndarray, X: np.ndarray,
                 view: np.ndarray, track_start: np.ndarray, n_views: int):
    """Q̂_o V_j⁻¹ (k, 3, 3) and the reduced right-hand side's Σ_o W_o V⁻¹ g_p (n, 12), W_o z =
    X_j ⊗ (Q̂_o z), in one compiled pass over the observations (sorted by track); None without
    numba.  Per-camera sums in a fixed number of chunks, added in order (thread-independent).
    """
    if not available():
        return None
    fn, _ = _schur_kernels()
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
    _, fn = _schur_kernels()
    dp = np.empty((len(X), 3))
    fn(np.ascontiguousarray(Qh), np.ascontiguousarray(Vinv), np.ascontiguousarray(g_p),
       np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(dP, dtype=float),
       view.astype(np.int64, copy=False), track_start.astype(np.int64, copy=False), dp)
    return dp


# ---------------------------------------------------------------------------------------------
# ADMM (admm.py): the rank-6 projection of every triplet matrix, eqs. (9)-(10).


def _compile_admm():
    _efns_kernels()   # binds the module global _efns_jacobi_eigh used below
    nb = _numba
    # the helper is a module global, not a closure cell (numba's on-disk cache; _compile_efns)
    global _admm_project, _admm_scratch
    jit = nb.njit(cache=True, nogil=True)   # strict IEEE ("Rounding", module docstring)

    @jit
    def _admm_scratch():  # pragma: no cover - compiled
        """_admm_project's work arrays: A, S (9, 9), lam (9,), used (9,), small (3,)."""
        return (np.empty((9, 9)), np.empty((9, 9)), np.empty(9), np.empty(9, np.bool_),
                np.empty(3, np.int64))

    @jit
    def _admm_project(A0, A, lam, V, warm, S, used, small, B):  # pragma: no cover - compiled
        """B = the nearest rank-6 matrix of the symmetric 9×9 A0 (project_rank6 of the numpy
        route: its three eigenvalues of smallest |λ| removed); V its eigenvectors (warm: V
        holds a nearby matrix's), A, lam, S, used, small scratch."""
        for i in range(9):
            for j in range(9):
                A[i, j] = A0[i, j]
        _efns_jacobi_eigh(A, lam, V, warm, S)
        for i in range(9):
            used[i] = False
        for s in range(3):
            best = -1
            for i in range(9):
                if not used[i] and (best < 0 or abs(lam[i]) < abs(lam[best])):
                    best = i
            used[best] = True
            small[s] = best
        for i in range(9):
            for j in range(9):
                b = A0[i, j]
                for s in range(3):
                    c = small[s]
                    b -= lam[c] * V[i, c] * V[j, c]
                B[i, j] = b

    @jit
    def step(T, Gamma, V, warm, B, sums):  # pragma: no cover - compiled
        A, S, lam, used, small = _admm_scratch()
        A0 = np.empty((9, 9))
        for k in range(T.shape[0]):
            for i in range(9):
                for j in range(9):
                    A0[i, j] = T[k, i, j] - Gamma[k, i, j]
            _admm_project(A0, A, lam, V[k], warm, S, used, small, B[k])
            r2 = 0.0
            t2 = 0.0
            for i in range(9):
                for j in range(9):
                    r = B[k, i, j] - T[k, i, j]
                    Gamma[k, i, j] += r
                    r2 += r * r
                    t2 += T[k, i, j] * T[k, i, j]
            sums[k, 0] = r2
            sums[k, 1] = t2

    @jit
    def triplet(T_hat, iterations, alpha, tol, min_iterations, cold_every, c_out,
                B_out):  # pragma: no cover - compiled
        A, S, lam, used, small = _admm_scratch()
        T = np.empty((9, 9))
        Tn = np.empty((9, 9))
        G = np.empty((9, 9))
        A0 = np.empty((9, 9))
        V = np.empty((9, 9))
        for k in range(T_hat.shape[0]):
            B = B_out[k]
            for i in range(9):
                for j in range(9):
                    T[i, j] = T_hat[k, i, j]
                    B[i, j] = T_hat[k, i, j]
                    G[i, j] = 0.0
            for it in range(1, iterations + 1):
                nrm = 0.0
                dual = 0.0
                for i in range(9):
                    for j in range(9):
                        if i // 3 == j // 3:   # the zero diagonal blocks
                            Tn[i, j] = 0.0
                        else:
                            z = 0.5 * ((B[i, j] + G[i, j]) + (B[j, i] + G[j, i]))
                            Tn[i, j] = (z + alpha * T_hat[k, i, j]) / (1.0 + alpha)
                        nrm += Tn[i, j] * Tn[i, j]
                        d = Tn[i, j] - T[i, j]
                        dual += d * d
                for i in range(9):
                    for j in range(9):
                        A0[i, j] = Tn[i, j] - G[i, j]
                _admm_project(A0, A, lam, V, (it - 1) % cold_every != 0, S, used, small, B)
                r2 = 0.0
                for i in range(9):
                    for j in range(9):
                        r = B[i, j] - Tn[i, j]
                        G[i, j] += r
                        r2 += r * r
                        T[i, j] = Tn[i, j]
                if (it >= min_iterations and np.sqrt(r2 / nrm) < tol
                        and np.sqrt(dual / nrm) < tol):
                    break
            c2 = 0.0
            for i in range(9):
                for j in range(9):
                    d = T[i, j] - T_hat[k, i, j]
                    c2 += d * d
            c_out[k] = np.sqrt(c2)

    return step, triplet


def _admm_kernels():
    return _kernel("admm", _compile_admm, "the ADMM projections")


def triplet_admm(T_hat: np.ndarray, iterations: int, alpha: float, tol: float,
                 min_iterations: int, cold_every: int):
    """admm.triplet_consistency compiled: each triplet's own ADMM in one pass (no batch to
    gather from and scatter to each iteration), its rank-6 projections by warm Jacobi sweeps.
    Returns (c (m,), B (m, 9, 9)); None without numba."""
    if not available():
        return None
    _, fn = _admm_kernels()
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
    fn, _ = _admm_kernels()
    sums = np.empty((len(T), 2))
    fn(T, Gamma, V, bool(warm), B, sums)
    return sums


# ---------------------------------------------------------------------------------------------
# EFNS (maximum-likelihood fundamental matrices, efns.py): each pair fitted alone.
# Every helper mirrors a function of the numpy route in efns.py (named in its docstring) and
# keeps its operation order where that is cheap, so that both routes agree to rounding.


def _compile_efns():
    nb = _numba
    # helpers are bound as module globals, not closure cells: numba's on-disk cache keys a
    # closure on its pickled cells, and a dispatcher pickles with a per-process id
    global _efns_normalize, _efns_cofactor_unit, _efns_all_finite, _efns_correction
    global _efns_optimal_correction, _efns_x_matrix, _efns_iterate, _efns_xi_star, _efns_fit
    global _efns_to_pixels, _efns_times_w, _efns_drop, _efns_weighted_cost, _efns_threshold2
    global _efns_rank2_unit, _efns_jacobi_eigh, _efns_select, _efns_median, _efns_pair
    flags = {"cache": True, "nogil": True, "error_model": "numpy"}
    # strict IEEE (no fastmath) but in one leaf: see "Rounding" in the module docstring
    jit = nb.njit(**flags)
    # reassociation lets LLVM vectorise the sums over the points (rounding-level change only);
    # _efns_x_matrix calls nothing, and with these flags on it alone the compiled and the
    # cached code agree bit for bit (tested)
    jit_sum = nb.njit(fastmath={"contract", "reassoc"}, **flags)

    @jit
    def _efns_normalize(a):  # pragma: no cover - compiled
        """linalg.normalize_rows for one vector (in place): a zero vector stays zero."""
        s = 0.0
        for i in range(a.shape[0]):
            s += a[i] * a[i]
        n = np.sqrt(s)
        if n > 0:
            for i in range(a.shape[0]):
                a[i] /= n

    @jit
    def _efns_cofactor_unit(u, out):  # pragma: no cover - compiled
        """efns._cofactor then normalize: row i of the cofactor matrix is F_{i+1} × F_{i+2}."""
        for i in range(3):
            a = 3 * ((i + 1) % 3)
            b = 3 * ((i + 2) % 3)
            for j in range(3):
                j1 = (j + 1) % 3
                j2 = (j + 2) % 3
                out[3 * i + j] = u[a + j1] * u[b + j2] - u[a + j2] * u[b + j1]
        _efns_normalize(out)

    @jit
    def _efns_all_finite(a):  # pragma: no cover - compiled
        for v in a.ravel():
            if not np.isfinite(v):
                return False
        return True

    @jit
    def _efns_jacobi_eigh(A, lam, V, warm, T):  # pragma: no cover - compiled
        """Eigen-decomposition of the symmetric (n, n) A (overwritten) by cyclic Jacobi
        rotations (Numerical Recipes' ``jacobi``): eigenvalues lam (n,), unsorted, and
        eigenvectors in the columns of V (n, n).  ``warm``: V holds the eigenvectors of a
        nearby matrix (the previous EFNS iteration's) and the rotations start from Vᵀ A V,
        nearly diagonal: 1-3 sweeps instead of ~7.  T (n, n) scratch.

        Why not ``np.linalg.eigh``: numba's LAPACK call costs ~13-20 µs for 9×9 (copies,
        workspace query), the EFNS iteration's largest cost; this is a few µs warm."""
        n = A.shape[0]
        if warm:   # A ← Vᵀ (A V), rows at a time (contiguous inner loops: vectorised)
            for i in range(n):
                for j in range(n):
                    T[i, j] = 0.0
                for k in range(n):
                    a = A[i, k]
                    for j in range(n):
                        T[i, j] += a * V[k, j]
            for i in range(n):
                for j in range(n):
                    A[i, j] = 0.0
            for k in range(n):
                for i in range(n):
                    v = V[k, i]
                    for j in range(n):
                        A[i, j] += v * T[k, j]
            for i in range(n):   # exactly symmetric (from the lower triangle)
                for j in range(i):
                    A[j, i] = A[i, j]
        else:
            for i in range(n):
                for j in range(n):
                    V[i, j] = 0.0
                V[i, i] = 1.0
        anorm = 0.0
        for i in range(n):
            for j in range(n):
                anorm += A[i, j] * A[i, j]
        # an off-diagonal entry below this is zeroed: it moves an eigenvector by at most
        # tiny/gap, 1/200 of LAPACK's own error eps‖A‖/gap (and the eigenvalue ~0 of the
        # projected-out direction would otherwise take sweeps down to underflow)
        tiny = 1e-18 * np.sqrt(anorm)
        for sweep in range(50):
            sm = 0.0
            for p in range(n - 1):
                for q in range(p + 1, n):
                    sm += abs(A[p, q])
            if sm == 0.0 or not np.isfinite(sm):
                break
            tresh = 0.2 * sm / (n * n) if sweep < 3 else 0.0
            for p in range(n - 1):
                for q in range(p + 1, n):
                    apq = A[p, q]
                    g = 100.0 * abs(apq)
                    app = A[p, p]
                    aqq = A[q, q]
                    if abs(apq) <= tiny or (sweep > 3 and abs(app) + g == abs(app)
                                            and abs(aqq) + g == abs(aqq)):
                        A[p, q] = 0.0   # negligible
                        A[q, p] = 0.0
                        continue
                    if abs(apq) <= tresh:
                        continue
                    h = aqq - app
                    if abs(h) + g == abs(h):
                        t = apq / h
                    else:
                        theta = 0.5 * h / apq
                        t = 1.0 / (abs(theta) + np.sqrt(1.0 + theta * theta))
                        if theta < 0.0:
                            t = -t
                    c = 1.0 / np.sqrt(1.0 + t * t)
                    sn = t * c
                    tau = sn / (1.0 + c)
                    h = t * apq
                    A[p, p] = app - h
                    A[q, q] = aqq + h
                    A[p, q] = 0.0
                    A[q, p] = 0.0
                    for k in range(n):   # rows / columns p, q (A stays symmetric)
                        if k != p and k != q:
                            akp = A[k, p]
                            akq = A[k, q]
                            A[k, p] = akp - sn * (akq + akp * tau)
                            A[k, q] = akq + sn * (akp - akq * tau)
                            A[p, k] = A[k, p]
                            A[q, k] = A[k, q]
                    for k in range(n):
                        vkp = V[k, p]
                        vkq = V[k, q]
                        V[k, p] = vkp - sn * (vkq + vkp * tau)
                        V[k, q] = vkq + sn * (vkp - vkq * tau)
        for i in range(n):
            lam[i] = A[i, i]

    @jit
    def _efns_select(a, k):  # pragma: no cover - compiled
        """The k-th smallest entry of a (0-based; a is reordered): Hoare's quickselect."""
        lo = 0
        hi = a.shape[0] - 1
        while lo < hi:
            pivot = a[(lo + hi) // 2]
            i = lo
            j = hi
            while i <= j:
                while a[i] < pivot:
                    i += 1
                while a[j] > pivot:
                    j -= 1
                if i <= j:
                    a[i], a[j] = a[j], a[i]
                    i += 1
                    j -= 1
            if k <= j:
                hi = j
            elif k >= i:
                lo = i
            else:
                break
        return a[k]

    @jit
    def _efns_median(a):  # pragma: no cover - compiled
        """np.median of a (k,) > 0 entries, none NaN (a is reordered)."""
        k = a.shape[0]
        if k % 2 == 1:
            return _efns_select(a, k // 2)
        return (_efns_select(a, k // 2 - 1) + _efns_select(a, k // 2)) / 2.0

    @jit
    def _efns_correction(u, x1, x2, xt1, xt2, w, n1, n2, dl):  # pragma: no cover - compiled
        """efns._correction_step (paper eq. 9) for one pair: the new corrections n1, n2 times
        w (n,) (w = None: unweighted).  Points x1, x2, corrections xt1, xt2, n1, n2 are
        (2, n) (rows x, y: contiguous rows vectorise, ~3x faster than (n, 2)); dl (n,)
        scratch.  Returns max |n − x̃|² over the points, NaN when one is not finite."""
        u0, u1, u2, u3, u4, u5, u6, u7, u8 = u[0], u[1], u[2], u[3], u[4], u[5], u[6], u[7], u[8]
        n = x1.shape[1]
        for p in range(n):
            t1x, t1y, t2x, t2y = xt1[0, p], xt1[1, p], xt2[0, p], xt2[1, p]
            h1x = x1[0, p] - t1x
            h1y = x1[1, p] - t1y
            h2x = x2[0, p] - t2x
            h2y = x2[1, p] - t2y
            a10 = u0 * h1x + u1 * h1y + u2   # F x̂1
            a11 = u3 * h1x + u4 * h1y + u5
            a12 = u6 * h1x + u7 * h1y + u8
            a20 = h2x * u0 + h2y * u3 + u6   # Fᵀ x̂2
            a21 = h2x * u1 + h2y * u4 + u7
            # (u, ξ*) = x̂2ᵀF x̂1 + x̃2ᵀ F x̂1 + x̂2ᵀ F x̃1
            r = ((h2x * a10 + h2y * a11 + a12) + (t2x * a10 + t2y * a11)
                 + (t1x * a20 + t1y * a21))
            d = (a10 * a10 + a11 * a11) + (a20 * a20 + a21 * a21)
            d = d if not d < 1e-300 else 1e-300   # np.maximum: NaN stays NaN
            e = r / d
            m1x, m1y, m2x, m2y = e * a20, e * a21, e * a10, e * a11
            dl[p] = ((m1x - t1x) ** 2 + (m2x - t2x) ** 2) + ((m1y - t1y) ** 2
                                                              + (m2y - t2y) ** 2)
            if w is not None:
                wp = w[p]
                m1x, m1y, m2x, m2y = m1x * wp, m1y * wp, m2x * wp, m2y * wp
            n1[0, p], n1[1, p], n2[0, p], n2[1, p] = m1x, m1y, m2x, m2y
        delta = 0.0   # separate pass: the one above stays branch-free (vectorised)
        for p in range(n):
            v = dl[p]
            if not v < np.inf:
                return np.nan
            if v > delta:
                delta = v
        return delta

    @jit
    def _efns_optimal_correction(u, x1, x2, xt1, xt2, n1, n2, dl):  # pragma: no cover
        """efns._optimal_correction_n for one pair (x̃ in xt1, xt2 (2, n) updated in place): at
        most 30 steps, until max |Δx̃|² <= 1e-30 over the pair's points."""
        for _ in range(30):
            delta = _efns_correction(u, x1, x2, xt1, xt2, None, n1, n2, dl)
            xt1[:, :] = n1
            xt2[:, :] = n2
            if not np.isfinite(delta) or delta <= 1e-30:
                break

    @jit_sum
    def _efns_x_matrix(u, XiT, Hp, wa, m, s0, X):  # pragma: no cover - compiled
        """X = M − L (9, 9) at u over the m used points (efns._efns_inner's Zᵀ diag(s) Z):
        M = Σ w ξ*ξ*ᵀ/(u, V0u), L = Σ w (u, ξ*)² V0/(u, V0u)², V0 = E ⊗ x̂1x̂1ᵀ + x̂2x̂2ᵀ ⊗ E.

        XiT (9, m) ξ*; Hp (4, m) x̂1, ŷ1, x̂2, ŷ2; wa (m,) weights; s0 (m,) scratch.  The sums
        run in a few passes over the points with at most 11 accumulators each (registers,
        vectorised): 2.6x faster than one dot product per entry."""
        # A1 = Σ c x̂1x̂1ᵀ, A2 = Σ c x̂2x̂2ᵀ with c = w (u, ξ*)²/(u, V0u)², and s = w/(u, V0u)
        axx = axy = ax = ayy = ay = a1 = bxx = bxy = bx = byy = by = 0.0
        for p in range(m):
            r = (u[0] * XiT[0, p] + u[1] * XiT[1, p] + u[2] * XiT[2, p] + u[3] * XiT[3, p]
                 + u[4] * XiT[4, p] + u[5] * XiT[5, p] + u[6] * XiT[6, p] + u[7] * XiT[7, p]
                 + u[8] * XiT[8, p])
            x1, y1, x2, y2 = Hp[0, p], Hp[1, p], Hp[2, p], Hp[3, p]
            j0 = u[0] * x1 + u[1] * y1 + u[2]   # (J_k, u): the 4 columns of ∂ξ/∂(x2,y2,x1,y1)
            j1 = u[3] * x1 + u[4] * y1 + u[5]
            j2 = u[0] * x2 + u[3] * y2 + u[6]
            j3 = u[1] * x2 + u[4] * y2 + u[7]
            d = j0 * j0 + j1 * j1 + j2 * j2 + j3 * j3   # (u, V0 u)
            d = d if not d < 1e-300 else 1e-300   # np.maximum: NaN stays NaN
            sp = wa[p] / d
            s0[p] = sp
            c = sp * r * r / d
            cx1, cy1, cx2, cy2 = c * x1, c * y1, c * x2, c * y2
            axx += cx1 * x1
            axy += cx1 * y1
            ax += cx1
            ayy += cy1 * y1
            ay += cy1
            a1 += c
            bxx += cx2 * x2
            bxy += cx2 * y2
            bx += cx2
            byy += cy2 * y2
            by += cy2
        # M = Σ s ξ*ξ*ᵀ, upper triangle by rows: {0}, {1}, {2}, {3, 4}, {5..8}
        z0, z1, z2, z3, z4 = XiT[0], XiT[1], XiT[2], XiT[3], XiT[4]
        z5, z6, z7, z8 = XiT[5], XiT[6], XiT[7], XiT[8]
        for i in range(3):
            zi = XiT[i]
            e0 = e1 = e2 = e3 = e4 = e5 = e6 = e7 = e8 = 0.0
            for p in range(m):
                v = s0[p] * zi[p]
                e0 += v * z0[p]
                e1 += v * z1[p]
                e2 += v * z2[p]
                e3 += v * z3[p]
                e4 += v * z4[p]
                e5 += v * z5[p]
                e6 += v * z6[p]
                e7 += v * z7[p]
                e8 += v * z8[p]
            X[i, 0], X[i, 1], X[i, 2], X[i, 3], X[i, 4] = e0, e1, e2, e3, e4
            X[i, 5], X[i, 6], X[i, 7], X[i, 8] = e5, e6, e7, e8
        b33 = b34 = b35 = b36 = b37 = b38 = b44 = b45 = b46 = b47 = b48 = 0.0
        for p in range(m):
            v = s0[p] * z3[p]
            t = s0[p] * z4[p]
            b33 += v * z3[p]
            b34 += v * z4[p]
            b35 += v * z5[p]
            b36 += v * z6[p]
            b37 += v * z7[p]
            b38 += v * z8[p]
            b44 += t * z4[p]
            b45 += t * z5[p]
            b46 += t * z6[p]
            b47 += t * z7[p]
            b48 += t * z8[p]
        X[3, 3], X[3, 4], X[3, 5], X[3, 6], X[3, 7], X[3, 8] = b33, b34, b35, b36, b37, b38
        X[4, 4], X[4, 5], X[4, 6], X[4, 7], X[4, 8] = b44, b45, b46, b47, b48
        c55 = c56 = c57 = c58 = c66 = c67 = c68 = c77 = c78 = c88 = 0.0
        for p in range(m):
            v = s0[p] * z5[p]
            t = s0[p] * z6[p]
            g = s0[p] * z7[p]
            c55 += v * z5[p]
            c56 += v * z6[p]
            c57 += v * z7[p]
            c58 += v * z8[p]
            c66 += t * z6[p]
            c67 += t * z7[p]
            c68 += t * z8[p]
            c77 += g * z7[p]
            c78 += g * z8[p]
            c88 += s0[p] * z8[p] * z8[p]
        X[5, 5], X[5, 6], X[5, 7], X[5, 8] = c55, c56, c57, c58
        X[6, 6], X[6, 7], X[6, 8] = c66, c67, c68
        X[7, 7], X[7, 8], X[8, 8] = c77, c78, c88
        for i in range(9):
            for j in range(i):
                X[i, j] = X[j, i]
        A = np.empty((2, 3, 3))
        A[0, 0, 0], A[0, 0, 1], A[0, 0, 2] = axx, axy, ax
        A[0, 1, 0], A[0, 1, 1], A[0, 1, 2] = axy, ayy, ay
        A[0, 2, 0], A[0, 2, 1], A[0, 2, 2] = ax, ay, a1
        A[1, 0, 0], A[1, 0, 1], A[1, 0, 2] = bxx, bxy, bx
        A[1, 1, 0], A[1, 1, 1], A[1, 1, 2] = bxy, byy, by
        A[1, 2, 0], A[1, 2, 1], A[1, 2, 2] = bx, by, a1
        # L = E ⊗ A1 + A2 ⊗ E: (E ⊗ A1)[3i+k, 3i+l] = A1[k,l], (A2 ⊗ E)[3k+i, 3l+i] = A2[k,l]
        for i in range(2):
            for k in range(3):
                for l in range(3):
                    X[3 * i + k, 3 * i + l] -= A[0, k, l]
                    X[3 * k + i, 3 * l + i] -= A[1, k, l]

    @jit
    def _efns_iterate(u, XiT, Hp, wa, m, midpoint_step, relax_below, max_inner, tol,
                      s0, V, warm):  # pragma: no cover - compiled
        """efns._efns_inner for one pair (u (9,) updated in place). Returns (iterations,
        converged).  V (9, 9), warm (1,) bool: the last eigenvectors of Y and whether they
        are usable (kept by the caller across rounds: Y moves little between them)."""
        X = np.empty((9, 9))
        T = np.empty((9, 9))
        Y = np.empty((9, 9))
        ud = np.empty(9)
        up = np.empty(9)
        uh = np.empty(9)
        lam = np.empty(9)
        rx = np.empty(9)
        midpoint = midpoint_step
        prev = np.inf
        iters = 0
        for _ in range(max_inner):
            _efns_x_matrix(u, XiT, Hp, wa, m, s0, X)
            _efns_cofactor_unit(u, ud)
            # Y = P X P, P = I − ud udᵀ, as (P X) P = (X − ud (udᵀX)) P; symmetric from its
            # lower triangle (what numpy's eigh reads; Jacobi rotates both triangles)
            for j in range(9):
                rx[j] = 0.0
            for k in range(9):
                for j in range(9):
                    rx[j] += ud[k] * X[k, j]
            for i in range(9):
                for j in range(9):
                    T[i, j] = X[i, j] - ud[i] * rx[j]
            for i in range(9):
                tu = 0.0
                for k in range(9):
                    tu += T[i, k] * ud[k]
                for j in range(i + 1):
                    Y[i, j] = T[i, j] - tu * ud[j]
                    Y[j, i] = Y[i, j]
            iters += 1
            if _efns_all_finite(Y):
                _efns_jacobi_eigh(Y, lam, V, warm[0], T)
                warm[0] = True
                # the two smallest |λ| (the first index on ties, as a stable argsort)
                i0 = 0
                for i in range(1, 9):
                    if abs(lam[i]) < abs(lam[i0]):
                        i0 = i
                i1 = 1 if i0 == 0 else 0
                for i in range(9):
                    if i != i0 and abs(lam[i]) < abs(lam[i1]):
                        i1 = i
                c1 = 0.0
                c2 = 0.0
                for i in range(9):
                    c1 += u[i] * V[i, i0]
                    c2 += u[i] * V[i, i1]
                for i in range(9):
                    uh[i] = c1 * V[i, i0] + c2 * V[i, i1]
                c = 0.0
                for i in range(9):
                    c += uh[i] * ud[i]
                for i in range(9):
                    up[i] = uh[i] - c * ud[i]
                _efns_normalize(up)   # N[P_u† û]
            else:   # numpy's eigh gives NaN here: the pair stops, not converged
                up[:] = np.nan
                warm[0] = False
            c = 0.0
            for i in range(9):
                c += up[i] * u[i]
            if c < 0:
                for i in range(9):
                    up[i] = -up[i]
            dd = 0.0
            for i in range(9):
                dd += (up[i] - u[i]) ** 2
            dd = np.sqrt(dd)
            finite = np.isfinite(dd)
            if dd < tol or not finite:
                u[:] = up
                return iters, finite
            # step: the paper's midpoint N[u + u'] or the normal-relaxed one (EFNSOptions.step)
            if dd >= prev:
                midpoint = True
            mid = midpoint or dd > relax_below
            prev = dd
            if mid:
                for i in range(9):
                    u[i] = up[i] + 0.0 * ud[i] + u[i]
            else:
                beta = 0.0
                for i in range(9):
                    beta += u[i] * ud[i]
                beta *= 2.0 / 3.0
                for i in range(9):
                    u[i] = up[i] + beta * ud[i]
            _efns_normalize(u)
        return iters, False

    @jit
    def _efns_xi_star(x1, x2, w, xt1, xt2, XiT, Hp, wa):  # pragma: no cover - compiled
        """ξ* = ξ(x̂) + first-order terms in x̃ (efns._efns_chunk) into XiT (9, m), x̂ into
        Hp (4, m), weights into wa (m,), for the m points of positive weight (zero weights add
        nothing: left out); x1, x2, xt1, xt2 (2, n).  Returns m."""
        m = 0
        for p in range(x1.shape[1]):
            if w[p] > 0:
                t1x, t1y, t2x, t2y = xt1[0, p], xt1[1, p], xt2[0, p], xt2[1, p]
                h1 = (x1[0, p] - t1x, x1[1, p] - t1y, 1.0)
                h2 = (x2[0, p] - t2x, x2[1, p] - t2y, 1.0)
                t1 = (t1x, t1y, 0.0)
                t2 = (t2x, t2y, 0.0)
                for i in range(3):
                    for j in range(3):
                        XiT[3 * i + j, m] = (h2[i] * h1[j] + t2[i] * h1[j]) + h2[i] * t1[j]
                Hp[0, m], Hp[1, m], Hp[2, m], Hp[3, m] = h1[0], h1[1], h2[0], h2[1]
                wa[m] = w[p]
                m += 1
        return m

    @jit
    def _efns_fit(x1, x2, w, u, xt1, xt2, ml, max_outer, midpoint_step, relax_below, max_inner,
                  tol, tol_outer, V, warm):  # pragma: no cover - compiled
        """efns._efns_chunk for one pair: x1, x2 (2, n) points, w (n,) weights, u (9,) start,
        xt1, xt2 (2, n) start corrections x̃ (already times w); u, x̃ updated in place.  V, warm:
        the eigen-solver's warm start (:func:`_efns_iterate`).  Returns (outer rounds, inner
        iterations, ok, inner_ok)."""
        n = x1.shape[1]
        _efns_normalize(u)
        XiT = np.empty((9, n))
        Hp = np.empty((4, n))
        wa = np.empty(n)
        s0 = np.empty(n)
        n1 = np.empty((2, n))
        n2 = np.empty((2, n))
        u_prev = np.empty(9)
        outer = 0
        inner = 0
        inner_ok = True
        outer_ok = False
        prev_move = np.nan
        for _ in range(max_outer if ml else 1):
            m = _efns_xi_star(x1, x2, w, xt1, xt2, XiT, Hp, wa)
            u_prev[:] = u
            it, ok = _efns_iterate(u, XiT, Hp, wa, m, midpoint_step, relax_below, max_inner,
                                   tol, s0, V, warm)
            inner += it
            inner_ok = inner_ok and ok
            outer += 1
            c = 0.0
            for i in range(9):
                c += u[i] * u_prev[i]
            sg = np.sign(c + 1e-300)
            moved = 0.0
            for i in range(9):
                u[i] *= sg
                moved += (u[i] - u_prev[i]) ** 2
            moved = np.sqrt(moved)
            # new corrections x̃ for the new u (eq. 9), x̂ = x − x̃ (eq. 10)
            _efns_correction(u, x1, x2, xt1, xt2, w, n1, n2, s0)
            xt1[:, :] = n1
            xt2[:, :] = n2
            # stop when u stopped moving or the linear-rate estimate of the distance still to
            # go, ρ·move/(1 − ρ), is below tol_outer (NaN ρ in the first round: inf)
            rho = moved / prev_move
            to_go = moved * rho / (1 - rho) if rho < 0.5 else np.inf
            prev_move = moved
            if moved < tol_outer or to_go < tol_outer or not ok:
                outer_ok = ok
                break
        if not ml:
            outer_ok = True
        return outer, inner, inner_ok and outer_ok, inner_ok

    @jit
    def _efns_weighted_cost(t1, t2, w):  # pragma: no cover - compiled
        """Σ w (|x̃1|² + |x̃2|²) for corrections t1, t2 (2, n)."""
        s = 0.0
        for p in range(w.shape[0]):
            s += w[p] * ((t1[0, p] * t1[0, p] + t2[0, p] * t2[0, p])
                         + (t1[1, p] * t1[1, p] + t2[1, p] * t2[1, p]))
        return s

    @jit
    def _efns_threshold2(dist2, w, sigmas, min_thr, hi_thr):  # pragma: no cover - compiled
        """efns._drop_thresholds for one pair: squared threshold (normalised units)."""
        if sigmas == 0:
            return hi_thr * hi_thr
        vals = np.empty(dist2.shape[0])
        k = 0
        for p in range(dist2.shape[0]):
            v = np.sqrt(dist2[p])
            if w[p] > 0 and not np.isnan(v):   # nanmedian over the used points
                vals[k] = v
                k += 1
        sigma = 1.4826 * _efns_median(vals[:k]) if k > 0 else np.nan
        t = sigmas * (sigma if np.isfinite(sigma) else np.inf)
        t = min(max(t, min_thr), hi_thr)   # np.clip
        return t * t

    @jit
    def _efns_rank2_unit(u, out):  # pragma: no cover - compiled
        """efns._rank2 for one pair: the closest rank-2 matrix of u (9,), unit norm, into out
        (3, 3).  One-sided Jacobi SVD (Hestenes): F V = B with orthogonal columns
        b_k = σ_k u_k, so F₂ = Σ_{k ≠ argmin σ} b_k v_kᵀ."""
        B = u.reshape(3, 3).copy()
        if not _efns_all_finite(B):
            out[:, :] = np.nan
            return
        V = np.eye(3)
        for _ in range(60):
            rotated = False
            for p in range(2):
                for q in range(p + 1, 3):
                    al = B[0, p] * B[0, p] + B[1, p] * B[1, p] + B[2, p] * B[2, p]
                    be = B[0, q] * B[0, q] + B[1, q] * B[1, q] + B[2, q] * B[2, q]
                    ga = B[0, p] * B[0, q] + B[1, p] * B[1, q] + B[2, p] * B[2, q]
                    if ga == 0.0 or abs(ga) <= 1e-17 * np.sqrt(al * be):
                        continue
                    rotated = True
                    zeta = (be - al) / (2.0 * ga)
                    t = 1.0 / (abs(zeta) + np.sqrt(1.0 + zeta * zeta))
                    if zeta < 0.0:
                        t = -t
                    c = 1.0 / np.sqrt(1.0 + t * t)
                    sn = c * t
                    for k in range(3):
                        bp = B[k, p]
                        bq = B[k, q]
                        B[k, p] = c * bp - sn * bq
                        B[k, q] = sn * bp + c * bq
                        vp = V[k, p]
                        vq = V[k, q]
                        V[k, p] = c * vp - sn * vq
                        V[k, q] = sn * vp + c * vq
            if not rotated:
                break
        kmin = 0
        smin = np.inf
        for k in range(3):
            sk = B[0, k] * B[0, k] + B[1, k] * B[1, k] + B[2, k] * B[2, k]
            if sk < smin:
                smin = sk
                kmin = k
        nrm = 0.0
        for i in range(3):
            for j in range(3):
                v = 0.0
                for k in range(3):
                    if k != kmin:
                        v += B[i, k] * V[j, k]
                out[i, j] = v
                nrm += v * v
        nrm = np.sqrt(nrm)
        for i in range(3):
            for j in range(3):
                out[i, j] /= nrm

    @jit
    def _efns_to_pixels(Fn, c, f0, out):  # pragma: no cover - compiled
        """F = H2⁻ᵀ F̄ H1⁻¹ (3, 3) into out, unit norm; H = [[f0, 0, cx], [0, f0, cy], [0, 0, 1]],
        c = (c1x, c1y, c2x, c2y); H⁻¹ = [[1/f0, 0, −cx/f0], [0, 1/f0, −cy/f0], [0, 0, 1]]."""
        a = np.empty((3, 3))   # H2⁻ᵀ F̄
        for j in range(3):
            a[0, j] = Fn[0, j] / f0
            a[1, j] = Fn[1, j] / f0
            a[2, j] = -c[2] / f0 * Fn[0, j] - c[3] / f0 * Fn[1, j] + Fn[2, j]
        nrm = 0.0
        for i in range(3):
            out[i, 0] = a[i, 0] / f0
            out[i, 1] = a[i, 1] / f0
            out[i, 2] = -c[0] / f0 * a[i, 0] - c[1] / f0 * a[i, 1] + a[i, 2]
            for j in range(3):
                nrm += out[i, j] * out[i, j]
        nrm = np.sqrt(nrm)
        for i in range(3):
            for j in range(3):
                out[i, j] /= nrm

    @jit
    def _efns_times_w(xt1, xt2, w):  # pragma: no cover - compiled
        """x̃ ← x̃ · w, x̃ (2, n) (efns._refit's start: dropped points start uncorrected)."""
        for k in range(2):
            for p in range(w.shape[0]):
                xt1[k, p] *= w[p]
                xt2[k, p] *= w[p]

    @jit
    def _efns_drop(x1, x2, w, u, xt1, xt2, ml, max_outer, midpoint_step, relax_below,
                   max_inner, tol, tol_outer, max_drop_rounds, sigmas, min_thr, hi_thr, V,
                   warm):  # pragma: no cover - compiled
        """efns._drop_outliers for one pair after the screening fit (u, x̃ (2, n)): drop the
        points farther than the threshold (w = 0) and refit, at most ``max_drop_rounds``
        times, then the ML fit when ``ml``.  Returns (squared threshold, outer rounds, inner
        iterations, ok, inner_ok) — ok, inner_ok of the last fit, or (-1, -1) when none ran."""
        n = x1.shape[1]
        t1 = np.empty((2, n))
        t2 = np.empty((2, n))
        n1 = np.empty((2, n))
        n2 = np.empty((2, n))
        dist2 = np.empty(n)
        no_ml = ml and not ml   # False, typed as a variable (a literal would compile again)
        thr2 = np.nan
        outer = 0
        inner = 0
        ok = -1
        inner_ok = -1
        rounds = 0
        while rounds < max_drop_rounds:
            t1[:, :] = xt1
            t2[:, :] = xt2
            _efns_optimal_correction(u, x1, x2, t1, t2, n1, n2, dist2)
            for p in range(n):
                dist2[p] = (t1[0, p] * t1[0, p] + t2[0, p] * t2[0, p]) + (
                    t1[1, p] * t1[1, p] + t2[1, p] * t2[1, p])
            if rounds == 0:   # the threshold comes from the first fit and stays fixed
                thr2 = _efns_threshold2(dist2, w, sigmas, min_thr, hi_thr)
            n_w = 0
            n_bad = 0
            for p in range(n):
                if w[p] > 0:
                    n_w += 1
                    if dist2[p] > thr2:
                        n_bad += 1
            if n_bad == 0 or n_w - n_bad < 8:   # never below efns._MIN_POINTS
                break
            for p in range(n):
                if dist2[p] > thr2:
                    w[p] = 0.0
            rounds += 1
            if rounds < max_drop_rounds or not ml:   # refit with the screening (one-round) fit
                _efns_times_w(xt1, xt2, w)
                o, i_, a, b = _efns_fit(x1, x2, w, u, xt1, xt2, no_ml, max_outer,
                                        midpoint_step, relax_below, max_inner, tol, tol_outer,
                                        V, warm)
                outer += o
                inner += i_
                ok, inner_ok = int(a), int(b)
        if ml:   # the ML fit on the kept correspondences
            _efns_times_w(xt1, xt2, w)
            o, i_, a, b = _efns_fit(x1, x2, w, u, xt1, xt2, ml, max_outer, midpoint_step,
                                    relax_below, max_inner, tol, tol_outer, V, warm)
            outer += o
            inner += i_
            ok, inner_ok = int(a), int(b)
        return thr2, outer, inner, ok, inner_ok

    # serial, nogil: efns.py runs blocks of pairs on Python threads.  (A prange loop here
    # added ~20 s to the first compile, ~40 % more: numba re-optimises the whole linked fit
    # inside the parfor's own module.)
    @jit
    def solve(y1, y2, start, valid, u0, ug, has_g, centers, f0, ml, max_outer, midpoint_step,
              relax_below, max_inner, tol, tol_outer, dropping, max_drop_rounds, sigmas,
              min_thr, hi_thr, lo, hi, F_out, ints_out, flags_out, costs_out,
              keep):  # pragma: no cover - compiled
        for q in range(lo, hi):   # efns._solve_chunk, for each pair alone
            if valid[q]:
                _efns_pair(q, y1, y2, start, u0, ug, has_g, centers, f0, ml, max_outer,
                           midpoint_step, relax_below, max_inner, tol, tol_outer, dropping,
                           max_drop_rounds, sigmas, min_thr, hi_thr, F_out, ints_out,
                           flags_out, costs_out, keep)

    @jit
    def _efns_pair(q, y1, y2, start, u0, ug, has_g, centers, f0, ml, max_outer, midpoint_step,
                   relax_below, max_inner, tol, tol_outer, dropping, max_drop_rounds, sigmas,
                   min_thr, hi_thr, F_out, ints_out, flags_out, costs_out,
                   keep):  # pragma: no cover - compiled
        """Pair q: writes row q of the outputs and its points' ``keep``."""
        s, e = start[q], start[q + 1]
        n = e - s
        x1 = np.empty((2, n))   # (2, n): see _efns_correction
        x2 = np.empty((2, n))
        for p in range(n):
            x1[0, p], x1[1, p] = y1[s + p, 0], y1[s + p, 1]
            x2[0, p], x2[1, p] = y2[s + p, 0], y2[s + p, 1]
        w = np.ones(n)
        u = u0[q].copy()
        xt1 = np.zeros((2, n))
        xt2 = np.zeros((2, n))
        V = np.empty((9, 9))
        warm = np.zeros(1, np.bool_)
        # with outlier dropping the fits before the last only have to find the outliers:
        # the one-round (Sampson) fit (efns._solve_chunk)
        outer, inner, ok, inner_ok = _efns_fit(x1, x2, w, u, xt1, xt2, ml and not dropping,
                                               max_outer, midpoint_step, relax_below,
                                               max_inner, tol, tol_outer, V, warm)
        thr2 = np.nan
        if dropping:
            thr2, o, i_, a, b = _efns_drop(x1, x2, w, u, xt1, xt2, ml, max_outer,
                                           midpoint_step, relax_below, max_inner, tol,
                                           tol_outer, max_drop_rounds, sigmas, min_thr,
                                           hi_thr, V, warm)
            outer += o
            inner += i_
            if a >= 0:
                ok, inner_ok = a == 1, b == 1
        # finish: exact rank 2, Gold-Standard costs of it and of the given F, pixels
        finite = _efns_all_finite(u)
        if not finite:
            u[:] = u0[q]
        Fn = np.empty((3, 3))
        _efns_rank2_unit(u, Fn)
        t1 = xt1.copy()
        t2 = xt2.copy()
        _efns_times_w(t1, t2, w)
        n1 = np.empty((2, n))
        n2 = np.empty((2, n))
        dl = np.empty(n)
        _efns_optimal_correction(Fn.ravel(), x1, x2, t1, t2, n1, n2, dl)
        cost = _efns_weighted_cost(t1, t2, w) * (f0 * f0)
        cost_init = np.nan
        if has_g[q]:
            t1[:, :] = 0.0
            t2[:, :] = 0.0
            _efns_optimal_correction(ug[q], x1, x2, t1, t2, n1, n2, dl)
            cost_init = _efns_weighted_cost(t1, t2, w) * (f0 * f0)
        _efns_to_pixels(Fn, centers[q], f0, F_out[q])
        n_used = 0
        for p in range(n):
            keep[s + p] = w[p] > 0
            if w[p] > 0:
                n_used += 1
        ints_out[q, 0] = outer
        ints_out[q, 1] = inner
        ints_out[q, 2] = n_used
        flags_out[q, 0] = ok
        flags_out[q, 1] = inner_ok
        flags_out[q, 2] = finite
        costs_out[q, 0] = cost
        costs_out[q, 1] = cost_init
        costs_out[q, 2] = thr2

    @jit   # serial: one cheap pass over the points
    def prepare(x1, x2, start, center, f0, G, has_g, need_moments, y1, y2, centers, valid, ug,
                M, NT):  # pragma: no cover - compiled
        """efns._normalised_inputs' numbers for each pair (see :func:`efns_prepare`)."""
        K = start.shape[0] - 1
        for q in range(K):
            s, e = start[q], start[q + 1]
            n = e - s
            ok = _efns_all_finite(x1[s:e]) and _efns_all_finite(x2[s:e])
            c = np.zeros(4)
            if ok and center and n > 0:
                for p in range(s, e):
                    c[0] += x1[p, 0]
                    c[1] += x1[p, 1]
                    c[2] += x2[p, 0]
                    c[3] += x2[p, 1]
                c /= n
            centers[q] = c
            if ok:   # normalised points; their spread must not vanish (efns._normalised_inputs)
                lo = np.full(4, np.inf)
                hi = np.full(4, -np.inf)
                for p in range(s, e):
                    v = ((x1[p, 0] - c[0]) / f0, (x1[p, 1] - c[1]) / f0,
                         (x2[p, 0] - c[2]) / f0, (x2[p, 1] - c[3]) / f0)
                    y1[p, 0], y1[p, 1], y2[p, 0], y2[p, 1] = v
                    for k in range(4):
                        lo[k] = min(lo[k], v[k])
                        hi[k] = max(hi[k], v[k])
                for k in range(4):
                    ok = ok and hi[k] - lo[k] > 1e-12
            valid[q] = ok
            if ok and has_g[q]:   # the given F in normalised coordinates: H2ᵀ F H1, unit
                Fg = G[q]
                a = np.empty((3, 3))   # H2ᵀ F: rows 0, 1 times f0; row 2 = c2x F0 + c2y F1 + F2
                for j in range(3):
                    a[0, j] = f0 * Fg[0, j]
                    a[1, j] = f0 * Fg[1, j]
                    a[2, j] = c[2] * Fg[0, j] + c[3] * Fg[1, j] + Fg[2, j]
                nrm = 0.0
                for i in range(3):   # (H2ᵀ F) H1
                    b = (f0 * a[i, 0], f0 * a[i, 1], c[0] * a[i, 0] + c[1] * a[i, 1] + a[i, 2])
                    for j in range(3):
                        ug[q, 3 * i + j] = b[j]
                        nrm += b[j] * b[j]
                nrm = np.sqrt(nrm)
                for j in range(9):
                    ug[q, j] /= nrm
            if ok and need_moments:   # efns._moments: M = Σ ξξᵀ, N_T = Σ V0[ξ]
                Mq = np.zeros((9, 9))
                A = np.zeros((2, 3, 3))
                xi = np.empty(9)
                for p in range(s, e):
                    h1 = (y1[p, 0], y1[p, 1], 1.0)
                    h2 = (y2[p, 0], y2[p, 1], 1.0)
                    for i in range(3):
                        for j in range(3):
                            xi[3 * i + j] = h2[i] * h1[j]
                            A[0, i, j] += h1[i] * h1[j]
                            A[1, i, j] += h2[i] * h2[j]
                    for i in range(9):
                        for j in range(9):
                            Mq[i, j] += xi[i] * xi[j]
                M[q] = Mq
                L = np.zeros((9, 9))
                for i in range(2):
                    for k in range(3):
                        for l in range(3):
                            L[3 * i + k, 3 * i + l] += A[0, k, l]
                            L[3 * k + i, 3 * l + i] += A[1, k, l]
                NT[q] = L

    return prepare, solve


def _efns_kernels():
    return _kernel("efns", _compile_efns, "the EFNS kernels")


def efns_prepare(x1: np.ndarray, x2: np.ndarray, start: np.ndarray, G: np.ndarray,
                 has_g: np.ndarray, f0: float, center: bool, need_moments: bool) -> dict:
    """Normalise K pairs for :func:`efns_solve` (efns._normalised_inputs' numeric part).

    Args:
        x1, x2: (P, 2) pixel points of all pairs, pair q in rows ``start[q]:start[q+1]``.
        start: (K+1,) row offsets; G: (K, 3, 3) given F (pixels, x2ᵀ F x1 = 0) where has_g (K,).
        need_moments: also return M = Σ ξξᵀ and N_T = Σ V0[ξ] (for the Taubin / LS starts).

    Returns:
        dict of ``y1, y2`` (P, 2) normalised points x̄ = (x − c)/f0; ``centers`` (K, 4) c1, c2;
        ``valid`` (K,) bool (all finite, non-vanishing spread); ``ug`` (K, 9) unit vec(H2ᵀ G H1)
        (NaN without a given F); ``M``, ``NT`` (K, 9, 9) or None.
    """
    prepare, _ = _efns_kernels()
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
    """The whole EFNS fit of each valid pair (efns._solve_chunk for one pair): EFNS + optimal
    corrections, outlier dropping, rank 2, Gold-Standard costs, F in pixels.  Releases the
    GIL: calls on disjoint ``rows`` may run on several threads at once.

    Args:
        y1, y2: (P, 2) normalised points, pair q in rows ``start[q]:start[q+1]``; valid (K,).
        u0: (K, 9) starts; ug (K, 9) the given F (normalised, unit) where has_g (K,);
        centers: (K, 4) c1, c2 of x̄ = (x − c)/f0.  Options as in :class:`efns.EFNSOptions`
        (thresholds ``min_thr``, ``hi_thr`` in normalised units, ``sigmas`` 0 = off).
        out: :func:`efns_outputs` to write into (new ones when None); rows: (lo, hi), only
            pairs lo..hi-1 (all when None).

    Returns:
        ``out`` with the views ``F`` (K, 3, 3) unit, pixels, before sign alignment;
        ``outer``, ``inner``, ``n_used`` (K,) int; ``ok``, ``inner_ok``, ``finite`` (K,)
        bool; ``cost``, ``cost_init`` (K,) px² (NaN without a given F); ``thr2`` (K,) squared
        threshold (normalised; NaN without dropping); ``keep`` (P,) bool, the points used.
    """
    _, solve = _efns_kernels()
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
