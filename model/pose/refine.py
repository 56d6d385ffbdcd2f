"""Optional ICP refinement of an estimated pose on the observed depth points (open3d).

Point-to-plane ICP (open3d ``registration_icp`` with ``TransformationEstimationPointToPlane``)
needs normals on the target cloud:

* with ``model_normals``: the target is the model (object frame, its own exact normals) and the
  source the observed points, started at the inverse of the pose; every observed point then has
  a counterpart on the model, which suits partial views;
* without: the target is the observed cloud, its normals estimated by open3d (hybrid
  radius / k-NN search, oriented towards the camera at the origin), and the source the model
  points, started at the pose.

Poses are object to camera, metres: X_cam = R @ X_obj + t. open3d is imported on first use.
"""

from __future__ import annotations

import numpy as np


def _cloud(points: np.ndarray, normals: np.ndarray | None = None):
    """An open3d PointCloud of (N,3) float64 points (and normals)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pc


def estimate_normals(points, radius: float = 0.01, max_nn: int = 30) -> np.ndarray:
    """Unit normals (N,3) of the points (N,3) m camera frame from open3d's local plane fits
    (neighbours within ``radius`` m, at most ``max_nn``), oriented towards the camera (origin)."""
    import open3d as o3d

    pc = _cloud(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return np.asarray(pc.normals)


def refine_icp(model_points, model_normals, observed_points, R, t, max_distance: float = 0.01,
               iterations: int = 30, normal_radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Refined pose (R (3,3), t (3,) m) by point-to-plane ICP.

    model_points (M,3) m object frame; model_normals (M,3) or None (then normals are estimated
    on the observed points, radius ``normal_radius``, default 3 * ``max_distance``);
    observed_points (N,3) m camera frame (the object's back-projected depth); R, t the starting
    pose. Correspondences farther than ``max_distance`` m are ignored; at most ``iterations``
    ICP steps. Returns the starting pose unchanged when fewer than 3 points correspond.
    """
    import open3d as o3d

    model = np.asarray(model_points, dtype=np.float64).reshape(-1, 3)
    observed = np.asarray(observed_points, dtype=np.float64).reshape(-1, 3)
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    if len(model) < 3 or len(observed) < 3:
        return R.copy(), t.copy()
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, t
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations)
    method = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    if model_normals is not None:
        target = _cloud(model, np.asarray(model_normals, dtype=np.float64).reshape(-1, 3))
        init = np.linalg.inv(pose)
        result = o3d.pipelines.registration.registration_icp(_cloud(observed), target, max_distance, init,
                                                             method, criteria)
        refined = np.linalg.inv(result.transformation)
    else:
        radius = 3.0 * max_distance if normal_radius is None else normal_radius
        target = _cloud(observed, estimate_normals(observed, radius))
        result = o3d.pipelines.registration.registration_icp(_cloud(model), target, max_distance, pose,
                                                             method, criteria)
        refined = np.asarray(result.transformation)
    if len(result.correspondence_set) < 3:
        return R.copy(), t.copy()
    u, _, vt = np.linalg.svd(refined[:3, :3])  # re-orthonormalise against drift
    r = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    return r, refined[:3, 3].copy()
