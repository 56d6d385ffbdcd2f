"""Exact k-nearest neighbours among points that one pinhole camera sees.

Every point set of the FFB6D input pipeline (the sampled points, the pixels of the CNN stages'
XYZ maps) lies in front of one camera, so it can be bucketed by the square image block each
point projects into. Queries are grouped by the block they project into (or the nearest block,
when they project outside the grid); a group gathers the points of the blocks within ``reach``
rings of its own block, and each query takes its k nearest among them. A query is done when the
bound below proves that no point outside the gathered region is nearer than its k-th (or when
every point is gathered); the group's other queries retry with twice the rings.

The bound. Write x = ((u - cx) / fx, (v - cy) / fy) for the normalised image coordinates of a
point and d = (x, 1) for its viewing ray. A point P lies on its ray, so a query Q at depth z_Q
is at least as far from P as from that ray:

    |Q - P| >= |Q| sin(angle(d_Q, d_P)) = z_Q |d_Q x d_P| / |d_P| >= z_Q delta / sqrt(1 + (r_Q + delta)^2)

with delta = |x_Q - x_P| (the first two components of d_Q x d_P) and r_Q = |x_Q| (so |x_P| <=
r_Q + delta). The right-hand side grows with delta, and a point whose pixel is g pixels in u
(in v) from Q's projection has delta >= g / fx (g / fy). For distances in the image plane the
bound is g itself. Rounding: every bound is shrunk by a relative 1e-9 and the pixel gap by an
absolute 1e-12 times the pixel coordinates' size, far above the rounding error of either.

`CameraKNN.query` answers 3D queries, `CameraKNN.query_pixels` image-plane ones, in compiled
(numba) loops on one core; the results equal brute force up to the order of equally distant
points. The search is fast when the queries lie near the points' surface, as every query of the
FFB6D pipeline does; a query far in front of or behind that surface is bounded only loosely and
may end up comparing itself with every point.
"""

import operator

import numba
import numpy as np

_SAFETY = 1.0 - 1e-9  # shrinks every bound a hair so that rounding never cuts off an exact tie


class CameraKNN:
    """Points (N,3), metres, in the frame of the camera with intrinsics ``K`` (3,3), z > 0,
    bucketed by image block for exact k-NN queries.

    per_block: mean points per block over the points' pixel bounding box (blocks are square, at
    least a pixel, about 1024 at most along a side of the grid); smaller blocks waste fewer
    distance tests, larger ones less bookkeeping.
    """

    def __init__(self, points: np.ndarray, K: np.ndarray, per_block: float = 2.0):
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0:
            raise ValueError("CameraKNN needs at least one point")
        if not (np.isfinite(points).all() and (points[:, 2] > 0).all()):
            raise ValueError("CameraKNN: every point must be finite and in front of the camera (z > 0)")
        K = np.asarray(K, dtype=np.float64)
        self.camera = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        if not (np.isfinite(self.camera).all() and (self.camera[:2] > 0).all()):
            raise ValueError("CameraKNN: K needs finite intrinsics with positive focal lengths")
        self.per_block = float(per_block)
        if not (np.isfinite(self.per_block) and self.per_block > 0):
            raise ValueError("CameraKNN: per_block must be a positive number")
        uv, origin, block, nbu, nbv = _grid(points, self.camera, self.per_block)
        self.grid = (origin, block, nbu, nbv)
        self.order, self.start = _sort_by_block(uv, *self.grid)
        self.points, self.uv = points[self.order], uv[self.order]  # block by block

    def query(self, queries: np.ndarray, k: int) -> np.ndarray:
        """(Q,k) int64 indices of the k points nearest in 3D to each query (Q,3) (z > 0), nearest
        first; with fewer than k points the nearest ones repeat (wrap)."""
        queries = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        if not (np.isfinite(queries).all() and (queries[:, 2] > 0).all()):
            raise ValueError("CameraKNN.query: every query must be finite and in front of the camera (z > 0)")
        return self._search(self.points, queries, k)

    def query_pixels(self, pixels: np.ndarray, k: int) -> np.ndarray:
        """(Q,k) int64 indices of the k points whose projections are nearest in the image plane
        to each pixel position (Q,2) (u, v), nearest first; wraps like `query`."""
        pixels = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(pixels).all():
            raise ValueError("CameraKNN.query_pixels: every pixel position must be finite")
        return self._search(self.uv, pixels, k)

    def _search(self, coords, queries, k):
        k = operator.index(k)
        if k < 1:
            raise ValueError("k must be at least 1")
        kk = min(k, len(self.points))
        # rings enough that the first gathered region holds about 2k points (no more than the grid)
        reach = max(1, int(np.ceil((np.sqrt(2.0 * kk / self.per_block) - 1.0) / 2.0)))
        reach = min(reach, max(self.grid[2], self.grid[3]))
        found = _search_by_block(coords, self.start, *self.grid, queries, kk, self.camera, reach)
        idx = self.order[found]
        return idx if kk == k else idx[:, np.arange(k) % kk]


