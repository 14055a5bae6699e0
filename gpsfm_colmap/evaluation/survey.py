"""Synthetic aerial surveys as COLMAP databases, with ground truth (used by the benchmarks
``scripts/benchmarks/survey_benchmark.py`` and ``projective_scale.py``).

    from gpsfm_colmap.evaluation.survey import SurveyConfig, make_survey
    stats = make_survey(SurveyConfig(n_images=50), "work/database.db")   # also writes work/gt/

The scene (metres; x east, y north, z up):

* terrain: a height field of smooth relief (Gaussian hills, ``relief_m`` standard deviation)
  with axis-aligned box buildings (flat roofs, 4-25 m high, ``building_fraction`` of the area),
  rasterised at ``raster_m`` for the occlusion test;
* 3-D points sampled uniformly on the ground and roofs and on the building walls (the same
  density per square metre), ``points_per_image`` of them in a nominal footprint;
* cameras: one shared SIMPLE_RADIAL camera (``width`` x ``height`` px, ``focal`` px, principal
  point at the centre, ``k1``), at ``altitude`` above the mean ground, tilted ``tilt_deg`` off
  nadir.  Grid mode: serpentine flight lines with ``forward_overlap`` / ``side_overlap`` (so a
  forward tilt alternates direction from line to line); strip mode: one straight line (a
  corridor survey) with ``strip_jitter_m`` of lateral / vertical jitter.  ``tilt_direction``:
  forward on a grid, to the side on a strip by default.  Every image gets
  ``attitude_jitter_deg`` of attitude noise;
* visibility by projection: a point is seen where it projects into the image, in front, within
  ``max_range_m``, from its front side (walls) at less than 80 degrees from the surface normal,
  and not hidden by the height field (ray marching; ``occlusion``);
* keypoints: each visible point detected with probability ``detect_prob``, projected, plus
  ``noise_px`` of Gaussian noise; plus ``clutter_fraction`` times as many random keypoints that
  match nothing; random order, SIFT-like 6-column affine keypoints and random 128-byte
  descriptors;
* raw matches for every pair that sees ``min_covisible`` common points (overlapping
  footprints): each true correspondence kept with probability ``match_recall`` x (1 - angle
  between the two viewing rays / ``max_match_angle_deg``), plus ``outlier_fraction`` of wrong
  matches (random one-to-one pairs of otherwise unmatched keypoints);
* verification as COLMAP's matcher does it: LO-RANSAC fundamental matrix
  (``pycolmap.estimate_fundamental_matrix``, 4 px, confidence 0.999), at least 15 inliers,
  config 3 (uncalibrated), or 6 (planar or panoramic) when a homography explains more than
  80 % of the F inliers (``planar_check``); failed pairs get an empty two-view geometry.

The database is a COLMAP 4.x one written with ``pycolmap.Database`` (one rig, one frame per
image), so ``pycolmap.incremental_mapping`` and ``global_mapping`` read it.  Without
``focal_prior`` the database camera has COLMAP's no-EXIF guess, focal = 1.2 max(w, h), and no
prior flag; the truth (``gt/``, a text model, same image names) has the true camera and poses.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class SurveyConfig:
    n_images: int = 50
    strip: bool = False
    seed: int = 0
    # camera
    width: int = 1200
    height: int = 900
    focal: float = 1000.0
    k1: float = 0.0
    focal_prior: bool = False       #: write the (EXIF-like, 1 % off) focal with the prior flag
    #: With ``focal_prior``: verify the pairs as COLMAP's matchers do for cameras with a focal
    #: prior (pycolmap.estimate_calibrated_two_view_geometry: config CALIBRATED, E and F, the
    #: relative pose), which GLOMAP needs to be right (its relative poses come from them).
    calibrated_pairs: bool = False
    # flight
    altitude: float = 100.0
    tilt_deg: float = 25.0
    #: "forward" (along the heading: alternates per line on a serpentine grid), "side" (to the
    #: right of the heading), "mix" (each image one of forward / right / back / left), "nadir"
    tilt_direction: str | None = None   # None: forward (grid), side (strip)
    forward_overlap: float = 0.8
    side_overlap: float = 0.65
    position_jitter_m: float = 1.0  #: grid: every axis
    strip_jitter_m: float = 1.5     #: strip: lateral and vertical (along track: a third)
    attitude_jitter_deg: float = 1.0
    # scene
    relief_m: float = 8.0
    building_fraction: float = 0.15
    raster_m: float = 0.5
    points_per_image: int = 1500
    occlusion: bool = True
    max_range_m: float = 300.0
    # features and matches
    noise_px: float = 1.0
    detect_prob: float = 0.9
    clutter_fraction: float = 1.0
    match_recall: float = 0.9
    max_match_angle_deg: float = 60.0
    outlier_fraction: float = 0.1
    min_covisible: int = 20
    ransac_max_error: float = 4.0
    min_num_inliers: int = 15
    planar_check: bool = True
    descriptors: bool = True
    gt_points: bool = False         #: also write the true points and tracks into gt/

    def tilt_mode(self) -> str:
        return self.tilt_direction or ("side" if self.strip else "forward")


# ----------------------------------------------------------------------------------------------
# Flight plan


def flight_plan(cfg: SurveyConfig) -> tuple[np.ndarray, np.ndarray, list[str], tuple[int, int]]:
    """Camera centres (n, 3), rotations cam_from_world (n, 3, 3), names, (lines, per line)."""
    rng = np.random.default_rng(cfg.seed)
    along = (1.0 - cfg.forward_overlap) * cfg.height / cfg.focal * cfg.altitude
    across = (1.0 - cfg.side_overlap) * cfg.width / cfg.focal * cfg.altitude
    if cfg.strip:
        lines, per_line = 1, cfg.n_images
    else:  # a roughly square block
        lines = max(1, int(round(np.sqrt(cfg.n_images * along / across))))
        per_line = max(2, int(round(cfg.n_images / lines)))
    C, R, names = [], [], []
    mode = cfg.tilt_mode()
    dirs = {"forward": 0.0, "right": -90.0, "back": 180.0, "left": 90.0}
    for k in range(lines):
        sign = 1.0 if k % 2 == 0 else -1.0  # serpentine
        heading = np.array([sign, 0.0, 0.0])
        for i in range(per_line):
            x = i * along if sign > 0 else (per_line - 1 - i) * along
            c = np.array([x, k * across, cfg.altitude])
            if cfg.strip:
                c += rng.normal(0.0, 1.0, 3) * np.array(
                    [cfg.strip_jitter_m / 3.0, cfg.strip_jitter_m, cfg.strip_jitter_m])
            else:
                c += rng.normal(0.0, cfg.position_jitter_m, 3)
            if mode == "forward":
                az = 0.0
            elif mode == "side":
                az = dirs["right"]
            elif mode == "mix":
                az = list(dirs.values())[rng.integers(4)]
            elif mode == "nadir":
                az = 0.0
            else:
                raise ValueError(f"unknown tilt direction {mode!r}")
            tilt = 0.0 if mode == "nadir" else cfg.tilt_deg
            R.append(_camera_rotation(heading, az, tilt, cfg.attitude_jitter_deg, rng))
            C.append(c)
            names.append(f"strip_{i:04d}.jpg" if cfg.strip else f"line{k:03d}_{i:04d}.jpg")
    return np.array(C), np.array(R), names, (lines, per_line)


def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(v)
    if th < 1e-15:
        return np.eye(3)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _camera_rotation(heading: np.ndarray, az_deg: float, tilt_deg: float, jitter_deg: float,
                     rng: np.random.Generator) -> np.ndarray:
    """cam_from_world: image top towards the heading, optical axis tilted off nadir towards the
    heading turned by az_deg (counter-clockwise), then a small random attitude error."""
    ez = np.array([0.0, 0.0, 1.0])
    y = -heading                      # image down = backwards
    z = -ez                           # looking down
    x = np.cross(y, z)                # image right = right of the heading
    a = np.radians(az_deg)
    d = np.cos(a) * heading + np.sin(a) * np.cross(ez, heading)  # tilt direction on the ground
    t = np.radians(tilt_deg)
    axis = np.cross(d, ez)            # rotating -ez about this axis moves it towards d
    Rt = _rotvec_matrix(axis * t)
    Rw = np.stack([Rt @ x, Rt @ y, Rt @ z])  # rows: camera axes in world coordinates
    J = _rotvec_matrix(rng.normal(0.0, np.radians(jitter_deg), 3))
    return J @ Rw


# ----------------------------------------------------------------------------------------------
# Camera model


def project(cfg: SurveyConfig, R: np.ndarray, C: np.ndarray, X: np.ndarray):
    """Pixel coordinates (m, 2) and depth (m,) of world points X (m, 3) in camera (R, C)."""
    Xc = (X - C) @ R.T
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = Xc[:, 0] / z
        v = Xc[:, 1] / z
    r2 = u * u + v * v
    s = 1.0 + cfg.k1 * r2
    uv = np.stack([cfg.focal * s * u + cfg.width / 2.0, cfg.focal * s * v + cfg.height / 2.0], 1)
    return uv, z


def footprint(cfg: SurveyConfig, R: np.ndarray, C: np.ndarray, z0: float = 0.0) -> np.ndarray:
    """The image corners' rays cut with the plane z = z0 (4, 2) (pinhole, no distortion)."""
    w, h, f = cfg.width, cfg.height, cfg.focal
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    rays_c = np.column_stack([(corners[:, 0] - w / 2) / f, (corners[:, 1] - h / 2) / f,
                              np.ones(4)])
    rays_w = rays_c @ R  # R^T ray
    t = (z0 - C[2]) / np.minimum(rays_w[:, 2], -1e-3)
    return C[:2] + t[:, None] * rays_w[:, :2]


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


