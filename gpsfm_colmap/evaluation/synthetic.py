"""Synthetic projective scenes with known truth: cameras on a ring around points, what they see.

The tests' scenes (tests/synthetic.py gives them to the tests) and
``scripts/benchmarks/bench_projective_ba.py``'s problem are built here, from these parts:

* cameras: :func:`ring_cameras` puts ``n`` cameras on an arc of radius 6 around the origin, at
  random heights, looking at the origin (or on a line, looking along +y); :func:`look_at` is
  the rotation;
* points: homogeneous rows (m, 4), uniform in a cube (:func:`uniform_points`) or standard
  normal (:func:`normal_points`);
* visibility: every view sees every point (:func:`all_observations`) or each (view, point) is
  seen with a probability, every point in at least ``min_views`` views
  (:func:`random_visibility`); observations are ``view``, ``track`` index arrays, view-major;
* projection: :func:`project`, the pixel (or unit-scale) coordinates of the observations.

:func:`ring_scene` is the usual assembly of the four.  Every random draw comes from the
generator passed in, in a fixed order (per camera: its height, then its intrinsics; then the
points, the directions at infinity, the visibility), so a seed gives the same scene everywhere.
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


def uniform_points(rng: np.random.Generator, m: int, half_width: float = 1.0) -> np.ndarray:
    """(m, 4) homogeneous points uniform in the cube [-half_width, half_width]³ (w = 1)."""
    return np.c_[rng.uniform(-half_width, half_width, (m, 3)), np.ones(m)]


def normal_points(rng: np.random.Generator, m: int) -> np.ndarray:
    """(m, 4) homogeneous points with standard normal coordinates (w = 1)."""
    return np.hstack([rng.normal(size=(m, 3)), np.ones((m, 1))])


def all_observations(n_views: int, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """``view``, ``track`` of every point in every view, view-major."""
    return np.repeat(np.arange(n_views), n_points), np.tile(np.arange(n_points), n_views)


def random_visibility(rng: np.random.Generator, n_views: int, n_points: int, fraction: float,
                      min_views: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """``view``, ``track`` of a random ``fraction`` of the (view, point) pairs, view-major; a
    point seen in fewer than ``min_views`` views is made visible in the first ``min_views``."""
    V = rng.random((n_views, n_points)) < fraction
    V[:min_views, V.sum(0) < min_views] = True
    return np.nonzero(V)


def project(P: np.ndarray, X: np.ndarray, view: np.ndarray, track: np.ndarray,
            return_w: bool = False):
    """(k, 2) image coordinates of the observations: ``P[view] X[track]``, dehomogenised.

    ``return_w``: also the (k,) third homogeneous coordinates (the depths, for cameras
    ``K [R | t]`` and points with w = 1)."""
    uvw = np.einsum("kij,kj->ki", P[view], X[track])
    xy = uvw[:, :2] / uvw[:, 2:]
    return (xy, uvw[:, 2]) if return_w else xy


def ring_scene(
    n: int,
    m: int,
    rng: np.random.Generator,
    span: float = 1.5 * np.pi,
    K: np.ndarray | Callable[[np.random.Generator], np.ndarray] = K_PIXEL,
    height: Callable[[np.random.Generator], float] = uniform_height,
    visibility: float = 0.6,
    min_views: int = 2,
    at_infinity: int = 0,
    infinity_direction: tuple[float, float, float] = (0.0, -1.0, 0.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``P`` (n, 3, 4), ``X`` (m, 4), ``view``, ``track``, ``xy``: :func:`ring_cameras`
    (``span``, ``K``, ``height``) around :func:`normal_points`, of which the first
    ``at_infinity`` are replaced by directions (w = 0) 0.2-normal around
    ``infinity_direction``, seen as :func:`random_visibility` (``visibility``, ``min_views``)
    draws, noise-free."""
    P = ring_cameras(n, rng, span=span, K=K, height=height)
    X = normal_points(rng, m)
    if at_infinity:
        d = rng.normal(size=(at_infinity, 3)) * 0.2 + np.array(infinity_direction)
        X[:at_infinity] = np.hstack([d, np.zeros((at_infinity, 1))])
    view, track = random_visibility(rng, n, m, visibility, min_views)
    return P, X, view, track, project(P, X, view, track)
