"""Camera and pose geometry in the OpenCV convention (x right, y down, z forward; metres).

A pose maps object to camera coordinates: ``X_cam = R @ X_obj + t``, stored as a 4x4 matrix
``T`` or a 3x4 ``[R|t]``.
"""

import numpy as np


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The 3x3 pinhole matrix K, float64."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def square_intrinsics(size: int, fov_deg: float = 40.0) -> np.ndarray:
    """K of a square ``size`` x ``size`` image with the given full field of view, centred."""
    f = 0.5 * size / np.tan(np.radians(fov_deg) / 2.0)
    c = (size - 1) / 2.0
    return intrinsics(f, f, c, c)


def to_homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3,3) rotation and (3,) translation -> (4,4) rigid transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4,4) rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    return to_homogeneous(R.T, -R.T @ t)


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4,4) or (3,4) rigid transform to (N,3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def project(K: np.ndarray, T: np.ndarray, points: np.ndarray):
    """Project (N,3) object points with pose T (object to camera).

    Returns ``(uv, z)``: (N,2) pixel coordinates (pixel centres at integers, as OpenCV)
    and (N,) depth in metres along the optical axis.
    """
    cam = transform(T, points)
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam[:, :2] / z[:, None]) @ K[:2, :2].T + K[:2, 2]
    return uv, z


def pixel_rays(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions (N,3), z = 1, through (N,2) sub-pixel positions."""
    uv1 = np.column_stack([uv, np.ones(len(uv))])
    return uv1 @ np.linalg.inv(K).T


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Object-to-camera pose (4,4) of an OpenCV camera at ``eye`` looking at ``target``.

    ``eye``, ``target`` and ``up`` are in the object frame. The image's "up" (-y) follows
    ``up`` projected onto the image plane; when the view is parallel to ``up``, the object's
    y axis is used instead.
    """
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    if abs(np.dot(z, up / np.linalg.norm(up))) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_cam_to_obj = np.column_stack([x, y, z])
    return invert(to_homogeneous(R_cam_to_obj, eye))


# OpenCV camera axes -> OpenGL camera axes (y up, looking down -z).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def convex_outline(points: np.ndarray) -> np.ndarray:
    """(F,2) counter-clockwise corners of the convex hull of (N,2) ``points``."""
    from scipy.spatial import ConvexHull

    return points[ConvexHull(points).vertices]


def outlines_apart(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """Whether convex outlines ``a`` (F,2) and ``b`` (G,2), counter-clockwise, lie at least
    ``gap`` apart along the normal of some edge of either (the separating axis test)."""
    for outline in (a, b):
        edges = np.roll(outline, -1, axis=0) - outline
        normals = np.column_stack([edges[:, 1], -edges[:, 0]]) / np.linalg.norm(edges, axis=1, keepdims=True)
        along_a, along_b = a @ normals.T, b @ normals.T  # (F,E), (G,E)
        gaps = np.maximum(along_b.min(axis=0) - along_a.max(axis=0), along_a.min(axis=0) - along_b.max(axis=0))
        if (gaps >= gap).any():
            return True
    return False


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H,W,3) float64 camera-frame points (m) of an (H,W) depth map in metres (0 gives 0)."""
    h, w = depth.shape
    x, y = _ray_coordinates(K, np.arange(w), np.arange(h))
    z = depth.astype(np.float32)
    return np.stack(np.broadcast_arrays(z * x[None, :], z * y[:, None], z), axis=-1)


def backproject_pixels(depth: np.ndarray, K: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N,3) float64 `backproject` points at the pixels (rows, cols) (N,) only; the same numbers."""
    x, y = _ray_coordinates(K, cols, rows)
    z = depth.astype(np.float32, copy=False)[rows, cols]
    return np.column_stack([z * x, z * y, z])


def _ray_coordinates(K: np.ndarray, cols: np.ndarray, rows: np.ndarray, dtype=np.float64) -> tuple:
    """Normalised image coordinates x' = (u - cx) / fx (cols) and y' = (v - cy) / fy (rows), in
    ``dtype`` (pixel indices are taken as float32 first, as every caller always did)."""
    return ((np.asarray(cols).astype(np.float32) - dtype(K[0, 2])) / dtype(K[0, 0]),
            (np.asarray(rows).astype(np.float32) - dtype(K[1, 2])) / dtype(K[1, 1]))


def normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H,W,3) float32 unit surface normals of an (H,W) depth map (m), camera frame, facing the camera.

    From the depth gradient (central differences): for a pinhole camera the cross product
    of the surface's pixel derivatives is proportional to
    ``(fx dz/du, fy dz/dv, -(z + fx dz/du x' + fy dz/dv y'))`` with ``x' = (u - cx) / fx``
    and ``y' = (v - cy) / fy``. Where a neighbour has no reading the normal points back
    along the viewing ray.
    """
    return np.stack(normal_components(depth, K), axis=-1)


def normal_components(depth: np.ndarray, K: np.ndarray):
    """The three (H,W) float32 components (x, y, z) of `normals_from_depth`."""
    z = depth.astype(np.float32)
    h, w = z.shape
    fx, fy = np.float32(K[0, 0]), np.float32(K[1, 1])
    gu, gv = np.zeros_like(z), np.zeros_like(z)
    gu[:, 1:-1] = (z[:, 2:] - z[:, :-2]) * (0.5 * fx)
    gv[1:-1] = (z[2:] - z[:-2]) * (0.5 * fy)
    present = z > 0
    complete = np.zeros_like(present)
    complete[1:-1, 1:-1] = (present[1:-1, 1:-1] & present[1:-1, 2:] & present[1:-1, :-2]
                            & present[2:, 1:-1] & present[:-2, 1:-1])
    return _unit_normals(K, np.arange(w)[None, :], np.arange(h)[:, None], z, gu, gv, complete)


def normals_at(depth: np.ndarray, K: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N,3) float32 `normals_from_depth` at the pixels (rows, cols) (N,) only; the same numbers."""
    z = depth.astype(np.float32, copy=False)
    h, w = z.shape
    fx, fy = np.float32(K[0, 0]), np.float32(K[1, 1])
    interior = (rows >= 1) & (rows <= h - 2) & (cols >= 1) & (cols <= w - 2)
    left, right = z[rows, np.maximum(cols - 1, 0)], z[rows, np.minimum(cols + 1, w - 1)]
    up, down = z[np.maximum(rows - 1, 0), cols], z[np.minimum(rows + 1, h - 1), cols]
    centre = z[rows, cols]
    gu = np.where(interior, (right - left) * (0.5 * fx), np.float32(0))
    gv = np.where(interior, (down - up) * (0.5 * fy), np.float32(0))
    complete = interior & (centre > 0) & (left > 0) & (right > 0) & (up > 0) & (down > 0)
    return np.stack(_unit_normals(K, cols, rows, centre, gu, gv, complete), axis=-1)