# ----------------------------------------------------------------------------------------------
# Terrain


@dataclass
class Terrain:
    x0: float
    y0: float
    res: float
    H: np.ndarray         #: (ny, nx) surface height (relief + buildings)
    G: np.ndarray         #: (ny, nx) ground height (relief only)
    boxes: np.ndarray     #: (b, 5) x0, y0, x1, y1, roof height

    def cell(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix = np.clip(np.floor((x - self.x0) / self.res).astype(np.int64), 0, self.H.shape[1] - 1)
        iy = np.clip(np.floor((y - self.y0) / self.res).astype(np.int64), 0, self.H.shape[0] - 1)
        return iy, ix

    def height(self, x, y):
        iy, ix = self.cell(x, y)
        return self.H[iy, ix]

    def ground(self, x, y):
        iy, ix = self.cell(x, y)
        return self.G[iy, ix]


def make_terrain(cfg: SurveyConfig, lo: np.ndarray, hi: np.ndarray,
                 rng: np.random.Generator) -> Terrain:
    res = cfg.raster_m
    nx = int(np.ceil((hi[0] - lo[0]) / res))
    ny = int(np.ceil((hi[1] - lo[1]) / res))
    xs = lo[0] + (np.arange(nx) + 0.5) * res
    ys = lo[1] + (np.arange(ny) + 0.5) * res
    area = (hi[0] - lo[0]) * (hi[1] - lo[1])
    G = np.zeros((ny, nx), np.float32)
    n_hills = max(6, int(area / 120.0**2))
    for _ in range(n_hills):  # separable Gaussians: cheap on a big raster
        cx, cy = rng.uniform(lo, hi)
        s = rng.uniform(40.0, 160.0)
        a = rng.normal(0.0, cfg.relief_m)
        G += a * np.outer(np.exp(-0.5 * ((ys - cy) / s) ** 2),
                          np.exp(-0.5 * ((xs - cx) / s) ** 2)).astype(np.float32)
    G -= np.float32(G.mean())
    H = G.copy()
    n_boxes = int(cfg.building_fraction * area / (19.0 * 19.0))
    boxes = []
    for _ in range(n_boxes):
        wx, wy = rng.uniform(8.0, 30.0, 2)
        cx, cy = rng.uniform(lo, hi)
        ix0 = int(np.floor((cx - wx / 2 - lo[0]) / res))
        iy0 = int(np.floor((cy - wy / 2 - lo[1]) / res))
        ix1 = ix0 + max(2, int(round(wx / res)))
        iy1 = iy0 + max(2, int(round(wy / res)))
        ix0, iy0 = max(ix0, 0), max(iy0, 0)
        ix1, iy1 = min(ix1, nx), min(iy1, ny)
        if ix1 - ix0 < 2 or iy1 - iy0 < 2:
            continue
        base = float(G[iy0:iy1, ix0:ix1].max())
        roof = base + rng.uniform(4.0, 25.0)
        if (H[iy0:iy1, ix0:ix1] > G[iy0:iy1, ix0:ix1] + 0.01).any():
            continue  # no overlapping buildings: each wall point belongs to one box
        H[iy0:iy1, ix0:ix1] = roof
        boxes.append((lo[0] + ix0 * res, lo[1] + iy0 * res, lo[0] + ix1 * res, lo[1] + iy1 * res,
                      roof))
    return Terrain(float(lo[0]), float(lo[1]), res, H, G, np.array(boxes).reshape(-1, 5))


def sample_points(cfg: SurveyConfig, ter: Terrain, lo, hi, density: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points on the surface (ground, roofs, walls) and their unit normals."""
    area = (hi[0] - lo[0]) * (hi[1] - lo[1])
    n_top = rng.poisson(density * area)
    xy = rng.uniform(lo, hi, (n_top, 2))
    X = [np.column_stack([xy, ter.height(xy[:, 0], xy[:, 1])])]
    N = [np.tile([0.0, 0.0, 1.0], (n_top, 1))]
    for x0, y0, x1, y1, roof in ter.boxes:
        for (ax, ay, bx, by, nrm) in ((x0, y0, x1, y0, (0, -1)), (x1, y0, x1, y1, (1, 0)),
                                       (x1, y1, x0, y1, (0, 1)), (x0, y1, x0, y0, (-1, 0))):
            length = np.hypot(bx - ax, by - ay)
            m = rng.poisson(density * length * max(roof - ter.ground(np.array([ax]),
                                                                     np.array([ay]))[0], 0))
            if m == 0:
                continue
            s = rng.uniform(0.0, 1.0, m)
            px, py = ax + s * (bx - ax), ay + s * (by - ay)
            # just outside the wall, so the raster's ground is the right one
            g = ter.ground(px + 0.25 * ter.res * nrm[0], py + 0.25 * ter.res * nrm[1])
            pz = rng.uniform(0.0, 1.0, m) * (roof - g) + g
            X.append(np.column_stack([px, py, pz]))
            N.append(np.tile([nrm[0], nrm[1], 0.0], (m, 1)))
    return np.concatenate(X), np.concatenate(N)


def occluded(ter: Terrain, X: np.ndarray, C: np.ndarray, step: float = 0.75,
             start: float = 0.6, tol: float = 0.2) -> np.ndarray:
    """(m,) True where the segment from X (m, 3) towards the camera centre C (3,) passes below
    the height field (sampled every ``step`` m from ``start`` m, until above every roof)."""
    v = C - X
    L = np.linalg.norm(v, axis=1)
    v = v / L[:, None]
    top = float(ter.H.max()) + 0.5
    t_end = np.minimum(L, (top - X[:, 2]) / np.maximum(v[:, 2], 1e-3))
    n_steps = int(np.ceil(max(float(t_end.max()) - start, 0.0) / step)) + 1
    hidden = np.zeros(len(X), bool)
    for k in range(n_steps):
        t = start + k * step
        act = t <= t_end
        if not act.any():
            break
        idx = np.nonzero(act)[0]
        p = X[idx] + t * v[idx]
        hidden[idx] |= ter.height(p[:, 0], p[:, 1]) > p[:, 2] + tol
    return hidden


# ----------------------------------------------------------------------------------------------
# The survey


@dataclass
class Survey:
    cfg: SurveyConfig
    C: np.ndarray
    R: np.ndarray
    names: list[str]
    layout: tuple[int, int]
    points: np.ndarray
    keypoints: list[np.ndarray]      #: per image (k, 2) float64 pixels
    point_of_kp: list[np.ndarray]    #: per image (k,) point index or -1 (clutter)
    stats: dict


def simulate(cfg: SurveyConfig) -> Survey:
    """Cameras, terrain, points, visibility and keypoints (no matches yet)."""
    rng = np.random.default_rng(cfg.seed + 1)
    C, R, names, layout = flight_plan(cfg)
    fps = np.array([footprint(cfg, R[i], C[i]) for i in range(len(C))])
    lo = fps.reshape(-1, 2).min(0) - 30.0
    hi = fps.reshape(-1, 2).max(0) + 30.0
    ter = make_terrain(cfg, lo, hi, rng)
    fp_area = float(np.mean([_polygon_area(f) for f in fps]))
    density = cfg.points_per_image / fp_area
    X, Nrm = sample_points(cfg, ter, lo, hi, density, rng)
    cos_max = np.cos(np.radians(80.0))
    kps, pofk = [], []
    n_obs = 0
    for i in range(len(C)):
        f = fps[i]
        flo, fhi = f.min(0) - 40.0, f.max(0) + 40.0
        cand = np.nonzero((X[:, 0] > flo[0]) & (X[:, 0] < fhi[0]) &
                          (X[:, 1] > flo[1]) & (X[:, 1] < fhi[1]))[0]
        uv, z = project(cfg, R[i], C[i], X[cand])
        d = C[i] - X[cand]
        rng_m = np.linalg.norm(d, axis=1)
        ok = ((z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < cfg.width) & (uv[:, 1] >= 0)
              & (uv[:, 1] < cfg.height) & (rng_m < cfg.max_range_m)
              & (np.einsum("ij,ij->i", Nrm[cand], d) > cos_max * rng_m))
        cand, uv = cand[ok], uv[ok]
        if cfg.occlusion and len(cand):
            vis = ~occluded(ter, X[cand], C[i])
            cand, uv = cand[vis], uv[vis]
        det = rng.random(len(cand)) < cfg.detect_prob
        cand, uv = cand[det], uv[det] + rng.normal(0.0, cfg.noise_px, (int(det.sum()), 2))
        inside = ((uv[:, 0] >= 0) & (uv[:, 0] < cfg.width) & (uv[:, 1] >= 0)
                  & (uv[:, 1] < cfg.height))
        cand, uv = cand[inside], uv[inside]
        n_obs += len(cand)
        n_cl = rng.poisson(cfg.clutter_fraction * len(cand)) if cfg.clutter_fraction > 0 else 0
        clutter = rng.uniform([0, 0], [cfg.width, cfg.height], (n_cl, 2))
        xy = np.concatenate([uv, clutter])
        pid = np.concatenate([cand, np.full(n_cl, -1, np.int64)])
        perm = rng.permutation(len(xy))
        kps.append(xy[perm])
        pofk.append(pid[perm])
    stats = {"lines": layout[0], "per_line": layout[1], "points3D": int(len(X)),
             "observations": int(n_obs), "keypoints": int(sum(len(k) for k in kps)),
             "buildings": int(len(ter.boxes)), "area_m2": float(np.prod(hi - lo)),
             "footprint_m2": fp_area}
    return Survey(cfg, C, R, names, layout, X, kps, pofk, stats)


def _kp_index_of_points(pofk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted point ids seen by an image and the keypoint index of each."""
    kp = np.nonzero(pofk >= 0)[0]
    order = np.argsort(pofk[kp], kind="stable")
    return pofk[kp][order], kp[order]


def make_matches(sv: Survey) -> list[tuple[int, int, np.ndarray, int]]:
    """Raw matches per overlapping pair: (i, j, (m, 2) uint32 keypoint indices, true count)."""
    import scipy.sparse as sp

    cfg = sv.cfg
    rng = np.random.default_rng(cfg.seed + 2)
    n = len(sv.names)
    seen = [_kp_index_of_points(p) for p in sv.point_of_kp]
    rows = np.concatenate([np.full(len(s[0]), i) for i, s in enumerate(seen)])
    cols = np.concatenate([s[0] for s in seen])
    V = sp.csr_matrix((np.ones(len(rows), np.int32), (rows, cols)),
                      shape=(n, len(sv.points)))
    cov = (V @ V.T).tocoo()
    keep = (cov.row < cov.col) & (cov.data >= cfg.min_covisible)
    pairs = sorted(zip(cov.row[keep].tolist(), cov.col[keep].tolist()))
    out = []
    max_ang = np.radians(cfg.max_match_angle_deg)
    for i, j in pairs:
        common, ia, ja = np.intersect1d(seen[i][0], seen[j][0], assume_unique=True,
                                        return_indices=True)
        P = sv.points[common]
        a = sv.C[i] - P
        b = sv.C[j] - P
        cosang = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1)
                                                * np.linalg.norm(b, axis=1))
        ang = np.arccos(np.clip(cosang, -1.0, 1.0))
        p = cfg.match_recall * np.clip(1.0 - ang / max_ang, 0.0, 1.0)
        k = rng.random(len(common)) < p
        true = np.column_stack([seen[i][1][ia[k]], seen[j][1][ja[k]]])
        n_true = len(true)
        n_wrong = int(rng.binomial(max(n_true, 1),
                                   cfg.outlier_fraction / (1 - cfg.outlier_fraction)))
        free_i = np.ones(len(sv.keypoints[i]), bool)
        free_i[true[:, 0]] = False
        free_i = np.flatnonzero(free_i)
        free_j = np.ones(len(sv.keypoints[j]), bool)
        free_j[true[:, 1]] = False
        free_j = np.flatnonzero(free_j)
        n_wrong = min(n_wrong, len(free_i), len(free_j))
        wrong = np.column_stack([rng.choice(free_i, n_wrong, replace=False),
                                 rng.choice(free_j, n_wrong, replace=False)])
        m = np.concatenate([true, wrong]).astype(np.uint32)
        m = m[rng.permutation(len(m))]
        out.append((i, j, m, n_true))
    return out


