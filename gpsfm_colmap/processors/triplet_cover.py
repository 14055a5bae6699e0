"""Triplet cover of the view graph (GPSfM, Sec. 3.3).

1. N_G edge-disjoint maximum spanning trees (forests) on the inlier counts w_ij; candidate
   triplets are the 3-cliques of their union.
2. Collinearity l_k: in each image of the triplet, the distance between the two epipoles divided
   by the distance of their midpoint from the image centre; l_k is the mean over the three images.
   Triplets with l_k < δ1 are dropped (collinear centres make the triplet degenerate).
3. Consistency c_k = ‖F̃_τ(k) − F̂_τ(k)‖ with F̃ the single-triplet ADMM result (normalised,
   unit-norm blocks).  Stability s_k = l_k^δ2 / c_k, δ2 = 0 if mean l_k > 0.5 else 1.2.
   With the observations given (the default in the projective core), c_k is replaced by the
   point consistency e_k: the median over the triplet's three-view tracks (up to 64) of the
   largest reprojection error (px) after triangulating them with F̃'s cameras (Corollary 1).
   ‖F̃ − F̂‖ cannot see F's that fit their matches but are ill-conditioned along the epipoles
   (planar scenes, lateral motion: Strecha entry-P10, where triplets with c_k ~ 1e-4 place a
   camera hundreds of pixels off); e_k measures exactly what the chained cameras need.
4. Triplets are adjacent when they share two images (one pair).  Keeping the largest connected
   component of that triplet graph, the lowest-stability triplets are removed greedily while the
   triplet graph stays connected and every image stays covered (the paper's minimal cover).

Images that no valid triplet reaches, or whose triplets are cut off from the largest triplet
component, cannot be placed by this method; they are reported in ``TripletCover.unplaced``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

from ..estimators.admm import triplet_consistency
from ..estimators.cameras import cameras_from_nview
from ..log import logger, progress
from ..scene.nview import NViewMatrix


@dataclass
class TripletCoverOptions:
    """Options of :func:`build_triplet_cover` (paper values as defaults)."""

    n_trees: int = 5                  # N_G edge-disjoint maximum spanning trees
    min_collinearity: float = 0.03    # δ1: drop triplets with l_k below it
    collinearity_power: float = 1.2   # δ2 when mean l_k ≤ 0.5 (else 0)
    # Single-triplet ADMM for c_k: on the shared Olsson data 10 iterations already rank the
    # triplets exactly as 3000 do (Spearman 1.0, c_k within 5 %); 30 leaves a margin.
    consistency_iterations: int = 30
    consistency_tol: float = 1e-6
    minimal: bool = True              # greedy removal down to a minimal connected cover
    collinearity_reduce: str = "mean"  # l_k over the three images: "mean" (paper) or "min"
    # Point-based consistency (needs the observations): the stability uses, instead of c_k,
    # the median reprojection error e_k of the triplet's three-view tracks, triangulated with
    # the cameras of its single-triplet ADMM result (s_k = l_k^δ2 / e_k).  ‖F̃ − F̂‖ misses
    # triplets whose F's are all well fitted by their matches but ill-conditioned along the
    # epipoles (planar scenes, lateral motion): their cameras can be wrong by tens of pixels.
    point_consistency: bool = True
    point_tracks: int = 64            # three-view tracks per triplet (evenly subsampled)
    point_min_tracks: int = 8         # fewer: e_k is taken as the worst e_k of the others


@dataclass
class TripletCover:
    """Result of :func:`build_triplet_cover`.

    triplets:     (m, 3) sorted view indices of the cover.
    collinearity: (m,) l_k;  consistency: (m,) c_k;  score: (m,) s_k.
    adjacency:    (m, m) sparse 0/1 triplet graph (shared pair).
    covered:      (n_views,) bool, views in the cover.
    unplaced:     view → reason for views not covered.
    n_candidates: triplets before filtering; n_valid: after the collinearity filter.
    """

    triplets: np.ndarray
    collinearity: np.ndarray
    consistency: np.ndarray
    score: np.ndarray
    adjacency: sp.csr_matrix
    covered: np.ndarray
    unplaced: dict[int, str] = field(default_factory=dict)
    n_candidates: int = 0
    n_valid: int = 0


def max_spanning_forests(n: int, pairs: np.ndarray, weights: np.ndarray, n_trees: int
                         ) -> np.ndarray:
    """(E,) bool: pairs on one of ``n_trees`` edge-disjoint maximum spanning forests."""
    E = len(pairs)
    chosen = np.zeros(E, bool)
    w = np.asarray(weights, np.float64)
    # minimum_spanning_tree takes positive weights with 0 = no edge: map large w to small cost.
    cost = (w.max() + 1.0) - w if E else w
    key = pairs[:, 0] * n + pairs[:, 1]
    for _ in range(n_trees):
        left = ~chosen
        if not left.any():
            break
        G = sp.csr_matrix((cost[left], (pairs[left, 0], pairs[left, 1])), shape=(n, n))
        T = minimum_spanning_tree(G).tocoo()
        if T.nnz == 0:
            break
        a, b = np.minimum(T.row, T.col), np.maximum(T.row, T.col)
        chosen |= np.isin(key, a * n + b)
    return chosen


def triangles(n: int, pairs: np.ndarray) -> np.ndarray:
    """(m, 3) sorted 3-cliques of the graph with edges ``pairs`` (i < j)."""
    if len(pairs) == 0:
        return np.zeros((0, 3), np.int64)
    A = np.zeros((n, n), bool)
    A[pairs[:, 0], pairs[:, 1]] = A[pairs[:, 1], pairs[:, 0]] = True
    common = A[pairs[:, 0]] & A[pairs[:, 1]]                 # (E, n)
    common &= np.arange(n)[None, :] > pairs[:, 1:2]
    e, k = np.nonzero(common)
    return np.stack([pairs[e, 0], pairs[e, 1], k], 1).astype(np.int64)


def epipoles(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right epipoles (E, 3) of blocks F_ij (E, 3, 3): e_iᵀ F_ij = 0, F_ij e_j = 0."""
    U, _, Vt = np.linalg.svd(F)
    return U[:, :, 2], Vt[:, 2, :]


