"""EFNS's compiled passes (maximum-likelihood fundamental matrices: :mod:`..efns_compiled`,
through the package's :func:`~gpsfm_colmap.estimators.kernels.efns_prepare` and
:func:`~gpsfm_colmap.estimators.kernels.efns_solve`): each pair fitted alone.

Why (the numpy route's profile: :mod:`..efns_compiled`'s docstring): the batched numpy route
stacks ξ* and the four Jacobian columns of every point into Z (K, 5N, 9) and pays, per EFNS
iteration of a chunk, for (K, 5N)-sized temporaries, a (K, 9, 5N) @ (K, 5N, 9) product, a
dozen small numpy calls and the working-set gathers; its optimal corrections step the whole
chunk until the slowest pair settles; and the Python around it costs 0.1-0.5 ms a pair in
numpy calls on 3×3 arrays.  :func:`solve_kernel` fits each pair start to finish (EFNS +
corrections + outlier dropping + rank 2 + costs) in one compiled pass with no Z: X = M − L is
summed from ξ* (9, N) and the points in register-blocked passes, point arrays are (2, N) so the
per-point loops vectorise, and the 9×9 eigen-problem is solved by Jacobi rotations
(:func:`.linalg.jacobi_eigh`) warm-started from the last eigenvectors (numba's LAPACK ``eigh``
call alone costs ~15-20 µs, more than the rest of an iteration).  It is serial and releases
the GIL; efns_compiled.py runs blocks of pairs on threads.  The first compile takes ~40-70 s
(numba re-optimises every linked helper in each caller).

Every helper mirrors a function of the numpy route (:mod:`..efns_numpy`, :mod:`..efns_common`;
named in its docstring) and keeps its operation order where that is cheap, so that both routes
agree to rounding.  Flags: strict IEEE with numpy's error model, but for the one leaf
:func:`_efns_x_matrix`, which calls nothing and may reassociate its sums ("Rounding" in the
package docstring).
"""

from __future__ import annotations

import numba
import numpy as np

from .linalg import jacobi_eigh

__all__ = ["prepare_kernel", "solve_kernel"]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_normalize(a):  # pragma: no cover - compiled
    """linalg.normalize_rows for one vector (in place): a zero vector stays zero."""
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * a[i]
    n = np.sqrt(s)
    if n > 0:
        for i in range(a.shape[0]):
            a[i] /= n


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_cofactor_unit(u, out):  # pragma: no cover - compiled
    """efns_numpy._cofactor then normalize: row i of the cofactor matrix is F_{i+1} × F_{i+2}."""
    for i in range(3):
        a = 3 * ((i + 1) % 3)
        b = 3 * ((i + 2) % 3)
        for j in range(3):
            j1 = (j + 1) % 3
            j2 = (j + 2) % 3
            out[3 * i + j] = u[a + j1] * u[b + j2] - u[a + j2] * u[b + j1]
    _efns_normalize(out)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_all_finite(a):  # pragma: no cover - compiled
    for v in a.ravel():
        if not np.isfinite(v):
            return False
    return True