_VERIFY_STATE: dict = {}


def _verify_chunk(idx: list[int]) -> list:
    import pycolmap

    sv, raw = _VERIFY_STATE["sv"], _VERIFY_STATE["raw"]
    cfg = sv.cfg
    ransac = pycolmap.RANSACOptions()  # COLMAP's two-view geometry defaults
    ransac.max_error = cfg.ransac_max_error
    ransac.confidence = 0.999
    ransac.min_inlier_ratio = 0.25
    ransac.min_num_trials = 100
    ransac.max_num_trials = 10000
    out = []
    for k in idx:
        i, j, m, _ = raw[k]
        if len(m) < cfg.min_num_inliers:
            out.append(None)
            continue
        p1 = sv.keypoints[i][m[:, 0]]
        p2 = sv.keypoints[j][m[:, 1]]
        ransac.random_seed = (cfg.seed * 1000003 + k) % 2**31
        if cfg.calibrated_pairs:
            out.append(_calibrated_geometry(p1, p2, ransac, _VERIFY_STATE["camera"], cfg))
            continue
        res = pycolmap.estimate_fundamental_matrix(p1, p2, ransac)
        if res is None or int(res["num_inliers"]) < cfg.min_num_inliers:
            out.append(None)
            continue
        mask = np.asarray(res["inlier_mask"], bool)
        config = 3  # UNCALIBRATED
        if cfg.planar_check:  # COLMAP: H explains > max_H_inlier_ratio (0.8) of F's inliers
            h = pycolmap.estimate_homography_matrix(p1, p2, ransac)
            if h is not None and int(h["num_inliers"]) > 0.8 * int(mask.sum()):
                config = 6  # PLANAR_OR_PANORAMIC
        out.append((mask, np.asarray(res["F"], np.float64), config))
    return out


