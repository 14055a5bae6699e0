"""Tracks: the union of the inlier matches of the usable pairs.

Every (image, keypoint) is a node and every inlier match an edge; a track is a connected
component (``scipy.sparse.csgraph.connected_components``).  A component that meets the same image
twice was glued by a wrong match (repeated structure: one wrong pair glues many tracks).  Such
components are built again **conflict-aware**: their matches are united strongest pair first
(most inliers), and a union that would put one track twice in an image is refused and counted
(``Tracks.num_refused_unions``), so the wrong matches split off instead of poisoning the track.
What still meets an image twice (only with ``conflict_aware=False``) is ambiguous there: the
observations in that image are dropped, and the track too when fewer than ``min_track_length``
images remain.  Everything is counted in :class:`Tracks`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .image_pair import Pair


@dataclass
class TrackOptions:
    """How the verified matches are chained into tracks."""

    #: Tracks seen in fewer images (after the ambiguous observations are dropped) are dropped.
    min_track_length: int = 2
    #: Rebuild components that meet an image twice, refusing the unions that cause it.
    conflict_aware: bool = True


@dataclass
class Tracks:
    """Observations grouped into tracks, sorted by track then image.

    Attributes:
        obs_image_id: (n_obs,) int64 image id of each observation.
        obs_point2D_idx: (n_obs,) int64 keypoint index in its image.
        obs_track: (n_obs,) int64 track index in 0..n_tracks-1 (non-decreasing).
        obs_xy: (n_obs, 2) float64 pixel coordinates.
        n_tracks: number of tracks.
        num_conflicting: tracks that met an image more than once.
        num_dropped_observations: observations dropped for such conflicts.
        num_dropped_tracks: components dropped for being shorter than the minimum length.
        num_refused_unions: matches the conflict-aware union refused.
    """

    obs_image_id: np.ndarray
    obs_point2D_idx: np.ndarray
    obs_track: np.ndarray
    obs_xy: np.ndarray
    n_tracks: int
    num_conflicting: int = 0
    num_dropped_observations: int = 0
    num_dropped_tracks: int = 0
    num_refused_unions: int = 0  #: matches not united: they would put a track twice in an image

    @property
    def lengths(self) -> np.ndarray:
        """(n_tracks,) number of observations (= images) per track."""
        return np.bincount(self.obs_track, minlength=self.n_tracks)

    @property
    def n_obs(self) -> int:
        return int(self.obs_track.shape[0])

    def subset(self, image_ids: Iterable[int], min_track_length: int = 2) -> "Tracks":
        """The tracks restricted to ``image_ids`` (re-indexed, short tracks dropped)."""
        keep = np.isin(self.obs_image_id, np.fromiter(image_ids, dtype=np.int64))
        counts = np.bincount(self.obs_track[keep], minlength=self.n_tracks)
        keep &= counts[self.obs_track] >= min_track_length
        old = self.obs_track[keep]
        uniq, new = np.unique(old, return_inverse=True)
        return Tracks(
            self.obs_image_id[keep],
            self.obs_point2D_idx[keep],
            new.astype(np.int64),
            self.obs_xy[keep],
            int(uniq.size),
        )


def longest_tracks_per_view(obs_view: np.ndarray, obs_track: np.ndarray, n_tracks: int,
                            per_view: int, use: np.ndarray | None = None) -> np.ndarray:
    """(n_tracks,) bool: the union over views of each view's ``per_view`` longest tracks.

    ``obs_view``, ``obs_track``: (n_obs,) view and track of each observation; ``use`` (n_obs,)
    bool limits the observations counted (default all); ``per_view <= 0`` selects every track.
    The cameras are over-determined by a few hundred well-spread tracks per image: the mapper's
    projective core runs on these (its BA is the costly part), and the projective BA's warm-up
    stages use them too.
    """
    if per_view <= 0:
        return np.ones(n_tracks, bool)
    if use is not None:
        obs_view, obs_track = obs_view[use], obs_track[use]
    length = np.bincount(obs_track, minlength=n_tracks)
    order = np.lexsort((-length[obs_track], obs_view))  # by view, longest track first
    v, t = obs_view[order], obs_track[order]
    rank = np.arange(v.size) - np.searchsorted(v, v, side="left")
    sel = np.zeros(n_tracks, bool)
    sel[t[rank < per_view]] = True
    return sel


def build_tracks(
    keypoints: dict[int, np.ndarray], pairs: list[Pair], options: TrackOptions | None = None,
    last: frozenset = frozenset(),
) -> Tracks:
    """Tracks from the inlier matches of ``pairs``.

    Args:
        keypoints: image_id -> (N_i, 2) pixel coordinates.
        pairs: usable pairs; their ``matches`` index into ``keypoints``.
        last: (image_id1, image_id2) of pairs whose matches the conflict-aware union takes
            after every other pair's (the view-graph cleaning's suspects): where they would
            glue two tracks into one that meets an image twice, the others win.
    """
    options = options or TrackOptions()
    image_ids = np.array(sorted(keypoints), dtype=np.int64)
    sizes = np.array([keypoints[i].shape[0] for i in image_ids], dtype=np.int64)
    offset = dict(zip(image_ids.tolist(), np.concatenate([[0], np.cumsum(sizes)[:-1]]).tolist()))
    n_nodes = int(sizes.sum())
    empty = Tracks(
        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), 0
    )
    used = [p for p in pairs
            if p.image_id1 in offset and p.image_id2 in offset and p.num_inliers > 0]
    edges = [
        (p.matches[:, 0].astype(np.int64) + offset[p.image_id1],
         p.matches[:, 1].astype(np.int64) + offset[p.image_id2])
        for p in used
    ]
    if not edges or n_nodes == 0:
        return empty
    # strongest pair first, the ``last`` pairs after all others: the order in which the
    # conflict-aware union takes the matches (ascending)
    strength = np.concatenate([
        np.full(e[0].size, e[0].size if (p.image_id1, p.image_id2) in last else -e[0].size)
        for p, e in zip(used, edges)])
    a = np.concatenate([e[0] for e in edges])
    b = np.concatenate([e[1] for e in edges])
    graph = sp.coo_matrix((np.ones(a.size, np.int8), (a, b)), shape=(n_nodes, n_nodes)).tocsr()
    _, label = connected_components(graph, directed=False)
    nodes = np.unique(np.concatenate([a, b]))  # only matched keypoints belong to tracks
    node_image_pos = np.searchsorted(np.cumsum(sizes), nodes, side="right")
    node_image = image_ids[node_image_pos]
    node_kp = nodes - (np.cumsum(sizes) - sizes)[node_image_pos]
    node_label = label[nodes]
    refused = 0
    if options.conflict_aware:
        node_label, refused = _split_conflicts(nodes, node_image, node_label, a, b, strength,
                                               label, n_nodes)

    # Observations of one component in the same image are ambiguous: drop them all.
    order = np.lexsort((node_kp, node_image, node_label))
    node_image, node_kp, node_label, nodes = (
        node_image[order], node_kp[order], node_label[order], nodes[order]
    )
    same = (node_label[1:] == node_label[:-1]) & (node_image[1:] == node_image[:-1])
    dup = np.zeros(node_label.size, bool)
    dup[1:] |= same
    dup[:-1] |= same
    num_conflicting = int(np.unique(node_label[dup]).size)
    num_dropped_obs = int(dup.sum())
    keep = ~dup
    node_image, node_kp, node_label, nodes = (
        node_image[keep], node_kp[keep], node_label[keep], nodes[keep]
    )

    uniq, track, counts = np.unique(node_label, return_inverse=True, return_counts=True)
    long_enough = counts >= options.min_track_length
    keep = long_enough[track]
    num_dropped_tracks = int((~long_enough).sum())
    new_index = np.cumsum(long_enough) - 1
    track = new_index[track[keep]]
    node_image, node_kp, nodes = node_image[keep], node_kp[keep], nodes[keep]
    xy = np.concatenate([keypoints[i] for i in image_ids.tolist()], axis=0)[nodes]
    return Tracks(
        obs_image_id=node_image.astype(np.int64),
        obs_point2D_idx=node_kp.astype(np.int64),
        obs_track=track.astype(np.int64),
        obs_xy=xy,
        n_tracks=int(long_enough.sum()),
        num_conflicting=num_conflicting,
        num_dropped_observations=num_dropped_obs,
        num_dropped_tracks=num_dropped_tracks,
        num_refused_unions=refused,
    )


def _split_conflicts(nodes: np.ndarray, node_image: np.ndarray, node_label: np.ndarray,
                     a: np.ndarray, b: np.ndarray, strength: np.ndarray, label: np.ndarray,
                     n_nodes: int) -> tuple[np.ndarray, int]:
    """New labels (n_nodes_used,) where the components that meet an image twice are rebuilt by
    a union-find that refuses unions putting one track twice in an image; and the number of
    refused matches.

    Only the conflicting components (a small share on ordinary scenes) go through the Python
    union-find, which scipy has no equivalent of; the others keep their label.
    """
    order = np.lexsort((node_image, node_label))
    lab_s, img_s = node_label[order], node_image[order]
    same = (lab_s[1:] == lab_s[:-1]) & (img_s[1:] == img_s[:-1])
    bad_labels = np.unique(lab_s[1:][same])
    if bad_labels.size == 0:
        return node_label, 0
    bad = np.zeros(label.max() + 1, bool)
    bad[bad_labels] = True
    sel = np.flatnonzero(bad[label[a]])
    sel = sel[np.argsort(strength[sel], kind="stable")]
    image_of = np.full(n_nodes, -1, np.int64)
    image_of[nodes] = node_image
    parent: dict[int, int] = {}
    images: dict[int, set] = {}

    def find(x: int) -> int:
        root = x
        while parent.get(root, root) != root:
            root = parent[root]
        while parent.get(x, x) != root:  # path compression
            parent[x], x = root, parent[x]
        return root

    refused = 0
    for u, v in zip(a[sel].tolist(), b[sel].tolist()):
        ru, rv = find(u), find(v)
        if ru == rv:
            continue
        iu = images.get(ru) or {int(image_of[u])}
        iv = images.get(rv) or {int(image_of[v])}
        if iu & iv:
            refused += 1
            continue
        if len(iu) < len(iv):
            ru, rv, iu, iv = rv, ru, iv, iu
        parent[rv] = ru
        iu |= iv
        images[ru] = iu
        images.pop(rv, None)
    new_label = node_label.copy()
    in_bad = bad[node_label]
    roots = np.array([find(int(x)) for x in nodes[in_bad]], np.int64)
    # fresh labels beyond the existing ones for the rebuilt components
    _, inv = np.unique(roots, return_inverse=True)
    new_label[in_bad] = label.max() + 1 + inv
    return new_label, refused