@numba.njit(cache=True, nogil=True, error_model="numpy")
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_median(a):  # pragma: no cover - compiled
    """np.median of a (k,) > 0 entries, none NaN (a is reordered)."""
    k = a.shape[0]
    if k % 2 == 1:
        return _efns_select(a, k // 2)
    return (_efns_select(a, k // 2 - 1) + _efns_select(a, k // 2)) / 2.0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_correction(u, x1, x2, xt1, xt2, w, n1, n2, dl):  # pragma: no cover - compiled
    """efns_common.correction_step (paper eq. 9) for one pair: the new corrections n1, n2 times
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_optimal_correction(u, x1, x2, xt1, xt2, n1, n2, dl):  # pragma: no cover
    """efns_common.optimal_correction_n for one pair (x̃ in xt1, xt2 (2, n) updated in place): at
    most 30 steps, until max |Δx̃|² <= 1e-30 over the pair's points."""
    for _ in range(30):
        delta = _efns_correction(u, x1, x2, xt1, xt2, None, n1, n2, dl)
        xt1[:, :] = n1
        xt2[:, :] = n2
        if not np.isfinite(delta) or delta <= 1e-30:
            break


@numba.njit(fastmath={"contract", "reassoc"}, cache=True, nogil=True,
            error_model="numpy")
def _efns_x_matrix(u, XiT, Hp, wa, m, s0, X):  # pragma: no cover - compiled
    """X = M − L (9, 9) at u over the m used points (efns_numpy._efns_inner's Zᵀ diag(s) Z):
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_iterate(u, XiT, Hp, wa, m, midpoint_step, relax_below, max_inner, tol,
                  s0, V, warm):  # pragma: no cover - compiled
    """efns_numpy._efns_inner for one pair (u (9,) updated in place). Returns (iterations,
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
            jacobi_eigh(Y, lam, V, warm[0], T)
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_xi_star(x1, x2, w, xt1, xt2, XiT, Hp, wa):  # pragma: no cover - compiled
    """ξ* = ξ(x̂) + first-order terms in x̃ (efns_numpy._efns_chunk) into XiT (9, m), x̂ into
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_fit(x1, x2, w, u, xt1, xt2, ml, max_outer, midpoint_step, relax_below, max_inner,
              tol, tol_outer, V, warm):  # pragma: no cover - compiled
    """efns_numpy._efns_chunk for one pair: x1, x2 (2, n) points, w (n,) weights, u (9,) start,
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_weighted_cost(t1, t2, w):  # pragma: no cover - compiled
    """Σ w (|x̃1|² + |x̃2|²) for corrections t1, t2 (2, n)."""
    s = 0.0
    for p in range(w.shape[0]):
        s += w[p] * ((t1[0, p] * t1[0, p] + t2[0, p] * t2[0, p])
                     + (t1[1, p] * t1[1, p] + t2[1, p] * t2[1, p]))
    return s


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_threshold2(dist2, w, sigmas, min_thr, hi_thr):  # pragma: no cover - compiled
    """efns_numpy._drop_thresholds for one pair: squared threshold (normalised units)."""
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_rank2_unit(u, out):  # pragma: no cover - compiled
    """efns_common.rank2 for one pair: the closest rank-2 matrix of u (9,), unit norm, into out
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_times_w(xt1, xt2, w):  # pragma: no cover - compiled
    """x̃ ← x̃ · w, x̃ (2, n) (efns_numpy._refit's start: dropped points start uncorrected)."""
    for k in range(2):
        for p in range(w.shape[0]):
            xt1[k, p] *= w[p]
            xt2[k, p] *= w[p]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _efns_drop(x1, x2, w, u, xt1, xt2, ml, max_outer, midpoint_step, relax_below,
               max_inner, tol, tol_outer, max_drop_rounds, sigmas, min_thr, hi_thr, V,
               warm):  # pragma: no cover - compiled
    """efns_numpy._drop_outliers for one pair after the screening fit (u, x̃ (2, n)): drop the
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
        if n_bad == 0 or n_w - n_bad < 8:   # never below efns_common.MIN_POINTS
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


# serial, nogil: efns_compiled.py runs blocks of pairs on Python threads.  (A prange loop here
# added ~20 s to the first compile, ~40 % more: numba re-optimises the whole linked fit
# inside the parfor's own module.)
@numba.njit(cache=True, nogil=True, error_model="numpy")
def solve_kernel(y1, y2, start, valid, u0, ug, has_g, centers, f0, ml, max_outer,
                 midpoint_step, relax_below, max_inner, tol, tol_outer, dropping,
                 max_drop_rounds, sigmas, min_thr, hi_thr, lo, hi, F_out, ints_out, flags_out,
                 costs_out, keep):  # pragma: no cover - compiled
    for q in range(lo, hi):   # efns_numpy._solve_chunk, for each pair alone
        if valid[q]:
            _efns_pair(q, y1, y2, start, u0, ug, has_g, centers, f0, ml, max_outer,
                       midpoint_step, relax_below, max_inner, tol, tol_outer, dropping,
                       max_drop_rounds, sigmas, min_thr, hi_thr, F_out, ints_out,
                       flags_out, costs_out, keep)


@numba.njit(cache=True, nogil=True, error_model="numpy")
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
    # the one-round (Sampson) fit (efns_numpy._solve_chunk)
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


# serial: one cheap pass over the points
@numba.njit(cache=True, nogil=True, error_model="numpy")
def prepare_kernel(x1, x2, start, center, f0, G, has_g, need_moments, y1, y2, centers, valid,
                   ug, M, NT):  # pragma: no cover - compiled
    """efns_numpy._normalised_inputs' numbers for each pair (the package's
    :func:`~gpsfm_colmap.estimators.kernels.efns_prepare`)."""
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
        if ok:   # normalised points; their spread must not vanish (efns_numpy._normalised_inputs)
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
        if ok and need_moments:   # efns_common.moments: M = Σ ξξᵀ, N_T = Σ V0[ξ]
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
