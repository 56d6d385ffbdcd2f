"""Tests of kpgen.datasets.synth.sensor (RGB-D sensor model) against analytic truth."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from kpgen.datasets.synth.sensor import (
    KINDS,
    SensorModel,
    apply_sensor,
    discontinuity_mask,
    noise_bound,
    noise_std,
    quantization_step,
)

H, W = 480, 640
BOX_ROWS, BOX_COLS = (150, 300), (250, 420)  # half-open pixel ranges of the box face
BOX_DEPTH, WALL_DEPTH = 1.0, 2.0  # m

# Only axial noise: no quantisation, edges or holes, and a range that keeps every reading.
NOISE_ONLY = dict(
    disparity_quantization=False, edge_dropout=0.0, hole_fraction=0.0, min_depth_m=0.1
)


# --------------------------------------------------------------------------- scenes


def plane(z: float) -> np.ndarray:
    """``(H, W) float32``: a fronto-parallel plane at ``z`` metres."""
    return np.full((H, W), z, np.float32)


def slanted_plane(z0: float, z1: float) -> np.ndarray:
    """``(H, W) float32``: depth rising linearly from ``z0`` (left) to ``z1`` (right column)."""
    return np.broadcast_to(np.linspace(z0, z1, W, dtype=np.float32), (H, W)).copy()


def box_scene(background: float = WALL_DEPTH) -> np.ndarray:
    """``(H, W) float32``: the box face at BOX_DEPTH in front of a wall (0 = no background)."""
    depth = np.full((H, W), background, np.float32)
    depth[slice(*BOX_ROWS), slice(*BOX_COLS)] = BOX_DEPTH
    return depth


def distance_to_box_edge() -> np.ndarray:
    """``(H, W) int``: Chebyshev distance (pixels) from each pixel to the nearest pixel on the
    other side of the box outline (1 for pixels touching the outline)."""
    v, u = np.mgrid[0:H, 0:W]
    (r0, r1), (c0, c1) = BOX_ROWS, BOX_COLS
    inside = (v >= r0) & (v < r1) & (u >= c0) & (u < c1)
    # outside: distance to the box; inside: distance to the nearest outside pixel
    dx = np.maximum.reduce([c0 - u, np.zeros_like(u), u - (c1 - 1)])
    dy = np.maximum.reduce([r0 - v, np.zeros_like(v), v - (r1 - 1)])
    out_dist = np.maximum(dx, dy)
    in_dist = np.minimum.reduce([u - c0 + 1, c1 - u, v - r0 + 1, r1 - v])
    return np.where(inside, in_dist, out_dist)


def errors(out: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``float64`` errors (m) of the surviving readings."""
    keep = out > 0
    return out[keep].astype(np.float64) - truth[keep].astype(np.float64)


# --------------------------------------------------------------------------- noise


@pytest.mark.parametrize("z", [0.5, 1.0, 2.0])
def test_noise_std_matches_model_on_planes(z):
    model = SensorModel(**NOISE_ONLY)
    out = apply_sensor(plane(z), model, rng=1)
    err = errors(out, plane(z))
    assert err.size == H * W  # nothing dropped
    sigma = float(noise_std(z, model))
    assert sigma == pytest.approx(0.0013 + 0.0015 * z * z)
    assert err.std() == pytest.approx(sigma, rel=0.05)
    assert abs(err.mean()) < 0.05 * sigma  # unbiased


@pytest.mark.parametrize("preset", ["structured_light", "time_of_flight"])
def test_noise_grows_with_distance_as_specified(preset):
    model = dataclasses.replace(getattr(SensorModel, preset)(), **NOISE_ONLY)
    zs = [0.5, 1.0, 2.0, 3.0]
    measured = np.array([errors(apply_sensor(plane(z), model, rng=7), plane(z)).std() for z in zs])
    expected = noise_std(zs, model)
    assert np.all(np.diff(measured) > 0)
    # the growth between distances follows the model (quadratic vs linear in z)
    np.testing.assert_allclose(measured / measured[1], expected / expected[1], rtol=0.05)
    if preset == "structured_light":
        assert expected[3] / expected[1] == pytest.approx((0.0013 + 0.0135) / 0.0028)
    else:
        assert expected[3] / expected[1] == pytest.approx(0.004 / 0.002)


