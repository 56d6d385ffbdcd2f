"""Exact lifting of image points onto the surface, and visibility."""

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from kpgen.geometry import intrinsics, project, to_homogeneous
from kpgen.keypoints.lift import SurfaceCaster
from kpgen.mesh import model_from_trimesh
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


def _model(mesh, name="part"):
    return model_from_trimesh(mesh, name)


def _brute_force_depth(triangles, origins, directions):
    """(N,) nearest hit parameter along each ray (origin + s direction) over all (F,3,3)
    triangles: the plane's hit, kept where it lies on the inner side of all three edges."""
    v0, v1, v2 = (triangles[:, i][None] for i in range(3))
    normal = np.cross(v1 - v0, v2 - v0)
    o, d = origins[:, None], directions[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.einsum("nfk,nfk->nf", v0 - o, normal) / np.einsum("nfk,nfk->nf", np.broadcast_to(d, (len(o), *normal.shape[1:])), normal)
    hit = o + s[..., None] * d
    inside = np.ones(s.shape, dtype=bool)
    for a, b in ((v0, v1), (v1, v2), (v2, v0)):
        inside &= np.einsum("nfk,nfk->nf", np.cross(b - a, hit - a), normal) >= -1e-18
    return np.where(inside & (s > 0), s, np.inf).min(axis=1)


def test_a_lifted_point_lies_on_its_face_plane_to_float64_precision(tmp_path):
    model = box_model(tmp_path)
    caster = SurfaceCaster(model)
    pose = _cube_pose()
    truth = _front_face_points(np.random.default_rng(2), 100)
    uv, _ = project(K, pose, truth)
    lifted, valid = caster.lift(K, pose, uv)
    assert valid.all()
    # Each lifted point has one coordinate on a face plane, x, y or z = +-h, where h is 0.1 as
    # the PLY stores it (float32: 0.1 + 1.5e-9): off by float64 rounding only.
    half = np.abs(model.vertices).max()
    assert half != 0.1 and np.abs(np.abs(lifted).max(axis=1) - half).max() < 1e-15
    assert np.abs(lifted - truth).max() < 1e-7  # truth lies on 0.1 itself, the faces 1.5e-9 beyond


def test_depth_of_a_tilted_plane_is_the_analytic_ray_plane_depth():
    # A 40 cm square at 0.5 m, turned 50 degrees about y: depth z = d / (n . ray) per pixel.
    square = trimesh.creation.box(extents=(0.4, 0.4, 1e-9))
    square.vertices[:, 2] = 0.0
    model = _model(square)
    pose = to_homogeneous(Rotation.from_euler("y", 50, degrees=True).as_matrix(), [0.0, 0.0, 0.5])
    depth = SurfaceCaster(model).depth_map(K, pose, 640, 480)
    normal, d = pose[:3, 2], pose[:3, 2] @ pose[:3, 3]
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    analytic = d / (rays @ normal)
    local = (rays * analytic[..., None] - pose[:3, 3]) @ pose[:3, :3]  # the ray's point on the plane
    inside = np.all(np.abs(local[..., :2]) < 0.2 - 1e-6, axis=-1)
    outside = np.any(np.abs(local[..., :2]) > 0.2 + 1e-6, axis=-1)
    assert inside.sum() > 10000 and outside.sum() > 10000
    assert np.abs(depth[inside] - analytic[inside]).max() < 1e-6  # float32 output rounding
    assert (depth[outside] == 0).all()
    exact = SurfaceCaster(model).depth_at(K, pose, np.column_stack([u[inside], v[inside]]))
    assert np.abs(exact - analytic[inside]).max() < 1e-13


def test_rays_through_shared_corners_and_edges_never_leak_through_a_closed_mesh():
    sphere = _model(trimesh.creation.icosphere(subdivisions=3, radius=0.1))
    caster = SurfaceCaster(sphere)
    pose = to_homogeneous(Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), [0, 0, 0.6])
    edges = sphere.vertices[sphere.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)]
    targets = np.vstack([sphere.vertices, edges.mean(axis=1)])
    uv, z = project(K, pose, targets)
    camera_frame = targets @ pose[:3, :3].T + pose[:3, 3]
    # Targets on the cap the camera sees (outward normal towards it): the first hit is the target.
    front = np.einsum("ij,ij->i", camera_frame - pose[:3, 3], camera_frame) < -1e-3
    depth = caster.depth_at(K, pose, uv[front])
    assert np.isfinite(depth).all()
    assert np.abs(depth - z[front]).max() < 1e-12


