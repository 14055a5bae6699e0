"""ADMM's compiled rank-6 projections (admm.py, eqs. (9)-(10), through the package's
:func:`~gpsfm_colmap.estimators.kernels.rank6_step` and ``triplet_admm``): each 9×9 triplet
matrix's three eigenvalues of smallest |λ| removed, by warm Jacobi sweeps
(:func:`.linalg.jacobi_eigh`) instead of a LAPACK call per matrix.  Serial, strict IEEE
("Rounding" in the package docstring).
"""

from __future__ import annotations

import numba
import numpy as np

from .linalg import jacobi_eigh

__all__ = ["rank6_step_kernel", "triplet_admm_kernel"]


@numba.njit(cache=True, nogil=True)
def _admm_scratch():  # pragma: no cover - compiled
    """_admm_project's work arrays: A, S (9, 9), lam (9,), used (9,), small (3,)."""
    return (np.empty((9, 9)), np.empty((9, 9)), np.empty(9), np.empty(9, np.bool_),
            np.empty(3, np.int64))


@numba.njit(cache=True, nogil=True)
def _admm_project(A0, A, lam, V, warm, S, used, small, B):  # pragma: no cover - compiled
    """B = the nearest rank-6 matrix of the symmetric 9×9 A0 (project_rank6 of the numpy
    route: its three eigenvalues of smallest |λ| removed); V its eigenvectors (warm: V
    holds a nearby matrix's), A, lam, S, used, small scratch."""
    for i in range(9):
        for j in range(9):
            A[i, j] = A0[i, j]
    jacobi_eigh(A, lam, V, warm, S)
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


@numba.njit(cache=True, nogil=True)
def rank6_step_kernel(T, Gamma, V, warm, B, sums):  # pragma: no cover - compiled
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


@numba.njit(cache=True, nogil=True)
def triplet_admm_kernel(T_hat, iterations, alpha, tol, min_iterations, cold_every, c_out,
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
