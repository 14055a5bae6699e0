"""One view-graph component set up for the projective core and the metric upgrade."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .tracks import Tracks


@dataclass
class ComponentProblem:
    """One view-graph component, set up for the projective core (view index v = position in
    ``image_ids``)."""

    image_ids: np.ndarray  #: (n,) database image ids, sorted
    F_hat: dict  #: (i, j) -> (3, 3) measured F_ij, the paper's convention x_iᵀ F_ij x_j = 0
    weights: dict  #: (i, j) -> inlier count
    tracks: Tracks  #: the component's tracks
    obs_view: np.ndarray  #: (n_obs,) view index of each track observation
    sizes: np.ndarray  #: (n, 2) image width, height
    cameras: list  #: (n,) database Camera of each view
    core: np.ndarray  #: (n_tracks,) bool: the tracks the projective core uses

    @property
    def core_obs(self) -> np.ndarray:
        """(n_obs,) bool: observations of core tracks."""
        return self.core[self.tracks.obs_track]

    @property
    def core_index(self) -> np.ndarray:
        """(n_tracks,) index of each core track among the core tracks."""
        return np.cumsum(self.core) - 1

    def registered_observations(self, registered: np.ndarray):
        """Observations of the ``registered`` (n,) bool views: (mask (n_obs,), view among the
        registered ones, track, xy)."""
        keep = registered[self.obs_view]
        reg = np.flatnonzero(registered)
        reg_pos = np.full(len(registered), -1)
        reg_pos[reg] = np.arange(reg.size)
        sub = self.tracks
        return keep, reg_pos[self.obs_view[keep]], sub.obs_track[keep], sub.obs_xy[keep]
