"""Exact lifting of image points onto a model's surface by ray casting (open3d).

Rays are cast in the object frame with directions scaled so that the hit distance equals
the camera-frame depth z, so every result is exact up to float32 rounding (micrometres).
"""

import numpy as np
import open3d as o3d

from kpgen.geometry import invert, pixel_rays, project

# Offsets (pixels) of the four neighbours used to detect depth discontinuities.
_NEIGHBOURS = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])


class SurfaceCaster:
    """Ray casting against one `ObjectModel`'s triangles, in its object frame (metres)."""

    def __init__(self, model):
        self.diameter = model.diameter
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(model.vertices.astype(np.float32)),
            o3d.core.Tensor(model.faces.astype(np.uint32)))

    def depth_at(self, K: np.ndarray, pose: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Depth z (N,) in metres of the first surface hit through (N,2) sub-pixels; inf = miss."""
        cam_to_obj = invert(pose)
        directions = pixel_rays(K, uv) @ cam_to_obj[:3, :3].T
        origins = np.broadcast_to(cam_to_obj[:3, 3], directions.shape)
        rays = np.hstack([origins, directions]).astype(np.float32)
        hits = self._scene.cast_rays(o3d.core.Tensor(rays))
        return hits["t_hit"].numpy().astype(np.float64)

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
        z_centre = self.depth_at(K, pose, uv)
        z_around = self.depth_at(K, pose, (uv[:, None, :] + _NEIGHBOURS).reshape(-1, 2)).reshape(-1, 4)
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