def _calibrated_geometry(p1: np.ndarray, p2: np.ndarray, ransac, camera, cfg: SurveyConfig):
    """(inlier mask, F, config, E, cam2_from_cam1) of one pair's matched points p1, p2 (m, 2)
    as COLMAP's matcher verifies a pair of cameras with a focal prior, or None."""
    import pycolmap

    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac = ransac
    opts.min_num_inliers = cfg.min_num_inliers
    opts.compute_relative_pose = True
    idx = np.repeat(np.arange(len(p1), dtype=np.uint32)[:, None], 2, axis=1)
    g = pycolmap.estimate_calibrated_two_view_geometry(camera, p1, camera, p2, idx, opts)
    config = int(g.config)
    inl = np.asarray(g.inlier_matches, np.int64).reshape(-1, 2)
    if config in (0, 1) or len(inl) < cfg.min_num_inliers:  # UNDEFINED, DEGENERATE
        return None
    mask = np.zeros(len(p1), bool)
    mask[inl[:, 0]] = True
    return mask, np.asarray(g.F, np.float64), config, np.asarray(g.E, np.float64), \
        g.cam2_from_cam1


def verify_pairs(sv: Survey, raw: list, jobs: int = 1, camera=None) -> list:
    """Per raw pair: None (fewer than min_num_inliers) or (inlier mask, F, config[, E,
    cam2_from_cam1]: ``cfg.calibrated_pairs``, with the database ``camera``)."""
    _VERIFY_STATE.update(sv=sv, raw=raw, camera=camera)
    try:
        idx = list(range(len(raw)))
        if jobs <= 1 or len(raw) < 64:
            return _verify_chunk(idx)
        import multiprocessing as mp

        chunks = [idx[a:a + 32] for a in range(0, len(idx), 32)]
        pool = mp.get_context("fork").Pool(jobs)
        parts = None
        try:
            parts = pool.map(_verify_chunk, chunks)
        finally:
            if parts is not None:
                pool.close()  # let the workers exit: terminate() would SIGTERM them
                pool.join()
            else:
                pool.terminate()
        return [r for part in parts for r in part]
    finally:
        _VERIFY_STATE.clear()


