"""Tests of kpgen.datasets.synth.holefill (IP-Basic depth completion).

The literal methods ("ffb6d", "multiscale", "fast") are checked against values derived by hand
from the published code (kujason/ip_basic depth_map_utils.py; depth_map_utils_ycb.py of
PVN3D / FFB6D) and, on the real frames of ../shared/assets, against a second transcription of
the published multi-scale algorithm written here with other primitives (scipy.ndimage
morphology and median, a numpy bilateral, per-column loops). The scaled methods keep the tests
of their own contract (readings beyond max_depth untouched, no pull towards holes).
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
import scipy.io
from scipy import ndimage

from conftest import ASSETS, LMO, asset
from kpgen.datasets.synth.holefill import BLURS, DEFAULT_METHOD, KITTI, METHODS, YCB, fill_depth

LITERAL = ("ffb6d", "multiscale", "fast")
SCALED = ("multiscale-scaled", "fast-scaled")
H, W = 480, 640
BOX = (slice(150, 300), slice(250, 420))  # rows, columns of the box face
BOX_DEPTH = 0.6  # m
MAX_DEPTH = 3.0  # FFB6D's


def test_method_names():
    assert DEFAULT_METHOD == "ffb6d"
    assert set(METHODS) == set(LITERAL) | set(SCALED)
    assert (YCB.threshold, YCB.near_max, YCB.medium_max) == (0.01, 1.0, 2.0)
    assert (KITTI.threshold, KITTI.near_max, KITTI.medium_max) == (0.1, 15.0, 30.0)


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
    """``(H, W) bool``: where a scaled filler without extrapolation must leave no hole: inside
    the bounding rows and columns of the readings, at or below each column's topmost reading."""
    valid = depth > 0
    rows = np.flatnonzero(valid.any(axis=1))
    cols = np.flatnonzero(valid.any(axis=0))
    box = np.zeros_like(valid)
    box[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = True
    return box & np.logical_or.accumulate(valid, axis=0)


def read_depth(path, metres_per_unit: float) -> np.ndarray:
    """A uint16 depth PNG as ``(H, W) float32`` metres."""
    raw = cv2.imread(str(asset(path)), cv2.IMREAD_UNCHANGED)
    assert raw is not None and raw.dtype == np.uint16 and raw.shape == (480, 640)
    return raw.astype(np.float32) * np.float32(metres_per_unit)


def lmo_frame() -> np.ndarray:
    """The LM-O Kinect frame, metres (uint16 mm, depth_scale 1.0)."""
    return read_depth(LMO / "test/000002/depth/000003.png", 1e-3)


def ycbv_frame(index: int) -> np.ndarray:
    """YCB-Video frame 0001/00000N, metres (uint16 in units of 1 / factor_depth m)."""
    folder = ASSETS / "ycbv_mini/data/0001"
    factor = scipy.io.loadmat(str(asset(folder / f"{index:06d}-meta.mat")))["factor_depth"].item()
    assert factor == 10000
    return read_depth(folder / f"{index:06d}-depth.png", 1.0 / factor)


def assert_sane(out: np.ndarray, depth: np.ndarray) -> None:
    """Shape, dtype, no NaN, no negatives."""
    assert out.shape == depth.shape and out.dtype == np.float32
    assert np.isfinite(out).all()
    assert (out >= 0).all()


def assert_filled_plausible(out, depth, truth, reach=20, tol=0.01):
    """Every filled value lies within ``tol`` m of the true depth range of the ``2 reach + 1``
    px window around it (dilations propagate values at most ``reach`` px here)."""
    k = np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)
    lo, hi = cv2.erode(truth, k), cv2.dilate(truth, k)
    filled = (depth == 0) & (out > 0)
    assert filled.any()
    assert (out[filled] >= lo[filled] - tol).all(), "a filled value is too near"
    assert (out[filled] <= hi[filled] + tol).all(), "a filled value is too far"


# --------------------------------------------------------------------------- (a) ffb6d by hand


