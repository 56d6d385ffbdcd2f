"""Exact lifting of image points onto a model's surface by ray casting (numpy, float64; open3d
for meshes of more than `OPEN3D_ABOVE_FACES` triangles, imported only then).

Every ray of one call leaves the same camera centre, so the triangles are moved into the
camera frame and binned by their projected bounding boxes on a grid over the queried image
region; each ray is intersected (Moller-Trumbore, float64) with the triangles of its cell
only. Ray directions have z = 1 in the camera frame, so the hit distance is the depth z and a
lifted point lies on its triangle's plane within float64 rounding (far below a nanometre).
"""

import numpy as np

from kpgen.geometry import invert, pixel_rays, project

# Offsets (pixels) of the four neighbours used to detect depth discontinuities.
_NEIGHBOURS = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
# Barycentric slack of the inside test, so that rays through shared edges and corners hit
# (hit points then lie at most this fraction of an edge outside their triangle, on its plane).
_EDGE_SLACK = 1e-9
# Ray-triangle tests evaluated at once (bounds the temporary arrays to some tens of MB).
_CHUNK = 1 << 18
# Above this many triangles open3d's BVH (about 0.8 s to import) is used instead: each numpy
# call costs time in proportion to the triangles, which for a 45k-triangle mesh over the
# default 80 views comes to seconds.
OPEN3D_ABOVE_FACES = 15000


