"""Tests of kpgen.datasets.holefill (IP-Basic depth completion)."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest

from kpgen.datasets.holefill import BLURS, METHODS, fill_depth

LMO_FRAME = (
    Path(__file__).resolve().parent.parent.parent
    / "shared/assets/bop_lmo_mini/test/000002/depth/000003.png"
)
H, W = 480, 640
BOX = (slice(150, 300), slice(250, 420))  # rows, columns of the box face
BOX_DEPTH = 0.6  # m


# --------------------------------------------------------------------------- helpers


def plane_and_box() -> np.ndarray:
    """``(H, W) float32`` metres: a plane tilted in x and y (0.8 .. 1.2 m) and a box face in
    front of it at 0.6 m."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    depth = 0.8 + 0.3 * u / (W - 1) + 0.1 * v / (H - 1)
    depth[BOX] = BOX_DEPTH
    return depth.astype(np.float32)


def punch_holes(truth: np.ndarray, seed: int = 0) -> np.ndarray:
    """Sensor-like input: 1 mm noise, 20 % random single-pixel holes, 40 random small blobs,
    a horizontal stripe of 20 missing rows and a vertical stripe of 12 missing columns."""
    rng = np.random.default_rng(seed)
    depth = truth + rng.normal(0.0, 0.001, truth.shape).astype(np.float32)
    depth[rng.random(truth.shape) < 0.2] = 0
    for y, x in zip(rng.integers(0, H - 8, 40), rng.integers(0, W - 8, 40)):
        depth[y : y + rng.integers(2, 9), x : x + rng.integers(2, 9)] = 0
    depth[330:350, :] = 0
    depth[100:, 520:532] = 0
    return depth


def reachable_region(depth: np.ndarray) -> np.ndarray:
    """``(H, W) bool``: where a filler without extrapolation must leave no hole.

    The bounding rows and columns of the readings (the Kinect's registered depth has an empty
    band at the left border and an empty first row that no dilation has to bridge), and in
    each column only the pixels at or below its topmost reading: without extrapolation IP-Basic
    leaves the area above a column's topmost reading empty on purpose.
    """
    valid = depth > 0
    rows = np.flatnonzero(valid.any(axis=1))
    cols = np.flatnonzero(valid.any(axis=0))
    box = np.zeros_like(valid)
    box[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = True
    return box & np.logical_or.accumulate(valid, axis=0)


def load_lmo_frame() -> np.ndarray:
    """The LM-O Kinect frame as ``(480, 640) float32`` metres (uint16 mm, depth_scale 1.0)."""
    if not LMO_FRAME.exists():
        pytest.skip(f"real LM-O depth frame not present at {LMO_FRAME}")
    raw = cv2.imread(str(LMO_FRAME), cv2.IMREAD_UNCHANGED)
    assert raw is not None and raw.dtype == np.uint16 and raw.shape == (480, 640)
    return raw.astype(np.float32) / 1000.0


def assert_sane(out: np.ndarray, depth: np.ndarray) -> None:
    """Shape, dtype, no NaN, no negatives, nothing beyond the input's largest reading."""
    assert out.shape == depth.shape and out.dtype == np.float32
    assert np.isfinite(out).all()
    assert (out >= 0).all()
    assert out.max() <= depth.max() + 1e-6


def assert_filled_plausible(out, depth, truth, reach=20, tol=0.01):
    """Every filled value lies within ``tol`` m of the true depth range of the ``2 reach + 1``
    px window around it (dilations propagate values at most ``reach`` px here)."""
    k = np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)
    lo, hi = cv2.erode(truth, k), cv2.dilate(truth, k)
    filled = (depth == 0) & (out > 0)
    assert filled.any()
    assert (out[filled] >= lo[filled] - tol).all(), "a filled value is too near"
    assert (out[filled] <= hi[filled] + tol).all(), "a filled value is too far"


ALL_OPTIONS = list(itertools.product(METHODS, BLURS, (False, True)))


# --------------------------------------------------------------------------- (a) synthetic