@pytest.mark.parametrize("z", [1.0, 2.0])
def test_quantised_noise_std_adds_the_uniform_rounding_error(z):
    # Sheppard: rounding to levels a step apart adds a variance of step**2 / 12.
    model = SensorModel(**{**NOISE_ONLY, "disparity_quantization": True})
    err = errors(apply_sensor(plane(z), model, rng=3), plane(z))
    expected = np.hypot(noise_std(z, model), quantization_step(z, model) / np.sqrt(12))
    assert err.std() == pytest.approx(float(expected), rel=0.05)


# --------------------------------------------------------------------------- quantisation


def test_structured_light_depth_takes_discrete_levels_with_analytic_spacing():
    model = SensorModel(
        sigma_base_m=0.0, sigma_quadratic=0.0, edge_dropout=0.0, hole_fraction=0.0
    )
    fb_over_q = model.focal_px * model.baseline_m / model.subpixel  # 348 m
    truth = slanted_plane(0.8, 1.6)
    out = apply_sensor(truth, model, rng=0)
    assert (out > 0).all()
    levels = np.unique(out).astype(np.float64)

    # every value is f b / (n q) for a whole disparity count n
    n = fb_over_q / levels
    np.testing.assert_allclose(n, np.rint(n), atol=1e-3)
    # the levels are consecutive: as many as disparity counts between the ends of the plane
    assert len(levels) == int(np.rint(fb_over_q / 0.8) - np.rint(fb_over_q / 1.6)) + 1
    np.testing.assert_array_equal(np.diff(np.rint(n)), -1)

    # spacing of neighbouring levels: exactly z1 z2 q / (f b), to first order z**2 q / (f b)
    spacing = np.diff(levels)
    np.testing.assert_allclose(spacing, levels[:-1] * levels[1:] / fb_over_q, rtol=1e-3)
    mid = 0.5 * (levels[:-1] + levels[1:])
    np.testing.assert_allclose(spacing, quantization_step(mid, model), rtol=0.01)
    assert quantization_step(1.0, model) == pytest.approx(1 / 348)  # 2.87 mm at 1 m
    assert spacing[-1] / spacing[0] == pytest.approx((1.6 / 0.8) ** 2, rel=0.02)

    # each pixel goes to its nearest level (at most half a step away)
    err = np.abs(out.astype(np.float64) - truth)
    assert (err <= 0.5 * quantization_step(truth + err, model) + 1e-6).all()


def test_time_of_flight_is_not_quantised():
    model = dataclasses.replace(SensorModel.time_of_flight(), sigma_base_m=0.0, sigma_linear=0.0)
    model = dataclasses.replace(model, edge_dropout=0.0, flying_pixels=0.0, hole_fraction=0.0)
    truth = slanted_plane(0.8, 1.6)
    np.testing.assert_array_equal(apply_sensor(truth, model, rng=0), truth)
    assert float(quantization_step(1.0, model)) == 0.0


# --------------------------------------------------------------------------- edges


def test_edge_dropout_removes_pixels_only_near_the_depth_step():
    model = SensorModel(hole_fraction=0.0, edge_dropout=0.5, edge_width_px=2)
    truth = box_scene()
    out = apply_sensor(truth, model, rng=11)
    dropped = out == 0
    dist = distance_to_box_edge()
    band = dist <= 2
    assert dropped.any()
    assert not (dropped & ~band).any()  # none far from the step (nor at the image border)
    assert dropped[band].mean() == pytest.approx(0.5, abs=0.05)
    inside = truth == BOX_DEPTH
    # both sides of the step lose readings: the box rim and the wall around it
    assert dropped[band & inside].mean() == pytest.approx(0.5, abs=0.07)
    assert dropped[band & ~inside].mean() == pytest.approx(0.5, abs=0.07)
    # every distance within the band is affected
    for d in (1, 2):
        assert dropped[dist == d].mean() == pytest.approx(0.5, abs=0.07)
    # the mask the dropout uses is exactly the analytic band
    np.testing.assert_array_equal(discontinuity_mask(truth, 0.02, 2), band)


