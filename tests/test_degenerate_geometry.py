"""Degenerate geometry the projective method cannot, or can only partly, reconstruct: a
forward-moving sequence is refused with a reason (exit 2), three collinear centres, a pure
rotation pair and a planar scene place what they can and name what they could not.

Each scene is crafted into a copy of the demo database: our own cameras and points, keypoint k
of every image being point k, F from the true poses.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cli_outcomes import assert_outcome, message_lines, run_main
from conftest import pid_of, sha256, variant
from synthetic import look_at


def _look_at(c: np.ndarray, target: np.ndarray) -> np.ndarray:
    return look_at(c, target, up=(0.0, 1.0, 0.0))  # rows: camera axes in world coordinates


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def crafted_database(base: Path, dst: Path, R: list, C: list, X: np.ndarray,
                     config: dict | None = None, noise_px: float = 0.5, seed: int = 0) -> Path:
    """Replace the 8 base images' keypoints and geometries with our own cameras and points.

    One SIMPLE_PINHOLE camera (f 1000, 1024x768); keypoint k of every image is point k (NaN-free:
    points behind a camera or outside its image are simply not matched); F from the true poses.
    ``config`` maps (i, j) to a COLMAP config (default 3, uncalibrated).
    """
    rng = np.random.default_rng(seed)
    K = np.array([[1000.0, 0, 512], [0, 1000.0, 384], [0, 0, 1]])
    n = len(R)
    assert n == 8
    xs, vis = [], []
    for Ri, Ci in zip(R, C):
        Xc = (X - Ci) @ Ri.T
        x = Xc @ K.T
        x = x[:, :2] / x[:, 2:3]
        x += rng.normal(0, noise_px, x.shape)
        inside = (Xc[:, 2] > 0.1) & (x[:, 0] > 0) & (x[:, 0] < 1024) & (x[:, 1] > 0) & \
            (x[:, 1] < 768)
        xs.append(np.where(inside[:, None], x, 0.0))
        vis.append(inside)

    def edit(con):
        con.execute("UPDATE cameras SET model=0, width=1024, height=768, params=?, "
                    "prior_focal_length=0", (np.array([1000.0, 512, 384]).tobytes(),))
        con.execute("DELETE FROM two_view_geometries")
        con.execute("DELETE FROM matches")
        for i in range(n):
            con.execute("UPDATE keypoints SET rows=?, cols=2, data=? WHERE image_id=?",
                        (len(X), xs[i].astype(np.float32).tobytes(), i + 1))
        Kinv = np.linalg.inv(K)
        for i in range(n):
            for j in range(i + 1, n):
                both = np.flatnonzero(vis[i] & vis[j])
                if both.size < 15:
                    continue
                Rij = R[j] @ R[i].T
                tij = R[j] @ (C[i] - C[j])
                F = Kinv.T @ _skew(tij) @ Rij @ Kinv  # x_j^T F x_i = 0
                m = np.stack([both, both], axis=1).astype(np.uint32)
                cfg = (config or {}).get((i, j), 3)
                con.execute("INSERT INTO two_view_geometries (pair_id, rows, cols, data, config,"
                            " F) VALUES (?, ?, 2, ?, ?, ?)",
                            (pid_of(i + 1, j + 1), len(m), m.tobytes(), cfg, F.tobytes()))

    return variant(base, dst, edit)


def _arc(n: int, radius: float = 20.0, span_deg: float = 70.0):
    ang = np.radians(np.linspace(-span_deg / 2, span_deg / 2, n))
    C = [np.array([radius * np.sin(a), 2.0 * np.cos(3 * a), -radius * np.cos(a)]) for a in ang]
    return [_look_at(c, np.zeros(3)) for c in C], C


def _points(rng, n=400, planar=False):
    X = rng.uniform(-5, 5, (n, 3))
    if planar:
        X[:, 2] = 0.0
    return X


def _degenerate_scene(name: str):
    rng = np.random.default_rng(7)
    if name.startswith("forward-moving"):
        d = np.array([0.0, 0.0, 1.0]) if "along" in name else np.array([0.3, 0.1, 1.0])
        d /= np.linalg.norm(d)
        C = [np.array([0.0, 0.0, -40.0]) + 3.0 * k * d for k in range(8)]
        R = [np.eye(3)] * 8
        X = rng.uniform([-12, -9, 0], [12, 9, 20], (600, 3))
        return R, C, X, None
    if name == "three collinear centres among general ones":
        R, C = _arc(8)
        C[1] = C[0] + 0.5 * (C[2] - C[0])  # images 1, 2, 3: centres on one line
        R[1] = _look_at(C[1], np.zeros(3))
        return R, C, _points(rng), None
    if name == "pure rotation pair":
        R, C = _arc(8)
        C[7] = C[0].copy()  # image 8 shares image 1's centre, turned by a few degrees
        R[7] = _look_at(C[7], np.array([1.5, 0.5, 0.0]))
        return R, C, _points(rng), {(0, 7): 5}  # COLMAP calls such a pair panoramic
    if name == "planar scene":
        R, C = _arc(8)
        return R, C, _points(rng, planar=True), None
    raise KeyError(name)


DEGENERATE = {
    # name: (allowed exit codes, least images placed when the exit code is 0)
    "forward-moving along the optical axis": ((2,), 0),
    "forward-moving, oblique": ((2,), 0),
    "three collinear centres among general ones": ((0,), 7),
    "pure rotation pair": ((0,), 7),
    "planar scene": ((0, 2), 0),
}


@pytest.mark.parametrize("name", list(DEGENERATE))
def test_degenerate_geometry(base, tmp_path, capsys, name):
    R, C, X, config = _degenerate_scene(name)
    db = crafted_database(base, tmp_path / "db.db", R, C, X, config)
    sha = sha256(db)
    out = tmp_path / "out"
    code, err = run_main(capsys, "mapper", "--database_path", db, "--output_path", out)
    codes, least = DEGENERATE[name]
    assert code in codes, err[-3000:]
    models = assert_outcome(code, err, code, None, db, sha, out)
    placed = {im.name for m in models for im in m.images.values() if im.has_pose}
    names = {f"camera000001_frame{k:06d}.png" for k in range(8)}
    if code == 0:
        assert len(placed) >= least, err[-3000:]
        # every image that is in no model is named, with its reason, in the summary
        for n in names - placed:
            assert re.search(re.escape(n) + r": \S", err), (n, err[-3000:])
    else:
        assert "No model could be reconstructed" in message_lines(err)[0]
        if name.startswith("forward-moving"):
            assert "camera centres collinear (forward-moving sequence)" in err
            assert "lie on one line" in err
