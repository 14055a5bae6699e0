"""The view graph: images as nodes, usable verified pairs as edges weighted by inlier count."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .image_pair import Pair


@dataclass
class ViewGraph:
    """Attributes:
    image_ids: (n,) sorted ids of the images that have at least one usable pair.
    pairs: the usable pairs (edges), in the order of ``edges``.
    edges: (k, 2) indices into ``image_ids`` (first < second).
    weights: (k,) inlier counts.
    """

    image_ids: np.ndarray
    pairs: list[Pair]
    edges: np.ndarray
    weights: np.ndarray

    @classmethod
    def from_pairs(cls, pairs: list[Pair]) -> "ViewGraph":
        ids = np.array(sorted({p.image_id1 for p in pairs} | {p.image_id2 for p in pairs}),
                       dtype=np.int64)
        if not pairs:
            return cls(ids, [], np.zeros((0, 2), np.int64), np.zeros(0))
        e = np.array([[p.image_id1, p.image_id2] for p in pairs], dtype=np.int64)
        edges = np.searchsorted(ids, e)
        weights = np.array([p.num_inliers for p in pairs], dtype=np.float64)
        return cls(ids, list(pairs), edges, weights)

    @property
    def n_images(self) -> int:
        return int(self.image_ids.size)

    def adjacency(self) -> sp.csr_matrix:
        """(n, n) symmetric sparse matrix of inlier counts."""
        n = self.n_images
        a = sp.coo_matrix((self.weights, (self.edges[:, 0], self.edges[:, 1])), shape=(n, n))
        return (a + a.T).tocsr()

    def components(self) -> list[np.ndarray]:
        """Image ids of each connected component, largest first (ties: smallest id first)."""
        if self.n_images == 0:
            return []
        _, label = connected_components(self.adjacency(), directed=False)
        comps = [self.image_ids[label == c] for c in range(label.max() + 1)]
        comps.sort(key=lambda c: (-c.size, int(c[0])))
        return comps

    def subgraph(self, image_ids: np.ndarray) -> "ViewGraph":
        keep = set(np.asarray(image_ids).tolist())
        return ViewGraph.from_pairs(
            [p for p in self.pairs if p.image_id1 in keep and p.image_id2 in keep]
        )
