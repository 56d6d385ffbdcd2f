"""The colour-camera estimators (datasets/analysis/camera_fit.py) on synthetic frames made with
known parameters, and on the real YCB-Video frames that the kinect preset was fitted to."""

import math

import cv2
import numpy as np
import pytest

from conftest import ASSETS, asset
from kpgen.datasets.analysis.camera_fit import (calibration_scene, camera_table, edge_widths, fit_camera,
                                                jpeg_quality, noise_curve, noise_samples, real_colour_frames)
from kpgen.datasets.store.shards import FORMAT, FORMAT_VERSION, Sample, shard_name, write_manifest, write_shard
from kpgen.datasets.synth.camera import CameraModel, apply_camera
from kpgen.errors import InputError

SHAPE = (240, 320)


def frames(model: CameraModel, n: int = 4, first_seed: int = 100) -> list:
    """``model`` applied to ``n`` calibration scenes that the fit's own scenes (seed 1) are not."""
    return [apply_camera(calibration_scene(np.random.default_rng(first_seed + i), SHAPE), model, i) for i in range(n)]


def to_srgb(light: np.ndarray) -> np.ndarray:
    """uint8 sRGB of linear light in [0, 1] (IEC 61966-2-1)."""
    v = np.where(light <= 0.0031308, 12.92 * light, 1.055 * np.maximum(light, 0.0031308) ** (1 / 2.4) - 0.055)
    return np.rint(v * 255).astype(np.uint8)


def jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    ok, data = cv2.imencode(".jpg", rgb[..., ::-1].copy(), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1].copy()


@pytest.mark.parametrize("a, b", [(1e-3, 2e-5), (3e-4, 0.0)])
def test_noise_curve_recovers_known_poisson_gaussian_noise(a, b):
    """Without mosaic and JPEG the figures are the model's: a within 10 %, b within 20 % + 3e-6."""
    curve = noise_curve(np.concatenate([noise_samples(rgb) for rgb in frames(CameraModel.ideal(noise_a=a, noise_b=b),
                                                                             n=6)]))
    assert curve.a == pytest.approx(a, rel=0.1)
    assert curve.b == pytest.approx(b, rel=0.2, abs=3e-6)
    assert sum(row[3] for row in curve.bins) >= 10  # most bins of 0.02..0.9 were used


def test_smooth_shading_is_not_noise():
    """Ramps of linear light (shading) across the frame: the plane fitted per block takes them."""
    y, x = np.mgrid[:SHAPE[0], :SHAPE[1]]
    ramps = [0.05 + 0.85 * (x / SHAPE[1]), 0.05 + 0.85 * (y / SHAPE[0]), 0.05 + 0.85 * ((x + y) / sum(SHAPE))]
    model = CameraModel.ideal(noise_a=5e-4)
    images = [apply_camera(to_srgb(np.repeat(ramp[..., None], 3, axis=2)), model, i) for i, ramp in enumerate(ramps)]
    curve = noise_curve(np.concatenate([noise_samples(rgb) for rgb in images]))
    assert curve.a == pytest.approx(5e-4, rel=0.1) and curve.b == pytest.approx(0.0, abs=3e-6)


def test_noise_curve_of_noise_free_frames_is_zero():
    curve = noise_curve(np.concatenate([noise_samples(rgb) for rgb in frames(CameraModel.ideal(), n=2)]))
    assert curve.a == pytest.approx(0.0, abs=1e-9) and curve.b == pytest.approx(0.0, abs=1e-9)


def test_edge_width_of_a_gaussian_blur_is_1_35_sigma():
    """The 25-75 % rise of a step blurred by a Gaussian of std s is 2 * 0.674 s; the scene's
    pixel area (variance 1/12) and the bilinear sampling along the normal (about 1/6) add to s^2."""
    for sigma in (1.0, 1.5):
        model = CameraModel.ideal(defocus_radius_px=(sigma, sigma))
        widths = np.concatenate([edge_widths(rgb) for rgb in frames(model, n=2)])
        assert widths.size > 500
        assert np.median(widths) == pytest.approx(1.349 * math.sqrt(sigma**2 + 1 / 12 + 1 / 6), rel=0.05)