def collinearity(F_px: NViewMatrix, triplets: np.ndarray, centres: np.ndarray,
                 reduce: str = "mean") -> np.ndarray:
    """(m,) l_k of sorted triplets from pixel blocks and image centres (n, 2).

    ``reduce``: how the three per-image values combine, "mean" (the paper's text) or "min"
    (the authors' code).
    """
    m = len(triplets)
    if m == 0:
        return np.zeros(0)
    el, er = epipoles(F_px.blocks)
    edges = F_px.triplet_edges(triplets)                     # slots (a,b), (a,c), (b,c)

    def dehom(e: np.ndarray) -> np.ndarray:
        w = e[:, 2]
        w = np.where(np.abs(w) < 1e-12, np.copysign(1e-12, w + 0.0), w)
        return e[:, :2] / w[:, None]

    # Epipoles in image a of b and c, in b of a and c, in c of a and b.
    e = {"ab": dehom(el[edges[:, 0]]), "ac": dehom(el[edges[:, 1]]),
         "ba": dehom(er[edges[:, 0]]), "bc": dehom(el[edges[:, 2]]),
         "ca": dehom(er[edges[:, 1]]), "cb": dehom(er[edges[:, 2]])}
    ls = []
    for img, (p, q) in enumerate((("ab", "ac"), ("ba", "bc"), ("ca", "cb"))):
        c = centres[triplets[:, img]]
        mid = np.linalg.norm((e[p] + e[q]) / 2 - c, axis=1)
        ls.append(np.linalg.norm(e[p] - e[q], axis=1) / np.maximum(mid, 1e-300))
    return np.min(ls, axis=0) if reduce == "min" else np.mean(ls, axis=0)


