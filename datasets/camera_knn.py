"""Exact k-nearest neighbours among points that one pinhole camera sees.

Every point set of the FFB6D input pipeline (the sampled points, the pixels of the CNN stages'
XYZ maps) lies in front of one camera, so it can be bucketed by the image block each point
projects into; a query then visits rings of blocks around its own projection, nearest ring
first, skips every block that provably holds nothing closer than its k-th best so far, and stops
at the first ring of which that holds as a whole.

The bound. Write x = ((u - cx) / fx, (v - cy) / fy) for the normalised image coordinates of a
point and d = (x, 1) for its viewing ray. A point P lies on its ray, so a query Q at depth z_Q
is at least as far from P as from that ray:

    |Q - P| >= |Q| sin(angle(d_Q, d_P)) = z_Q |d_Q x d_P| / |d_P| >= z_Q delta / sqrt(1 + (r_Q + delta)^2)

with delta = |x_Q - x_P| (the first two components of d_Q x d_P) and r_Q = |x_Q| (so |x_P| <=
r_Q + delta). The right-hand side grows with delta, and a point whose pixel is g pixels (in the
image plane) from Q's projection has delta >= g / max(fx, fy): a block at pixel gap g holds
nothing nearer than that bound at delta = g / max(fx, fy). For distances in the image plane the
bound is g itself.

`CameraKNN.query` answers 3D queries, `CameraKNN.query_pixels` image-plane ones. The search is one
compiled (numba) loop on one core; its results equal brute force up to the order of equally
distant points.
"""

import numba
import numpy as np

_SAFETY = 1.0 - 1e-9  # shrinks every bound a hair so that rounding never cuts off an exact tie


class CameraKNN:
    """Points (N,3), metres, in the frame of the camera with intrinsics ``K`` (3,3), z > 0,
    bucketed by image block for exact k-NN queries.

    per_block: mean points per block over the points' pixel bounding box (blocks are square, at
    least a pixel, at most 1024 to a side); smaller blocks waste fewer distance tests, larger
    ones fewer block visits.
    """

    def __init__(self, points: np.ndarray, K: np.ndarray, per_block: float = 2.0):
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0:
            raise ValueError("CameraKNN needs at least one point")
        if not (points[:, 2] > 0).all():
            raise ValueError("CameraKNN: every point must lie in front of the camera (z > 0)")
        K = np.asarray(K, dtype=np.float64)
        self.camera = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        self.order, self.start, origin, block, nbu, nbv = _bucket(points, self.camera, per_block)
        self.grid = (origin, block, nbu, nbv)
        self.points, self.uv = _gather(points, self.order, self.camera)  # block by block

    def __len__(self) -> int:
        return len(self.points)

    def query(self, queries: np.ndarray, k: int) -> np.ndarray:
        """(Q,k) int64 indices of the k points nearest in 3D to each query (Q,3) (z > 0), nearest
        first; with fewer than k points the nearest ones repeat (wrap)."""
        queries = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        if not (queries[:, 2] > 0).all():
            raise ValueError("CameraKNN.query: every query must lie in front of the camera (z > 0)")
        return self._search(self.points, queries, k)

    def query_pixels(self, pixels: np.ndarray, k: int) -> np.ndarray:
        """(Q,k) int64 indices of the k points whose projections are nearest in the image plane
        to each pixel position (Q,2) (u, v), nearest first; wraps like `query`."""
        return self._search(self.uv, np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 2), k)

    def _search(self, coords, queries, k):
        if k < 1:
            raise ValueError("k must be at least 1")
        kk = min(k, len(self.points))
        found = _ring_search(coords, self.start, *self.grid, queries, kk, self.camera)
        idx = self.order[found]
        return idx if kk == k else idx[:, np.arange(k) % kk]


@numba.njit(cache=True, inline="always")
def _project(points, i, camera):
    """Pixel position (u, v) of ``points[i]``."""
    return (camera[0] * points[i, 0] / points[i, 2] + camera[2],
            camera[1] * points[i, 1] / points[i, 2] + camera[3])


@numba.njit(cache=True)
def _bucket(points, camera, per_block):
    """The block grid of the points (N,3) and a counting sort of them by block.

    Returns (order (N,), start (nbu*nbv+1,), origin (2,) pixels, block side (pixels), nbu, nbv):
    blocks are numbered row-major (bv * nbu + bu), block b holds the points order[start[b]:start[b+1]].
    """
    n = points.shape[0]
    lo_u, lo_v, hi_u, hi_v = np.inf, np.inf, -np.inf, -np.inf
    for i in range(n):
        u, v = _project(points, i, camera)
        lo_u, hi_u, lo_v, hi_v = min(lo_u, u), max(hi_u, u), min(lo_v, v), max(hi_v, v)
    extent_u, extent_v = max(hi_u - lo_u, 1.0), max(hi_v - lo_v, 1.0)
    block = max(np.sqrt(extent_u * extent_v * per_block / n), max(extent_u, extent_v) / 1024.0, 1.0)
    nbu, nbv = int(extent_u / block) + 1, int(extent_v / block) + 1
    cell = np.empty(n, np.int64)
    start = np.zeros(nbu * nbv + 1, np.int64)
    for i in range(n):
        u, v = _project(points, i, camera)
        cell[i] = min(int((v - lo_v) / block), nbv - 1) * nbu + min(int((u - lo_u) / block), nbu - 1)
        start[cell[i] + 1] += 1
    for b in range(nbu * nbv):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return order, start, np.array([lo_u, lo_v]), block, nbu, nbv


