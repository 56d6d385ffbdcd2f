"""Analytic checks of camera geometry, viewpoint sampling and farthest point sampling."""

import numpy as np
import pytest

from kpgen.geometry import (backproject, backproject_pixels, intrinsics, invert, look_at, normals_at,
                            normals_from_depth, pixel_rays, project, to_homogeneous)
from kpgen.keypoints.fps import farthest_point_sampling
from kpgen.keypoints.viewpoints import fibonacci_sphere, fill_distance, latlon_grid, view_poses


def test_known_point_projects_where_the_pinhole_model_says():
    K = intrinsics(500.0, 400.0, 320.0, 240.0)
    T = to_homogeneous(np.eye(3), [0.1, -0.2, 2.0])
    uv, z = project(K, T, np.array([[0.1, 0.2, 0.0]]))
    # camera point (0.2, 0.0, 2.0): u = 500 * 0.1 + 320, v = 400 * 0 + 240
    np.testing.assert_allclose(uv[0], [370.0, 240.0])
    assert z[0] == pytest.approx(2.0)


def test_pixel_rays_invert_projection():
    K = intrinsics(572.4, 573.6, 325.3, 242.0)
    points = np.random.default_rng(0).uniform([-0.3, -0.3, 0.5], [0.3, 0.3, 2.0], (50, 3))
    uv, z = project(K, np.eye(4), points)
    np.testing.assert_allclose(pixel_rays(K, uv) * z[:, None], points, atol=1e-12)


def tilted_plane_depth(K, shape=(60, 80)):
    """Depth (m) of the plane n . X = 0.8 (n tilted 30 degrees about x) at every pixel, and n
    oriented towards the camera."""
    h, w = shape
    n = np.array([0.0, np.sin(np.pi / 6), np.cos(np.pi / 6)])
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    return (0.8 / (rays @ n)).astype(np.float32), -n


def test_backprojected_pixels_lie_on_their_plane_and_project_back():
    K = intrinsics(80.0, 82.0, 40.5, 29.5)
    depth, normal = tilted_plane_depth(K)
    points = backproject(depth, K).reshape(-1, 3)
    np.testing.assert_allclose(points @ -normal, 0.8, rtol=1e-6)
    uv, _ = project(K, np.eye(4), points)
    v, u = np.divmod(np.arange(depth.size), depth.shape[1])
    np.testing.assert_allclose(uv, np.column_stack([u, v]), atol=1e-4)


def test_plane_normals_and_the_per_pixel_variants_equal_the_full_maps():
    K = intrinsics(80.0, 82.0, 40.5, 29.5)
    depth, normal = tilted_plane_depth(K)
    full = normals_from_depth(depth, K)
    np.testing.assert_allclose(full[1:-1, 1:-1] @ normal, 1.0, atol=1e-4)  # interior: the plane's normal
    depth[20:25, 30:50] = 0  # a hole: its border pixels fall back to the viewing ray
    rng = np.random.default_rng(0)
    rows = np.concatenate([rng.integers(0, 60, 400), [0, 59, 22, 19, 25]])
    cols = np.concatenate([rng.integers(0, 80, 400), [7, 79, 0, 40, 40]])
    np.testing.assert_array_equal(backproject_pixels(depth, K, rows, cols), backproject(depth, K)[rows, cols])
    np.testing.assert_array_equal(normals_at(depth, K, rows, cols), normals_from_depth(depth, K)[rows, cols])


def test_look_at_points_the_optical_axis_at_the_target_with_image_up_along_up():
    eye, target = np.array([1.0, 2.0, 0.5]), np.array([0.1, -0.1, 0.0])
    T = look_at(eye, target, up=(0, 0, 1))
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    cam_target = T[:3, :3] @ target + T[:3, 3]
    np.testing.assert_allclose(cam_target[:2], 0.0, atol=1e-12)
    assert cam_target[2] == pytest.approx(np.linalg.norm(target - eye))
    above = T[:3, :3] @ (target + [0, 0, 0.1]) + T[:3, 3]
    assert above[1] < 0  # OpenCV y points down, so world "up" is negative y


