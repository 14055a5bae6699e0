"""Cut a large view-graph component into overlapping clusters of images.

The projective core is reliable on a few dozen images and fragile on a few hundred: on the
synthetic aerial surveys (docs/performance.md) the 50-image survey is upgraded right in every run,
the 98-image one on a knife edge (two failures in five runs), the 198-image one never — the
frame of many nearly parallel views over nearly flat ground bends along its weak directions
until no metric upgrade explains it.  COLMAP's hierarchical mapper meets size the same way
(``pycolmap.SceneClusteringOptions``: clusters of at most ``leaf_max_num_images`` with
``image_overlap`` shared images, reconstructed alone, then merged): each cluster here is a
problem of the size the core handles, and the merge (estimators.cluster_merge) aligns them by
their shared images.

pycolmap binds the hierarchical mapper's options and pipeline but not its scene clustering, so
the cut is done here: recursive spectral bisection of the inlier-weighted view graph (the
Fiedler vector of its normalised Laplacian, scipy), split where the two sides get leaf counts
in proportion; then each leaf grows by the outside images it shares the most inliers with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..scene.view_graph import ViewGraph


@dataclass
class PartitionOptions:
    """When and how a component is cut into clusters (COLMAP's hierarchical mapper's names)."""

    #: Images a leaf cluster owns at most (0: never cut; the whole component in one projective
    #: frame).  A component with more than ``leaf_max_num_images + image_overlap`` images is
    #: cut.  COLMAP's hierarchical mapper uses 500; the projective core needs far fewer: on
    #: the 198-image survey, clusters of 30 took 5–25 s each and 8 of 9 were right (the
    #: ninth failed its verification, or came out with a focal length 28 % off, which the
    #: merge rejects); clusters of 52 took 7–80 s and 3 to 5 of 5 were right, run to run.
    leaf_max_num_images: int = 24
    #: Images each cluster takes from its neighbours (those it shares the most inliers with),
    #: shared with the clusters that own them: the merge aligns the clusters by them.
    image_overlap: int = 8

    def validate(self) -> str:
        """The first problem with these options, or ""."""
        if self.leaf_max_num_images < 0:
            return "leaf_max_num_images must be 0 or more"
        if self.leaf_max_num_images and not 3 <= self.leaf_max_num_images:
            return "leaf_max_num_images must be 0 or at least 3"
        if self.leaf_max_num_images and self.image_overlap < 3:
            return "image_overlap must be at least 3"
        return ""


@dataclass
class Cluster:
    image_ids: np.ndarray  #: (n,) sorted: the leaf and its overlap
    leaf: np.ndarray  #: (m,) sorted: the images this cluster owns


def needs_partition(n_images: int, options: PartitionOptions) -> bool:
    return options.leaf_max_num_images > 0 and \
        n_images > options.leaf_max_num_images + options.image_overlap


def partition_view_graph(graph: ViewGraph, options: PartitionOptions) -> list[Cluster]:
    """Overlapping clusters of ``graph``'s images (one connected component).

    Returns:
        the clusters, leaves in the order of the bisection: every image is in exactly one
        leaf, each leaf connected in the graph and at most ``leaf_max_num_images`` (about
        equal sizes), and each cluster adds ``image_overlap`` images of other leaves (fewer
        where a leaf has fewer neighbours).  One cluster of all images when no cut is needed.
    """
    n = graph.n_images
    if not needs_partition(n, options):
        ids = graph.image_ids.copy()
        return [Cluster(ids, ids)]
    A = graph.adjacency().astype(np.float64)
    limit = options.leaf_max_num_images
    leaves = _bisect(A, np.arange(n), int(np.ceil(n / limit)))
    # A side that kept only its connected piece gets fewer nodes than its leaf count asked
    # for, the other more: cut the leaves that came out too large once more.
    for _ in range(n):
        big = [k for k, v in enumerate(leaves) if v.size > limit]
        if not big:
            break
        k = big[0]
        parts = _bisect(A, leaves[k], int(np.ceil(leaves[k].size / limit)))
        if len(parts) == 1:  # (cannot be cut further)
            break
        leaves[k:k + 1] = parts
    return [Cluster(graph.image_ids[np.sort(_grow(A, v, options.image_overlap))],
                    graph.image_ids[np.sort(v)]) for v in leaves]


def _bisect(A: sp.csr_matrix, nodes: np.ndarray, n_leaves: int) -> list[np.ndarray]:
    """``nodes`` (view indices) cut into ``n_leaves`` connected leaves of about equal size."""
    if n_leaves <= 1 or nodes.size < 2:
        return [nodes]
    k_left = n_leaves // 2
    order = np.argsort(_fiedler(A[nodes][:, nodes]), kind="stable")
    cut = int(round(nodes.size * k_left / n_leaves))
    left, right = _connected_sides(A, nodes[order[:cut]], nodes[order[cut:]])
    return _bisect(A, left, k_left) + _bisect(A, right, n_leaves - k_left)


def _fiedler(W: sp.spmatrix) -> np.ndarray:
    """(m,) the Fiedler vector of the normalised Laplacian of the weights ``W`` (m, m)
    (dense eigh: the subgraphs here have at most a few thousand nodes, and ARPACK's shift-
    invert on a singular Laplacian needs care that this size does not pay for)."""
    W = W.toarray()
    d = W.sum(axis=1)
    s = 1.0 / np.sqrt(np.maximum(d, 1e-12))
    L = np.eye(len(d)) - s[:, None] * W * s[None, :]
    _, vecs = scipy.linalg.eigh(L, subset_by_index=[1, 1])
    f = vecs[:, 0] * s
    return f if f[np.argmax(np.abs(f))] > 0 else -f  # a fixed sign: the same cut every run


def _connected_sides(A: sp.csr_matrix, left: np.ndarray, right: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Each side's pieces that are not connected to its largest one move to the other side."""
    for _ in range(2):
        moved = False
        for a, b in ((0, 1), (1, 0)):
            sides = [left, right]
            side = sides[a]
            if side.size == 0:
                continue
            _, label = connected_components(A[side][:, side], directed=False)
            if label.max() == 0:
                continue
            main = np.bincount(label).argmax()
            sides[b] = np.concatenate([sides[b], side[label != main]])
            sides[a] = side[label == main]
            left, right = sides
            moved = True
        if not moved:
            break
    return np.sort(left), np.sort(right)