@pytest.mark.parametrize("value", [0.8, 1.5, 2.5, 2.98])
def test_ffb6d_constant_plane_with_holes_is_the_constant(value):
    # 2.98 m lies in (max_depth - 0.1, max_depth - 0.01): a reading for the YCB variant,
    # whose validity threshold is 0.01 (the KITTI code's 0.1 would drop it).
    depth = np.full((60, 80), value, np.float32)
    depth[20:30, 30:40] = 0  # 10 x 10 px: beyond the cross dilations, within the 9x9 fill
    depth[45, 10] = depth[50:52, 60:63] = 0
    out = fill_depth(depth, method="ffb6d")
    np.testing.assert_allclose(out, value, atol=2e-6)


@pytest.mark.parametrize("value", [0.5, 1.5, 2.5])
def test_ffb6d_lone_reading_is_removed_by_the_median(value):
    # Its cross dilation (at most 7 + 7 - 1 px) and the closing (which keeps a cross) leave at
    # most 9 of the 25 pixels of any 5x5 median window holding it: the median empties it.
    depth = np.zeros((64, 64), np.float32)
    depth[32, 32] = value
    assert (fill_depth(depth, method="ffb6d") == 0).all()


BAND_ROW = 40


@pytest.mark.parametrize(
    "method,max_depth,value,arm",
    [
        ("ffb6d", 3.0, 0.5, 3),  # near (<= 1 m): 7x7 cross
        ("ffb6d", 3.0, 1.5, 2),  # medium (<= 2 m): 5x5 cross
        ("ffb6d", 3.0, 2.5, 1),  # far: 3x3 cross
        ("multiscale", 100.0, 10.0, 3),  # KITTI: near <= 15 m
        ("multiscale", 100.0, 20.0, 2),  # medium <= 30 m
        ("multiscale", 100.0, 40.0, 1),  # far
    ],
)
def test_multiscale_grows_a_line_of_readings_by_its_range_kernel(method, max_depth, value, arm):
    """One full row of readings at row 40. Expected support, derived from the published code:
    the range's cross dilation makes a band of rows 40 +- arm; the 5x5 closing keeps it; the
    5x5 median keeps it (every window of a band pixel holds >= 3 of its 5 rows); the top mask
    excludes the rows above it (no extrapolation); the 9x9 fill adds 4 rows below and the six
    masked 5x5 fills 2 rows each: rows 40 - arm .. 40 + arm + 16."""
    depth = np.zeros((100, 64), np.float32)
    depth[BAND_ROW] = value
    out = fill_depth(depth, method=method, max_depth=max_depth)
    first, last = BAND_ROW - arm, BAND_ROW + arm + 16
    assert (out[:first] == 0).all() and (out[last + 1 :] == 0).all()
    assert (out[first : last + 1] > 0).all()
    # Away from the edges the median and bilateral blur see only the constant.
    np.testing.assert_allclose(out[first + 2 : last - 1], value, rtol=1e-6)
    # At the edges the bilateral blur weighs the empty rows (inverted value 0) in: the depth
    # moves towards max_depth, the more the nearer the value is to max_depth.
    edges = out[[first, last]]
    assert (edges >= value - 1e-5).all() and (edges <= max_depth).all()
    if max_depth - value > 2:
        np.testing.assert_allclose(edges, value, atol=1e-4)


def test_ffb6d_pixels_above_each_column_top_stay_empty():
    """Readings at 0.8 m (near) from row 60 in columns < 40 and from row 90 in the others. The
    7x7 cross grows them 3 rows up; above that the top mask keeps the 9x9 and the six 5x5
    fills (16 rows of reach) out, and the blurs only touch pixels inside it."""
    depth = np.zeros((140, 80), np.float32)
    depth[60:, :40] = 0.8
    depth[90:, 40:] = 0.8
    depth[100:110, 10:20] = depth[120:126, 50:70] = 0  # holes below the tops get filled
    out = fill_depth(depth, method="ffb6d")
    assert (out[:57] == 0).all()
    assert (out[:87, 43:] == 0).all()  # 3 columns of horizontal cross arm beside the step
    np.testing.assert_allclose(out[57:, :36], 0.8, atol=1e-4)
    np.testing.assert_allclose(out[87:, 44:], 0.8, atol=1e-4)

    extended = fill_depth(depth, method="ffb6d", extrapolate=True)
    np.testing.assert_allclose(extended, 0.8, atol=1e-3)  # tops copied up, then all filled