def test_look_at_straight_down_the_up_axis_is_well_defined():
    T = look_at([0, 0, 2.0], [0, 0, 0])
    assert np.all(np.isfinite(T))
    np.testing.assert_allclose((T[:3, :3] @ [0, 0, 0] + T[:3, 3])[:2], 0, atol=1e-12)


def test_invert_is_the_inverse():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = to_homogeneous(q * np.sign(np.linalg.det(q)), rng.normal(size=3))
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)


def test_fibonacci_sphere_covers_the_whole_sphere_evenly():
    directions = fibonacci_sphere(200)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0)
    # Every direction on the sphere (including both poles) has a view within 15 degrees.
    probes = np.vstack([[0, 0, 1], [0, 0, -1], np.random.default_rng(0).normal(size=(2000, 3))])
    probes /= np.linalg.norm(probes, axis=1, keepdims=True)
    nearest = np.degrees(np.arccos(np.clip((probes @ directions.T).max(axis=1), -1, 1)))
    assert nearest.max() < 15.0
    # Equal-area: each hemisphere, and each of the 8 octants, holds its share.
    assert abs((directions[:, 2] < 0).sum() - 100) <= 1
    octant = (directions > 0) @ [1, 2, 4]
    assert np.all(np.abs(np.bincount(octant, minlength=8) - 25) <= 4)


def test_ffb6d_grid_never_sees_the_underside_but_fibonacci_does():
    assert latlon_grid().shape == (9, 3)
    assert np.all(latlon_grid()[:, 2] > 0)
    assert (fibonacci_sphere(64)[:, 2] < -0.5).sum() >= 10


def test_fill_distance_makes_a_sphere_span_the_requested_fraction():
    K = intrinsics(600, 600, 239.5, 239.5)
    radius = 0.1
    d = fill_distance(radius, K, (480, 480), 0.5)
    # The tangent cone of a sphere at distance d has half-angle asin(r/d).
    half_width_px = 600 * np.tan(np.arcsin(radius / d))
    assert 2 * half_width_px == pytest.approx(0.5 * 480)


def test_view_poses_put_the_target_on_the_optical_axis_at_the_distance():
    target = np.array([0.01, 0.02, 0.03])
    for T in view_poses(fibonacci_sphere(20), target, 0.7):
        np.testing.assert_allclose(T[:3, :3] @ target + T[:3, 3], [0, 0, 0.7], atol=1e-12)


def test_fps_picks_the_corners_of_a_square_grid_first():
    g = np.linspace(0, 1, 11)
    points = np.array([[x, y, 0.0] for x in g for y in g])
    chosen = points[farthest_point_sampling(points, 4, start="center")]
    corners = {(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)}
    assert {tuple(p[:2]) for p in chosen} == corners


def test_fps_maximises_the_minimum_distance_on_a_line():
    points = np.linspace(0, 1, 101)[:, None] * [1.0, 0.0, 0.0]
    chosen = np.sort(points[farthest_point_sampling(points, 3, start=0)][:, 0])
    np.testing.assert_allclose(chosen, [0.0, 0.5, 1.0])


def test_fps_is_deterministic_and_seeded_starts_differ():
    points = np.random.default_rng(3).normal(size=(500, 3))
    a = farthest_point_sampling(points, 10, start="random", rng=7)
    b = farthest_point_sampling(points, 10, start="random", rng=7)
    np.testing.assert_array_equal(a, b)
    assert len(set(a)) == 10
    c = farthest_point_sampling(points, 10, start="center")
    assert c[0] == np.argmax(np.linalg.norm(points - points.mean(0), axis=1))


def test_weighted_fps_avoids_zero_weight_outliers():
    rng = np.random.default_rng(4)
    points = np.vstack([rng.normal(size=(200, 3)) * 0.1, [[10.0, 0, 0], [-10.0, 0, 0]]])
    weights = np.r_[np.ones(200), 0.0, 0.0]
    chosen = farthest_point_sampling(points, 5, weights=weights)
    assert 200 not in chosen and 201 not in chosen
    assert {200, 201} <= set(farthest_point_sampling(points, 5))


def test_fps_rejects_impossible_requests():
    with pytest.raises(ValueError):
        farthest_point_sampling(np.zeros((3, 3)), 4)
    with pytest.raises(ValueError):
        farthest_point_sampling(np.zeros((3, 3)), 2, weights=[1, -1, 1])