def _unit_normals(K, cols, rows, z, gu, gv, complete):
    """Unit normal components (x, y, z) from the depth z, its pixel derivatives gu = fx dz/du and
    gv = fy dz/dv, and where the derivatives are ``complete``; pixels (cols, rows) broadcast."""
    x, y = _ray_coordinates(K, cols, rows, np.float32)
    nz = -(z + gu * x + gv * y)
    nx = np.where(complete, gu, -x)
    ny = np.where(complete, gv, -y)
    nz = np.where(complete, nz, np.float32(-1.0))
    scale = 1.0 / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), np.float32(1e-20))
    return nx * scale, ny * scale, nz * scale


def mask_extent(mask: np.ndarray):
    """(x_min, y_min, x_max, y_max) inclusive of the set pixels of an (H,W) bool mask; None when empty."""
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    if len(rows) == 0:
        return None
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


# The support plane of a depth map (`support_plane`).
PLANE_POINTS = 4000  # back-projected pixels at most
PLANE_TRIALS = 256  # RANSAC 3-point planes
PLANE_TOLERANCE = 0.01  # inlier distance, share of the median depth (1 cm at 1 m)
PLANE_MIN_SHARE = 0.3  # of the points on the plane for it to count
PLANE_MIN_POINTS = 200


def support_plane(depth: np.ndarray, K: np.ndarray, keep: np.ndarray, seed: int = 0):
    """(unit normal (3,), point (3,)) of the dominant plane of the (H,W) depth (m, 0 = no
    reading) at the (H,W) bool pixels ``keep``, camera frame, the normal towards the camera;
    None when the plane is not clear.

    At most PLANE_POINTS of the pixels are back-projected; a seeded RANSAC over PLANE_TRIALS
    3-point planes keeps the one with the most points within PLANE_TOLERANCE of the median
    depth, least squares (the smallest principal axis) refines it on those inliers twice. The
    plane is clear when it holds PLANE_MIN_SHARE of at least PLANE_MIN_POINTS points.
    """
    rows, cols = np.nonzero(keep & (depth > 0))
    if rows.size < PLANE_MIN_POINTS:
        return None
    rng = np.random.default_rng(seed)
    pick = rng.choice(rows.size, min(rows.size, PLANE_POINTS), replace=False)
    points = backproject_pixels(depth, K, rows[pick], cols[pick])
    tolerance = PLANE_TOLERANCE * float(np.median(points[:, 2]))
    a, b, c = (points[rng.integers(0, len(points), PLANE_TRIALS)] for _ in range(3))
    normals = np.cross(b - a, c - a)
    lengths = np.linalg.norm(normals, axis=1)
    normals, a = normals[lengths > 0] / lengths[lengths > 0, None], a[lengths > 0]
    support = (np.abs(points @ normals.T - (a * normals).sum(axis=1)) < tolerance).sum(axis=0)
    best = int(np.argmax(support))
    normal, origin = normals[best], a[best]
    for _ in range(2):
        inliers = points[np.abs((points - origin) @ normal) < tolerance]
        if len(inliers) < 3:
            return None
        origin = inliers.mean(axis=0)
        normal = np.linalg.svd(inliers - origin, full_matrices=False)[2][-1]
    share = np.mean(np.abs((points - origin) @ normal) < tolerance)
    if share < PLANE_MIN_SHARE or len(inliers) < PLANE_MIN_POINTS:
        return None
    return (normal if normal @ origin < 0 else -normal), origin

