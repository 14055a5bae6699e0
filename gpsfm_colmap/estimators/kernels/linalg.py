"""The compiled symmetric eigen-solver that the ADMM and the EFNS kernels share.

Imported only by the compiled routes (numba at the top); the flags are those of the EFNS
kernels (strict IEEE, numpy's error model: see "Rounding" in the package docstring).

Editing this file: numba keys a function's on-disk cache on its own source file only (the
file's hash and the function's bytecode), and a cached caller carries the machine code of its
callees.  An edit here recompiles :func:`jacobi_eigh`, but the cached callers in admm.py and
efns.py keep the old solver until their own files change or their cache (this package's
``__pycache__``, or ``NUMBA_CACHE_DIR``) is cleared.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["jacobi_eigh"]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def jacobi_eigh(A, lam, V, warm, T):  # pragma: no cover - compiled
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
