"""CameraKNN against brute force, on point sets built to stress its image-block bound."""

import numpy as np
import pytest

from kpgen.model.data.camera_knn import CameraKNN

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
WIDE = np.array([[160.0, 0.0, 320.0], [0.0, 160.0, 240.0], [0.0, 0.0, 1.0]])  # about 126 degrees across
ANAMORPHIC = np.array([[300.0, 0.0, 100.0], [0.0, 900.0, 400.0], [0.0, 0.0, 1.0]])  # fx != fy, off-centre


def backprojected(K, depth_of, count, rng, u_range=(0, 640), v_range=(0, 480)):
    """(count,3) points on the rays of random pixels, at depths ``depth_of(u, v)``."""
    u, v = rng.uniform(*u_range, count), rng.uniform(*v_range, count)
    z = depth_of(u, v)
    return np.column_stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])


def steps(u, v):
    """A table at 1.2 m, a box face at 0.6 m and a grazing ramp: depth discontinuities."""
    z = np.full_like(u, 1.2)
    z[(u > 200) & (u < 420) & (v > 150) & (v < 330)] = 0.6
    ramp = u < 120
    z[ramp] = 0.3 + 0.02 * u[ramp]
    return z


def brute_distances(queries, points, k):
    d = np.sqrt(((queries[:, None, :] - points[None, :, :]) ** 2).sum(-1))
    return np.sort(d, axis=1)[:, :k]


def assert_exact(queries, points, idx, k):
    """idx (Q,k) names the k nearest points of each query: its distances are the k smallest."""
    got = np.linalg.norm(queries[:, None, :] - points[idx], axis=-1)
    np.testing.assert_allclose(got, brute_distances(queries, points, k), rtol=0, atol=1e-12)
    if len(points) >= k:
        assert all(len(set(row)) == k for row in idx.tolist())  # no point twice


@pytest.mark.parametrize("camera", [K, WIDE, ANAMORPHIC], ids=["linemod", "wide", "anamorphic"])
@pytest.mark.parametrize("n_points", [3, 40, 700, 5000])
@pytest.mark.parametrize("k", [1, 16])
def test_equals_brute_force(camera, n_points, k):
    rng = np.random.default_rng(n_points + k)
    points = backprojected(camera, steps, n_points, rng)
    queries = np.vstack([points[:300], backprojected(camera, steps, 600, rng)])
    idx = CameraKNN(points, camera).query(queries, k)
    assert idx.shape == (len(queries), k) and idx.dtype == np.int64
    if n_points >= k:
        assert_exact(queries, points, idx, k)
    else:  # fewer points than k: all of them, nearest first, then again (wrap)
        assert_exact(queries, points, idx[:, :n_points], n_points)
        np.testing.assert_array_equal(idx[:, n_points:], idx[:, np.arange(n_points, k) % n_points])


def test_queries_far_from_the_points_in_the_image_and_in_depth():
    rng = np.random.default_rng(1)
    points = backprojected(K, steps, 400, rng, u_range=(0, 200), v_range=(0, 150))  # top-left corner
    queries = np.vstack([backprojected(K, lambda u, v: np.full_like(u, 4.0), 300, rng, (400, 640), (300, 480)),
                         backprojected(K, lambda u, v: np.full_like(u, 0.05), 300, rng)])
    for k in (1, 16):
        assert_exact(queries, points, CameraKNN(points, K).query(queries, k), k)


def test_two_clusters_far_apart_in_the_image():
    rng = np.random.default_rng(4)
    left = backprojected(K, steps, 300, rng, u_range=(0, 5), v_range=(0, 480))
    right = backprojected(K, steps, 300, rng, u_range=(635, 640), v_range=(0, 480))
    points = np.vstack([left, right])
    queries = backprojected(K, lambda u, v: np.full_like(u, 0.2), 400, rng, u_range=(200, 440))
    for per_block in (0.05, 2.0):  # many empty blocks between the clusters, or few
        knn = CameraKNN(points, K, per_block)
        for k in (1, 16):
            assert_exact(queries, points, knn.query(queries, k), k)


def test_k_distinct_points_even_when_every_distance_ties():
    """A query so far away that all distances round to one value and the bound overflows, in
    front of a nearly empty part of the image (a cluster in one corner, two points elsewhere)."""
    rng = np.random.default_rng(5)
    points = np.vstack([backprojected(K, steps, 498, rng, (0, 100), (0, 100)),
                        backprojected(K, steps, 2, rng, (300, 320), (240, 250))])
    query = backprojected(K, lambda u, v: np.full_like(u, 1e160), 1, rng, (310, 311), (245, 246))
    idx = CameraKNN(points, K).query(query, 16)
    assert len(set(idx[0].tolist())) == 16


def test_duplicate_points_and_self_queries():
    rng = np.random.default_rng(2)
    points = np.repeat(backprojected(K, steps, 300, rng), 3, axis=0)  # every point three times
    idx = CameraKNN(points, K).query(points, 16)
    assert_exact(points, points, idx, 16)
    assert (np.linalg.norm(points[idx[:, :3]] - points[:, None], axis=-1) == 0).all()


def test_pixel_queries_equal_brute_force_in_the_image_plane():
    rng = np.random.default_rng(3)
    points = backprojected(K, steps, 900, rng)
    knn = CameraKNN(points, K)
    uv = np.column_stack([K[0, 0] * points[:, 0] / points[:, 2] + K[0, 2],
                          K[1, 1] * points[:, 1] / points[:, 2] + K[1, 2]])
    pixels = np.column_stack([rng.integers(-50, 690, 700), rng.integers(-50, 530, 700)]).astype(float)
    for k in (1, 16):
        assert_exact(pixels, uv, knn.query_pixels(pixels, k), k)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="at least one point"):
        CameraKNN(np.zeros((0, 3)), K)
    with pytest.raises(ValueError, match="in front of the camera"):
        CameraKNN(np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 0.0]]), K)
    with pytest.raises(ValueError, match="finite"):
        CameraKNN(np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]]), K)
    for bad_K in (np.diag([-500.0, 500.0, 1.0]), np.diag([500.0, np.nan, 1.0])):
        with pytest.raises(ValueError, match="positive focal lengths"):
            CameraKNN(np.array([[0.0, 0.0, 1.0]]), bad_K)
    with pytest.raises(ValueError, match="per_block"):
        CameraKNN(np.array([[0.0, 0.0, 1.0]]), K, per_block=0.0)
    knn = CameraKNN(np.array([[0.0, 0.0, 1.0]]), K)
    with pytest.raises(ValueError, match="in front of the camera"):
        knn.query(np.array([[0.0, 0.0, -1.0]]), 1)
    with pytest.raises(ValueError, match="finite"):
        knn.query_pixels(np.array([[np.inf, 3.0]]), 1)
    with pytest.raises(ValueError, match="k must be"):
        knn.query(np.array([[0.0, 0.0, 1.0]]), 0)
