"""The paper's Olsson-format ``.mat`` files read into the projective core's inputs.

Each file holds ``M`` (2n × N: rows 2i, 2i+1 are the x, y pixel coordinates of the tracks in
image i, 0 = not seen), ``FN`` (3n × 3n measured n-view fundamental matrix, x_iᵀ F_ij x_j = 0,
zero blocks where unmeasured) and optionally ``pointMatchesInliers`` (inlier counts, row i /
column j > i).  Read by ``scripts/benchmarks/paper_table.py`` (GPSfM's Table 1) and the tests.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import UserError


def load_olsson(path: Path) -> dict:
    """Read an Olsson-format .mat file into the core's inputs (pixel coordinates)."""
    import scipy.io

    try:
        d = scipy.io.loadmat(str(path))
    except Exception as exc:  # scipy raises several types for a bad file
        raise UserError(f"{path} is not a readable .mat file ({exc})") from None
    for key in ("M", "FN"):
        if key not in d:
            raise UserError(f"{path} has no variable {key!r} (expected M, FN, pointMatchesInliers)")
    M = np.asarray(d["M"], dtype=np.float64)
    FN = np.asarray(d["FN"], dtype=np.float64)
    n = M.shape[0] // 2
    if M.shape[0] != 2 * n or FN.shape != (3 * n, 3 * n):
        raise UserError(f"{path}: M is {M.shape} and FN {FN.shape}; expected 2n × N and 3n × 3n")
    W = np.ones((n, n))
    if "pointMatchesInliers" in d:
        pmi = np.asarray(d["pointMatchesInliers"], dtype=np.float64)
        pmi = pmi[..., 0] if pmi.ndim == 3 else pmi
        W = np.zeros((n, n))
        W[: pmi.shape[0], : pmi.shape[1]] = pmi[:n, :n]
        W = np.maximum(W, W.T)
    x, y = M[0::2], M[1::2]
    vis = (x != 0) | (y != 0)
    view, track = np.nonzero(vis)                     # sorted by view
    obs_xy = np.stack([x[view, track], y[view, track]], 1)
    Fb = FN.reshape(n, 3, n, 3).transpose(0, 2, 1, 3)
    F_hat, weights = {}, {}
    for i, j in zip(*np.triu_indices(n, 1)):
        B = Fb[i, j]
        if np.abs(B).max() > 0:
            F_hat[(int(i), int(j))] = B.copy()
            weights[(int(i), int(j))] = float(W[i, j]) if W[i, j] > 0 else 1.0
    return dict(F_hat=F_hat, weights=weights, obs_view=view, obs_track=track, obs_xy=obs_xy,
                n_views=n, n_tracks=M.shape[1])