def make_survey(cfg: SurveyConfig, database_path: str | Path, gt_path: str | Path | None = None,
                log=print, jobs: int = 1) -> dict:
    """Write the survey's database (a NEW file) and ground truth (``gt/`` beside it).

    ``jobs`` > 1 verifies the pairs in that many forked processes (pycolmap's RANSAC holds the
    GIL, so threads would not help)."""
    import pycolmap

    database_path = Path(database_path)
    if database_path.exists():
        raise FileExistsError(f"{database_path} exists; the generator only writes new files")
    gt_path = Path(gt_path) if gt_path else database_path.parent / "gt"
    t0 = time.perf_counter()
    sv = simulate(cfg)
    t_sim = time.perf_counter() - t0
    raw = make_matches(sv)
    t_match = time.perf_counter() - t0 - t_sim
    cam_model = pycolmap.CameraModelId.SIMPLE_RADIAL
    true_params = [cfg.focal, cfg.width / 2.0, cfg.height / 2.0, cfg.k1]
    if cfg.focal_prior:
        db_params, prior = [cfg.focal * 1.01, cfg.width / 2.0, cfg.height / 2.0, 0.0], True
    else:
        db_params, prior = [1.2 * max(cfg.width, cfg.height), cfg.width / 2.0,
                            cfg.height / 2.0, 0.0], False

    if cfg.calibrated_pairs and not cfg.focal_prior:
        raise ValueError("calibrated_pairs needs focal_prior (COLMAP verifies a pair as "
                         "calibrated only for cameras with a focal prior)")
    verified = verify_pairs(sv, raw, jobs, pycolmap.Camera(
        model=cam_model, width=cfg.width, height=cfg.height, params=db_params))
    t_verify = time.perf_counter() - t0 - t_sim - t_match

    rng = np.random.default_rng(cfg.seed + 3)
    n_verified = n_inl = n_inl_true = n_true_raw = n_raw = n_planar = 0
    db = pycolmap.Database.open(str(database_path))
    try:
        tx = pycolmap.DatabaseTransaction(db)  # one transaction: committed when deleted
        cam = pycolmap.Camera(model=cam_model, width=cfg.width, height=cfg.height,
                              params=db_params)
        cam.has_prior_focal_length = prior
        cam_id = db.write_camera(cam)
        rig = pycolmap.Rig()
        rig.add_ref_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=cam_id))
        rig_id = db.write_rig(rig)
        ids = []
        for i, name in enumerate(sv.names):
            image_id = db.write_image(pycolmap.Image(name=name, camera_id=cam_id))
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(pycolmap.data_t(
                sensor_id=pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=cam_id),
                id=image_id))
            db.write_frame(frame)
            ids.append(image_id)
            xy = sv.keypoints[i]
            scale = rng.uniform(1.5, 6.0, len(xy))
            ang = rng.uniform(-np.pi, np.pi, len(xy))
            kp6 = np.column_stack([xy, scale * np.cos(ang), -scale * np.sin(ang),
                                   scale * np.sin(ang), scale * np.cos(ang)]).astype(np.float32)
            db.write_keypoints(image_id, kp6)
            if cfg.descriptors:
                desc = rng.integers(0, 256, (len(xy), 128), dtype=np.uint8)
                db.write_descriptors(image_id, pycolmap.FeatureDescriptors(
                    pycolmap.FeatureExtractorType.SIFT, desc))
        assert ids == list(range(1, len(ids) + 1))  # so pairs (i, j), i < j, keep their order
        for (i, j, m, n_true), ver in zip(raw, verified):
            id1, id2 = ids[i], ids[j]
            db.write_matches(id1, id2, m)
            n_raw += len(m)
            n_true_raw += n_true
            tvg = pycolmap.TwoViewGeometry()
            if ver is not None:
                mask, F, config = ver[:3]
                inl = m[mask]
                tvg.config = pycolmap.TwoViewGeometryConfiguration(config)
                tvg.F = F
                if len(ver) > 3:  # calibrated: E and the relative pose, as COLMAP stores them
                    tvg.E, tvg.cam2_from_cam1 = ver[3], ver[4]
                tvg.inlier_matches = np.ascontiguousarray(inl, np.uint32)
                n_verified += 1
                n_planar += config in (4, 5, 6)
                n_inl += len(inl)
                pi, pj = sv.point_of_kp[i][inl[:, 0]], sv.point_of_kp[j][inl[:, 1]]
                n_inl_true += int(((pi == pj) & (pi >= 0)).sum())
            else:
                tvg.config = pycolmap.TwoViewGeometryConfiguration(1)  # DEGENERATE
            db.write_two_view_geometry(id1, id2, tvg)
        del tx  # commits
    finally:
        db.close()
    t_db = time.perf_counter() - t0 - t_sim - t_match - t_verify
    write_ground_truth(sv, true_params, gt_path)
    stats = dict(sv.stats)
    stats.update({
        "images": len(sv.names), "matched_pairs": len(raw), "verified_pairs": n_verified,
        "planar_pairs": n_planar, "raw_matches": n_raw, "true_raw_matches": n_true_raw,
        "inliers": n_inl, "inlier_precision": n_inl_true / max(n_inl, 1),
        "inlier_recall": n_inl_true / max(n_true_raw, 1),
        "db_MB": database_path.stat().st_size / 2**20,
        "t_simulate": t_sim, "t_matches": t_match, "t_verify": t_verify, "t_write": t_db,
        "gen_seconds": time.perf_counter() - t0,
    })
    if log:
        log(f"survey: {stats['images']} images ({stats['lines']} line(s) x {stats['per_line']}), "
            f"{stats['points3D']} points, {stats['observations']} observations, "
            f"{stats['keypoints']} keypoints, {n_verified}/{len(raw)} pairs verified "
            f"({n_planar} planar), inliers {n_inl} "
            f"(precision {stats['inlier_precision']:.3f}, recall {stats['inlier_recall']:.3f}), "
            f"{stats['db_MB']:.1f} MB, {stats['gen_seconds']:.1f} s "
            f"(simulate {t_sim:.1f}, matches {t_match:.1f}, verify {t_verify:.1f}, "
            f"write {t_db:.1f})")
    return stats


