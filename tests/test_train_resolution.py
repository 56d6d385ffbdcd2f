"""The training resolution (`kpgen.model.data.pipeline.fit_frame`) against the renderer: a
frame downscaled or cropped, with its intrinsics, must show what a camera with those
intrinsics sees at the new size (the ground-truth pose projects onto the resized masks)."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpgen.geometry import intrinsics, project, to_homogeneous
from kpgen.mesh import sample_surface
from kpgen.model.data.pipeline import (InputConfig, crop_origin, fit_frame, frame_inputs, nearest_sources,
                                       scaled_intrinsics)
from meshes import box_model

K = intrinsics(400.0, 410.0, 122.8, 93.4)  # a principal point off the centre, off the pixel grid
W, H = 240, 192
POSE = to_homogeneous(Rotation.from_euler("xyz", [30, -40, 15], degrees=True).as_matrix(), [0.03, -0.02, 1.0])


@pytest.fixture(scope="module")
def scene(renderer, tmp_path_factory):
    """(model, rgb, depth, instance) of one box at POSE, rendered at W x H with K."""
    model = box_model(tmp_path_factory.mktemp("box"), extents=(0.2, 0.12, 0.16))
    result = renderer.render([(model, POSE)], K, W, H)
    return model, result.rgb, result.depth, result.instance


def mismatches(a, b) -> int:
    return int(((a > 0) != (b > 0)).sum())


def test_nearest_sources_take_the_pixel_under_each_new_centre():
    assert nearest_sources(240, 80).tolist() == list(range(1, 240, 3))  # 3x: exactly the middle pixel
    assert nearest_sources(160, 80).tolist() == list(range(1, 160, 2))  # 2x: of the two, the lower one
    assert nearest_sources(7, 7).tolist() == list(range(7))


def test_a_downscaled_frame_is_what_the_scaled_camera_sees(renderer, scene):
    model, rgb, depth, instance = scene
    small_rgb, small_depth, small_instance, K_small = fit_frame(rgb, depth, instance, K,
                                                                InputConfig(resolution=(64, 80)))
    assert small_rgb.shape == (64, 80, 3) and small_depth.shape == small_instance.shape == (64, 80)
    # 3x down: each new pixel centre is an old one, so a render at K' sees exactly the same rays.
    direct_instance, direct_depth = renderer.render_masks([(model, POSE)], K_small, 80, 64)
    assert direct_instance.sum() > 300 and mismatches(small_instance, direct_instance) <= 2
    both = (small_depth > 0) & (direct_depth > 0)
    assert np.abs(small_depth[both] - direct_depth[both]).max() < 1e-4
    # Scaling K without the half-pixel term puts the silhouette a third of a pixel off.
    naive = np.diag([1 / 3, 1 / 3, 1.0]) @ K
    assert mismatches(small_instance, renderer.render_masks([(model, POSE)], naive, 80, 64)[0]) >= 10
    # The model's surface projects with K' onto the resized mask.
    uv, _ = project(K_small, POSE, sample_surface(model, 4000, np.random.default_rng(0)))
    cols, rows = np.rint(uv).astype(int).T
    assert small_instance[rows, cols].mean() > 0.95  # the misses: points within half a pixel of the outline
    assert cv2.dilate(small_instance, np.ones((3, 3), np.uint8))[rows, cols].all()
    # Colour is averaged over 3x3 blocks (cv2.INTER_AREA), centred on the same pixels.
    blocks = rgb.reshape(64, 3, 80, 3, 3).astype(float).mean(axis=(1, 3))
    assert np.abs(small_rgb - blocks).max() <= 1


def test_a_halved_frame_keeps_its_masks_on_the_projection(renderer, scene):
    model, rgb, depth, instance = scene
    _, _, small_instance, K_small = fit_frame(rgb, depth, instance, K, InputConfig(resolution=(96, 120)))
    np.testing.assert_allclose(K_small[:2, 2], (K[:2, 2] + 0.5) / 2 - 0.5)
    direct = renderer.render_masks([(model, POSE)], K_small, 120, 96)[0]
    iou = ((small_instance > 0) & (direct > 0)).sum() / ((small_instance > 0) | (direct > 0)).sum()
    assert iou > 0.95
    uv, _ = project(K_small, POSE, sample_surface(model, 4000, np.random.default_rng(1)))
    cols, rows = np.rint(uv).astype(int).T
    assert cv2.dilate(small_instance, np.ones((3, 3), np.uint8))[rows, cols].all()


def test_a_crop_is_what_the_shifted_camera_sees_and_holds_the_instances(renderer, scene):
    model, rgb, depth, instance = scene
    config = InputConfig(resolution=(64, 80), resize="crop")
    crop_rgb, crop_depth, crop_instance, K_crop = fit_frame(rgb, depth, instance, K, config)
    top, left = crop_origin(instance, (64, 80), (H, W))
    np.testing.assert_array_equal(crop_instance, instance[top:top + 64, left:left + 80])
    np.testing.assert_allclose(K_crop[:2, 2], K[:2, 2] - (left, top))
    direct_instance, direct_depth = renderer.render_masks([(model, POSE)], K_crop, 80, 64)
    assert mismatches(crop_instance, direct_instance) == 0
    np.testing.assert_allclose(crop_depth, direct_depth, atol=1e-5)
    rows, cols = np.nonzero(instance)
    centre = np.array([(rows.min() + rows.max()) // 2, (cols.min() + cols.max()) // 2])
    assert np.all(np.abs(centre - (top + 32, left + 40)) <= 1)
    # Training crops: seeded, anywhere inside the frame that keeps the instances' centre in view.
    random = InputConfig(resolution=(64, 80), resize="crop", random_crop=True)
    origins = [crop_origin(instance, (64, 80), (H, W), np.random.default_rng(s)) for s in range(30)]
    assert origins[:5] == [crop_origin(instance, (64, 80), (H, W), np.random.default_rng(s)) for s in range(5)]
    assert len(set(origins)) > 10
    for top, left in origins:
        assert 0 <= top <= H - 64 and 0 <= left <= W - 80
        assert top <= centre[0] < top + 64 and left <= centre[1] < left + 80
    assert fit_frame(rgb, depth, instance, K, random, np.random.default_rng(4))[0].shape == (64, 80, 3)


def test_frame_inputs_downscale_as_training_did_and_keep_whole_frames_of_a_crop_trained_network(scene):
    _, rgb, depth, _ = scene
    small = frame_inputs(rgb, depth, K, InputConfig(n_points=256, resolution=(64, 80)), rng=0)
    assert small["rgb"].shape == (3, 64, 80)
    np.testing.assert_allclose(small["K"], scaled_intrinsics(K.astype(np.float32), 1 / 3, 1 / 3), rtol=1e-6)
    whole = frame_inputs(rgb, depth, K, InputConfig(n_points=256, resolution=(64, 80), resize="crop"), rng=0)
    assert whole["rgb"].shape == (3, H, W)
    with pytest.raises(ValueError, match="smaller than the resolution"):
        frame_inputs(rgb, depth, K, InputConfig(n_points=256, resolution=(240, 320)), name="frame")