def test_edge_dropout_applies_at_silhouettes_against_no_reading():
    model = SensorModel(hole_fraction=0.0, edge_dropout=1.0, edge_width_px=1)
    truth = box_scene(background=0.0)
    out = apply_sensor(truth, model, rng=2)
    rim = (truth > 0) & (distance_to_box_edge() <= 1)
    assert (out[rim] == 0).all()
    assert (out[(truth > 0) & ~rim] > 0).all()
    assert (out[truth == 0] == 0).all()


def test_depth_changes_below_the_threshold_are_no_discontinuity():
    model = SensorModel(hole_fraction=0.0, edge_dropout=1.0, edge_threshold_m=0.02)
    truth = box_scene()
    truth[truth == WALL_DEPTH] = BOX_DEPTH + 0.015  # a 1.5 cm step
    assert (apply_sensor(truth, model, rng=0) > 0).all()


def test_flying_pixels_lie_between_foreground_and_background_near_edges_only():
    model = dataclasses.replace(SensorModel.time_of_flight(), hole_fraction=0.0)
    truth = box_scene()
    out = apply_sensor(truth, model, rng=5)
    bound = noise_bound(truth, model)
    off = (out > 0) & (np.abs(out.astype(np.float64) - truth) > bound)
    band = distance_to_box_edge() <= model.edge_width_px
    assert off.any()
    assert not (off & ~band).any()
    # mixed depths lie between the box and the wall (up to the noise)
    assert (out[off] > BOX_DEPTH).all() and (out[off] < WALL_DEPTH + 0.01).all()
    # 30 % of the band dropped, half of the rest flying
    assert (out[band] == 0).mean() == pytest.approx(0.3, abs=0.04)
    assert off[band].mean() == pytest.approx(0.35, abs=0.05)
    assert not model.bounded


def test_pixel_sized_parameters_scale_with_the_focal_length_of_K():
    model = SensorModel(hole_fraction=0.0, edge_dropout=1.0, edge_width_px=2)
    K = np.array([[2 * model.focal_px, 0, W / 2], [0, 2 * model.focal_px, H / 2], [0, 0, 1]])
    out = apply_sensor(box_scene(), model, rng=0, K=K)
    dist = distance_to_box_edge()
    np.testing.assert_array_equal(out == 0, dist <= 4)  # a band twice as wide


# --------------------------------------------------------------------------- holes


@pytest.mark.parametrize("fraction", [0.0, 0.02, 0.1, 1.0])
def test_hole_fraction_matches_on_a_full_plane(fraction):
    model = SensorModel(**{**NOISE_ONLY, "hole_fraction": fraction})
    out = apply_sensor(plane(1.0), model, rng=4)
    assert (out == 0).mean() == pytest.approx(fraction, abs=1.0 / (H * W))


def test_hole_fraction_counts_readings_and_holes_are_blobs():
    model = SensorModel(**{**NOISE_ONLY, "hole_fraction": 0.02, "hole_size_px": 12.0})
    truth = box_scene(background=0.0)
    valid = truth > 0
    areas = []
    for seed in range(4):
        holes = valid & (apply_sensor(truth, model, rng=seed) == 0)
        assert holes.sum() / valid.sum() == pytest.approx(0.02, abs=1.0 / valid.sum())
        full = apply_sensor(plane(1.0), model, rng=seed) == 0
        count, _, stats, _ = cv2.connectedComponentsWithStats(full.view(np.uint8), connectivity=8)
        areas.append(stats[1:, cv2.CC_STAT_AREA])
    diameter = np.sqrt(4 * np.concatenate(areas).mean() / np.pi)
    assert 0.6 * 12 < diameter < 1.6 * 12  # blobs about hole_size_px across, not speckle


# --------------------------------------------------------------------------- bounds, range