@numba.njit(cache=True)
def _grid(points, camera, per_block):
    """Pixel positions uv (N,2) of the points and their block grid: (uv, origin (2,) pixels,
    block side in pixels, nbu, nbv)."""
    n = points.shape[0]
    uv = np.empty((n, 2))
    for i in range(n):
        uv[i, 0] = camera[0] * points[i, 0] / points[i, 2] + camera[2]
        uv[i, 1] = camera[1] * points[i, 1] / points[i, 2] + camera[3]
    lo_u, lo_v = uv[:, 0].min(), uv[:, 1].min()
    extent_u, extent_v = max(uv[:, 0].max() - lo_u, 1.0), max(uv[:, 1].max() - lo_v, 1.0)
    block = max(np.sqrt(extent_u * extent_v * per_block / n), max(extent_u, extent_v) / 1024.0, 1.0)
    return uv, np.array([lo_u, lo_v]), block, int(extent_u / block) + 1, int(extent_v / block) + 1


@numba.njit(cache=True)
def _sort_by_block(uv, origin, block, nbu, nbv):
    """Counting sort of pixel positions (N,2) by block, blocks numbered row-major (bv * nbu + bu),
    positions outside the grid taken by the nearest block: (order (N,), start (nbu*nbv+1,));
    block b holds order[start[b]:start[b+1]]."""
    n = uv.shape[0]
    cell = np.empty(n, np.int64)
    start = np.zeros(nbu * nbv + 1, np.int64)
    for i in range(n):
        bu = min(max(int(np.floor((uv[i, 0] - origin[0]) / block)), 0), nbu - 1)
        bv = min(max(int(np.floor((uv[i, 1] - origin[1]) / block)), 0), nbv - 1)
        cell[i] = bv * nbu + bu
        start[cell[i] + 1] += 1
    for b in range(nbu * nbv):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return order, start


@numba.njit(cache=True)
def _gather(coords, start, nbu, nbv, bu, bv, rings, xs, ys, zs, which):
    """Copy the points of the blocks within ``rings`` of block (bu, bv), row by row (a row of
    blocks is one run of the sorted points) from the middle row outwards, into xs, ys, zs (N,)
    (zs untouched for 2-column coords) and their rows into ``which``; returns how many."""
    u0, u1 = max(bu - rings, 0), min(bu + rings, nbu - 1)
    c = 0
    for step in range(2 * rings + 1):  # rows bv, bv + 1, bv - 1, bv + 2, ...
        rv = bv + (step + 1) // 2 if step % 2 else bv - step // 2
        if 0 <= rv < nbv and u0 <= u1:
            for j in range(start[rv * nbu + u0], start[rv * nbu + u1 + 1]):
                xs[c], ys[c] = coords[j, 0], coords[j, 1]
                if coords.shape[1] == 3:
                    zs[c] = coords[j, 2]
                which[c] = j
                c += 1
    return c


@numba.njit(cache=True)
def _outside_bound_sq(u, v, origin_u, origin_v, block, nbu, nbv, bu, bv, rings, per_px_u, per_px_v, z, r, in_3d):
    """Squared lower bound (module docstring) on the distance from a query projecting to pixel
    (u, v), at depth z with ray radius r (3D; ignored for image-plane distance), to every point
    outside the blocks within ``rings`` of block (bu, bv). Scalars only: cheap to call."""
    slack = 1e-12 * (abs(u) + abs(v) + abs(origin_u) + abs(origin_v) + block)  # pixels, for rounding
    fu, fv = (u - origin_u) / block, (v - origin_v) / block  # block units
    delta = np.inf  # normalised image-plane distance to the nearest point outside
    if bu - rings > 0:
        delta = min(delta, max((fu - (bu - rings)) * block - slack, 0.0) * per_px_u)
    if bu + rings < nbu - 1:
        delta = min(delta, max((bu + rings + 1 - fu) * block - slack, 0.0) * per_px_u)
    if bv - rings > 0:
        delta = min(delta, max((fv - (bv - rings)) * block - slack, 0.0) * per_px_v)
    if bv + rings < nbv - 1:
        delta = min(delta, max((bv + rings + 1 - fv) * block - slack, 0.0) * per_px_v)
    if delta == np.inf:  # no block outside
        return np.inf
    return (z * delta) ** 2 / (1.0 + (r + delta) ** 2) if in_3d else delta * delta