class SurfaceCaster:
    """Ray casting against one `ObjectModel`'s triangles, in its object frame (metres)."""

    def __init__(self, model):
        self.diameter = model.diameter
        self._vertices = np.asarray(model.vertices, dtype=np.float64)
        self._corners = tuple(np.ascontiguousarray(c, dtype=np.int64) for c in np.asarray(model.faces).T)
        self._last = (None, None)  # (pose bytes, its CameraTriangles): calls come view by view
        if len(self._corners[0]) > OPEN3D_ABOVE_FACES:
            self._bvh, self._terms = Open3dScene(self._vertices, np.asarray(model.faces)), None
        else:
            self._bvh, self._terms = None, object_frame_terms(self._vertices, self._corners)

    def depth_at(self, K: np.ndarray, pose: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Depth z (N,) in metres of the first surface hit through (N,2) sub-pixels; inf = miss."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self._bvh is not None:
            return self._bvh.depth_at(K, pose, uv)
        key = np.asarray(pose, dtype=np.float64).tobytes()
        if self._last[0] != key:
            self._last = (key, CameraTriangles(self._vertices, self._corners, self._terms, pose))
        return self._last[1].first_hit_depth(pixel_rays(K, uv)[:, :2])

    def depth_map(self, K: np.ndarray, pose: np.ndarray, width: int, height: int) -> np.ndarray:
        """Exact depth (H,W) float32 metres at pixel centres, 0 = background."""
        u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
        z = self.depth_at(K, pose, np.column_stack([u.ravel(), v.ravel()]))
        return np.where(np.isfinite(z), z, 0.0).reshape(height, width).astype(np.float32)

    def lift(self, K: np.ndarray, pose: np.ndarray, uv: np.ndarray, edge_tolerance: float = 0.01):
        """Lift (N,2) sub-pixel positions to object-frame surface points.

        Returns ``(points (N,3) m, valid (N,) bool)``. A position is invalid when its ray
        misses, or when it lies on a depth discontinuity: the depth of its neighbours one
        pixel away bends by more than ``edge_tolerance`` x diameter (planes and smooth
        slopes, however steep, pass).
        """
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        around = (uv[:, None, :] + _NEIGHBOURS).reshape(-1, 2)
        z = self.depth_at(K, pose, np.vstack([uv, around]))
        z_centre, z_around = z[:len(uv)], z[len(uv):].reshape(-1, 4)
        with np.errstate(invalid="ignore"):  # misses are inf; they fail the validity test anyway
            bend = np.maximum(np.abs(z_around[:, 0] + z_around[:, 1] - 2 * z_centre),
                              np.abs(z_around[:, 2] + z_around[:, 3] - 2 * z_centre))
        valid = np.isfinite(z_centre) & np.all(np.isfinite(z_around), axis=1)
        valid &= np.where(valid, bend, np.inf) <= edge_tolerance * self.diameter
        cam_points = pixel_rays(K, uv) * np.where(valid, z_centre, 0.0)[:, None]
        cam_to_obj = invert(pose)
        points = cam_points @ cam_to_obj[:3, :3].T + cam_to_obj[:3, 3]
        return points, valid

    def visible(self, K: np.ndarray, pose: np.ndarray, points: np.ndarray, width: int, height: int,
                tolerance: float = 1e-3):
        """Which (N,3) object-frame surface points a camera sees unoccluded inside its image.

        Returns ``(visible (N,) bool, uv (N,2))``; ``tolerance`` is a fraction of the diameter.
        """
        uv, z = project(K, pose, points)
        inside = (z > 0) & np.all(np.isfinite(uv), axis=1)
        inside &= (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
        visible = np.zeros(len(points), dtype=bool)
        if inside.any():
            hit = self.depth_at(K, pose, uv[inside])
            visible[inside] = np.abs(hit - z[inside]) <= tolerance * self.diameter
        return visible, uv


class Open3dScene:
    """open3d's ray casting (float32, exact to micrometres) for large meshes."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))

    def depth_at(self, K: np.ndarray, pose: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """As `SurfaceCaster.depth_at`: rays cast in the object frame, scaled so that t = z."""
        cam_to_obj = invert(pose)
        directions = pixel_rays(K, uv) @ cam_to_obj[:3, :3].T
        rays = np.hstack([np.broadcast_to(cam_to_obj[:3, 3], directions.shape), directions]).astype(np.float32)
        return self._scene.cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)


class CameraTriangles:
    """A model's triangles seen from one camera (``pose`` (4,4), object to camera), binned
    by their projected bounding boxes on demand; rays leave the camera centre."""

    def __init__(self, vertices: np.ndarray, corners: tuple, terms: np.ndarray, pose: np.ndarray):
        """``vertices`` (V,3) m object frame; ``corners``: three (F,) int64 vertex indices, one
        per triangle corner; ``terms``: their (F,16) `object_frame_terms`."""
        camera = vertices @ pose[:3, :3].T + pose[:3, 3]
        front = camera[:, 2] > 0
        ahead = front[corners[0]] & front[corners[1]] & front[corners[2]]
        # Triangles crossing the camera plane project without bounds: tested against every ray.
        self.straddling = np.nonzero((front[corners[0]] | front[corners[1]] | front[corners[2]]) & ~ahead)[0]
        self.ahead = np.nonzero(ahead)[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            flat = camera[:, :2] / camera[:, 2:]
        fx = [flat[c[self.ahead], 0] for c in corners]
        fy = [flat[c[self.ahead], 1] for c in corners]
        low = np.column_stack([np.minimum(np.minimum(fx[0], fx[1]), fx[2]), np.minimum(np.minimum(fy[0], fy[1]), fy[2])])
        high = np.column_stack([np.maximum(np.maximum(fx[0], fx[1]), fx[2]), np.maximum(np.maximum(fy[0], fy[1]), fy[2])])
        pad = 1e-9 * (1.0 + np.maximum(np.abs(low), np.abs(high)))  # projection rounding: stay conservative
        self.low, self.high = low - pad, high + pad
        self.terms, self.pose = terms, pose

    def first_hit_depth(self, rays: np.ndarray) -> np.ndarray:
        """Depth z (N,) m of the nearest triangle hit in front of the camera by each ray through
        (N,2) ray-plane points (x, y) (direction (x, y, 1)); inf = miss."""
        depth = np.full(len(rays), np.inf)
        if len(rays) == 0:
            return depth
        tri_pairs, ray_pairs = candidate_pairs(self.low, self.high, rays)
        tri_pairs = self.ahead[tri_pairs]
        if len(self.straddling):
            tri_pairs = np.concatenate([tri_pairs, np.repeat(self.straddling, len(rays))])
            ray_pairs = np.concatenate([ray_pairs, np.tile(np.arange(len(rays)), len(self.straddling))])
        used, tri_pairs = np.unique(tri_pairs, return_inverse=True)
        planes = self.terms[used] @ camera_frame_map(self.pose)
        for start in range(0, len(tri_pairs), _CHUNK):
            t, r = tri_pairs[start:start + _CHUNK], ray_pairs[start:start + _CHUNK]
            distance = ray_distance(rays[r], planes[t])
            hit = np.isfinite(distance)
            np.minimum.at(depth, r[hit], distance[hit])
        return depth


def object_frame_terms(vertices: np.ndarray, corners: tuple) -> np.ndarray:
    """(F,16) per triangle, object frame: n = e1 x e2, v0 x e2, e1 x v0, e1, e2 and n . v0
    (v0 its first corner, e1 = v1 - v0, e2 = v2 - v0); `camera_frame_map` turns them into the
    terms of the Moller-Trumbore test for rays from the camera centre."""
    v0, v1, v2 = (vertices[c] for c in corners)
    e1, e2 = v1 - v0, v2 - v0
    normal = np.cross(e1, e2)
    return np.column_stack([normal, np.cross(v0, e2), np.cross(e1, v0), e1, e2, np.einsum("ij,ij->i", normal, v0)])


def camera_frame_map(pose: np.ndarray) -> np.ndarray:
    """(16,10) linear map from `object_frame_terms` to the camera-frame terms n, v0 x e2,
    e1 x v0 and n . v0 under ``pose`` (R, t): with v0' = R v0 + t and e' = R e,
    v0' x e2' = R (v0 x e2) + t x R e2, e1' x v0' = R (e1 x v0) - t x R e1, n' . v0' = n . v0 + n . R^T t."""
    R, t = pose[:3, :3], pose[:3, 3]
    skew = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    moved = (skew @ R).T  # row e -> (t x R e) as a row
    M = np.zeros((16, 10))
    M[0:3, 0:3] = M[3:6, 3:6] = M[6:9, 6:9] = R.T
    M[12:15, 3:6] = moved
    M[9:12, 6:9] = -moved
    M[0:3, 9] = R.T @ t
    M[15, 9] = 1.0
    return M


def ray_distance(rays: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Paired test: depth (M,) at which the ray through each of (M,2) ray-plane points (x, y)
    meets its triangle, given by (M,10) camera-frame terms n, v0 x e2, e1 x v0, n . v0 (see
    `camera_frame_map`); inf where it misses or the hit is behind the camera."""
    x, y = rays[:, 0], rays[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / (x * planes[:, 0] + y * planes[:, 1] + planes[:, 2])  # 1 / (d . n)
        a = -(x * planes[:, 3] + y * planes[:, 4] + planes[:, 5]) * inverse
        b = -(x * planes[:, 6] + y * planes[:, 7] + planes[:, 8]) * inverse
        t = planes[:, 9] * inverse
        hit = (a >= -_EDGE_SLACK) & (b >= -_EDGE_SLACK) & (a + b <= 1 + _EDGE_SLACK) & (t > 0)
    return np.where(hit & np.isfinite(t), t, np.inf)


def candidate_pairs(low: np.ndarray, high: np.ndarray, points: np.ndarray):
    """(box ids, point ids), int64: the pairs where one of the (T,2) boxes ``low``..``high``
    may contain one of the (N,2) points, up to the cells of a grid over the points' bounding
    box (every pair where it does is listed).

    The points are sorted by cell, row after row, so those of one row of a box are one
    contiguous run: pairs come from (box, row) runs, never from empty cells.
    """
    origin, extent = points.min(axis=0), points.max(axis=0) - points.min(axis=0)
    overlap = (high[:, 0] >= origin[0]) & (high[:, 1] >= origin[1])
    overlap &= (low[:, 0] <= origin[0] + extent[0]) & (low[:, 1] <= origin[1] + extent[1])
    kept = np.nonzero(overlap)[0]
    if len(kept) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    low, high = low[kept], high[kept]
    cell = _cell_size(high - low, extent)
    shape = np.floor(extent / cell).astype(np.int64) + 1
    first = np.clip(np.floor((low - origin) / cell).astype(np.int64), 0, shape - 1)
    last = np.clip(np.floor((high - origin) / cell).astype(np.int64), 0, shape - 1)
    point_cells = np.minimum(np.floor((points - origin) / cell).astype(np.int64), shape - 1)
    point_keys = point_cells[:, 1] * shape[0] + point_cells[:, 0]
    order = np.argsort(point_keys, kind="stable")
    sorted_keys = point_keys[order]

    rows = last[:, 1] - first[:, 1] + 1
    row_box = np.repeat(np.arange(len(kept)), rows)
    row_start = (np.repeat(first[:, 1], rows) + np.arange(len(row_box))
                 - np.repeat(np.cumsum(rows) - rows, rows)) * shape[0]
    begin = np.searchsorted(sorted_keys, row_start + first[row_box, 0], side="left")
    end = np.searchsorted(sorted_keys, row_start + last[row_box, 0], side="right")
    runs = end - begin
    within = np.arange(runs.sum()) - np.repeat(np.cumsum(runs) - runs, runs)
    return kept[np.repeat(row_box, runs)], order[np.repeat(begin, runs) + within]


def _cell_size(sizes: np.ndarray, extent: np.ndarray) -> float:
    """Grid cell side: half the median box's size (a box spans about three cells a side), but
    no finer than 2^20 cells along the points' extent, so cell keys stay far from overflow."""
    typical = 0.5 * float(np.median(np.maximum(sizes[:, 0], sizes[:, 1])))
    return max(typical, float(extent.max()) / 2 ** 20, 1e-12)
