"""Appearance statistics (kpgen.datasets.analysis.appearance, the appearance section of `kpgen
shards stats`) against images whose answers are known by construction."""

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ASSETS, asset
from kpgen.datasets.analysis import appearance as ap
from kpgen.datasets.store.shards import Sample
from test_stats import K, write_dataset

H, W = 96, 128
GREY_LUMA_NOISE = 1.0  # grey noise (the same on R, G, B) passes to the luma unchanged
CHANNEL_LUMA_NOISE = float(np.linalg.norm(ap.LUMA_WEIGHTS))  # independent per channel: 0.668


def grey(values) -> np.ndarray:
    """(H,W) values -> (H,W,3) uint8 grey image (R = G = B, so luma = value)."""
    return np.repeat(np.clip(np.round(values), 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def smooth_background() -> np.ndarray:
    """(H,W) float: slow shading, a ramp and a product of sines, 8-bit units."""
    yy, xx = np.mgrid[:H, :W]
    return 110 + 0.3 * xx + 30 * np.sin(xx / 40) * np.cos(yy / 50)


def noisy(base, sigma, seed, per_channel=False) -> np.ndarray:
    """(H,W,3) uint8: ``base`` (H,W) plus Gaussian noise of std ``sigma`` (grey or per channel)."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(0, sigma, (H, W, 3)) if per_channel else np.repeat(rng.normal(0, sigma, (H, W, 1)), 3, 2)
    return np.clip(np.round(base[..., None] + noise), 0, 255).astype(np.uint8)


def block(top, left, height, width, index=1, instance=None) -> np.ndarray:
    """(H,W) uint8 instance map with a rectangle of ``index`` (on ``instance`` if given)."""
    instance = np.zeros((H, W), np.uint8) if instance is None else instance
    instance[top:top + height, left:left + width] = index
    return instance


def measured(rgb, instance=None) -> dict:
    return ap.frame_appearance(rgb, np.zeros((H, W), np.uint8) if instance is None else instance)


# -- single statistics ------------------------------------------------------------------------

@pytest.mark.parametrize("sigma", [2.0, 5.0, 10.0])
def test_noise_level_of_known_gaussian_noise_on_smooth_shading(sigma):
    base = smooth_background()
    assert measured(noisy(base, sigma, 1))["noise_frame"] == pytest.approx(sigma * GREY_LUMA_NOISE, rel=0.1)
    per_channel = measured(noisy(base, sigma, 2, per_channel=True))["noise_frame"]
    assert per_channel == pytest.approx(sigma * CHANNEL_LUMA_NOISE, rel=0.1)


def test_noise_level_ignores_edges_and_is_zero_without_noise():
    # diagonal steps of 60 every 8 pixels (vertical ones vanish in the residual, being f(x)): the
    # plain MAD of every pixel's residual is 3 times too high, the flatter half's is right
    yy, xx = np.mgrid[:H, :W]
    stripes = 80.0 + 60.0 * (((xx + yy) // 8) % 2)
    for sigma in (1.0, 3.0):
        assert measured(noisy(stripes, sigma, 3))["noise_frame"] == pytest.approx(sigma, rel=0.15)
    ramp = np.arange(W)[None, :].repeat(H, 0) + np.arange(H)[:, None]  # integers: no rounding
    assert measured(grey(ramp))["noise_frame"] == 0.0


def test_noise_level_per_region():
    """Noise on the object only: the objects region sees all of it, the whole frame less."""
    instance = block(20, 30, 50, 60)
    rgb = grey(np.full((H, W), 120.0))
    rgb[instance > 0] = noisy(np.full((H, W), 120.0), 6.0, 4)[instance > 0]
    found = measured(rgb, instance)
    assert found["noise_objects"] == pytest.approx(6.0, rel=0.1)
    assert found["noise_frame"] < 3.0
    assert measured(rgb)["noise_objects"] is None  # no object pixel


def test_clipped_share_counts_pixels_with_any_channel_at_250_or_more():
    rgb = grey(np.full((H, W), 128.0))
    rgb[0, :10] = (255, 0, 0)  # one channel high is enough
    rgb[1, :4] = 250
    rgb[2, :3] = (0, 0, 251)
    rgb[3, :20] = 249  # not clipped
    instance = block(0, 0, 2, 5)  # holds 5 + 4 clipped of its 10 pixels
    found = measured(rgb, instance)
    assert found["clipped_frame"] == pytest.approx(17 / (H * W))
    assert found["clipped_objects"] == pytest.approx(9 / 10)


def test_luma_weights_red_green_blue_as_bt601():
    primaries = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]], np.uint8)
    assert ap.luma(primaries)[0] == pytest.approx([0.299 * 255, 0.587 * 255, 0.114 * 255, 255.0])


def test_saturation_of_grey_is_zero_and_of_pure_colours_one():
    greys = np.array([[[0, 0, 0], [1, 1, 1], [128, 128, 128], [255, 255, 255]]], np.uint8)
    assert ap.saturation(greys).tolist() == [[0.0, 0.0, 0.0, 0.0]]
    pure = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0], [0, 40, 90], [3, 0, 0]]], np.uint8)
    assert ap.saturation(pure) == pytest.approx(np.ones((1, 6)))
    assert ap.saturation(np.array([[[200, 100, 50]]], np.uint8))[0, 0] == pytest.approx(0.75)
    grey_frame = ap.AppearanceStats()
    grey_frame.add(grey(smooth_background()), np.zeros((H, W), np.uint8))
    assert grey_frame.summary()["saturation_frame"]["q75"] < 1 / ap.PIXEL_BINS["saturation"][2]  # first bin


@pytest.mark.parametrize("slope", [(3.0, 0.0), (0.0, 2.0), (3.0, 4.0)])
def test_gradient_of_a_linear_ramp_is_its_slope(slope):
    yy, xx = np.mgrid[:H, :W]
    ramp = grey(10 + 0.25 * (slope[0] * xx + slope[1] * yy))  # below 255 over the whole image
    expected = 0.25 * np.hypot(*slope)
    inner = ap.interior(np.ones((H, W), bool))
    gradient = ap.gradient_magnitude(ap.luma(ramp))[inner]
    # the rounding to integers leaves up to 0.5 per pixel; the mean keeps the slope exactly
    assert gradient.mean() == pytest.approx(expected, rel=0.02)
    found = ap.AppearanceStats()
    found.add(ramp, np.zeros((H, W), np.uint8))
    median = found.summary()["gradient_frame"]["q50"]
    assert abs(median - expected) <= 0.5
    exact = np.float32(10 + 3 * xx + 4 * yy)  # no rounding: exact everywhere inside the border
    assert np.allclose(ap.gradient_magnitude(exact)[inner], 5.0)


def test_contact_ratio_is_one_without_shading_and_below_one_under_a_painted_shadow():
    instance = block(20, 30, 40, 50)
    rgb = grey(np.full((H, W), 160.0))
    rgb[instance > 0] = (200, 40, 40)
    assert measured(rgb, instance)["contact_ratio"] == [1.0]
    rgb[60:68, 30:80] = 80  # rows 1..8 below the lowest mask row (59): half as bright
    assert measured(rgb, instance)["contact_ratio"] == [pytest.approx(0.5)]
    # another object right below, or the image's bottom edge, leave no column to count
    below = block(61, 20, 10, 70, index=2, instance=instance.copy())
    assert ap.contact_ratio(ap.luma(rgb), below, 1) is None
    assert ap.contact_ratio(ap.luma(rgb), below, 2) == 1.0  # the lower one stands on plain background
    assert measured(rgb, block(H - 8, 30, 8, 50))["contact_ratio"] == []
    # two objects in one frame: one ratio each
    found = ap.AppearanceStats()
    found.add(rgb, block(20, 90, 30, 20, index=2, instance=instance.copy()))
    assert sorted(found.values["contact_ratio"]) == [pytest.approx(0.5), 1.0]


def test_contact_ratio_follows_the_lowest_pixel_of_each_column():
    """A triangle: the band follows its slanted lower edge, one column at a time."""
    instance = np.zeros((H, W), np.uint8)
    y = ap.luma(grey(np.full((H, W), 100.0)))
    rows, cols = np.mgrid[:H, :W]
    instance[(rows >= 10) & (rows <= 10 + (cols - 20) // 2) & (cols >= 20) & (cols < 100)] = 1
    bottom = 10 + (np.arange(20, 100) - 20) // 2
    for c, b in zip(range(20, 100), bottom):
        y[b + 1:b + 7, c] = 25.0  # the near band (2..5 rows below) and no further
    assert ap.contact_ratio(y, instance, 1) == pytest.approx(0.25)


# -- distances ----------------------------------------------------------------------------------

def uniform_values(low) -> np.ndarray:
    """(H,W) integers low..low+99, each about as often (a discrete uniform distribution)."""
    return low + (np.arange(H * W) % 100).reshape(H, W)


def uniform_luma_stats(low, frames=2):
    """AppearanceStats of grey frames of `uniform_values` (luma = value)."""
    found = ap.AppearanceStats()
    values = uniform_values(low)
    for _ in range(frames):
        found.add(grey(values), np.zeros((H, W), np.uint8))
    return found


def test_wasserstein_of_a_shifted_distribution_is_the_shift():
    a, b = uniform_luma_stats(40), uniform_luma_stats(60)
    distances = ap.appearance_distances(a, b)
    assert distances["luma_frame"] == {"wasserstein": pytest.approx(20.0, abs=0.5), "unit": "8-bit"}
    assert distances["luma_objects"]["wasserstein"] is None  # no object on either side
    assert all(d["wasserstein"] in (0.0, None) for n, d in distances.items() if n != "luma_frame")
    a.values["noise_frame"], b.values["noise_frame"] = [1.0, 2.0, 4.0], [1.5, 2.5, 4.5]
    a.values["clipped_frame"], b.values["clipped_frame"] = [0.1, 0.3], [0.2, 0.2]  # same mean, W1 0.1
    b.values["contact_ratio"], a.values["contact_ratio"] = [0.9, 0.7], [1.0, 1.0, 1.0, 1.0]
    distances = ap.appearance_distances(a, b)
    assert distances["noise_frame"]["wasserstein"] == pytest.approx(0.5)
    assert distances["contact_ratio"]["wasserstein"] == pytest.approx(0.2)
    assert distances["clipped_frame"] == {"wasserstein": pytest.approx(0.1), "unit": "share"}
    itself = ap.appearance_distances(a, a)
    assert all(d["wasserstein"] in (0.0, None) for d in itself.values())


def test_quartiles_from_the_histograms():
    found = uniform_luma_stats(40, frames=1)
    summary = found.summary()["luma_frame"]
    assert summary["count"] == H * W and summary["unit"] == "8-bit"
    for q in (0.25, 0.5, 0.75):
        assert abs(summary[f"q{round(q * 100)}"] - np.quantile(uniform_values(40), q)) <= 0.5


# -- whole datasets and the command -------------------------------------------------------------

def frame(rgb, instance) -> Sample:
    """A Sample of ``rgb`` and ``instance`` (one instance per label), flat depth, no pose meaning."""
    depth = np.full((H, W), 800, np.uint16)
    ids = [int(i) for i in np.unique(instance) if i > 0]
    return Sample(rgb=rgb, depth=depth, depth_filled=depth, instance=instance, K=K,
                  obj_id=np.ones(len(ids), np.int16),
                  pose=np.tile(np.float32([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.8]]), (len(ids), 1, 1)),
                  visib_fract=np.ones(len(ids), np.float32), bbox_visib=np.tile(np.int32([0, 0, 4, 4]), (len(ids), 1)))


def scenes(noise, brightness, seed):
    """Three frames: an object on a shaded table with a darker band below it, noise ``noise``."""
    samples = []
    for k in range(3):
        instance = block(15 + 5 * k, 30, 40, 50)
        base = brightness + 0.2 * smooth_background()
        base[instance > 0] = 60 + 20 * k
        base[55 + 5 * k:60 + 5 * k, 30:80] *= 0.8
        samples.append(frame(noisy(base, noise, seed + k, per_channel=True), instance))
    return samples


def test_dataset_through_shards_stats_compare(tmp_path):
    from kpgen.cli.main import main

    real = write_dataset(tmp_path / "real", scenes(3.0, 60.0, 0), splits=(1,))
    synthetic = write_dataset(tmp_path / "synthetic", scenes(0.0, 100.0, 10), splits=())
    result = CliRunner().invoke(main, ["shards", "stats", str(real), "--compare", str(real),
                                       "--compare", str(synthetic)])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    names = ap.AppearanceStats().names()
    assert list(report["appearance"]) == names and "noise" in report["definitions"]["appearance"]
    assert report["appearance"]["noise_frame"]["count"] == 3
    assert report["appearance"]["noise_frame"]["q50"] == pytest.approx(3.0 * CHANNEL_LUMA_NOISE, rel=0.15)
    assert report["compared"][1]["appearance"]["noise_frame"]["q50"] < 0.3
    assert report["appearance"]["contact_ratio"]["q50"] == pytest.approx(0.8, abs=0.05)
    itself, other = (c["appearance_distances"] for c in report["compared"])
    assert all(itself[n]["wasserstein"] == pytest.approx(0.0, abs=1e-9) for n in names)
    for name in ("luma_frame", "luma_objects", "noise_frame", "noise_objects", "gradient_frame", "saturation_frame"):
        assert other[name]["wasserstein"] > 0, name
    noise_real, noise_synthetic = (ap.appearance_stats(d).values["noise_frame"] for d in (real, synthetic))
    # every real frame noisier than every synthetic one: W1 is the difference of the means
    assert other["noise_frame"]["wasserstein"] == pytest.approx(np.mean(noise_real) - np.mean(noise_synthetic))
    assert other["luma_frame"]["unit"] == "8-bit"
    # the folder streams to the same figures as the samples themselves
    assert ap.appearance_stats(real).summary() == ap.appearance_stats(scenes(3.0, 60.0, 0)).summary()


def test_real_ycbv_frame_noise_is_in_a_kinect_s_range():
    folder = asset(ASSETS / "ycbv_mini") / "data" / "0001"
    rgb = cv2.cvtColor(cv2.imread(str(folder / "000001-color.png")), cv2.COLOR_BGR2RGB)
    label = cv2.imread(str(folder / "000001-label.png"), cv2.IMREAD_UNCHANGED)
    found = ap.frame_appearance(rgb, label)
    assert 0.5 < found["noise_frame"] < 4.0 and 0.5 < found["noise_objects"] < 4.0
    assert 0.0 < found["clipped_frame"] < 0.1
    assert len(found["contact_ratio"]) >= 2