@pytest.mark.parametrize(
    "model",
    [
        SensorModel(),
        SensorModel(sigma_base_m=0.003, sigma_quadratic=0.004, subpixel=0.5),
        SensorModel.time_of_flight(flying_pixels=0.0),
        SensorModel(noise_clip_sigma=3.0),
    ],
    ids=["structured_light", "heavy", "tof_no_flying", "clip3"],
)
def test_every_surviving_reading_lies_within_the_noise_bound(model):
    assert model.bounded
    for truth in (box_scene(), slanted_plane(0.6, 4.0)):
        out = apply_sensor(truth, model, rng=9)
        keep = out > 0
        err = np.abs(out.astype(np.float64) - truth)[keep]
        bound = noise_bound(truth, model, k=model.noise_clip_sigma)[keep]
        assert (err <= bound).all()
        assert (err / bound).max() > 0.5  # and the bound is not vacuous


def test_noise_bound_values():
    model = SensorModel()
    z = np.array([0.5, 1.0, 2.0])
    expected = 4 * (0.0013 + 0.0015 * z**2) + z**2 / 348 + 1e-6
    np.testing.assert_allclose(noise_bound(z, model), expected, rtol=1e-12)
    np.testing.assert_allclose(noise_bound(z, model, k=0.0), z**2 / 348 + 1e-6, rtol=1e-12)
    assert noise_bound(z.reshape(3, 1), model).shape == (3, 1)
    with pytest.raises(ValueError):
        noise_bound(z, model, k=-1.0)


@pytest.mark.parametrize(
    "model",
    [
        SensorModel(),
        SensorModel.time_of_flight(),
        SensorModel(lateral_sigma_px=1.5),
        SensorModel(min_depth_m=0.0, sigma_base_m=0.5, noise_clip_sigma=np.inf),
    ],
    ids=["structured_light", "time_of_flight", "lateral", "huge_noise_no_min"],
)
def test_output_is_sane_and_no_reading_stays_no_reading(model):
    rng = np.random.default_rng(0)
    truth = box_scene()
    truth[rng.random((H, W)) < 0.2] = 0  # scattered pixels without a reading
    truth[:60] = 0
    truth[400:, :100] = 0.01  # very near readings
    out = apply_sensor(truth, model, rng=1)
    assert out.dtype == np.float32 and out.shape == (H, W)
    assert np.isfinite(out).all()
    assert (out >= 0).all()
    assert (out[truth == 0] == 0).all()
    kept = out[out > 0]
    assert (kept >= model.min_depth_m).all() and (kept <= model.max_depth_m).all()


def test_readings_outside_the_working_range_become_zero():
    model = SensorModel(edge_dropout=0.0, hole_fraction=0.0)  # 0.5 .. 5 m
    assert (apply_sensor(plane(0.3), model, rng=0) == 0).all()
    assert (apply_sensor(plane(6.0), model, rng=0) == 0).all()
    assert (apply_sensor(plane(1.0), model, rng=0) > 0).all()
    # at the limit, the readings that the noise moves out of the range are dropped
    out = apply_sensor(plane(0.5), model, rng=0)
    assert 0.3 < (out == 0).mean() < 0.7
    assert (out[out > 0] >= 0.5).all()


# --------------------------------------------------------------------------- determinism


@pytest.mark.parametrize(
    "model",
    [SensorModel(), SensorModel.time_of_flight(), SensorModel(lateral_sigma_px=0.8)],
    ids=["structured_light", "time_of_flight", "lateral"],
)
def test_same_seed_same_bytes_different_seed_different(model):
    truth = box_scene()
    before = truth.copy()
    a = apply_sensor(truth, model, rng=123)
    b = apply_sensor(truth, model, rng=np.random.default_rng(123))
    c = apply_sensor(truth, model, rng=124)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()
    np.testing.assert_array_equal(truth, before)  # input untouched
    gen = np.random.default_rng(5)
    first, second = apply_sensor(truth, model, gen), apply_sensor(truth, model, gen)
    assert first.tobytes() != second.tobytes()  # the Generator advances