def write_ground_truth(sv: Survey, params: list[float], gt_path: Path) -> None:
    """The true cameras (and, with cfg.gt_points, points and tracks) as a text model."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model=pycolmap.CameraModelId.SIMPLE_RADIAL, width=sv.cfg.width,
                          height=sv.cfg.height, params=params, camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    for i, name in enumerate(sv.names):
        kw = {"keypoints": sv.keypoints[i]} if sv.cfg.gt_points else {}
        im = pycolmap.Image(name=name, camera_id=1, image_id=i + 1, **kw)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(sv.R[i]), -sv.R[i] @ sv.C[i])
        rec.add_image_with_trivial_frame(im, pose)
    if sv.cfg.gt_points:
        tracks: dict[int, list[tuple[int, int]]] = {}
        for i, pofk in enumerate(sv.point_of_kp):
            for kp in np.nonzero(pofk >= 0)[0]:
                tracks.setdefault(int(pofk[kp]), []).append((i + 1, int(kp)))
        for pid, obs in tracks.items():
            if len(obs) < 2:
                continue
            tr = pycolmap.Track()
            for image_id, kp in obs:
                tr.add_element(image_id, kp)
            rec.add_point3D(sv.points[pid], tr)
    if gt_path.exists():
        shutil.rmtree(gt_path)
    gt_path.mkdir(parents=True)
    rec.write_text(str(gt_path))

