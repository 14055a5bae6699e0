"""Triplet cover: covers every reachable image, connected, minimal; collinear triplets removed."""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import connected_components

from gpsfm_colmap.processors.triplet_cover import (
    TripletCoverOptions,
    build_triplet_cover,
    collinearity,
    max_spanning_forests,
    point_consistency,
    triangles,
    triplet_graph,
    triplet_track_observations,
)
from gpsfm_colmap.scene.nview import NViewMatrix
import synthetic


def ring_cameras(n: int, seed: int, line: bool = False) -> np.ndarray:
    """(n, 3, 4) pixel cameras K[R|t] on a ring (or a line) looking at the origin."""
    return synthetic.ring_cameras(n, np.random.default_rng(seed), line=line)


def inputs(P: np.ndarray, pairs: np.ndarray, noise: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    px = NViewMatrix.from_cameras(P, pairs)
    N = np.array([[[1 / 300, 0, -320 / 300], [0, 1 / 300, -240 / 300], [0, 0, 1]]] * len(P))
    nrm = px.normalized(N)
    nrm.blocks += noise * rng.standard_normal(nrm.blocks.shape)
    centres = np.tile([320.0, 240.0], (len(P), 1))
    w = rng.integers(50, 500, len(px.pairs)).astype(float)
    return px, nrm, w, centres


def test_spanning_forests_are_edge_disjoint_trees():
    n = 8
    pairs = np.stack(np.triu_indices(n, 1), 1)
    w = np.arange(len(pairs), dtype=float)
    one = max_spanning_forests(n, pairs, w, 1)
    assert one.sum() == n - 1
    # The maximum spanning tree of a complete graph with these weights: check its total weight
    # against the best possible n-1 edges forming a tree, via a brute-force Kruskal.
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            a = parent[a]
        return a
    best = 0.0
    for e in np.argsort(-w):
        a, b = find(pairs[e, 0]), find(pairs[e, 1])
        if a != b:
            parent[a] = b
            best += w[e]
    assert w[one].sum() == best
    # The second forest spans what is left: here the first tree is the star at view 7 (its
    # edges weigh most), so view 7 is isolated afterwards and the forest has n - 2 edges.
    two = max_spanning_forests(n, pairs, w, 2)
    assert (two & one).sum() == one.sum()
    import scipy.sparse as sp
    left = ~one
    G = sp.csr_matrix((np.ones(left.sum()), (pairs[left, 0], pairs[left, 1])), shape=(n, n))
    ncomp = connected_components(G, directed=False)[0]
    assert (two & ~one).sum() == n - ncomp == n - 2


def test_triangles():
    pairs = np.array([[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [3, 4]])
    assert triangles(5, pairs).tolist() == [[0, 1, 2], [1, 2, 3]]


def test_cover_covers_and_is_connected():
    n = 12
    P = ring_cameras(n, 1)
    pairs = np.stack(np.triu_indices(n, 1), 1)
    px, nrm, w, centres = inputs(P, pairs, noise=1e-3)
    cov = build_triplet_cover(px, nrm, w, centres)
    assert cov.covered.all() and not cov.unplaced
    assert np.unique(cov.triplets).size == n
    ncomp, _ = connected_components(cov.adjacency, directed=False)
    assert ncomp == 1
    assert (triplet_graph(cov.triplets, n) != cov.adjacency).nnz == 0
    assert cov.n_candidates >= cov.n_valid >= len(cov.triplets)
    # Minimal: removing any triplet uncovers an image or disconnects the triplet graph.
    for t in range(len(cov.triplets)):
        rest = np.delete(np.arange(len(cov.triplets)), t)
        covered = np.unique(cov.triplets[rest]).size == n
        sub = cov.adjacency[rest][:, rest]
        connected = connected_components(sub, directed=False)[0] == 1
        assert not (covered and connected)
    # Without the greedy removal every non-collinear candidate stays.
    full = build_triplet_cover(px, nrm, w, centres, TripletCoverOptions(minimal=False))
    assert len(full.triplets) == full.n_valid > len(cov.triplets)
    # The inconsistent (noisier) triplets score lower.
    assert np.all(full.score > 0) and np.all(np.isfinite(full.score))


def test_collinear_triplets_are_dropped_and_reported():
    P = ring_cameras(5, 0, line=True)                     # centres on a line
    pairs = np.stack(np.triu_indices(5, 1), 1)
    px, nrm, w, centres = inputs(P, pairs)
    l = collinearity(px, triangles(5, pairs), centres)
    assert l.max() < 1e-6
    cov = build_triplet_cover(px, nrm, w, centres)
    assert len(cov.triplets) == 0 and not cov.covered.any()
    assert set(cov.unplaced) == set(range(5))
    assert all("collinear" in r for r in cov.unplaced.values())
    # Non-collinear cameras score well above δ1.
    P = ring_cameras(5, 0)
    px, nrm, w, centres = inputs(P, pairs)
    assert collinearity(px, triangles(5, pairs), centres).min() > 0.03


def test_unreachable_and_disconnected_views_are_reported():
    n = 9
    P = ring_cameras(n, 2)
    # Views 0-5 fully connected, 6-8 a separate triangle sharing no pair with the rest, view 8
    # also linked to view 0 by a single pair (no triplet through it).
    block = np.stack(np.triu_indices(6, 1), 1)
    pairs = np.concatenate([block, [[6, 7], [6, 8], [7, 8], [0, 8]]])
    px, nrm, w, centres = inputs(P, pairs)
    cov = build_triplet_cover(px, nrm, w, centres)
    assert cov.covered[:6].all() and not cov.covered[6:].any()
    assert set(cov.unplaced) == {6, 7, 8}
    assert all("largest triplet component" in cov.unplaced[v] for v in (6, 7, 8))
    # A view with a single pair: no triplet reaches it.
    pairs = np.concatenate([block, [[0, 6]]])
    px, nrm, w, centres = inputs(P[:7], pairs)
    cov = build_triplet_cover(px, nrm, w, centres)
    assert cov.unplaced == {6: "no triplet of the view graph reaches it"}


def observations(P: np.ndarray, n_points: int, seed: int, noise_px: float = 0.0):
    """Every point seen by every camera: obs_view, obs_track, obs_xy (pixels)."""
    rng = np.random.default_rng(seed)
    X = synthetic.uniform_points(rng, n_points, half_width=2.0)
    ov, ot = synthetic.all_observations(len(P), n_points)
    noise = noise_px * rng.standard_normal((len(P), n_points, 2))
    return ov, ot, synthetic.project(P, X, ov, ot) + noise.reshape(-1, 2)


def test_triplet_track_observations():
    # Track 0 in views 0, 1, 2; track 1 in 0, 1; track 2 in 0, 1, 2, 3.
    ov = np.array([0, 1, 2, 0, 1, 3, 2, 1, 0])
    ot = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    obs, owner = triplet_track_observations(np.array([[0, 1, 2], [1, 2, 3], [0, 1, 3]]),
                                            ov, ot, 4, 10)
    assert owner.tolist() == [0, 0, 1, 2]
    assert obs.tolist() == [[0, 1, 2], [8, 7, 6], [7, 6, 5], [8, 7, 5]]
    # At most max_tracks per triplet, spread over the common tracks.
    obs, owner = triplet_track_observations(np.array([[0, 1, 2]]), ov, ot, 4, 1)
    assert len(obs) == 1


def test_point_consistency_flags_a_wrong_camera():
    P = ring_cameras(5, 2)
    ov, ot, xy = observations(P, 40, 0)
    tri = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]])
    P_trip = P[tri].copy()
    H = np.random.default_rng(1).standard_normal((4, 4))      # any frame per triplet
    e = point_consistency(P_trip @ H, tri, ov, ot, xy, 5)
    assert e.max() < 1e-6
    # Triplet 1's copy of camera 3 is off (its F's would still fit two-view matches along
    # the epipolar lines if the motion were degenerate): only that triplet scores badly.
    rng = np.random.default_rng(2)
    P_trip[1, 2] += 1e-2 * np.linalg.norm(P_trip[1, 2]) * rng.standard_normal((3, 4))
    e = point_consistency(P_trip, tri, ov, ot, xy, 5)
    assert e[1] > 1.0 and e[0] < 1e-6 and e[2] < 1e-6
    # Too few shared tracks: NaN.
    assert np.isnan(point_consistency(P_trip, tri, ov, ot, xy, 5, min_tracks=41)).all()


