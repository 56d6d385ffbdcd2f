"""The colour camera model (datasets/synth/camera.py) against independent truth: each effect
alone on images with a known answer (flat fields, edges), measured in linear light decoded here
with the sRGB formula written out; OpenCV's JPEG; determinism; the [camera] TOML."""

import dataclasses
import math

import cv2
import numpy as np
import pytest

from kpgen.datasets.synth.camera import (CameraModel, apply_camera, camera_from_toml, camera_model, camera_toml,
                                         draw_camera)
from kpgen.datasets.synth.sensor import SensorModel, sensor_from_toml, sensor_toml
from kpgen.errors import InputError

H, W = 120, 160


def to_linear(rgb: np.ndarray) -> np.ndarray:
    """float64 linear light of 8-bit sRGB (IEC 61966-2-1), written out independently."""
    v = rgb.astype(np.float64) / 255.0
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def to_srgb(x) -> np.ndarray:
    """uint8 sRGB of linear light."""
    x = np.clip(np.asarray(x, np.float64), 0, 1)
    v = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.rint(v * 255).astype(np.uint8)


def flat(light, shape=(H, W)) -> np.ndarray:
    """(H, W, 3) uint8 image of one linear colour (a scalar: grey)."""
    return np.broadcast_to(to_srgb(np.broadcast_to(light, 3)), (*shape, 3)).copy()


def textured(seed=0, shape=(H, W)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (*shape, 3), dtype=np.uint8)