def test_ffb6d_readings_within_threshold_of_max_depth_act_as_holes():
    """The YCB code inverts to max_depth - d and treats inverted values <= 0.01 as empty."""
    # Alone, readings at 2.995 m keep their inverted value 0.005, and the fills (4 + 6 x 2 px)
    # spread it: the published code returns 0.005 m there.
    depth = np.zeros((64, 64), np.float32)
    depth[24:40, 24:40] = 2.995
    out = fill_depth(depth, method="ffb6d")
    expected = np.zeros_like(depth)
    expected[8:56, 8:56] = np.float32(3.0) - np.float32(2.995)
    np.testing.assert_allclose(out, expected, atol=1e-7)

    # Beside readings at 1.0 m (near) they are a hole the near value grows into: 3 px of the
    # 7x7 cross, 4 px of the 9x9 fill, 6 x 2 px of masked 5x5 fills.
    depth = np.zeros((40, 80), np.float32)
    depth[:, :40] = 1.0
    depth[:, 40:] = 2.995
    out = fill_depth(depth, method="ffb6d")
    np.testing.assert_allclose(out[:, : 40 + 19], 1.0, atol=1e-3)
    np.testing.assert_allclose(out[:, 40 + 19 :], 0.005, atol=1e-6)

    # Beyond max_depth the inverted value is negative: the published code returns that
    # negative number; here it is 0 (FFB6D keeps depth > 1e-6 only: the same downstream).
    depth = np.zeros((64, 64), np.float32)
    depth[24:40, 24:40] = 4.0
    assert (fill_depth(depth, method="ffb6d") == 0).all()


def test_kitti_threshold_drops_the_last_decimetre():
    # The KITTI code's validity threshold is 0.1: at max_depth 3 a plane at 2.95 m inverts to
    # 0.05, counts as empty everywhere and comes back as 0.05 m; the YCB code keeps it.
    depth = np.full((40, 60), 2.95, np.float32)
    np.testing.assert_allclose(fill_depth(depth, method="multiscale"), 0.05, atol=1e-6)
    np.testing.assert_allclose(fill_depth(depth, method="ffb6d"), 2.95, atol=1e-6)


def test_fast_fills_large_holes_only_when_extrapolating():
    # The published fill_in_fast dilates (5x5 diamond, 5x5 closing, 7x7 fill: 5 px) and applies
    # its 31x31 fill only with extrapolate; the scaled variant always does.
    depth = np.full((96, 128), 0.8, np.float32)
    depth[28:68, 44:84] = 0  # 40 x 40 px
    depth[10:14, 10:14] = 0  # small: filled by every variant
    centre = (slice(40, 56), slice(56, 72))
    fast = fill_depth(depth, method="fast")
    assert (fast[centre] == 0).all()
    np.testing.assert_allclose(fast[5:20, 5:20], 0.8, atol=1e-6)
    assert (fill_depth(depth, method="fast", extrapolate=True)[centre] > 0).all()
    np.testing.assert_allclose(fill_depth(depth, method="fast-scaled")[centre], 0.8, atol=1e-3)


# --------------------------------------------------------------------------- (b) real frames
# A second transcription of the published fill_in_multiscale, from its description.