@numba.njit(cache=True)
def _search_by_block(coords, start, origin, block, nbu, nbv, queries, k, camera, reach):
    """(Q,k) rows of ``coords`` (sorted by block) nearest to each query, nearest first.

    Queries with 3 columns are camera-frame points (3D distance, projected with ``camera`` =
    fx, fy, cx, cy); with 2 columns, pixel positions (image-plane distance). Module docstring:
    the method and its bound. One compiled loop nest on purpose (78 lines): the state of a
    query block (its gathered candidates, their bounds, the retries) lives in its locals, and
    split into helpers it would be passed between them.
    """
    n_queries, dims = queries.shape
    in_3d = dims == 3
    per_px_u, per_px_v = (_SAFETY / camera[0], _SAFETY / camera[1]) if in_3d else (_SAFETY, _SAFETY)
    query_uv, depth, radius = np.empty((n_queries, 2)), np.ones(n_queries), np.zeros(n_queries)
    for q in range(n_queries):
        if in_3d:
            depth[q] = queries[q, 2]
            xn, yn = queries[q, 0] / depth[q], queries[q, 1] / depth[q]
            radius[q] = np.sqrt(xn * xn + yn * yn)
            query_uv[q, 0], query_uv[q, 1] = camera[0] * xn + camera[2], camera[1] * yn + camera[3]
        else:
            query_uv[q, 0], query_uv[q, 1] = queries[q, 0], queries[q, 1]
    q_order, q_start = _sort_by_block(query_uv, origin, block, nbu, nbv)

    n = coords.shape[0]
    xs, ys, zs, dist = np.empty(n), np.empty(n), np.zeros(n), np.empty(n)
    which = np.empty(n, np.int64)
    best_d, best_j = np.empty(k), np.empty(k, np.int64)
    pending = np.empty(n_queries, np.int64)
    out = np.empty((n_queries, k), np.int64)
    for b in range(nbu * nbv):
        n_pending = q_start[b + 1] - q_start[b]
        if n_pending == 0:
            continue
        pending[:n_pending] = q_order[q_start[b]:q_start[b + 1]]
        bu, bv = b % nbu, b // nbu
        rings = reach
        while n_pending > 0:
            c = _gather(coords, start, nbu, nbv, bu, bv, rings, xs, ys, zs, which)
            whole = c == n  # every point gathered: nothing is left to bound
            kept = 0
            for t in range(n_pending):
                q = pending[t]
                # the k nearest gathered points: squared distances ascending in best_d, their
                # gathered positions in best_j (inf / 0 while fewer than k are gathered)
                qx, qy, qz = queries[q, 0], queries[q, 1], (queries[q, 2] if in_3d else 0.0)
                for i in range(c):
                    dx, dy, dz = xs[i] - qx, ys[i] - qy, zs[i] - qz
                    dist[i] = dx * dx + dy * dy + dz * dz
                for slot in range(k):
                    best_d[slot], best_j[slot] = np.inf, 0
                if k == 1:  # a plain minimum, the common case, without the insertion below
                    for i in range(c):
                        if dist[i] < best_d[0]:
                            best_d[0], best_j[0] = dist[i], i
                else:
                    filled = 0
                    for i in range(c):
                        d = dist[i]
                        if filled < k:
                            slot = filled
                            filled += 1
                        elif d < best_d[k - 1]:
                            slot = k - 1
                        else:
                            continue
                        while slot > 0 and best_d[slot - 1] > d:
                            best_d[slot], best_j[slot] = best_d[slot - 1], best_j[slot - 1]
                            slot -= 1
                        best_d[slot], best_j[slot] = d, i
                bound = _outside_bound_sq(query_uv[q, 0], query_uv[q, 1], origin[0], origin[1], block, nbu, nbv,
                                          bu, bv, rings, per_px_u, per_px_v, depth[q], radius[q], in_3d)
                if whole or (c >= k and best_d[k - 1] <= bound):
                    for slot in range(k):
                        out[q, slot] = which[best_j[slot]]
                else:
                    pending[kept] = q
                    kept += 1
            n_pending = kept
            rings *= 2  # doubling keeps far searches (sparse or clustered points) near linear
    return out