def test_triangles_across_the_camera_plane_are_hit_from_inside_a_room():
    # Camera at the centre of a 2 m room looking at +z: every ray within 45 degrees meets the
    # far wall at depth 1; the four side walls straddle the camera plane and are hit beyond.
    room = _model(trimesh.creation.box(extents=(2.0, 2.0, 2.0)))
    caster = SurfaceCaster(room)
    camera = intrinsics(200.0, 200.0, 99.5, 99.5)
    depth = caster.depth_map(camera, np.eye(4), 200, 200)
    assert np.abs(depth - 1.0).max() < 1e-6
    aside = caster.depth_at(camera, np.eye(4), np.array([[-400.0, 99.5]]))  # 68 degrees to the left
    assert abs(aside[0] - 200.0 / 499.5) < 1e-12  # meets the side wall x = -1 at z = 1 / 2.4975


def test_a_mixed_part_matches_an_independent_ray_caster():
    # Large flat faces beside fine ones (a CAD-like plate with a cylinder boss), from several
    # sides: the first hit agrees with a brute-force caster of another method (every ray
    # against every triangle, object frame: plane hit, then same-side tests on the edges).
    plate = trimesh.creation.box(extents=(0.2, 0.12, 0.01))
    boss = trimesh.creation.cylinder(radius=0.02, height=0.05, sections=96)
    boss.apply_translation([0.05, 0.0, 0.03])
    part = trimesh.util.concatenate([plate, boss])
    caster = SurfaceCaster(_model(part))
    rng = np.random.default_rng(3)
    for angles in ([0, 0, 0], [60, 10, 0], [-120, 30, 45], [170, -20, 80]):
        pose = to_homogeneous(Rotation.from_euler("xyz", angles, degrees=True).as_matrix(), [0.0, 0.0, 0.5])
        uv = rng.uniform([200, 120], [440, 360], (1500, 2))
        depth = caster.depth_at(K, pose, uv)
        cam_to_obj = np.linalg.inv(pose)
        directions = np.column_stack([(uv - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(uv))]) @ cam_to_obj[:3, :3].T
        origins = np.broadcast_to(cam_to_obj[:3, 3], directions.shape)
        expected = _brute_force_depth(part.vertices[part.faces], origins, directions)
        assert (np.isfinite(depth) == np.isfinite(expected)).mean() > 0.998  # grazing silhouette rays aside
        both = np.isfinite(depth) & np.isfinite(expected)
        assert both.sum() > 500 and np.abs(depth[both] - expected[both]).max() < 1e-9


def test_a_large_mesh_casts_with_open3d_and_agrees_with_the_numpy_caster(monkeypatch):
    import kpgen.keypoints.lift

    sphere = _model(trimesh.creation.icosphere(subdivisions=4, radius=0.1))  # 5120 triangles
    pose = to_homogeneous(Rotation.from_euler("xyz", [30, -10, 5], degrees=True).as_matrix(), [0, 0, 0.5])
    uv = np.random.default_rng(4).uniform(150, 490, (3000, 2))
    exact = SurfaceCaster(sphere).depth_at(K, pose, uv)
    monkeypatch.setattr(kpgen.keypoints.lift, "OPEN3D_ABOVE_FACES", 5000)
    large = SurfaceCaster(sphere)
    assert large._bvh is not None
    bvh = large.depth_at(K, pose, uv)
    assert (np.isfinite(exact) == np.isfinite(bvh)).mean() > 0.999 and np.isfinite(exact).sum() > 1000
    both = np.isfinite(exact) & np.isfinite(bvh)
    assert np.abs(exact[both] - bvh[both]).max() < 1e-5  # open3d's float32