@pytest.mark.parametrize("method,blur,extrapolate", ALL_OPTIONS)
def test_synthetic_holes_filled_with_plausible_values(method, blur, extrapolate):
    truth = plane_and_box()
    depth = punch_holes(truth)
    out = fill_depth(depth, method=method, blur=blur, extrapolate=extrapolate)
    assert_sane(out, depth)

    holes = depth == 0
    assert not (out[reachable_region(depth)] == 0).any(), "a hole inside the valid region stayed"

    # Plane and box interiors (away from the box silhouette, where the dilations grow the
    # foreground over the background): every filled value within 2 cm of the truth.
    edge = np.zeros((H, W), np.uint8)
    edge[BOX] = 1
    edge = cv2.morphologyEx(edge, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    far_from_edge = cv2.distanceTransform(1 - edge, cv2.DIST_L2, 5) > 25
    interior = holes & far_from_edge & (out > 0)
    error = np.abs(out - truth)[interior]
    assert interior.sum() > 0.15 * H * W
    assert error.max() < 0.02, f"filled value off by {error.max():.3f} m"

    # Near the silhouette a filled value must lie between the nearest and the farthest true
    # depth of its neighbourhood.
    assert_filled_plausible(out, depth, truth)

    # Readings move only as the filters move them.
    valid = depth > 0
    assert np.median(np.abs(out - depth)[valid]) < 0.003


@pytest.mark.parametrize("method,blur", list(itertools.product(METHODS, BLURS)))
def test_unreachable_holes_stay_empty(method, blur):
    truth = plane_and_box()
    depth = truth.copy()
    depth[140:340, 220:420] = 0  # 200 x 200 px: beyond the reach of every dilation
    depth[:40, :] = 0  # no readings in the top rows
    depth[240, 250] = truth[240, 250]  # a lone reading inside the big hole
    out = fill_depth(depth, method=method, blur=blur)
    assert (out[230:250, 310:330] == 0).all()
    # Readings next to a hole that is never filled are neither emptied nor pulled by the
    # blurs (a plain median or Gaussian would drag them towards the empty value); the lone
    # reading survives.
    valid = depth > 0
    assert (out[valid] > 0).all(), "a reading was emptied"
    assert np.abs(out - truth)[valid].max() < 0.01
    # Values filled next to the remaining holes are not pulled towards them either. The lone
    # reading travels farthest: up to 3 + 4 + 15 px of dilation plus 2 + 2 px of blur.
    assert_filled_plausible(out, depth, truth, reach=28)
    if method == "multiscale":  # no extrapolation: above each column's top reading stays 0
        assert (out[:25, :] == 0).all()


def test_extrapolation_extends_top_rows():
    depth = plane_and_box()
    depth[:40, :] = 0
    out = fill_depth(depth, method="multiscale", extrapolate=True)
    assert (out[:40, :] > 0).all()
    np.testing.assert_allclose(out[0, 100:540], out[45, 100:540], atol=0.01)


def test_all_holes_and_tiny_images():
    assert (fill_depth(np.zeros((48, 64), np.float32)) == 0).all()
    one = fill_depth(np.full((1, 1), 1.0, np.float32))
    np.testing.assert_allclose(one, 1.0, atol=1e-6)
    out = fill_depth(np.array([[0, 1.0, 0], [1.0, 0, 1.0]], np.float32), method="fast")
    assert (out > 0).all()


# --------------------------------------------------------------------------- (b) every option


@pytest.mark.parametrize("method,blur,extrapolate", ALL_OPTIONS)
def test_every_option_outputs_no_negative_or_nan(method, blur, extrapolate):
    rng = np.random.default_rng(1)
    depth = punch_holes(plane_and_box(), seed=2)
    depth[:, 600:] = rng.uniform(2.9, 6.0, (H, 40)).astype(np.float32)  # around max_depth
    depth[rng.random((H, W)) < 0.3] = 0
    before = depth.copy()
    out = fill_depth(depth, method=method, blur=blur, extrapolate=extrapolate, max_depth=3.0)
    assert_sane(out, depth)
    np.testing.assert_array_equal(depth, before)  # the input is not modified
    again = fill_depth(depth, method=method, blur=blur, extrapolate=extrapolate, max_depth=3.0)
    np.testing.assert_array_equal(out, again)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_float_dtypes_accepted(dtype):
    depth = punch_holes(plane_and_box()).astype(dtype)
    out = fill_depth(depth)
    assert out.dtype == np.float32 and (out >= 0).all()


# --------------------------------------------------------------------------- (c) far depth


@pytest.mark.parametrize("method,blur,extrapolate", ALL_OPTIONS)
def test_far_depth_kept_unchanged(method, blur, extrapolate):
    max_depth = 3.0
    truth = plane_and_box()
    truth[:, 400:] = np.linspace(3.2, 6.0, W - 400, dtype=np.float32)  # beyond max_depth
    truth[:, 340:370] = 2.95  # just below max_depth: IP-Basic's 0.1 m blind band
    truth[:, 370:400] = max_depth  # exactly max_depth is a reading, not far depth
    depth = punch_holes(truth, seed=3)
    depth[:, 370:] = truth[:, 370:] * (depth[:, 370:] > 0)  # exact values (no noise), holes
    out = fill_depth(depth, method=method, blur=blur, extrapolate=extrapolate, max_depth=max_depth)
    assert_sane(out, depth)

    far = depth > max_depth
    np.testing.assert_array_equal(out[far], depth[far])

    # Readings in (max_depth - 0.1, max_depth] survive and stay plausible.
    for cols, value in ((slice(345, 365), 2.95), (slice(375, 395), max_depth)):
        assert (np.abs(out[20:320, cols] - value) < 0.01).all(), value
    # Filled values never come from the excluded far readings.
    filled = (depth == 0) & (out > 0)
    assert (out[filled] <= max_depth).all()


def test_far_depth_on_real_frame():
    depth = load_lmo_frame()
    max_depth = 1.2  # puts about a third of this frame's readings beyond it
    far = depth > max_depth
    assert far.mean() > 0.1
    out = fill_depth(depth, max_depth=max_depth)
    assert_sane(out, depth)
    np.testing.assert_array_equal(out[far], depth[far])
    near = (depth > 0) & ~far
    assert (out[near] > 0).all() and (out[near] <= max_depth).all()


# --------------------------------------------------------------------------- (d) real frame


@pytest.mark.parametrize("method", METHODS)
def test_real_kinect_frame(method):
    depth = load_lmo_frame()
    out = fill_depth(depth, method=method)
    assert_sane(out, depth)

    # The frame's readings (0.88 .. 1.80 m) are all below max_depth = 3 m, so there is no far
    # area to exclude here; the region excludes the empty left band and the first row (see
    # reachable_region), which no dilation of the paper has to bridge without extrapolation.
    region = reachable_region(depth)
    assert region.mean() > 0.95
    holes_left = int((out[region] == 0).sum())
    assert holes_left == 0, f"{holes_left} holes left inside the valid region"

    valid = depth > 0
    change = np.abs(out - depth)[valid]
    assert np.median(change) < 0.01, f"median change of readings {np.median(change):.4f} m"
    # Filled values lie within the depth range of the frame.
    filled = ~valid & (out > 0)
    assert out[filled].min() >= depth[valid].min() - 1e-6
    assert out[filled].max() <= depth[valid].max() + 1e-6


def test_real_kinect_frame_extrapolated_has_no_hole():
    depth = load_lmo_frame()
    out = fill_depth(depth, extrapolate=True)
    rows, cols = np.flatnonzero((depth > 0).any(1)), np.flatnonzero((depth > 0).any(0))
    assert (out[: rows[-1] + 1, cols[0] : cols[-1] + 1] > 0).all()


# --------------------------------------------------------------------------- (e) bad input


@pytest.mark.parametrize(
    "depth,match",
    [
        (np.ones((4, 4, 1), np.float32), "2-D"),
        (np.ones(16, np.float32), "2-D"),
        (np.zeros((0, 5), np.float32), "empty"),
        (np.ones((4, 4), np.uint16), "floating"),
        (np.ones((4, 4), np.int32), "floating"),
        (np.ones((4, 4), bool), "floating"),
        (np.array([[1.0, np.nan]], np.float32), "finite"),
        (np.array([[1.0, np.inf]], np.float32), "finite"),
        (np.array([[1.0, -0.5]], np.float32), ">= 0"),
    ],
)
def test_bad_depth_raises(depth, match):
    with pytest.raises(ValueError, match=match):
        fill_depth(depth)


def test_bad_options_raise():
    depth = plane_and_box()
    with pytest.raises(ValueError, match="method must be one of.*fast.*multiscale"):
        fill_depth(depth, method="nearest")
    with pytest.raises(ValueError, match="blur must be one of.*bilateral.*gaussian"):
        fill_depth(depth, blur="box")
    for bad in (0.0, -1.0, float("nan"), float("inf"), "3", None, True):
        with pytest.raises(ValueError, match="max_depth"):
            fill_depth(depth, max_depth=bad)