def test_perfect_is_the_identity():
    model = SensorModel.perfect()
    assert model.kind == "perfect" and model.bounded and not model.has_noise
    truth = box_scene(background=0.0)
    truth[:, :50] = 9.0  # far readings too
    out = apply_sensor(truth, model, rng=0)
    assert out.tobytes() == truth.tobytes()
    assert out is not truth
    out64 = apply_sensor(truth.astype(np.float64) + 1e-9, model, rng=0)
    np.testing.assert_array_equal(out64, (truth.astype(np.float64) + 1e-9).astype(np.float32))
    assert out64.dtype == np.float32


# --------------------------------------------------------------------------- the model


def test_presets():
    assert SensorModel.structured_light() == SensorModel()
    tof = SensorModel.time_of_flight()
    assert tof.kind == "time_of_flight" and not tof.disparity_quantization
    assert tof.sigma_quadratic == 0 and tof.sigma_linear > 0 and tof.flying_pixels > 0
    assert tof.hole_size_px < SensorModel().hole_size_px
    assert tof.hole_fraction < SensorModel().hole_fraction
    assert SensorModel.time_of_flight(hole_fraction=0.1).hole_fraction == 0.1
    assert set(KINDS) >= {SensorModel().kind, tof.kind, SensorModel.perfect().kind}
    with pytest.raises(dataclasses.FrozenInstanceError):
        SensorModel().sigma_base_m = 1.0  # type: ignore[misc]
    # defaults of a Kinect v1: ~2.8 mm noise (fitted to real frames) and ~2.9 mm steps at 1 m, ~4 cm noise at 5 m
    assert float(noise_std(1.0, SensorModel())) == pytest.approx(0.0028)
    assert float(noise_std(5.0, SensorModel())) == pytest.approx(0.04, rel=0.1)
    assert float(quantization_step(5.0, SensorModel())) == pytest.approx(0.072, rel=0.01)


@pytest.mark.parametrize(
    "bad",
    [
        dict(sigma_base_m=-0.001),
        dict(sigma_linear=-1e-3),
        dict(sigma_quadratic=float("nan")),
        dict(lateral_sigma_px=-0.5),
        dict(noise_clip_sigma=0.0),
        dict(hole_fraction=-0.1),
        dict(hole_fraction=1.5),
        dict(edge_dropout=1.01),
        dict(flying_pixels=-0.2),
        dict(hole_size_px=0.0),
        dict(edge_width_px=-1),
        dict(edge_width_px=1.5),
        dict(edge_threshold_m=0.0),
        dict(baseline_m=0.0),
        dict(focal_px=-580.0),
        dict(subpixel=0.0),
        dict(min_depth_m=-0.1),
        dict(min_depth_m=2.0, max_depth_m=1.0),
        dict(max_depth_m=float("nan")),
        dict(disparity_quantization="yes"),
        dict(kind="lidar"),
        dict(sigma_base_m="0.001"),
    ],
)
def test_bad_parameters_raise(bad):
    with pytest.raises(ValueError):
        SensorModel(**bad)


@pytest.mark.parametrize(
    "depth",
    [
        np.zeros((2, 3, 4), np.float32),
        np.zeros((0, 4), np.float32),
        np.ones((4, 4), np.uint16),
        np.array([[1.0, np.nan]], np.float32),
        np.array([[1.0, np.inf]], np.float32),
        np.array([[1.0, -0.5]], np.float32),
    ],
    ids=["3d", "empty", "uint16", "nan", "inf", "negative"],
)
def test_bad_depth_raises(depth):
    with pytest.raises(ValueError):
        apply_sensor(depth, SensorModel(), rng=0)


def test_bad_arguments_raise():
    with pytest.raises(TypeError):
        apply_sensor(plane(1.0), SensorModel(), rng=None)
    with pytest.raises(TypeError):
        apply_sensor(plane(1.0), {"sigma_base_m": 0.001}, rng=0)
    with pytest.raises(ValueError):
        apply_sensor(plane(1.0), SensorModel(), rng=0, K=np.eye(2))
    with pytest.raises(ValueError):
        apply_sensor(plane(1.0), SensorModel(), rng=0, K=np.zeros((3, 3)))