def _cross(size: int) -> np.ndarray:
    footprint = np.zeros((size, size), bool)
    footprint[size // 2, :] = footprint[:, size // 2] = True
    return footprint


def _dilate(image, footprint):
    return ndimage.grey_dilation(image, footprint=footprint, mode="constant", cval=-np.inf)


def _erode(image, footprint):
    return ndimage.grey_erosion(image, footprint=footprint, mode="constant", cval=np.inf)


def _median5(image):
    return ndimage.median_filter(image, size=5, mode="nearest")  # OpenCV replicates the border


def _bilateral(image, sigma_color, sigma_space=2.0, radius=2):
    """OpenCV's bilateral filter of diameter 5: the pixels within a radius of 2, mirrored
    border (OpenCV's reflect-101), Gaussian weights in space and value, in float64."""
    f = image.astype(np.float64)
    padded = np.pad(f, radius, mode="reflect")
    num, den = np.zeros_like(f), np.zeros_like(f)
    for i, j in itertools.product(range(-radius, radius + 1), repeat=2):
        if i * i + j * j <= radius * radius:
            n = padded[radius + i : radius + i + f.shape[0], radius + j : radius + j + f.shape[1]]
            w = np.exp(-(i * i + j * j) / (2 * sigma_space**2) - (n - f) ** 2 / (2 * sigma_color**2))
            num += w * n
            den += w
    return (num / den).astype(np.float32)


def _column_tops(valid):
    """Row of each column's first True; 0 where none (np.argmax of the published code)."""
    tops = []
    for column in valid.T:
        rows = np.flatnonzero(column)
        tops.append(rows[0] if rows.size else 0)
    return np.array(tops)


def reference_multiscale(depth, max_depth, threshold, near, medium, extrapolate=False):
    t, md = threshold, np.float32(max_depth)
    inv = depth.copy()
    inv[depth > t] = md - depth[depth > t]
    dilated = inv.copy()
    for low, high, size in ((medium, np.inf, 3), (near, medium, 5), (t, near, 7)):
        ranged = np.where((depth > low) & (depth <= high), inv, 0).astype(np.float32)
        grown = _dilate(ranged, _cross(size))
        dilated[grown > t] = grown[grown > t]
    square5 = np.ones((5, 5), bool)
    closed = _erode(_dilate(dilated, square5), square5)
    blurred = closed.copy()
    blurred[closed > t] = _median5(closed)[closed > t]
    rows = np.arange(depth.shape[0])[:, None]
    empty = (blurred <= t) & (rows >= _column_tops(blurred > t))
    filled = blurred.copy()
    filled[empty] = _dilate(blurred, np.ones((9, 9), bool))[empty]
    tops = _column_tops(filled > t)
    if extrapolate:
        for column, top in enumerate(tops):
            filled[:top, column] = filled[top, column]
        allowed = np.ones(depth.shape, bool)
    else:
        allowed = rows >= tops
    for _ in range(6):
        empty = (filled < t) & allowed
        filled[empty] = _dilate(filled, square5)[empty]
    smooth = (filled > t) & allowed
    filled[smooth] = _median5(filled)[smooth]
    filled[smooth] = _bilateral(filled, 0.5)[smooth]
    out = filled.copy()
    out[filled > t] = md - filled[filled > t]
    return np.maximum(out, 0)


REAL_CASES = [("lmo", 3.0, False), ("lmo", 1.2, False), ("lmo", 3.0, True)] + [
    (f"ycbv{i}", 3.0, False) for i in range(1, 6)
]


@pytest.mark.parametrize("frame,max_depth,extrapolate", REAL_CASES)
def test_ffb6d_matches_a_second_transcription_on_real_frames(frame, max_depth, extrapolate):
    depth = lmo_frame() if frame == "lmo" else ycbv_frame(int(frame[4:]))
    expected = reference_multiscale(depth, max_depth, 0.01, 1.0, 2.0, extrapolate)
    out = fill_depth(depth, method="ffb6d", max_depth=max_depth, extrapolate=extrapolate)
    assert_sane(out, depth)
    agree = float((np.abs(out - expected) <= 0.001).mean())
    print(f"{frame} max_depth {max_depth} extrapolate {extrapolate}: {agree:.4%} within 1 mm")
    assert agree >= 0.995
    if max_depth < depth.max():  # readings beyond max_depth: dropped where not overwritten
        assert (out[depth > max_depth] <= max_depth).all()


def test_kitti_multiscale_matches_the_transcription_on_the_real_frame():
    depth = lmo_frame()
    expected = reference_multiscale(depth, 100.0, 0.1, 15.0, 30.0)
    out = fill_depth(depth, method="multiscale", max_depth=100.0)
    assert (np.abs(out - expected) <= 0.001).mean() >= 0.995


def test_scaled_multiscale_is_not_ffb6d():
    depth = ycbv_frame(1)
    agree = (np.abs(fill_depth(depth, method="multiscale-scaled") - fill_depth(depth)) <= 0.001).mean()
    assert agree < 0.9


# --------------------------------------------------------------------------- (c) every method


ALL_OPTIONS = list(itertools.product(METHODS, BLURS, (False, True)))


@pytest.mark.parametrize("method,blur,extrapolate", ALL_OPTIONS)
def test_every_option_outputs_no_negative_or_nan(method, blur, extrapolate):
    rng = np.random.default_rng(1)
    depth = punch_holes(plane_and_box(), seed=2)
    depth[:, 600:] = rng.uniform(2.9, 6.0, (H, 40)).astype(np.float32)  # around max_depth
    depth[rng.random((H, W)) < 0.3] = 0
    depth[5, 5] = 0.005  # below both validity thresholds
    before = depth.copy()
    out = fill_depth(depth, method=method, blur=blur, extrapolate=extrapolate, max_depth=MAX_DEPTH)
    assert_sane(out, depth)
    np.testing.assert_array_equal(depth, before)  # the input is not modified
    again = fill_depth(depth, method=method, blur=blur, extrapolate=extrapolate, max_depth=MAX_DEPTH)
    np.testing.assert_array_equal(out, again)


@pytest.mark.parametrize("method", METHODS)
def test_real_kinect_frame(method):
    depth = lmo_frame()
    out = fill_depth(depth, method=method)
    assert_sane(out, depth)
    valid = depth > 0
    change = np.abs(out - depth)[valid]
    assert np.median(change) < 0.01, f"median change of readings {np.median(change):.4f} m"
    assert (out == 0).mean() < (depth == 0).mean() / 2  # most holes filled
    # Filled values never come out nearer than the nearest reading; the literal methods' blurs
    # may pull values next to holes towards max_depth.
    filled = ~valid & (out > 0)
    assert out[filled].max() <= MAX_DEPTH
    assert out[filled & (out > 0.1)].min() >= depth[valid].min() - 1e-6


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_float_dtypes_accepted(dtype):
    depth = punch_holes(plane_and_box()).astype(dtype)
    out = fill_depth(depth)
    assert out.dtype == np.float32 and (out >= 0).all()


@pytest.mark.parametrize("method", METHODS)
def test_all_holes_and_tiny_images(method):
    assert (fill_depth(np.zeros((48, 64), np.float32), method=method) == 0).all()
    one = fill_depth(np.full((1, 1), 1.0, np.float32), method=method)
    np.testing.assert_allclose(one, 1.0, atol=1e-6)


# --------------------------------------------------------------------------- (d) scaled methods


@pytest.mark.parametrize("method,blur,extrapolate", list(itertools.product(SCALED, BLURS, (False, True))))
def test_scaled_synthetic_holes_filled_with_plausible_values(method, blur, extrapolate):
    truth = plane_and_box()
    depth = punch_holes(truth)
    out = fill_depth(depth, method=method, blur=blur, extrapolate=extrapolate)
    assert_sane(out, depth)
    assert out.max() <= depth.max() + 1e-6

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
    assert_filled_plausible(out, depth, truth)
    assert np.median(np.abs(out - depth)[depth > 0]) < 0.003


@pytest.mark.parametrize("method,blur", list(itertools.product(SCALED, BLURS)))
def test_scaled_unreachable_holes_stay_empty(method, blur):
    truth = plane_and_box()
    depth = truth.copy()
    depth[140:340, 220:420] = 0  # 200 x 200 px: beyond the reach of every dilation
    depth[:40, :] = 0  # no readings in the top rows
    depth[240, 250] = truth[240, 250]  # a lone reading inside the big hole
    out = fill_depth(depth, method=method, blur=blur)
    assert (out[230:250, 310:330] == 0).all()
    # Readings next to a hole that is never filled are neither emptied nor pulled by the
    # blurs; the lone reading survives (its window is never all values: no median).
    valid = depth > 0
    assert (out[valid] > 0).all(), "a reading was emptied"
    assert np.abs(out - truth)[valid].max() < 0.01
    # The lone reading travels farthest: up to 3 + 4 + 15 px of dilation plus 2 + 2 px of blur.
    assert_filled_plausible(out, depth, truth, reach=28)
    if method == "multiscale-scaled":  # no extrapolation: above each column's top stays 0
        assert (out[:25, :] == 0).all()


def test_scaled_extrapolation_extends_top_rows():
    depth = plane_and_box()
    depth[:40, :] = 0
    out = fill_depth(depth, method="multiscale-scaled", extrapolate=True)
    assert (out[:40, :] > 0).all()
    np.testing.assert_allclose(out[0, 100:540], out[45, 100:540], atol=0.01)


@pytest.mark.parametrize("method,blur,extrapolate", list(itertools.product(SCALED, BLURS, (False, True))))
def test_scaled_far_depth_kept_unchanged(method, blur, extrapolate):
    truth = plane_and_box()
    truth[:, 400:] = np.linspace(3.2, 6.0, W - 400, dtype=np.float32)  # beyond max_depth
    truth[:, 340:370] = 2.95  # just below max_depth
    truth[:, 370:400] = MAX_DEPTH  # exactly max_depth is a reading, not far depth
    depth = punch_holes(truth, seed=3)
    depth[:, 370:] = truth[:, 370:] * (depth[:, 370:] > 0)  # exact values (no noise), holes
    out = fill_depth(depth, method=method, blur=blur, extrapolate=extrapolate, max_depth=MAX_DEPTH)
    assert_sane(out, depth)
    far = depth > MAX_DEPTH
    np.testing.assert_array_equal(out[far], depth[far])
    for cols, value in ((slice(345, 365), 2.95), (slice(375, 395), MAX_DEPTH)):
        assert (np.abs(out[20:320, cols] - value) < 0.01).all(), value
    filled = (depth == 0) & (out > 0)
    assert (out[filled] <= MAX_DEPTH).all()


@pytest.mark.parametrize("method", SCALED)
def test_scaled_real_frame_far_depth_and_no_hole(method):
    depth = lmo_frame()
    max_depth = 1.2  # puts about a third of this frame's readings beyond it
    far = depth > max_depth
    assert far.mean() > 0.1
    out = fill_depth(depth, method=method, max_depth=max_depth)
    np.testing.assert_array_equal(out[far], depth[far])
    near = (depth > 0) & ~far
    assert (out[near] > 0).all() and (out[near] <= max_depth).all()
    # With all readings below max_depth no hole stays inside the region the dilations reach
    # (it excludes the frame's empty left band and first row).
    out = fill_depth(depth, method=method)
    region = reachable_region(depth)
    assert region.mean() > 0.95 and not (out[region] == 0).any()
    rows, cols = np.flatnonzero((depth > 0).any(1)), np.flatnonzero((depth > 0).any(0))
    extended = fill_depth(depth, method=method, extrapolate=True)
    assert (extended[: rows[-1] + 1, cols[0] : cols[-1] + 1] > 0).all()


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
    with pytest.raises(ValueError, match="method must be one of.*ffb6d.*multiscale-scaled"):
        fill_depth(depth, method="nearest")
    with pytest.raises(ValueError, match="blur must be one of.*bilateral.*gaussian"):
        fill_depth(depth, blur="box")
    for bad in (0.0, -1.0, float("nan"), float("inf"), "3", None, True):
        with pytest.raises(ValueError, match="max_depth"):
            fill_depth(depth, max_depth=bad)