def test_jpeg_quality_of_opencv_compressed_frames():
    noisy = frames(CameraModel.kinect(noise_a=1e-3, jpeg_quality=(0, 0)), n=2)
    assert jpeg_quality(noisy) == 0 and jpeg_quality(frames(CameraModel.ideal(), n=2)) == 0
    for quality in (20, 50, 75, 85):
        assert abs(jpeg_quality([jpeg(rgb, quality) for rgb in noisy]) - quality) <= 1, quality
    assert jpeg_quality([jpeg(rgb, 95) for rgb in noisy]) == 0  # steps of 1-2 levels: not found, as documented


@pytest.mark.parametrize("truth", [
    CameraModel.kinect(noise_a=1e-3, noise_b=2e-5, defocus_radius_px=(0.75, 1.25)),
    CameraModel.kinect(noise_a=3e-3, noise_b=0.0, defocus_radius_px=(1.2, 2.0), jpeg_quality=(60, 60)),
], ids=["mosaic", "mosaic+jpeg60"])
def test_fit_camera_recovers_a_known_camera(truth):
    model, real, simulated = fit_camera(frames(truth), seed=1, scenes=2)
    assert model.kind == "custom"
    assert model.noise_a == pytest.approx(truth.noise_a, rel=0.12)
    if not truth.jpeg_quality[0]:  # JPEG removes most of the read noise: its b is not recovered
        assert model.noise_b == pytest.approx(truth.noise_b, rel=0.3)
    assert abs(model.jpeg_quality[0] - truth.jpeg_quality[0]) <= 1 and model.jpeg_quality[0] == model.jpeg_quality[1]
    assert sum(model.defocus_radius_px) / 2 == pytest.approx(sum(truth.defocus_radius_px) / 2, abs=0.2)
    assert simulated.noise.a == pytest.approx(real.noise.a, rel=0.05)  # the fit closes on its own figures
    table = camera_table(real, simulated, model)
    assert "noise std at 0.5" in table and f"{model.noise_a:.3g}" in table


def test_real_ycbv_frames_give_the_kinect_preset():
    """The preset's fitted values are what the fit reads on every fourth of the 20 frames."""
    folder = asset(ASSETS / "ycbv_0001" / "data" / "0001")
    images = [cv2.imread(str(folder / f"{i:06d}-color.png"))[..., ::-1].copy() for i in range(1, 21, 4)]
    preset = CameraModel.kinect()
    model, real, _ = fit_camera(images, seed=0, scenes=2)
    assert model.noise_a == pytest.approx(preset.noise_a, rel=0.1) and model.noise_b <= 1e-5
    assert model.jpeg_quality == preset.jpeg_quality == (0, 0)
    assert model.ae_target == pytest.approx(preset.ae_target, abs=0.02)
    assert sum(model.defocus_radius_px) / 2 == pytest.approx(sum(preset.defocus_radius_px) / 2, abs=0.15)
    srgb_slope = 1.055 / 2.4 * 0.5 ** (1 / 2.4 - 1)  # d sRGB / d linear at 0.5
    assert 3.0 < math.sqrt(real.noise.variance(0.5)) * srgb_slope * 255 < 5.0  # about 4 levels at mid grey


def test_real_colour_frames_reads_the_real_samples_of_a_dataset(tmp_path):
    rng = np.random.default_rng(0)

    def sample(seed):
        return Sample(rgb=rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), depth=np.zeros((24, 32), np.uint16),
                      depth_filled=np.zeros((24, 32), np.uint16), instance=np.zeros((24, 32), np.uint8),
                      K=np.eye(3, dtype=np.float32), obj_id=np.zeros(0, np.int16), pose=np.zeros((0, 3, 4), np.float32),
                      visib_fract=np.zeros(0, np.float32), bbox_visib=np.zeros((0, 4), np.int32), seed=seed)

    def dataset(name, samples):
        folder = tmp_path / name
        folder.mkdir()
        write_manifest(folder, {"format": FORMAT, "format_version": FORMAT_VERSION, "objects": [], "settings": {},
                                "seed": 0, "shards": [write_shard(folder / shard_name(0), samples)]})
        return folder

    samples = [sample(-1), sample(7), sample(-1)]
    found = real_colour_frames(dataset("mixed", samples))
    assert len(found) == 2 and np.array_equal(found[0], samples[0].rgb) and np.array_equal(found[1], samples[2].rgb)
    assert len(real_colour_frames(dataset("many", [sample(-1) for _ in range(5)]), max_frames=3)) == 3
    synthetic = dataset("synthetic", [sample(3)])
    with pytest.raises(InputError, match="no real frames") as error:
        real_colour_frames(synthetic)
    assert str(synthetic) in str(error.value)