def _grow(A: sp.csr_matrix, leaf: np.ndarray, extra: int) -> np.ndarray:
    """``leaf`` and the ``extra`` outside views with the most inliers to it."""
    inside = np.zeros(A.shape[0], bool)
    inside[leaf] = True
    w = np.asarray(A[leaf].sum(axis=0)).ravel()
    w[inside] = 0
    cand = np.flatnonzero(w > 0)
    take = cand[np.argsort(-w[cand], kind="stable")[:extra]]
    return np.concatenate([leaf, take])


def calibrating_cluster_first(clusters: list[Cluster], graph: ViewGraph,
                              suspects: frozenset | set) -> list[Cluster]:
    """``clusters`` with the one best placed to calibrate the component first: the smallest
    share of its pairs among the view-graph cleaning's ``suspects`` ((image_id1, image_id2)),
    then of planar pairs (COLMAP's config 4 and 6), then the partition's order.  A cluster
    whose triplets contradict many of its pairs, or whose F's are fixed only up to a
    homography, has a projective frame that no calibration explains as a whole: on the
    198-image survey the three clusters with at most 18 % suspect and 33 % planar pairs had
    frames consistent with the true cameras, the five with 45–62 % planar pairs did not."""
    def score(k: int) -> tuple[float, float, int]:
        pairs = graph.subgraph(clusters[k].image_ids).pairs
        n = max(len(pairs), 1)
        suspect = sum((p.image_id1, p.image_id2) in suspects for p in pairs) / n
        planar = sum(p.config in (4, 6) for p in pairs) / n
        return round(suspect, 2), round(planar, 2), k

    first = min(range(len(clusters)), key=score)
    return [clusters[first]] + [c for k, c in enumerate(clusters) if k != first]
