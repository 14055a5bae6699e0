"""Synthetic scenes for the tests (and scripts/bench_projective_ba.py): one look-at camera ring.

Every test that needs cameras around a scene builds them here: :func:`ring_cameras` puts ``n``
cameras on an arc of radius 6 around the origin, at random heights, looking at the origin (or on
a line, looking along +y); :func:`look_at` is the rotation.  The random draws happen in a fixed
order (per camera: its height, then its intrinsics), so a seed gives the same scene everywhere.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

#: Pixel intrinsics of a 640×480 image (focal 800 px, principal point at the centre).
K_PIXEL = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])


def look_at(c: np.ndarray, target: np.ndarray | None = None,
            up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(3, 3) rotation cam_from_world of a camera at ``c`` looking at ``target`` (the origin).

    Rows: the camera's x, y, z axes in world coordinates; z points at the target, x is
    perpendicular to ``up`` (any horizontal axis when z is parallel to ``up``).
    """
    z = -c if target is None else np.asarray(target, float) - c
    z = z / np.linalg.norm(z)
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def uniform_height(rng: np.random.Generator) -> float:
    """A camera height uniform in [-1, 1]."""
    return rng.uniform(-1, 1)


def normal_height(rng: np.random.Generator) -> float:
    """A camera height from N(0, 0.5²)."""
    return 0.5 * rng.normal()


def random_unit_intrinsics(skew: float = 0.0) -> Callable[[np.random.Generator], np.ndarray]:
    """Intrinsics of unit scale: focal lengths 1 + 0.2 U(0, 1) each, principal point
    (0.05, -0.03), the given skew."""
    def draw(rng: np.random.Generator) -> np.ndarray:
        return np.array([[1 + 0.2 * rng.random(), skew, 0.05], [0, 1 + 0.2 * rng.random(), -0.03],
                         [0, 0, 1]])
    return draw


def ring_cameras(
    n: int,
    rng: np.random.Generator,
    span: float = 1.5 * np.pi,
    K: np.ndarray | Callable[[np.random.Generator], np.ndarray] = K_PIXEL,
    height: Callable[[np.random.Generator], float] = uniform_height,
    line: bool = False,
) -> np.ndarray:
    """(n, 3, 4) cameras ``K [R | -R c]`` on an arc of ``span`` radians (from angle 0) of
    radius 6 around the origin, looking at it; heights from ``height(rng)``.

    ``K``: fixed (3, 3) intrinsics or ``K(rng)`` drawn per camera after its height.  ``line``:
    centres evenly spaced on the segment x in [-4, 4], y = -6, z = 0, all looking along +y
    (no random draw).
    """
    P = []
    for k, a in enumerate(np.linspace(0, span, n)):
        if line:
            c = np.array([-4.0 + 8.0 * k / max(n - 1, 1), -6.0, 0.0])
            R = look_at(c, c + np.array([0.0, 1.0, 0.0]))
        else:
            c = np.array([6 * np.cos(a), 6 * np.sin(a), height(rng)])
            R = look_at(c)
        Kc = K(rng) if callable(K) else K
        P.append(Kc @ np.c_[R, -R @ c])
    return np.array(P)