def test_cover_with_point_consistency():
    n = 10
    P = ring_cameras(n, 3)
    pairs = np.stack(np.triu_indices(n, 1), 1)
    px, nrm, w, centres = inputs(P, pairs, noise=1e-3, seed=1)
    ov, ot, xy = observations(P, 60, 4, noise_px=0.5)
    xn = (xy - [320.0, 240.0]) / 300.0
    obs = (ov, ot, xn, np.full(len(ov), 300.0))
    full = build_triplet_cover(px, nrm, w, centres, TripletCoverOptions(minimal=False),
                               observations=obs)
    # The score is l^δ2 / e_k with e_k of the single-triplet cameras (pixels, ~ the noise).
    e = 1.0 / full.score                                       # δ2 = 0: mean l_k > 0.5
    assert full.collinearity.mean() > 0.5
    assert np.all(np.isfinite(e)) and 0.1 < np.median(e) < 5.0
    off = build_triplet_cover(px, nrm, w, centres,
                              TripletCoverOptions(minimal=False, point_consistency=False),
                              observations=obs)
    assert np.allclose(off.score, 1.0 / off.consistency)
    cov = build_triplet_cover(px, nrm, w, centres, observations=obs)
    assert cov.covered.all()
    assert connected_components(cov.adjacency, directed=False)[0] == 1
