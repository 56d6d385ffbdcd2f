"""Farthest point sampling: deterministic, vectorised, optionally weighted."""

import numpy as np


def farthest_point_sampling(points: np.ndarray, n: int, start="center", weights=None,
                            rng=None) -> np.ndarray:
    """Indices (n,) of ``n`` points of (N,3) ``points`` chosen by farthest point sampling.

    Each step takes the point that maximises ``weight * distance to the chosen set``;
    with no weights this is plain FPS. ``start``: "center" (the point farthest from the
    centroid, as FFB6D seeds it), "random" (drawn from ``rng``, a seed or Generator), or
    an index. Ties go to the lowest index, so the result is fully deterministic.
    """
    points = np.asarray(points, dtype=np.float64)
    count = len(points)
    if not 0 < n <= count:
        raise ValueError(f"cannot choose {n} of {count} points")
    w = np.ones(count) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (count,) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite, non-negative, one per point")
    if start == "center":
        first = int(np.argmax(w * np.linalg.norm(points - points.mean(axis=0), axis=1)))
    elif start == "random":
        first = int(np.random.default_rng(rng).integers(count))
    else:
        first = int(start)
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = first
    nearest = np.linalg.norm(points - points[first], axis=1)
    for k in range(1, n):
        chosen[k] = int(np.argmax(w * nearest))
        np.minimum(nearest, np.linalg.norm(points - points[chosen[k]], axis=1), out=nearest)
    return chosen
