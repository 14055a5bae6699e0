"""The GPSfM projective core: measured fundamental matrices + tracks → projective cameras, points.

Reads top to bottom:

1. normalise each image (N_i: zero mean, unit variance of its observations, per axis when the
   images are anisotropic) and the blocks F̂ⁿ_ij = N_i⁻ᵀ F̂_ij N_j⁻¹ (unit norm);
2. triplet cover of the view graph (``processors/triplet_cover.py``);
3. ADMM on the triplets' n-view matrix (``estimators/admm.py``);
4. cameras per triplet by Corollary 1 and one projective frame (``estimators/cameras.py``);
5. linear triangulation, projective bundle adjustment (Huber) with re-triangulation inside;
6. denormalise: P_i ← N_i⁻¹ P_i, residuals to pixels.

Everything between 1 and 6 runs in normalised coordinates.  The mapper calls
:func:`projective_reconstruction`; ``scripts/benchmarks/paper_table.py`` feeds it the paper's
own inputs.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.ndimage

from ..errors import UserError
from ..estimators.admm import ADMMOptions, admm_rank6
from ..estimators.cameras import cameras_from_nview, register_triplets
from ..estimators.projective_ba import (
    ProjectiveBAInfo,
    ProjectiveBAOptions,
    projective_bundle_adjustment,
)
from ..estimators.resection import ResectionOptions, projective_resection
from ..estimators.triangulation import TriangulationOptions, triangulate_tracks
from ..log import StageTimer, logger
from ..processors.triplet_cover import TripletCoverOptions, build_triplet_cover
from ..scene.nview import NViewMatrix
from ..scene.tracks import longest_tracks_per_view


@dataclass
class ProjectiveOptions:
    """Options of :func:`projective_reconstruction` (paper values as defaults)."""

    cover: TripletCoverOptions = field(default_factory=TripletCoverOptions)
    admm: ADMMOptions = field(default_factory=ADMMOptions)
    triangulation: TriangulationOptions = field(default_factory=TriangulationOptions)
    ba: ProjectiveBAOptions = field(default_factory=ProjectiveBAOptions)
    anisotropy_threshold: float = 0.4   # per-axis normalisation when mean var ratio is below it
    # Scale(s) of the projective BA's robust loss (``ba.loss``: Huber by default) in *pixels*,
    # converted to normalised units with the mean image scale (overrides ba.huber_delta; None
    # keeps ba.huber_delta).  The paper's setting is one Huber of 0.1 px: the authors'
    # Ceres BA runs on pixel residuals with HuberLoss(0.1): nearly an L1 cost, which is why
    # their *mean* errors sit below a least-squares optimum.  A sequence runs one BA per value,
    # each from the last (a continuation): 0.3 px first converges robustly from the initial
    # cameras, 0.01 px then polishes towards the L1 optimum, i.e. the mean error itself.  On
    # the shared Olsson files this gives a lower mean error than one 0.1 px run on every file
    # (docs/method.md) at about the same time.
    loss_scale_px: float | tuple[float, ...] | None = (0.3, 0.01)
    # Run the BA in a frame with one scale for all images (see projective_reconstruction):
    # its cost is then the pixel cost; on the Olsson files it lowers the mean error by 1-2 %.
    ba_shared_scale: bool = True
    # Function tolerance of the BA stages before the last (they only need to get close); None
    # runs them like the last.
    ba_warmup_tolerance: float | None = 1e-3
    # The stages before the last use only the longest tracks: in every view its this many
    # longest tracks (None or 0: all; all too when that keeps 70 % of the tracks); the other
    # tracks are then re-triangulated from the new cameras.
    ba_warmup_tracks_per_view: int | None = 300
    run_ba: bool = True
    # Repair after the BA (off by default): a camera whose median reprojection error is above
    # this (pixels, and above 3× the median camera's) is placed again by projective resection
    # from the points of the cameras that agree, then the BA runs once more; one that cannot be
    # re-placed is left out (unplaced).  On a 198-image aerial survey the ADMM put 18 of 198
    # cameras hundreds of pixels off and one round re-placed 13 of them, but the survey still
    # fails later (self-calibration); on castle-P30 (one thread) it left 3 cameras out and the
    # mapper then wrote a model with one image 15° off that passed verification, where without
    # it the model is right (docs/method.md).  3.0 turns it on.
    repair_max_error_px: float | None = None
    # at most this fraction of the registered cameras is re-placed (more: the frame itself is
    # wrong, which the repair cannot mend; it is left to the mapper's checks)
    repair_max_fraction: float = 0.5
    # at most this many repair rounds, each followed by the BA (a camera re-placed next to a
    # wrong one can need a second: the wrong one's points pulled it)
    repair_rounds: int = 2
    resection: ResectionOptions = field(default_factory=ResectionOptions)


@dataclass
class ProjectiveResult:
    """Output of :func:`projective_reconstruction` (pixel coordinates).

    P:               (n_views, 3, 4) cameras, NaN for views not placed.
    X:               (n_tracks, 4) homogeneous points (unit norm in the normalised frame, then
                     in the pixel frame of P), NaN rows where not triangulated.
    registered:      (n_views,) bool.
    obs_residual_px: (n_obs,) reprojection error after BA in px, NaN for unused observations.
    triplets:        (m, 3) view indices of the triplet cover used.
    triplet_score:   (m,) stability s_k;  triplet_collinearity (m,) l_k;
                     triplet_consistency (m,) c_k;  triplet_sigma_ratio (m,) final σ7/σ6.
    unplaced:        view → reason.
    admm_history:    'iteration', 'primal', 'dual' (every iteration); 'sigma_iteration',
                     'sigma_ratio' (mean σ7/σ6, every ADMMOptions.history_every iterations).
    times:           seconds per stage: normalize, cover, admm, cameras, triangulation, ba, total.
    normalization:   (n_views, 3, 3) N_i.
    ba_info:         the ProjectiveBAInfo of the last BA stage (or None); ba_initial_cost,
                     ba_final_cost, ba_iterations are its values (one Huber threshold, all
                     tracks).
    ba_stages:       per BA stage: loss_scale_px, n_observations, iterations, initial_cost,
                     final_cost, seconds.
    repaired:        view → its median reprojection error (px) after the first BA, for the
                     views the repair placed again by resection (removed ones are in unplaced).
    """

    P: np.ndarray
    X: np.ndarray
    registered: np.ndarray
    obs_residual_px: np.ndarray
    triplets: np.ndarray
    unplaced: dict[int, str]
    admm_history: dict[str, list[float]]
    times: dict[str, float]
    triplet_score: np.ndarray = field(default_factory=lambda: np.zeros(0))
    triplet_collinearity: np.ndarray = field(default_factory=lambda: np.zeros(0))
    triplet_consistency: np.ndarray = field(default_factory=lambda: np.zeros(0))
    triplet_sigma_ratio: np.ndarray = field(default_factory=lambda: np.zeros(0))
    track_ok: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    normalization: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    admm_iterations: int = 0
    #: ADMM met its tolerances (False: it stopped at its iteration cap, the triplets not
    #: exactly rank 6; the cameras come from their rank-6 projection all the same).
    admm_converged: bool = True
    ba_initial_cost: float = float("nan")
    ba_final_cost: float = float("nan")
    ba_iterations: int = 0
    ba_info: ProjectiveBAInfo | None = None
    ba_stages: list[dict[str, float]] = field(default_factory=list)
    repaired: dict[int, float] = field(default_factory=dict)

    @property
    def mean_reprojection_error_px(self) -> float:
        r = self.obs_residual_px
        r = r[np.isfinite(r)]
        return float(r.mean()) if r.size else float("nan")


def normalization_transforms(obs_view: np.ndarray, obs_xy: np.ndarray, n_views: int,
                             image_sizes: np.ndarray | None = None,
                             anisotropy_threshold: float = 0.4) -> np.ndarray:
    """(n_views, 3, 3) N_i: the observations of image i to zero mean and unit variance.

    Isotropic (one scale) unless the images are anisotropic on average (mean over images of
    min(var_x/var_y, var_y/var_x) below ``anisotropy_threshold``), then per axis.  A view with
    fewer than two observations uses its image size (or the identity).
    """
    cnt = np.bincount(obs_view, minlength=n_views).astype(float)
    sx = np.bincount(obs_view, obs_xy[:, 0], n_views)
    sy = np.bincount(obs_view, obs_xy[:, 1], n_views)
    safe = np.maximum(cnt, 1)
    mx, my = sx / safe, sy / safe
    vx = np.bincount(obs_view, (obs_xy[:, 0] - mx[obs_view]) ** 2, n_views) / safe
    vy = np.bincount(obs_view, (obs_xy[:, 1] - my[obs_view]) ** 2, n_views) / safe
    good = (cnt >= 2) & (vx > 0) & (vy > 0)
    if image_sizes is not None:
        w, h = np.asarray(image_sizes, float)[:, 0], np.asarray(image_sizes, float)[:, 1]
        mx, my = np.where(good, mx, w / 2), np.where(good, my, h / 2)
        vx, vy = np.where(good, vx, w ** 2 / 12), np.where(good, vy, h ** 2 / 12)
    else:
        mx, my = np.where(good, mx, 0.0), np.where(good, my, 0.0)
        vx, vy = np.where(good, vx, 1.0), np.where(good, vy, 1.0)
    ratio = np.minimum(vx / vy, vy / vx)
    if ratio.mean() < anisotropy_threshold:
        kx, ky = 1 / np.sqrt(vx), 1 / np.sqrt(vy)
    else:
        kx = ky = 1 / np.sqrt((vx + vy) / 2)
    N = np.zeros((n_views, 3, 3))
    N[:, 0, 0], N[:, 1, 1], N[:, 2, 2] = kx, ky, 1.0
    N[:, 0, 2], N[:, 1, 2] = -kx * mx, -ky * my
    return N


def _check_inputs(F_hat: dict, obs_view: np.ndarray, obs_track: np.ndarray, obs_xy: np.ndarray,
                  n_views: int, image_sizes: np.ndarray | None) -> None:
    if n_views < 3:
        raise UserError(f"a projective reconstruction needs at least 3 views, got {n_views}")
    if not (len(obs_view) == len(obs_track) == len(obs_xy)) or obs_xy.ndim != 2 or (
            obs_xy.shape[1] != 2):
        raise UserError("obs_view, obs_track and obs_xy (n_obs, 2) must have the same length")
    if len(obs_view) and (obs_view.min() < 0 or obs_view.max() >= n_views):
        raise UserError(f"obs_view has indices outside [0, {n_views})")
    if len(obs_track) and obs_track.min() < 0:
        raise UserError("obs_track has negative indices")
    if not np.isfinite(obs_xy).all():
        raise UserError("obs_xy contains non-finite coordinates")
    if image_sizes is not None and np.asarray(image_sizes).shape != (n_views, 2):
        raise UserError(f"image_sizes must have shape ({n_views}, 2)")
    if not F_hat:
        raise UserError("no fundamental matrices given")


def _normalize(F_hat: dict, weights: dict, obs_view: np.ndarray, obs_xy: np.ndarray,
               n_views: int, image_sizes: np.ndarray | None, opt: ProjectiveOptions):
    """Step 1: the normalisations N_i and the blocks F̂ⁿ_ij = N_i⁻ᵀ F̂_ij N_j⁻¹.

    Returns ``(F_px, F_n, w, N, centres, xy_n)``: the measured and normalised n-view matrices
    (non-finite and zero blocks dropped), ``w`` (n_pairs,) the weights of ``F_px.pairs``,
    ``N`` (n_views, 3, 3), ``centres`` (n_views, 2) image centres in pixels (the mean of the
    observations without ``image_sizes``), ``xy_n`` (n_obs, 2) the observations x_n = N_i x.
    """
    good = {k: v for k, v in F_hat.items()
            if np.all(np.isfinite(v)) and np.abs(np.asarray(v)).max() > 0}
    if not good:
        raise UserError("every given fundamental matrix is zero or non-finite")
    F_px = NViewMatrix.from_dict(good, n_views)
    w = np.array([float(weights.get((int(i), int(j)), weights.get((int(j), int(i)), 1.0)))
                  for i, j in F_px.pairs])
    N = normalization_transforms(obs_view, obs_xy, n_views, image_sizes,
                                 opt.anisotropy_threshold)
    F_n = F_px.normalized(N)
    if image_sizes is not None:
        centres = np.asarray(image_sizes, float) / 2
    else:
        cnt = np.maximum(np.bincount(obs_view, minlength=n_views), 1)
        centres = np.stack([np.bincount(obs_view, obs_xy[:, 0], n_views) / cnt,
                            np.bincount(obs_view, obs_xy[:, 1], n_views) / cnt], 1)
    # Normalised observations x_n = N_i x (affine).
    Nv = N[obs_view]
    xy_n = np.einsum("kij,kj->ki", Nv[:, :2, :2], obs_xy) + Nv[:, :2, 2]
    return F_px, F_n, w, N, centres, xy_n


def _unplaced_by_cover(cover, n_views: int) -> dict[int, str]:
    """View → reason for the views the triplet cover left out (its own reasons, else "no valid
    triplet reaches it")."""
    unplaced = dict(cover.unplaced)
    for v in range(n_views):
        if v not in unplaced and not cover.covered[v]:
            unplaced[v] = "no valid triplet reaches it"
    return unplaced


def _admm_cameras(F_n: NViewMatrix, cover, n_views: int, opt: ProjectiveOptions,
                  timer: StageTimer):
    """Steps 3–4: ADMM on the triplets' n-view matrix, cameras per triplet (Corollary 1) and
    one projective frame.

    Returns ``(P_n (n_views, 3, 4) normalised cameras, NaN where not placed, admm history,
    sigma (m,) final σ7/σ6 per triplet, ADMM iterations)``.
    """
    triplets = cover.triplets
    m = len(triplets)
    P_n = np.full((n_views, 3, 4), np.nan)
    hist: dict[str, list[float]] = {"iteration": [], "primal": [], "dual": [],
                                    "sigma_iteration": [], "sigma_ratio": []}
    sig = np.zeros(m)
    admm_iters, converged = 0, True
    if m:
        with timer("admm"):
            all_edges = F_n.triplet_edges(triplets)                    # (m, 3) into F_n
            used, local = np.unique(all_edges, return_inverse=True)
            res = admm_rank6(F_n.blocks[used], local.reshape(m, 3), opt.admm)
            hist, sig, admm_iters = res.history, res.sigma_ratio, res.iterations
            converged = res.converged
        with timer("cameras"):
            P_trip, ok_trip = cameras_from_nview(res.T)                # (m, 3, 3, 4)
            P_n, placed = register_triplets(triplets, P_trip, cover.adjacency, cover.score,
                                            n_views, valid=ok_trip)
            for t in np.flatnonzero(~ok_trip):
                logger.warning("triplet %s has no valid cameras (inertia / singular V_i)",
                               triplets[t].tolist())
    return P_n, hist, sig, admm_iters, converged


def _ba_frame(N_reg: np.ndarray, P_reg: np.ndarray, oxy: np.ndarray, ov: np.ndarray,
              scale: float, shared_scale: bool):
    """The BA frame: one scale ``S`` for all images.

    With the per-image N_i a normalised residual is s_i × the pixel one, so the robust cost
    would weigh image i by s_i (images with spread-out points less).  Rescaling each image
    about its own centre to one shared scale S, x_b = M_i x_n with M_i = diag(S/s_i, S/s_i, 1),
    makes it the pixel cost × S.  ``N_reg`` (n_reg, 3, 3), ``P_reg`` (n_reg, 3, 4), ``oxy``
    (k, 2) normalised observations of views ``ov`` (k,).  Returns ``(M (n_reg, 3, 3) or None
    when not ``shared_scale``, P_b (n_reg, 3, 4), oxy_b (k, 2))``.
    """
    if shared_scale:
        S = scale
        M = np.tile(np.eye(3), (len(N_reg), 1, 1))
        M[:, 0, 0] = S / N_reg[:, 0, 0]
        M[:, 1, 1] = S / N_reg[:, 1, 1]
        return M, M @ P_reg, oxy * M[ov][:, [0, 1], [0, 1]]
    return None, P_reg, oxy


def _stage_options(k: int, n_stages: int, delta: float, mask: np.ndarray, ov, ot,
                   track_ok: np.ndarray, n_tracks: int, opt: ProjectiveOptions):
    """BA stage ``k`` of the continuation: its options (Huber δ = ``delta``) and observation
    mask (k,): a stage before the last (a warm-up) has a looser function tolerance and only
    the longest tracks of each view, unless those keep 70 % of the tracks."""
    ba_opt = dataclasses.replace(opt.ba, huber_delta=float(delta))
    stage_mask = mask
    warmup = k < n_stages - 1
    if warmup and opt.ba_warmup_tolerance is not None:
        ba_opt = dataclasses.replace(
            ba_opt, function_tolerance=max(opt.ba_warmup_tolerance,
                                           ba_opt.function_tolerance))
    if warmup and opt.ba_warmup_tracks_per_view:
        sel = longest_tracks_per_view(
            ov, ot, n_tracks, opt.ba_warmup_tracks_per_view, use=mask)
        if sel.sum() < 0.7 * track_ok.sum():   # else not worth a subset
            stage_mask = mask & sel[ot]
    return ba_opt, stage_mask


def _ba_continuation(P_b, X_ba, ov, ot, oxy_b, mask, track_ok, n_tracks: int, deltas,
                     scale: float, opt: ProjectiveOptions):
    """Projective BA, one stage per robust-loss scale in ``deltas``, each from the last.

    ``P_b`` (n_reg, 3, 4), ``X_ba`` (n_tracks, 4), observations ``ov``, ``ot`` (k,), ``oxy_b``
    (k, 2) in the BA frame, ``mask`` (k,) those of triangulated tracks.  A warm-up stage on a
    subset re-triangulates the other tracks from its cameras.  Returns ``(P_b, X_ba, the last
    stage's ProjectiveBAInfo, ba_stages)``.
    """
    ba_info = None
    ba_stages: list[dict[str, float]] = []
    for k, delta in enumerate(deltas):   # a continuation when several are given
        ba_opt, stage_mask = _stage_options(k, len(deltas), delta, mask, ov, ot, track_ok,
                                            n_tracks, opt)
        P_b, X_ba, info = projective_bundle_adjustment(
            P_b, X_ba, ov, ot, oxy_b, ba_opt, obs_mask=stage_mask)
        if stage_mask is not mask:   # the other tracks from the new cameras
            X_all, _ = triangulate_tracks(P_b, ov, ot, oxy_b, n_tracks,
                                          opt.triangulation, obs_mask=mask)
            sub = np.zeros(n_tracks, bool)
            sub[ot[stage_mask]] = True
            X_ba = np.where(sub[:, None], X_ba, X_all)
        logger.info("BA stage %d (%s %.3g px): %d iterations, cost %.4g -> %.4g, "
                    "%.2f s", k + 1, ba_opt.loss, delta / scale, info.iterations,
                    info.initial_cost, info.final_cost, info.seconds)
        ba_stages.append(dict(loss_scale_px=float(delta / scale),
                              n_observations=int(stage_mask.sum()),
                              iterations=int(info.iterations),
                              initial_cost=float(info.initial_cost),
                              final_cost=float(info.final_cost),
                              seconds=float(info.seconds)))
        ba_info = info
        X_ba = np.where(np.isfinite(X_ba), X_ba, 0.0)
    return P_b, X_ba, ba_info, ba_stages


def _triangulate_refine(P_n, registered, N, obs_view, obs_track, xy_n, n_tracks: int,
                        n_obs: int, opt: ProjectiveOptions, timer: StageTimer):
    """Step 5: linear triangulation, then projective BA, of the registered views.

    ``P_n`` (n_views, 3, 4) normalised cameras, refined in place; ``N`` (n_views, 3, 3);
    ``xy_n`` (n_obs, 2) normalised observations.  Returns ``(X (n_tracks, 4), track_ok
    (n_tracks,), resid_px (n_obs,) reprojection errors in pixels, the last BA stage's info or
    None, ba_stages)``.
    """
    X = np.full((n_tracks, 4), np.nan)
    track_ok = np.zeros(n_tracks, bool)
    resid_px = np.full(n_obs, np.nan)
    ba_info = None
    ba_stages: list[dict[str, float]] = []
    if not (registered.sum() >= 3 and n_tracks):
        return X, track_ok, resid_px, ba_info, ba_stages
    reg_idx = np.flatnonzero(registered)
    remap = np.full(len(registered), -1, np.int64)
    remap[reg_idx] = np.arange(len(reg_idx))
    use = registered[obs_view]
    ov, ot, oxy = remap[obs_view[use]], obs_track[use], xy_n[use]
    P_reg = P_n[reg_idx]
    with timer("triangulation"):
        X, track_ok = triangulate_tracks(P_reg, ov, ot, oxy, n_tracks, opt.triangulation)
    mask = track_ok[ot]
    if opt.run_ba and mask.any():
        scale = float(np.exp(np.log(np.abs(N[reg_idx, 0, 0] * N[reg_idx, 1, 1])).mean() / 2))
        deltas = ([opt.ba.huber_delta] if opt.loss_scale_px is None else
                  [h * scale for h in np.atleast_1d(opt.loss_scale_px)])
        X_ba = np.where(track_ok[:, None], X, 0.0)
        M, P_b, oxy_b = _ba_frame(N[reg_idx], P_reg, oxy, ov, scale, opt.ba_shared_scale)
        with timer("ba"):
            P_b, X_ba, ba_info, ba_stages = _ba_continuation(
                P_b, X_ba, ov, ot, oxy_b, mask, track_ok, n_tracks, deltas, scale, opt)
            X = np.where(track_ok[:, None], X_ba, np.nan)
        r = np.asarray(ba_info.residuals)
        if M is not None:   # back to the per-image normalised frame
            P_reg = np.linalg.inv(M) @ P_b
            r = r / M[ov][:, [0, 1], [0, 1]]
        else:
            P_reg = P_b
    else:
        proj = np.einsum("kij,kj->ki", P_reg[ov], np.nan_to_num(X[ot]))
        r = proj[:, :2] / proj[:, 2:3] - oxy
    # Residuals to pixels: the linear part of N_i⁻¹.
    Ninv = np.linalg.inv(N)
    rv = np.einsum("kij,kj->ki", Ninv[obs_view[use], :2, :2], r)
    e = np.linalg.norm(rv, axis=1)
    e[~mask] = np.nan
    resid_px[np.flatnonzero(use)] = e
    P_n[reg_idx] = P_reg
    return X, track_ok, resid_px, ba_info, ba_stages


def _per_view_median(values: np.ndarray, obs_view: np.ndarray, n_views: int) -> np.ndarray:
    """(n_views,) median of the finite ``values`` (n_obs,) of each view; NaN where none."""
    ok = np.isfinite(values)
    has = np.bincount(obs_view[ok], minlength=n_views) > 0
    med = np.full(n_views, np.nan)
    if has.any():
        med[has] = scipy.ndimage.median(values[ok], obs_view[ok], np.flatnonzero(has))
    return med


def _repair_cameras(P_n, registered, resid_px, N, obs_view, obs_track, xy_n, n_tracks: int,
                    unplaced: dict[int, str], opt: ProjectiveOptions) -> dict[int, float]:
    """Re-place the cameras that disagree with their tracks after the BA (in place).

    A registered view whose median reprojection error is above ``opt.repair_max_error_px`` and
    3× the median view's is estimated again by :func:`projective_resection` from the points
    triangulated with the other views; a view that cannot be re-placed is unregistered (its
    reason in ``unplaced``).  Returns view → its median error before (px) for the re-placed
    views; ``P_n`` (n_views, 3, 4) normalised cameras and ``registered`` are updated.
    """
    n_views = len(P_n)
    med = _per_view_median(resid_px, obs_view, n_views)
    reg = registered & np.isfinite(med)
    if reg.sum() < 4:
        return {}
    thr = max(float(opt.repair_max_error_px), 3.0 * float(np.median(med[reg])))
    bad = reg & (med > thr)
    if not bad.any():
        return {}
    if bad.sum() > opt.repair_max_fraction * reg.sum():
        logger.warning("projective reconstruction: %d of %d cameras have a median reprojection "
                       "error above %.3g px; too many to re-place", int(bad.sum()),
                       int(reg.sum()), thr)
        return {}
    good = registered & ~bad
    X, ok = triangulate_tracks(P_n, obs_view, obs_track, xy_n, n_tracks, opt.triangulation,
                               obs_mask=good[obs_view])
    px_scale = 1.0 / np.sqrt(np.abs(N[:, 0, 0] * N[:, 1, 1]))
    repaired: dict[int, float] = {}
    usable = np.flatnonzero(bad[obs_view] & ok[obs_track])      # the bad views' usable points
    usable = usable[np.argsort(obs_view[usable], kind="stable")]
    bounds = np.searchsorted(obs_view[usable], np.arange(n_views + 1))
    for v in np.flatnonzero(bad):
        sel = usable[bounds[v]:bounds[v + 1]]
        P, inl = projective_resection(X[obs_track[sel]], xy_n[sel], thr / px_scale[v],
                                      opt.resection)
        if P is None:
            registered[v] = False
            P_n[v] = np.nan
            unplaced[int(v)] = (f"its camera disagreed with its tracks after the projective BA "
                                f"(median error {med[v]:.3g} px) and re-placing it from "
                                f"{len(sel)} points failed")
        else:
            P_n[v] = P
            repaired[int(v)] = float(med[v])
    logger.info("projective repair: %d cameras with a median reprojection error above %.3g px; "
                "%d re-placed by resection, %d left out", int(bad.sum()), thr, len(repaired),
                int(bad.sum()) - len(repaired))
    return repaired


def projective_reconstruction(F_hat: dict[tuple[int, int], np.ndarray],
                              weights: dict[tuple[int, int], float],
                              obs_view: np.ndarray, obs_track: np.ndarray, obs_xy: np.ndarray,
                              n_views: int, image_sizes: np.ndarray | None = None,
                              options: ProjectiveOptions | None = None) -> ProjectiveResult:
    """Global projective SfM (GPSfM) from measured fundamental matrices and tracks.

    F_hat:       {(i, j): F_ij} with i < j and x_iᵀ F_ij x_j = 0 in pixels (a key i > j is taken
                 transposed); non-finite or zero blocks are ignored.
    weights:     {(i, j): inlier count} (missing pairs weigh 1).
    obs_view, obs_track: (n_obs,) int;  obs_xy: (n_obs, 2) pixels.
    image_sizes: (n_views, 2) width, height (image centres for the collinearity score); None
                 uses the mean of each view's observations.
    Reconstructs the largest connected component of the triplet graph; the other views are in
    ``unplaced`` with the reason.
    """
    opt = options or ProjectiveOptions()
    t_start = time.perf_counter()
    timer = StageTimer()
    obs_view = np.asarray(obs_view, np.int64).ravel()
    obs_track = np.asarray(obs_track, np.int64).ravel()
    obs_xy = np.asarray(obs_xy, np.float64).reshape(-1, 2)
    _check_inputs(F_hat, obs_view, obs_track, obs_xy, n_views, image_sizes)
    n_tracks = int(obs_track.max()) + 1 if len(obs_track) else 0
    n_obs = len(obs_view)

    with timer("normalize"):
        F_px, F_n, w, N, centres, xy_n = _normalize(F_hat, weights, obs_view, obs_xy, n_views,
                                                    image_sizes, opt)
    with timer("cover"):
        # Pixels per normalised unit of each observation (point-based triplet consistency).
        px_scale = 1.0 / np.sqrt(np.abs(N[:, 0, 0] * N[:, 1, 1]))
        cover = build_triplet_cover(F_px, F_n, w, centres, opt.cover,
                                    observations=(obs_view, obs_track, xy_n,
                                                  px_scale[obs_view]))
    unplaced = _unplaced_by_cover(cover, n_views)
    P_n, hist, sig, admm_iters, admm_converged = _admm_cameras(F_n, cover, n_views, opt, timer)
    registered = np.isfinite(P_n).all(axis=(1, 2))
    for v in np.flatnonzero(~registered):
        unplaced.setdefault(int(v), "its triplets gave no valid cameras")
    X, track_ok, resid_px, ba_info, ba_stages = _triangulate_refine(
        P_n, registered, N, obs_view, obs_track, xy_n, n_tracks, n_obs, opt, timer)
    repaired: dict[int, float] = {}
    for _round in range(opt.repair_rounds if opt.run_ba and opt.repair_max_error_px else 0):
        before = registered.copy()
        with timer("repair"):
            new = _repair_cameras(P_n, registered, resid_px, N, obs_view, obs_track, xy_n,
                                  n_tracks, unplaced, opt)
        if not new and (registered == before).all():
            break
        for v, e in new.items():
            repaired.setdefault(v, e)
        # the BA again, with the new cameras (one re-placed next to a wrong one can need a
        # second round: the wrong one's points pulled it)
        X, track_ok, resid_px, ba_info, stages = _triangulate_refine(
            P_n, registered, N, obs_view, obs_track, xy_n, n_tracks, n_obs, opt, timer)
        ba_stages = ba_stages + stages
    # Step 6, denormalise: P_i ← N_i⁻¹ P_i (X is unchanged: the 3-D frame is the same).
    P = np.linalg.inv(N) @ P_n
    P /= np.linalg.norm(P, axis=(1, 2), keepdims=True)
    times = dict(timer.times)
    times["total"] = time.perf_counter() - t_start
    return ProjectiveResult(
        P=P, X=X, registered=registered, obs_residual_px=resid_px, triplets=cover.triplets,
        unplaced=unplaced, admm_history=hist, times=times, triplet_score=cover.score,
        triplet_collinearity=cover.collinearity, triplet_consistency=cover.consistency,
        triplet_sigma_ratio=sig, track_ok=track_ok, normalization=N, admm_iterations=admm_iters,
        admm_converged=admm_converged,
        ba_initial_cost=float(getattr(ba_info, "initial_cost", np.nan)),
        ba_final_cost=float(getattr(ba_info, "final_cost", np.nan)),
        ba_stages=ba_stages, repaired=repaired,
        ba_iterations=int(getattr(ba_info, "iterations", 0)), ba_info=ba_info)