@numba.njit(cache=True)
def _gather(points, order, camera):
    """The points (N,3) and their pixel positions (N,2) in ``order``."""
    n = len(order)
    sorted_points, uv = np.empty((n, 3)), np.empty((n, 2))
    for j in range(n):
        sorted_points[j] = points[order[j]]
        uv[j, 0], uv[j, 1] = _project(points, order[j], camera)
    return sorted_points, uv


@numba.njit(cache=True, inline="always")
def _scan(coords, j0, j1, queries, q, best_d, best_j):
    """Insert rows j0..j1-1 of ``coords`` into the ascending best list of query ``q``."""
    k = len(best_d)
    for j in range(j0, j1):
        dx, dy = coords[j, 0] - queries[q, 0], coords[j, 1] - queries[q, 1]
        d = dx * dx + dy * dy
        if coords.shape[1] == 3:
            dz = coords[j, 2] - queries[q, 2]
            d += dz * dz
        if d < best_d[k - 1]:
            slot = k - 1
            while slot > 0 and best_d[slot - 1] > d:
                best_d[slot] = best_d[slot - 1]
                best_j[slot] = best_j[slot - 1]
                slot -= 1
            best_d[slot] = d
            best_j[slot] = j


@numba.njit(cache=True)
def _ring_search(coords, start, origin, block, nbu, nbv, queries, k, camera):
    """(Q,k) rows of ``coords`` (sorted by block) nearest to each query row, nearest first.

    Queries with 3 columns are camera-frame points (3D distance, projected with ``camera`` =
    fx, fy, cx, cy); with 2 columns, pixel positions (image-plane distance). Each query scans
    the 3x3 blocks around its own (rings 0 and 1, three contiguous runs of rows), then the
    rings beyond as far as the bounds of the module docstring demand.
    """
    n_queries, dims = queries.shape
    in_3d = dims == 3
    per_px = _SAFETY / max(camera[0], camera[1]) if in_3d else _SAFETY
    out = np.empty((n_queries, k), np.int64)
    best_d = np.empty(k)  # squared distances, ascending
    best_j = np.empty(k, np.int64)
    for q in range(n_queries):
        if in_3d:
            z = queries[q, 2]
            xn, yn = queries[q, 0] / z, queries[q, 1] / z
            r = np.sqrt(xn * xn + yn * yn)
            u, v = camera[0] * xn + camera[2], camera[1] * yn + camera[3]
        else:
            z, r = 1.0, 0.0
            u, v = queries[q, 0], queries[q, 1]
        for slot in range(k):
            best_d[slot], best_j[slot] = np.inf, 0
        fu, fv = (u - origin[0]) / block, (v - origin[1]) / block  # position in block units
        bu, bv = int(np.floor(fu)), int(np.floor(fv))
        inset = min(fu - bu, bu + 1 - fu, fv - bv, bv + 1 - fv)
        u0, u1 = max(bu - 1, 0), min(bu + 1, nbu - 1)
        if u0 <= u1:
            for rv in range(max(bv - 1, 0), min(bv + 1, nbv - 1) + 1):
                _scan(coords, start[rv * nbu + u0], start[rv * nbu + u1 + 1], queries, q, best_d, best_j)
        last_ring = max(abs(bu), abs(nbu - 1 - bu), abs(bv), abs(nbv - 1 - bv))
        for ring in range(2, last_ring + 1):
            # squared bound per squared block of gap, valid for every block of this ring
            if in_3d:
                widest = 1.5 * (ring + 1) * block * per_px  # >= delta of any block of the ring
                scale = (z * block * per_px) ** 2 / (1.0 + (r + widest) ** 2)
            else:
                scale = (block * per_px) ** 2
            if scale * (ring - 1 + inset) ** 2 >= best_d[k - 1]:
                break
            for rv in range(max(bv - ring, 0), min(bv + ring, nbv - 1) + 1):
                step = 1 if rv == bv - ring or rv == bv + ring else 2 * ring
                gap_v = max(rv - fv, fv - rv - 1.0, 0.0)
                for ru in range(bu - ring, bu + ring + 1, step):
                    gap_u = max(ru - fu, fu - ru - 1.0, 0.0)
                    if 0 <= ru < nbu and scale * (gap_u * gap_u + gap_v * gap_v) < best_d[k - 1]:
                        b = rv * nbu + ru
                        _scan(coords, start[b], start[b + 1], queries, q, best_d, best_j)
        for slot in range(k):
            out[q, slot] = best_j[slot]
    return out
