"""The projective BA's compiled passes (projective_ba.py, through the package's
:func:`~gpsfm_colmap.estimators.kernels.camera_pair_blocks`, ``linearize_blocks``,
``schur_reduce`` and ``schur_back_substitute``, which prepare the arrays and hold the numpy
fallbacks).

Parallel over cameras (the camera-pair sums) or over a fixed number of chunks of tracks (the
observation passes), so that no sum depends on the thread count (the package docstring,
"Threads").  Strict IEEE: no ``fastmath`` ("Rounding").
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["camera_pair_kernel", "linearize_kernel", "schur_reduce_kernel", "schur_back_kernel"]


@numba.njit(parallel=True, cache=True, nogil=True)
def camera_pair_kernel(Qt, QhT, XXt, pair_a, pair_b, pair_j, pair_key, cam_start,
                       cam_key_start, cam_order, out):  # pragma: no cover
    # Each camera i sums the pairs whose first observation is in it (their camera pairs
    # (i, k) are its own rows of the output, keys cam_key_start[i]..: no two threads
    # write the same block, and the order of the sums is fixed, whatever the thread
    # count); its pairs are in track order, so what one pair reads lies just after what
    # the last one read.  The sums go to a buffer of the camera's own blocks (9 × 16,
    # contiguous: vectorised), then into the output's layout.
    n = cam_start.shape[0] - 1
    for u in numba.prange(n):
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


@numba.njit(parallel=True, cache=True, nogil=True)
def linearize_kernel(P, X, C, view, track, e, r, w, omega, track_start, n_chunks, V, g_p,
                     Qh, T_buf, gc_buf):  # pragma: no cover
    m = track_start.shape[0]
    k = view.shape[0]
    for c in numba.prange(n_chunks):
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


@numba.njit(parallel=True, cache=True, nogil=True)
def schur_reduce_kernel(Qh, Vinv, g_p, X, view, track_start, n_chunks, Qt,
                        h_buf):  # pragma: no cover
    m = track_start.shape[0]
    k = view.shape[0]
    for c in numba.prange(n_chunks):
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


@numba.njit(parallel=True, cache=True, nogil=True)
def schur_back_kernel(Qh, Vinv, g_p, X, dP, view, track_start, dp):  # pragma: no cover
    m = track_start.shape[0]
    k = view.shape[0]
    for j in numba.prange(m):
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
