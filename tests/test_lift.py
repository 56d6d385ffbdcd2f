"""Exact lifting of image points onto the surface, and visibility."""

import numpy as np
from scipy.spatial.transform import Rotation

from kpgen.geometry import intrinsics, project, to_homogeneous
from kpgen.lift import SurfaceCaster
from meshes import box_model

K = intrinsics(600.0, 600.0, 319.5, 239.5)


def _cube_pose():
    return to_homogeneous(Rotation.from_euler("xyz", [20, -35, 10], degrees=True).as_matrix(), [0.03, -0.02, 0.8])


def _front_face_points(rng, count):
    """Points on the cube faces that face the camera, away from the face edges (object frame)."""
    R = _cube_pose()[:3, :3]
    points = []
    for axis in range(3):
        for sign in (-1, 1):
            if (R @ (sign * np.eye(3)[axis]))[2] < -0.2:  # outward normal turned towards the camera
                p = rng.uniform(-0.08, 0.08, (count, 3))
                p[:, axis] = sign * 0.1
                points.append(p)
    return np.vstack(points)


def test_lifting_on_a_cube_at_a_known_pose_returns_the_surface_point(tmp_path):
    caster = SurfaceCaster(box_model(tmp_path))
    pose = _cube_pose()
    truth = _front_face_points(np.random.default_rng(0), 200)
    uv, _ = project(K, pose, truth)
    lifted, valid = caster.lift(K, pose, uv)
    assert valid.all()
    assert np.abs(lifted - truth).max() < 1e-4  # within 0.1 mm


def test_lifting_rejects_silhouette_edges_and_misses(tmp_path):
    caster = SurfaceCaster(box_model(tmp_path))
    pose = _cube_pose()
    depth = caster.depth_map(K, pose, 640, 480)
    inside = depth > 0
    # Pixels on the object whose right or lower neighbour is background: a depth discontinuity.
    edge = inside & (~np.roll(inside, -1, axis=1) | ~np.roll(inside, -1, axis=0))
    v, u = np.nonzero(edge)
    _, valid = caster.lift(K, pose, np.column_stack([u, v]).astype(float))
    assert valid.mean() < 0.05
    _, valid = caster.lift(K, pose, np.array([[2.0, 2.0]]))
    assert not valid[0]


def test_lifting_keeps_points_on_steep_but_smooth_faces(tmp_path):
    caster = SurfaceCaster(box_model(tmp_path))
    pose = to_homogeneous(Rotation.from_euler("y", 75, degrees=True).as_matrix(), [0, 0, 0.8])
    R = pose[:3, :3]
    truth = np.random.default_rng(1).uniform(-0.08, 0.08, (100, 3))
    axis = int(np.argmin([min((R @ (s * np.eye(3)[a]))[2] for s in (-1, 1)) for a in range(3)]))
    sign = -1 if (R @ np.eye(3)[axis])[2] > 0 else 1
    truth[:, axis] = sign * 0.1
    uv, _ = project(K, pose, truth)
    lifted, valid = caster.lift(K, pose, uv)
    assert valid.mean() > 0.95
    assert np.abs(lifted[valid] - truth[valid]).max() < 1e-4


def test_visibility_separates_front_and_back_faces(tmp_path):
    caster = SurfaceCaster(box_model(tmp_path))
    pose = to_homogeneous(np.eye(3), [0, 0, 1.0])
    front, back = np.array([[0.01, 0.02, -0.1]]), np.array([[0.01, 0.02, 0.1]])
    visible, _ = caster.visible(K, pose, np.vstack([front, back]), 640, 480)
    assert visible.tolist() == [True, False]
    far_off = to_homogeneous(np.eye(3), [5.0, 0, 1.0])
    assert not caster.visible(K, far_off, front, 640, 480)[0][0]
