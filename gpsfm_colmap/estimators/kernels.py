"""Compiled kernels (numba) for the hot loops numpy cannot batch without Python overhead.

Why numba: the projective BA's reduced camera system is a sum over every pair of observations of
one track (about a million at 200 images), grouped by camera pair.  numpy does each group with
one GEMM, but at thousands of camera pairs the Python loop over groups, the gathers and the
temporaries cost more than the arithmetic (0.5-0.8 s an iteration at 200 images).  The kernel
below does the same sums in one compiled pass, camera pairs spread over threads, with no
temporaries.  numba installs from PyPI wheels (Linux, macOS, Windows; CPython 3.10-3.13), so the
README's one command still needs no compiler; it is imported lazily and every kernel has the
numpy path as a fallback (``GPSFM_NO_NUMBA=1`` forces it; the tests compare the two).

Threads: :func:`set_num_threads` (the mapper's ``--num_threads``) sets numba's pool; kernels
take the camera pairs in parallel chunks (``prange``), each writing its own output rows, so
the result does not depend on the thread count.
"""

from __future__ import annotations

import os

import numpy as np

from ..log import logger

__all__ = ["available", "set_num_threads", "get_num_threads", "camera_pair_blocks"]

_numba = None
_kernels: dict = {}


def available() -> bool:
    """True when numba imports (and ``GPSFM_NO_NUMBA`` is not set)."""
    global _numba
    if os.environ.get("GPSFM_NO_NUMBA"):
        return False
    if _numba is None:
        try:
            import numba

            _numba = numba
        except Exception as e:  # pragma: no cover - numba is a dependency
            logger.debug("numba unavailable (%s); numpy fallbacks are used", e)
            _numba = False
    return bool(_numba)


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

    @nb.njit(parallel=True, cache=True, nogil=True, fastmath={"contract"})
    def kernel(Qt, QhT, XXt, pair_a, pair_b, pair_j, key_start, out):  # pragma: no cover
        q = key_start.shape[0] - 1
        for t in nb.prange(q):
            acc = np.zeros((9, 16))
            for p in range(key_start[t], key_start[t + 1]):
                a = pair_a[p]
                b = pair_b[p]
                j = pair_j[p]
                for r in range(3):
                    for c in range(3):
                        m = (Qt[a, r, 0] * QhT[b, 0, c] + Qt[a, r, 1] * QhT[b, 1, c]
                             + Qt[a, r, 2] * QhT[b, 2, c])
                        row = acc[3 * r + c]
                        for uv in range(16):  # contiguous: vectorised
                            row[uv] += m * XXt[j, uv]
            # (9 = r c, 16 = u v) -> rows 4 r + u, columns 4 c + v of vec(P) row-major
            for r in range(3):
                for c in range(3):
                    for u in range(4):
                        for v in range(4):
                            out[t, 4 * r + u, 4 * c + v] = acc[3 * r + c, 4 * u + v]

    return kernel


def camera_pair_blocks(Qt: np.ndarray, QhT: np.ndarray, XXt: np.ndarray, pair_a: np.ndarray,
                       pair_b: np.ndarray, pair_j: np.ndarray, key_start: np.ndarray
                       ) -> np.ndarray:
    """Σ over the observation pairs of each camera pair of (Q̂_a V⁻¹ Q̂_bᵀ) ⊗ (X_j X_jᵀ).

    Args:
        Qt: (k, 3, 3) Q̂_o V_j⁻¹ per observation; QhT: (k, 3, 3) Q̂_oᵀ.
        XXt: (m, 16) X_j X_jᵀ per point (row-major 4×4).
        pair_a, pair_b, pair_j: (p,) the observations and the point of each pair, sorted by
            camera pair; key_start: (q+1,) the pair range of each camera pair.

    Returns:
        (q, 12, 12) blocks, rows and columns ordered as vec(P) row-major (3 rows × 4).
    """
    q = len(key_start) - 1
    if available():
        fn = _kernels.get("camera_pair_blocks")
        if fn is None:
            fn = _kernels["camera_pair_blocks"] = _compile_camera_pair_blocks()
        out = np.empty((q, 12, 12))
        fn(np.ascontiguousarray(Qt), np.ascontiguousarray(QhT), np.ascontiguousarray(XXt),
           pair_a.astype(np.int64, copy=False), pair_b.astype(np.int64, copy=False),
           pair_j.astype(np.int64, copy=False), key_start.astype(np.int64, copy=False), out)
        return out
    R = np.empty((q, 9, 16))
    for t in range(q):
        s0, s1 = key_start[t], key_start[t + 1]
        M = np.matmul(Qt.take(pair_a[s0:s1], axis=0), QhT.take(pair_b[s0:s1], axis=0))
        np.dot(M.reshape(-1, 9).T, XXt.take(pair_j[s0:s1], axis=0), out=R[t])
    return R.reshape(q, 3, 3, 4, 4).transpose(0, 1, 3, 2, 4).reshape(q, 12, 12)
