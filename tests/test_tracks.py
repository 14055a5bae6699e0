"""Tracks and the view graph on a hand-made match set and on a synthetic pycolmap scene."""

from __future__ import annotations

import numpy as np

from gpsfm_colmap.io.database import read_database
from gpsfm_colmap.scene.image_pair import Pair
from gpsfm_colmap.scene.tracks import TrackOptions, build_tracks
from gpsfm_colmap.scene.view_graph import ViewGraph
from conftest import make_synthetic_database


def _pair(i, j, m):
    return Pair(i, j, 3, np.eye(3), np.array(m, dtype=np.uint32).reshape(-1, 2))


def _track_sets(t):
    tracks = {}
    for tr in range(t.n_tracks):
        sel = t.obs_track == tr
        tracks[tr] = sorted(zip(t.obs_image_id[sel].tolist(), t.obs_point2D_idx[sel].tolist()))
    return sorted(tracks.values())


def test_hand_made_tracks():
    kps = {i: np.arange(20, dtype=float).reshape(10, 2) + 100 * i for i in (1, 2, 3, 4)}
    pairs = [
        _pair(1, 2, [[0, 0], [1, 1], [5, 5]]),
        _pair(2, 3, [[0, 0], [1, 2]]),
        _pair(1, 3, [[0, 0]]),
        # image 3 keypoints 3 and 4 end up in one component through image 4: a conflict
        _pair(3, 4, [[3, 0], [4, 0]]),
        _pair(1, 4, [[9, 0]]),
    ]
    t = build_tracks(kps, pairs, TrackOptions(conflict_aware=False))
    got = _track_sets(t)
    # {1:0,2:0,3:0}, {1:1,2:1,3:2}, {1:5,2:5}; the conflicting component {3:3,3:4,4:0,1:9} loses
    # its two image-3 observations and keeps {1:9, 4:0}.
    assert got == sorted([
        [(1, 0), (2, 0), (3, 0)],
        [(1, 1), (2, 1), (3, 2)],
        [(1, 5), (2, 5)],
        [(1, 9), (4, 0)],
    ])
    assert t.num_conflicting == 1 and t.num_dropped_observations == 2
    # conflict-aware (the default): the stronger pair (3, 4) unites 3:3 with 4:0 first, the
    # union of 3:4 with that track is refused (image 3 twice), and 1:9 joins through (1, 4)
    c = build_tracks(kps, pairs)
    assert _track_sets(c) == sorted([
        [(1, 0), (2, 0), (3, 0)],
        [(1, 1), (2, 1), (3, 2)],
        [(1, 5), (2, 5)],
        [(1, 9), (3, 3), (4, 0)],
    ])
    assert c.num_refused_unions == 1 and c.num_conflicting == 0
    # coordinates are the keypoints'
    for img, kp, xy in zip(t.obs_image_id, t.obs_point2D_idx, t.obs_xy):
        np.testing.assert_array_equal(xy, kps[img][kp])
    assert np.all(np.diff(t.obs_track) >= 0)


def test_conflict_that_leaves_one_image_drops_the_track():
    kps = {i: np.zeros((5, 2)) for i in (1, 2)}
    t = build_tracks(kps, [_pair(1, 2, [[0, 0], [1, 0]])], TrackOptions(conflict_aware=False))
    assert t.n_tracks == 0 and t.num_conflicting == 1
    # conflict-aware: the first match makes a track, the second is refused
    c = build_tracks(kps, [_pair(1, 2, [[0, 0], [1, 0]])])
    assert c.n_tracks == 1 and c.num_refused_unions == 1
    assert sorted(zip(c.obs_image_id.tolist(), c.obs_point2D_idx.tolist())) == [(1, 0), (2, 0)]


def test_synthetic_tracks_match_3d_points(tmp_path):
    path = tmp_path / "syn.db"
    rec = make_synthetic_database(path, num_images=6, num_points=120)
    data = read_database(path)
    t = build_tracks(data.keypoints, data.pairs)
    # every observation of a synthetic 3D point is one track and vice versa
    truth = {}
    for pid, p in rec.points3D.items():
        truth[pid] = sorted((el.image_id, el.point2D_idx) for el in p.track.elements)
    got = []
    for tr in range(t.n_tracks):
        sel = t.obs_track == tr
        got.append(sorted(zip(t.obs_image_id[sel].tolist(), t.obs_point2D_idx[sel].tolist())))
    assert sorted(got) == sorted(truth.values())
    assert t.num_conflicting == 0


def test_view_graph_components_largest_first():
    pairs = [_pair(1, 2, [[0, 0]] * 20), _pair(2, 3, [[0, 0]] * 30), _pair(7, 9, [[0, 0]] * 15)]
    g = ViewGraph.from_pairs(pairs)
    comps = g.components()
    assert [c.tolist() for c in comps] == [[1, 2, 3], [7, 9]]
    assert g.adjacency()[0, 1] == 20 and g.adjacency()[1, 0] == 20
    assert g.subgraph(np.array([7, 9])).n_images == 2