def triplet_graph(triplets: np.ndarray, n_views: int) -> sp.csr_matrix:
    """(m, m) 0/1 adjacency: triplets sharing a pair of views."""
    m = len(triplets)
    keys = np.concatenate([triplets[:, 0] * n_views + triplets[:, 1],
                           triplets[:, 0] * n_views + triplets[:, 2],
                           triplets[:, 1] * n_views + triplets[:, 2]])
    _, pair_id = np.unique(keys, return_inverse=True)
    inc = sp.csr_matrix((np.ones(3 * m), (np.tile(np.arange(m), 3), pair_id)),
                        shape=(m, pair_id.max() + 1 if m else 0))
    A = (inc @ inc.T).tocsr()
    A.setdiag(0)
    A.eliminate_zeros()
    A.data[:] = 1
    return A


def _connected_without(t: int, targets: np.ndarray, nbrs: list[np.ndarray], keep: np.ndarray
                       ) -> bool:
    """Whether ``targets`` (the kept neighbours of t) stay connected once ``t`` is gone.

    A breadth-first search grown from every target at once, always expanding the class (set of
    targets found connected so far) that has visited the fewest triplets: classes merge when
    their searches meet (success once one class is left), and a class whose search runs dry
    while others remain proves a cut.  Neighbours of t that share the same pair are adjacent,
    so in a dense triplet graph this ends at once; when t is a cut vertex the small side is
    exhausted first, so no check costs more than the smaller side (a full
    connected-components pass per candidate would cost O(m) each).
    """
    k = len(targets)
    parent = list(range(k))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    owner = {int(u): i for i, u in enumerate(targets)}
    owner[t] = -1
    frontier: list[list[int]] = [[int(u)] for u in targets]
    size = [1] * k
    classes = k
    for i, u in enumerate(targets):            # targets adjacent to each other merge at once
        for x in nbrs[u]:
            j = owner.get(int(x))
            if j is not None and j >= 0:
                a, b = find(i), find(j)
                if a != b:
                    parent[a] = b
                    size[b] += size[a]
                    frontier[b] += frontier[a]
                    frontier[a] = []
                    classes -= 1
    while classes > 1:
        roots = {find(i) for i in range(k)}
        r = min(roots, key=lambda c: size[c])
        if not frontier[r]:
            return False                            # this side is closed off: t is a cut
        nxt: list[int] = []
        for u in frontier[r]:
            for x in nbrs[u]:
                x = int(x)
                if not keep[x]:
                    continue
                j = owner.get(x)
                if j is None:
                    owner[x] = r
                    nxt.append(x)
                    size[r] += 1
                elif j >= 0:
                    a, b = find(j), find(r)
                    if a != b:
                        parent[b] = a
                        size[a] += size[b]
                        nxt += frontier[a]
                        frontier[a] = []
                        classes -= 1
                        r = a
        frontier[r] = nxt
        if classes == 1:
            break
    return True


def _minimal_cover(A: sp.csr_matrix, triplets: np.ndarray, score: np.ndarray, n_views: int
                   ) -> np.ndarray:
    """(m,) bool kept: greedy removal in increasing score, keeping connectivity and coverage.

    Repeated passes (at most 3): a triplet kept because its removal would have cut the graph can
    become removable once the branch it connected is gone.
    """
    m = len(triplets)
    keep = np.ones(m, bool)
    count = np.bincount(triplets.ravel(), minlength=n_views)
    A = A.tocsr()
    nbrs = [A.indices[A.indptr[t]:A.indptr[t + 1]] for t in range(m)]
    order = np.argsort(score, kind="stable")
    for _pass in range(3):
        changed = False
        for t in progress(order, f"minimal cover (pass {_pass + 1})", unit="triplet"):
            if not keep[t] or (count[triplets[t]] < 2).any() or keep.sum() == 1:
                continue
            nb = nbrs[t][keep[nbrs[t]]]
            if len(nb) > 1 and not _connected_without(int(t), nb, nbrs, keep):
                continue
            keep[t] = False
            count[triplets[t]] -= 1
            changed = True
        if not changed:
            break
    return keep