def edge(vertical: bool, shape=(H, W)) -> np.ndarray:
    """A step from linear 0.05 to 0.8: across x (a vertical edge) or across y."""
    light = np.full(shape, 0.05)
    if vertical:
        light[:, shape[1] // 2:] = 0.8
    else:
        light[shape[0] // 2:, :] = 0.8
    return np.repeat(to_srgb(light)[..., None], 3, axis=2)


def spread(profile: np.ndarray) -> float:
    """Second central moment (px^2) of the derivative of a rising edge profile."""
    d = np.diff(profile)
    x = np.arange(d.size)
    mean = (d * x).sum() / d.sum()
    return float((d * (x - mean) ** 2).sum() / d.sum())


def every_effect(**overrides) -> CameraModel:
    return CameraModel.kinect(vignetting=0.3, defocus_kernel="disk", defocus_radius_px=(1.0, 1.5),
                              motion_length_px=(2.0, 4.0), jpeg_quality=(85, 95), exposure="percentile",
                              tone_gamma=1.2, noise_b=1e-5, **overrides)


# --------------------------------------------------------------------------- identity, determinism


def test_ideal_model_returns_its_input_byte_for_byte():
    rgb = textured()
    out = apply_camera(rgb, CameraModel.ideal(), np.random.default_rng(0))
    assert out.dtype == np.uint8 and np.array_equal(out, rgb) and out is not rgb
    assert not CameraModel.ideal().linear and CameraModel.kinect().linear


def test_same_seed_same_bytes_other_seed_other_bytes():
    rgb, model = textured(1), every_effect()
    first = apply_camera(rgb, model, np.random.default_rng(5))
    assert np.array_equal(first, apply_camera(rgb, model, np.random.default_rng(5)))
    assert np.array_equal(first, apply_camera(rgb, model, 5))  # a seed is the same as its Generator
    assert not np.array_equal(first, apply_camera(rgb, model, np.random.default_rng(6)))
    gen = np.random.default_rng(5)
    apply_camera(rgb, model, gen)
    assert not np.array_equal(first, apply_camera(rgb, model, gen))  # the Generator was advanced


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="uint8"):
        apply_camera(textured().astype(np.float32), CameraModel.ideal(), 0)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        apply_camera(textured()[..., 0], CameraModel.ideal(), 0)
    with pytest.raises(TypeError, match="CameraModel"):
        apply_camera(textured(), SensorModel(), 0)
    with pytest.raises(TypeError, match="rng"):
        apply_camera(textured(), CameraModel.ideal(), None)


# --------------------------------------------------------------------------- noise


@pytest.mark.parametrize("level", [0.05, 0.2, 0.5, 0.8])
def test_noise_variance_is_a_times_signal_plus_b(level):
    a, b = 2e-3, 2e-5
    out = apply_camera(flat(level, (256, 256)), CameraModel.ideal(noise_a=a, noise_b=b), np.random.default_rng(1))
    light = to_linear(out)
    truth = to_linear(flat(level, (1, 1)))[0, 0, 0]  # the 8-bit input's own level
    expected = a * truth + b
    n = light.size
    assert light.var() == pytest.approx(expected, rel=5 * math.sqrt(2 / n) + 0.01)
    assert light.mean() == pytest.approx(truth, abs=5 * math.sqrt(expected / n) + 2e-4)
    # independent per channel: the channels do not correlate
    flat_channels = light.reshape(-1, 3).T
    assert abs(np.corrcoef(flat_channels)[0, 1]) < 0.02


def test_noise_is_drawn_on_the_mosaic_before_demosaicing():
    """With the RGGB mosaic, a red sample keeps the raw variance at red sites; at blue sites
    red is the mean of four independent diagonal samples: a quarter of it."""
    a, b, level = 4e-3, 0.0, 0.5
    model = CameraModel.ideal(noise_a=a, noise_b=b, bayer="bilinear")
    light = to_linear(apply_camera(flat(level, (256, 256)), model, np.random.default_rng(2)))[4:-4, 4:-4]
    truth = a * to_linear(flat(level, (1, 1)))[0, 0, 0]
    red_at_red, red_at_blue = light[0::2, 0::2, 0], light[1::2, 1::2, 0]
    green_at_green, green_at_red = light[0::2, 1::2, 1], light[0::2, 0::2, 1]
    tolerance = 5 * math.sqrt(2 / red_at_red.size) + 0.02
    assert red_at_red.var() == pytest.approx(truth, rel=tolerance)
    assert green_at_green.var() == pytest.approx(truth, rel=tolerance)
    assert red_at_blue.var() == pytest.approx(truth / 4, rel=tolerance)
    assert green_at_red.var() == pytest.approx(truth / 4, rel=tolerance)


# --------------------------------------------------------------------------- mosaic, white balance


def test_mosaic_and_demosaicing_keep_a_constant_colour():
    colours = [(0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (0.8, 0.3, 0.05), (0.02, 0.5, 0.9), (0.18, 0.18, 0.18)]
    for method in ("bilinear", "edge_aware"):
        model = CameraModel.ideal(bayer=method)
        for colour in colours:
            rgb = flat(colour, (17, 23))  # odd sizes: the borders end on every site
            assert np.array_equal(apply_camera(rgb, model, 0), rgb), (method, colour)


def test_every_grey_level_survives_the_linear_path():
    """Decoding to linear light and encoding back returns each of the 256 levels: bands of one
    grey, 6 rows each, through the mosaic (the demosaicing only sees one band inside it)."""
    rgb = np.repeat(np.repeat(np.arange(256, dtype=np.uint8), 6)[:, None], 8, axis=1)
    rgb = np.repeat(rgb[..., None], 3, axis=2)
    out = apply_camera(rgb, CameraModel.ideal(bayer="bilinear"), 0)
    inside = np.arange(256) * 6 + 2
    assert np.array_equal(out[inside, 2:6], rgb[inside, 2:6])
    assert np.array_equal(out[inside + 1, 2:6], rgb[inside + 1, 2:6])


@pytest.mark.parametrize("bayer", ["off", "bilinear"])
def test_white_balance_gains_multiply_the_channel_means_as_drawn(bayer):
    model = CameraModel.ideal(white_balance_spread=0.2, bayer=bayer)
    rgb = flat((0.3, 0.4, 0.35), (64, 64))
    for seed in (3, 4):
        gains = draw_camera(model, np.random.default_rng(seed)).wb_gains
        assert gains[1] == 1.0 and gains[0] != 1.0 and gains[2] != 1.0
        before = to_linear(rgb).mean(axis=(0, 1))
        after = to_linear(apply_camera(rgb, model, np.random.default_rng(seed))).mean(axis=(0, 1))
        assert after / before == pytest.approx(gains, rel=0.01)


# --------------------------------------------------------------------------- optics


@pytest.mark.parametrize("kernel, radius, moment", [("gaussian", 2.0, 4.0), ("gaussian", 1.0, 1.0),
                                                     ("disk", 4.0, 4.0 + 1 / 12), ("disk", 3.0, 2.25 + 1 / 12)])
def test_defocus_spreads_an_edge_by_its_radius(kernel, radius, moment):
    """A uniform disk of radius r has a marginal second moment r^2 / 4 (plus 1/12 for the pixel
    area its coverage integrates); a Gaussian of std s, s^2. An edge's derivative is the marginal."""
    model = CameraModel.ideal(defocus_kernel=kernel, defocus_radius_px=(radius, radius))
    out = to_linear(apply_camera(edge(vertical=True), model, 0))
    assert spread(out[H // 2, :, 1]) == pytest.approx(moment, rel=0.04)
    assert spread(to_linear(apply_camera(edge(vertical=False), model, 0))[:, W // 2, 1]) == pytest.approx(
        moment, rel=0.04)


def test_motion_blur_spreads_along_its_drawn_angle():
    """A path of length L at angle a: second moment L^2 cos(a)^2 / 12 across a vertical edge,
    L^2 sin(a)^2 / 12 across a horizontal one (plus at most 1/6 from splatting it on pixels)."""
    length = 12.0
    model = CameraModel.ideal(motion_length_px=(length, length))
    for seed in (0, 1, 2):
        angle = draw_camera(model, np.random.default_rng(seed)).motion_angle_rad
        across_x = spread(to_linear(apply_camera(edge(True), model, np.random.default_rng(seed)))[H // 2, :, 0])
        across_y = spread(to_linear(apply_camera(edge(False), model, np.random.default_rng(seed)))[:, W // 2, 0])
        assert across_x == pytest.approx(length**2 * math.cos(angle) ** 2 / 12, abs=0.3)
        assert across_y == pytest.approx(length**2 * math.sin(angle) ** 2 / 12, abs=0.3)


def test_vignetting_follows_the_cos4_law():
    strength, level = 0.3, 0.6
    out = to_linear(apply_camera(flat(level, (121, 161)), CameraModel.ideal(vignetting=strength), 0))[..., 1]
    centre = out[60, 80]
    phi = math.acos((1 - strength) ** 0.25)  # the field angle of the corners
    for (y, x) in [(0, 0), (120, 160), (0, 80), (60, 0), (30, 40)]:
        rho = math.hypot(y - 60, x - 80) / math.hypot(60, 80)
        expected = math.cos(math.atan(rho * math.tan(phi))) ** 4
        assert out[y, x] / centre == pytest.approx(expected, abs=0.006), (y, x)
    assert out[0, 0] / centre == pytest.approx(1 - strength, abs=0.006)


# --------------------------------------------------------------------------- exposure


def test_fixed_exposure_scales_linear_light_by_two_to_the_ev():
    rgb = flat(0.2, (32, 32))
    out = to_linear(apply_camera(rgb, CameraModel.ideal(exposure_ev=1.5), 0))
    assert out.mean() / to_linear(rgb).mean() == pytest.approx(2**1.5, rel=0.01)


def test_auto_exposure_brings_the_metered_statistic_to_its_target():
    rgb = np.random.default_rng(4).integers(0, 120, (H, W, 3), dtype=np.uint8)  # dark: nothing clips at 2x
    luma = lambda image: to_linear(image) @ np.array([0.2126, 0.7152, 0.0722])  # noqa: E731
    model = CameraModel.ideal(exposure="mean", ae_target=0.15, ae_limit_ev=4.0)
    assert luma(apply_camera(rgb, model, 0)).mean() == pytest.approx(0.15, rel=0.01)
    model = CameraModel.ideal(exposure="percentile", ae_percentile=90.0, ae_target=0.4, ae_limit_ev=4.0)
    assert np.percentile(luma(apply_camera(rgb, model, 0)), 90) == pytest.approx(0.4, rel=0.02)
    # the metered correction stops at ae_limit_ev, and exposure_ev compensates on top
    model = CameraModel.ideal(exposure="mean", ae_target=0.9, ae_limit_ev=0.5, exposure_ev=-0.25)
    assert luma(apply_camera(rgb, model, 0)).mean() / luma(rgb).mean() == pytest.approx(2**0.25, rel=0.01)


# --------------------------------------------------------------------------- JPEG


def test_jpeg_is_opencvs_encode_decode_at_the_drawn_quality():
    rgb = textured(7)
    for quality in (30, 75, 95):
        ok, data = cv2.imencode(".jpg", rgb[..., ::-1].copy(), [cv2.IMWRITE_JPEG_QUALITY, quality])
        expected = cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1]
        assert np.array_equal(apply_camera(rgb, CameraModel.ideal(jpeg_quality=(quality, quality)), 0), expected)
    model = CameraModel.ideal(jpeg_quality=(60, 70))
    drawn = {draw_camera(model, np.random.default_rng(s)).jpeg_quality for s in range(200)}
    assert drawn == set(range(60, 71))


# --------------------------------------------------------------------------- TOML, presets, checks


def test_camera_toml_round_trip_and_a_file_shared_with_the_sensor(tmp_path):
    model = every_effect(kind="custom")
    path = tmp_path / "camera.toml"
    path.write_text(camera_toml(model))
    assert camera_from_toml(path) == model
    both = tmp_path / "fitted.toml"
    sensor = dataclasses.replace(SensorModel.structured_light(), sigma_base_m=0.002)
    both.write_text(sensor_toml(sensor) + "\n" + camera_toml(model))
    assert sensor_from_toml(both) == sensor and camera_from_toml(both) == model
    top = tmp_path / "top.toml"  # sensor keys at the top level, then a [camera] table
    top.write_text("sigma_base_m = 0.002\n" + camera_toml(model))
    assert sensor_from_toml(top) == sensor and camera_from_toml(top) == model
    plain = tmp_path / "plain.toml"
    plain.write_text("noise_a = 0.001\nbayer = 'off'\n")
    assert camera_from_toml(plain) == CameraModel.kinect(noise_a=0.001, bayer="off")
    assert camera_model(str(path)) == model
    assert camera_model("kinect") == CameraModel.kinect() and camera_model("ideal") == CameraModel.ideal()


@pytest.mark.parametrize("text, key", [
    ("[camera]\nnoise = 1\n", "noise"),
    ("[camera]\nnoise_a = -0.001\n", "noise_a"),
    ("[camera]\nvignetting = 1.0\n", "vignetting"),
    ("[camera]\njpeg_quality = [0, 50]\n", "jpeg_quality"),
    ("[camera]\ndefocus_radius_px = [2.0, 1.0]\n", "defocus_radius_px"),
    ("[camera]\nbayer = 'rggb'\n", "bayer"),
    ("[camera]\nexposure_ev = 'bright'\n", "exposure_ev"),
    ("[camera]\nmotion_length_px = 3\n", "motion_length_px"),
    ("[sensor]\nsigma_base_m = 0.001\n", "no [camera] table"),
])
def test_bad_camera_files_are_one_line_naming_file_and_key(tmp_path, text, key):
    path = tmp_path / "camera.toml"
    path.write_text(text)
    with pytest.raises(InputError) as error:
        camera_from_toml(path)
    message = str(error.value)
    assert str(path) in message and key in message and "\n" not in message


def test_unknown_preset_and_unreadable_files(tmp_path):
    with pytest.raises(InputError, match="'kinect2' is not one of kinect, ideal"):
        camera_model("kinect2", "scene.toml")
    with pytest.raises(InputError, match="cannot read camera file"):
        camera_from_toml(tmp_path / "absent.toml")
    (tmp_path / "broken.toml").write_text("[camera\n")
    with pytest.raises(InputError, match="cannot read camera file"):
        camera_from_toml(tmp_path / "broken.toml")


@pytest.mark.parametrize("field, value", [
    ("kind", "webcam"), ("exposure", "auto"), ("ae_target", 0.0), ("ae_percentile", 101.0),
    ("exposure_spread_ev", -0.1), ("tone_gamma", 0.0), ("defocus_radius_px", (0.0, 25.0)),
    ("jpeg_quality", (50.5, 60)), ("noise_b", math.inf), ("white_balance_spread", True),
])
def test_fields_are_checked_on_construction(field, value):
    with pytest.raises(ValueError, match=field):
        CameraModel(**{field: value})


def test_ranges_become_tuples_and_presets_take_overrides():
    model = CameraModel(defocus_radius_px=[1, 2], jpeg_quality=[80, 90])
    assert model.defocus_radius_px == (1.0, 2.0) and model.jpeg_quality == (80, 90)
    assert CameraModel.kinect(noise_a=0.01).noise_a == 0.01 and CameraModel.kinect().kind == "kinect"
    assert CameraModel.ideal(bayer="bilinear").bayer == "bilinear"
