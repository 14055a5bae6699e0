"""Linear (DLT) projective triangulation of tracks, batched over all tracks.

For a track observed at image points x_o = (x, y) by cameras P_o (3×4), each observation gives
the two linear equations (x P_o³ − P_o¹) X = 0 and (y P_o³ − P_o²) X = 0 in the homogeneous point
X (4,).  Stacking them into A_j (2 L_j × 4), the point is the eigenvector of A_jᵀA_j (4×4) with the
smallest eigenvalue.  We accumulate A_jᵀA_j per track with one ``np.bincount`` per entry (no loop
over tracks or observations) and solve all tracks with one batched ``np.linalg.eigh``.

Coordinates are used as given: the caller normalises them (GPSfM works in normalised image
coordinates).  Every camera is scaled to unit Frobenius norm first, which changes no geometry but
keeps the equations of different cameras on the same footing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TriangulationOptions", "triangulate_tracks", "segment_sum", "triangulate_metric",
           "metric_cameras"]


@dataclass
class TriangulationOptions:
    """Options of :func:`triangulate_tracks`.

    A track is ``ok`` when it has at least ``min_views`` usable observations (in distinct
    images), its 4×4 normal matrix is not degenerate (second-smallest / largest eigenvalue above
    ``min_eigenvalue_ratio``: a 2-D null space means the rays do not fix the point, e.g. all
    cameras share a centre), every projective depth |P³X| is above ``min_depth`` (relative to
    ‖P³‖‖X‖), and the largest reprojection error of its observations is at most
    ``max_reprojection_error`` (in the caller's units; ``inf`` disables the test).
    """

    min_views: int = 2
    min_eigenvalue_ratio: float = 1e-12
    min_depth: float = 1e-10
    max_reprojection_error: float = np.inf


def segment_sum(values: np.ndarray, index: np.ndarray, n: int) -> np.ndarray:
    """Sum rows of ``values`` (k, ...) into ``n`` bins by ``index`` (k,) → (n, ...).

    ``np.bincount`` per column: much faster than ``np.add.at`` and needs no sorting.
    """
    values = np.asarray(values, dtype=float)
    flat = values.reshape(len(values), int(np.prod(values.shape[1:])))
    out = np.empty((n, flat.shape[1]))
    for c in range(flat.shape[1]):
        out[:, c] = np.bincount(index, weights=flat[:, c], minlength=n)
    return out.reshape((n,) + values.shape[1:])


def triangulate_tracks(
    P: np.ndarray,
    obs_view: np.ndarray,
    obs_track: np.ndarray,
    obs_xy: np.ndarray,
    n_tracks: int,
    options: TriangulationOptions | None = None,
    obs_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate every track linearly (DLT) from projective cameras.

    Args:
        P: (n, 3, 4) cameras.
        obs_view: (n_obs,) int, image index of each observation.
        obs_track: (n_obs,) int, track index of each observation, in [0, n_tracks).
        obs_xy: (n_obs, 2) image points (in the frame of ``P``).
        n_tracks: number of tracks.
        options: :class:`TriangulationOptions`.
        obs_mask: (n_obs,) bool, observations to use (default all).

    Returns:
        X: (n_tracks, 4) homogeneous points, unit norm, sign chosen so that most projective
        depths P³X are positive; rows of tracks with no usable observation are NaN.
        ok: (n_tracks,) bool, see :class:`TriangulationOptions`.
    """
    opts = options or TriangulationOptions()
    P = np.asarray(P, dtype=float)
    obs_view = np.asarray(obs_view, dtype=np.intp)
    obs_track = np.asarray(obs_track, dtype=np.intp)
    obs_xy = np.asarray(obs_xy, dtype=float)
    P_norm = np.linalg.norm(P.reshape(len(P), -1), axis=1)
    cam_ok = np.isfinite(P_norm) & (P_norm > 0)  # unknown (NaN / zero) cameras are skipped
    use = np.all(np.isfinite(obs_xy), axis=1) & cam_ok[obs_view]
    if obs_mask is not None:
        use &= np.asarray(obs_mask, dtype=bool)
    v, t, xy = obs_view[use], obs_track[use], obs_xy[use]

    Pn = np.where(cam_ok[:, None, None], P, 0.0) / np.where(cam_ok, P_norm, 1.0)[:, None, None]
    Po = Pn[v]  # (k, 3, 4)
    A = xy[:, :, None] * Po[:, 2:3, :] - Po[:, :2, :]  # (k, 2, 4)
    AtA = np.einsum("kri,krj->kij", A, A)  # (k, 4, 4)
    iu = np.triu_indices(4)
    M = np.zeros((n_tracks, 4, 4))
    M[:, iu[0], iu[1]] = segment_sum(AtA[:, iu[0], iu[1]], t, n_tracks)
    M = M + np.triu(M, 1).transpose(0, 2, 1)

    # Distinct images per track (a track seen twice in one image is no second view).
    n_views = len(P)
    key = np.unique(t * n_views + v)
    n_distinct = np.bincount(key // n_views, minlength=n_tracks)
    has = np.bincount(t, minlength=n_tracks) > 0

    X = np.full((n_tracks, 4), np.nan)
    ok = np.zeros(n_tracks, dtype=bool)
    idx = np.flatnonzero(has)
    if len(idx) == 0:
        return X, ok
    lam, vec = np.linalg.eigh(M[idx])  # ascending eigenvalues, (q, 4), (q, 4, 4)
    Xh = vec[:, :, 0]
    scale = np.maximum(lam[:, 3], np.finfo(float).tiny)
    well_posed = lam[:, 1] / scale > opts.min_eigenvalue_ratio

    # Sign: most depths positive.
    Xk = np.zeros((n_tracks, 4))
    Xk[idx] = Xh
    w = np.einsum("ki,ki->k", Po[:, 2, :], Xk[t])
    flip = np.bincount(t, weights=np.sign(w), minlength=n_tracks) < 0
    Xk[flip] *= -1.0
    w = np.where(flip[t], -w, w)

    depth_ok = np.abs(w) > opts.min_depth * np.linalg.norm(Po[:, 2, :], axis=1)
    all_depth_ok = np.bincount(t, weights=(~depth_ok).astype(float), minlength=n_tracks) == 0
    good = np.zeros(n_tracks, dtype=bool)
    good[idx] = well_posed
    good &= all_depth_ok & (n_distinct >= opts.min_views)
    if np.isfinite(opts.max_reprojection_error):
        proj = np.einsum("kij,kj->ki", Po, Xk[t])
        wsafe = np.where(depth_ok, proj[:, 2], 1.0)
        err = np.linalg.norm(proj[:, :2] / wsafe[:, None] - xy, axis=1)
        err = np.where(depth_ok, err, np.inf)
        worst = np.full(n_tracks, -np.inf)
        np.maximum.at(worst, t, err)
        good &= worst <= opts.max_reprojection_error
    X[idx] = Xk[idx]
    ok = good
    return X, ok


def triangulate_metric(K: np.ndarray, R: np.ndarray, t: np.ndarray, sizes: np.ndarray,
                       obs_view: np.ndarray, obs_track: np.ndarray, obs_xy: np.ndarray,
                       n_tracks: int, max_error_px: float, obs_mask: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Every track triangulated from metric cameras K_i [R_i | t_i].

    Linear (DLT, the projective core's batched triangulation) in image coordinates centred and
    scaled by max(w, h) for conditioning.  Observations reprojecting worse than ``max_error_px``
    or behind their camera are dropped and their tracks re-triangulated once.

    Returns X (n_tracks, 3) (NaN where fewer than 2 good observations remain) and
    obs_ok (n_obs,) bool.
    """
    T = np.zeros((len(K), 3, 3))
    s = sizes.max(axis=1)
    T[:, 0, 0] = T[:, 1, 1] = 1.0 / s
    T[:, :2, 2] = -sizes / 2 / s[:, None]
    T[:, 2, 2] = 1.0
    P = K @ np.concatenate([R, t[:, :, None]], axis=2)                   # (n, 3, 4)
    Pn = T @ P
    xn = (obs_xy - sizes[obs_view] / 2) / s[obs_view, None]
    obs_ok = np.ones(len(obs_view), bool) if obs_mask is None else np.asarray(obs_mask).copy()
    X = np.full((n_tracks, 3), np.nan)
    for _ in range(2):
        Xh, ok = triangulate_tracks(Pn, obs_view, obs_track, xn, n_tracks, obs_mask=obs_ok)
        with np.errstate(divide="ignore", invalid="ignore"):
            X = Xh[:, :3] / Xh[:, 3:4]
        X[~ok | ~np.isfinite(X).all(axis=1)] = np.nan
        proj = np.einsum("kij,kj->ki", P[obs_view], np.c_[X[obs_track], np.ones(len(obs_view))])
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(proj[:, :2] / proj[:, 2:3] - obs_xy, axis=1)
        good = (proj[:, 2] > 0) & (err <= max_error_px)
        good &= np.isfinite(err)
        if np.array_equal(good & obs_ok, obs_ok):
            break
        obs_ok &= good
    count = np.bincount(obs_track[obs_ok], minlength=n_tracks)
    X[count < 2] = np.nan
    obs_ok &= count[obs_track] >= 2
    return X, obs_ok


def metric_cameras(rec, image_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K (n, 3, 3), R (n, 3, 3), t (n, 3) of ``image_ids`` in a pycolmap reconstruction."""
    K, R, t = [], [], []
    for image_id in image_ids:
        im = rec.image(int(image_id))
        pose = im.cam_from_world()
        K.append(rec.camera(im.camera_id).calibration_matrix())
        R.append(pose.rotation.matrix())
        t.append(pose.translation)
    return np.array(K), np.array(R), np.array(t)