def triplet_track_observations(triplets: np.ndarray, obs_view: np.ndarray,
                               obs_track: np.ndarray, n_views: int, max_tracks: int
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Observations of up to ``max_tracks`` tracks seen in all three views of each triplet.

    Returns ``obs`` (M, 3) observation indices (views a, b, c of the triplet) and ``owner``
    (M,) the triplet of each row; tracks are subsampled evenly over the common tracks.
    """
    n_tracks = int(obs_track.max()) + 1 if len(obs_track) else 0
    key = obs_view.astype(np.int64) * max(n_tracks, 1) + obs_track
    key_u, first = np.unique(key, return_index=True)          # one observation per (view, track)
    v_u = key_u // max(n_tracks, 1)
    bounds = np.searchsorted(v_u, np.arange(n_views + 1))
    tracks_of = [key_u[bounds[v]:bounds[v + 1]] - v * max(n_tracks, 1) for v in range(n_views)]
    obs_of = [first[bounds[v]:bounds[v + 1]] for v in range(n_views)]
    rows, owner = [], []
    for k, (a, b, c) in enumerate(np.asarray(triplets)):
        common = np.intersect1d(np.intersect1d(tracks_of[a], tracks_of[b], assume_unique=True),
                                tracks_of[c], assume_unique=True)
        if len(common) > max_tracks:
            common = common[np.linspace(0, len(common) - 1, max_tracks).astype(np.int64)]
        if not len(common):
            continue
        rows.append(np.stack([obs_of[v][np.searchsorted(tracks_of[v], common)]
                              for v in (a, b, c)], 1))
        owner.append(np.full(len(common), k))
    if not rows:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    return np.concatenate(rows), np.concatenate(owner)


def point_consistency(P_trip: np.ndarray, triplets: np.ndarray, obs_view: np.ndarray,
                      obs_track: np.ndarray, obs_xy: np.ndarray, n_views: int,
                      obs_scale: np.ndarray | None = None, max_tracks: int = 64,
                      min_tracks: int = 8) -> np.ndarray:
    """(m,) median reprojection error e_k of each triplet's three-view tracks.

    P_trip: (m, 3, 3, 4) cameras of each triplet (in the frame of ``obs_xy``); every track is
    triangulated linearly from its three views and reprojected.  ``obs_scale`` (n_obs,)
    converts residuals to pixels.  NaN where fewer than ``min_tracks`` tracks are shared.
    """
    m = len(triplets)
    obs, owner = triplet_track_observations(triplets, obs_view, obs_track, n_views, max_tracks)
    e_k = np.full(m, np.nan)
    if not len(obs):
        return e_k
    P = P_trip[owner]                                           # (M, 3, 3, 4)
    x = obs_xy[obs]                                             # (M, 3, 2)
    A = np.concatenate([x[..., 0:1] * P[:, :, 2] - P[:, :, 0],
                        x[..., 1:2] * P[:, :, 2] - P[:, :, 1]], axis=1)   # (M, 6, 4)
    A /= np.maximum(np.linalg.norm(A, axis=2, keepdims=True), 1e-300)
    _, Q = np.linalg.eigh(np.swapaxes(A, 1, 2) @ A)
    X = Q[:, :, 0]                                              # (M, 4)
    proj = np.einsum("mvij,mj->mvi", P, X)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.linalg.norm(proj[..., :2] / proj[..., 2:3] - x, axis=2)     # (M, 3)
    if obs_scale is not None:
        r = r * obs_scale[obs]
    r = np.where(np.isfinite(r), r, np.inf)
    cnt = np.bincount(owner, minlength=m)
    order = np.lexsort((r.max(axis=1), owner))                 # by triplet, then error
    rs = r.max(axis=1)[order]
    start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    good = cnt >= max(min_tracks, 1)
    mid = start + (cnt - 1) // 2
    e_k[good] = rs[mid[good]]
    return e_k


def build_triplet_cover(F_px: NViewMatrix, F_norm: NViewMatrix, weights: np.ndarray,
                        centres: np.ndarray, options: TripletCoverOptions | None = None,
                        observations: tuple[np.ndarray, ...] | None = None
                        ) -> TripletCover:
    """Build the triplet cover.

    F_px:    measured blocks in pixel coordinates (epipoles for the collinearity score).
    F_norm:  the same pairs, normalised coordinates and unit-norm blocks (consistency score).
    weights: (E,) inlier counts of F_px.pairs.
    centres: (n_views, 2) image centres in pixels.
    observations: optional (obs_view, obs_track, obs_xy_normalised, obs_scale_to_px) for the
             point-based consistency (``options.point_consistency``).
    """
    opt = options or TripletCoverOptions()
    n = F_px.n_views
    pairs = F_px.pairs
    in_trees = max_spanning_forests(n, pairs, weights, opt.n_trees)
    cand = triangles(n, pairs[in_trees])
    n_cand = len(cand)
    reached = np.zeros(n, bool)
    reached[cand.ravel()] = True
    l = collinearity(F_px, cand, centres, opt.collinearity_reduce)
    ok = l >= opt.min_collinearity
    cand, l = cand[ok], l[ok]
    n_valid = len(cand)
    use_points = opt.point_consistency and observations is not None and n_valid > 0
    if n_valid:
        c, B = triplet_consistency(F_norm.triplet_matrices(cand), opt.consistency_iterations,
                                   tol=opt.consistency_tol, return_matrices=True)
    else:
        c, B = np.zeros(0), np.zeros((0, 9, 9))
    delta2 = 0.0 if (n_valid and l.mean() > 0.5) else opt.collinearity_power
    err = c
    if use_points:
        ov, ot, oxy, oscale = observations
        P_trip, ok_trip = cameras_from_nview(B)
        e_k = point_consistency(P_trip, cand, ov, ot, oxy, n, oscale, opt.point_tracks,
                                opt.point_min_tracks)
        e_k[~ok_trip] = np.inf
        if np.isfinite(e_k).any():
            worst = np.nanmax(np.where(np.isfinite(e_k), e_k, np.nan))
            err = np.where(np.isnan(e_k), worst, e_k)
            logger.info("triplet point consistency: median e_k %.3g px (best %.3g, worst %.3g)",
                        np.median(err[np.isfinite(err)]), np.min(err), np.max(err))
    s = l ** delta2 / np.maximum(err, 1e-300)

    unplaced: dict[int, str] = {}
    covered_valid = np.zeros(n, bool)
    covered_valid[cand.ravel()] = True
    for v in np.flatnonzero(~covered_valid):
        unplaced[int(v)] = ("no triplet of the view graph reaches it" if not reached[v] else
                            "all its triplets are (nearly) collinear")
    A = triplet_graph(cand, n) if n_valid else sp.csr_matrix((0, 0))
    if n_valid:
        ncomp, lab = connected_components(A, directed=False)
        if ncomp > 1:
            views_per = [np.unique(cand[lab == k]).size for k in range(ncomp)]
            best = int(np.argmax(views_per))
            sel = lab == best
            in_best = np.zeros(n, bool)
            in_best[cand[sel].ravel()] = True
            for v in np.flatnonzero(covered_valid & ~in_best):
                unplaced[int(v)] = "its triplets are not connected to the largest triplet component"
            cand, l, c, s = cand[sel], l[sel], c[sel], s[sel]
            A = A[sel][:, sel]
        if opt.minimal and len(cand) > 1:
            keep = _minimal_cover(A, cand, s, n)
            cand, l, c, s = cand[keep], l[keep], c[keep], s[keep]
            A = A[keep][:, keep]
    covered = np.zeros(n, bool)
    covered[cand.ravel()] = True
    logger.info("triplet cover: %d candidates, %d non-collinear, %d kept, %d/%d views covered",
                n_cand, n_valid, len(cand), covered.sum(), n)
    return TripletCover(cand, l, c, s, A.tocsr(), covered, unplaced, n_cand, n_valid)
