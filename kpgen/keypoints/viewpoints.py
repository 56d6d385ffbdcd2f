"""Camera viewpoints around an object: object-to-camera poses in the OpenCV convention."""

import numpy as np

from kpgen.geometry import look_at

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


def fibonacci_sphere(n: int, offset: float = 0.5) -> np.ndarray:
    """(n,3) unit vectors spread evenly over the whole sphere, poles included.

    ``offset`` in (0,1) shifts the latitudes; two different offsets give interleaved sets
    (for example selection views and held-out views).
    """
    if n < 1:
        raise ValueError("need at least one viewpoint")
    i = np.arange(n) + offset
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = GOLDEN_ANGLE * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def fibonacci_band(n: int, elevation_deg: tuple, offset: float = 0.5) -> np.ndarray:
    """(n,3) unit vectors spread evenly (equal area each) over the band of elevations
    ``(low, high)`` degrees above the x-y plane (+z up); (-90, 90) is `fibonacci_sphere`."""
    if n < 1:
        raise ValueError("need at least one viewpoint")
    low, high = np.radians(elevation_deg)
    if not -np.pi / 2 <= low <= high <= np.pi / 2:
        raise ValueError(f"elevation range {tuple(elevation_deg)} must lie in -90..90 degrees, low first")
    i = np.arange(n) + offset
    z = np.sin(high) - (np.sin(high) - np.sin(low)) * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = GOLDEN_ANGLE * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def elevations_deg(directions: np.ndarray) -> np.ndarray:
    """(N,) degrees above the x-y plane of (N,3) direction vectors (any length)."""
    directions = np.asarray(directions, dtype=float)
    return np.degrees(np.arcsin(directions[:, 2] / np.linalg.norm(directions, axis=1)))


def jittered(directions: np.ndarray, max_deg: float, rng) -> np.ndarray:
    """(N,3) unit vectors: each of (N,3) ``directions`` turned by a random angle, uniform in
    0..``max_deg`` degrees, about a random axis perpendicular to it (``rng``: seed or Generator)."""
    rng = np.random.default_rng(rng)
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    axis = np.cross(unit, rng.normal(size=unit.shape))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.radians(rng.uniform(0.0, max_deg, len(unit)))[:, None]
    return unit * np.cos(angle) + np.cross(axis, unit) * np.sin(angle)


def latlon_grid(n_lat: int = 3, n_lon: int = 3, min_elevation_deg: float = 10.0,
                max_elevation_deg: float = 70.0) -> np.ndarray:
    """FFB6D's sampler, for comparison: ``n_lat`` elevations x ``n_lon`` azimuths (upper half only).

    Returns (n_lat*n_lon, 3) unit vectors; none of them sees the object's underside.
    """
    elevations = np.radians(np.linspace(min_elevation_deg, max_elevation_deg, n_lat))
    azimuths = np.linspace(0.0, 2.0 * np.pi, n_lon, endpoint=False)
    el, az = np.meshgrid(elevations, azimuths, indexing="ij")
    el, az = el.ravel(), az.ravel()
    return np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def fill_distance(radius: float, K: np.ndarray, size: tuple, fill: float) -> float:
    """Camera distance (m) at which a sphere of ``radius`` spans ``fill`` of the image's shorter side.

    ``size`` is (width, height) in pixels.
    """
    half_px = 0.5 * fill * min(size)
    focal = min(K[0, 0], K[1, 1])
    half_angle = np.arctan(half_px / focal)
    return float(radius / np.sin(half_angle))


def view_poses(directions: np.ndarray, target: np.ndarray, distance) -> np.ndarray:
    """(N,4,4) object-to-camera poses of cameras at ``target + distance * direction`` looking at
    ``target``; ``distance`` in metres, one for all or (N,), one per view."""
    target = np.asarray(target, dtype=float)
    distances = np.broadcast_to(np.asarray(distance, dtype=float), (len(directions),))
    return np.stack([look_at(target + r * d, target) for d, r in zip(directions, distances)])
