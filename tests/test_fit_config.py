"""`kpgen scenes fit-config` (kpgen.datasets.analysis.fit_config) and the support-plane elevation of
`kpgen.datasets.analysis.stats`, against truths made independently: an analytic plane, a synthetic
dataset of known elevations and camera, and the ground truth files of the real ycbv_mini frames."""

import tomllib

import cv2
import numpy as np
import pytest
import scipy.io
from click.testing import CliRunner

from conftest import ASSETS, asset
from kpgen.cli.main import main
from kpgen.datasets.analysis import fit_config, stats
from kpgen.datasets.synth.settings import settings_from_dict
from test_stats import sample, write_dataset

REFERENCE = ASSETS / "ffb6d_reference"
YCBV = ASSETS / "ycbv_mini"
SMALL_CAMERA = [200.0, 200.0, 80.0, 60.0, 160, 120]  # fx, fy, cx, cy, width, height


def plane_depth(K, width, height, elevation_deg, distance_m, roll_deg):
    """(H,W) float depth (m) of a plane seen by a camera whose optical axis meets it at
    ``elevation_deg``, ``distance_m`` from the point it looks at, rolled about the axis;
    pixels whose ray misses the plane (or lands beyond 3 m) are 0."""
    e, roll = np.radians(elevation_deg), np.radians(roll_deg)
    up = np.array([0.0, -np.cos(e), -np.sin(e)])  # the plane's normal (world up) in the camera frame
    up = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]]) @ up
    height_m = distance_m * np.sin(e)  # the camera over the plane
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=-1)
    towards = rays @ up  # < 0: the ray goes down to the plane
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(towards < 0, -height_m / towards, 0.0)
    return np.where(depth < 3.0, depth, 0.0)


@pytest.mark.parametrize("elevation", [20.0, 45.0, 70.0, 88.0])
def test_plane_elevation_of_an_analytic_plane_with_noise_holes_and_clutter(elevation):
    rng = np.random.default_rng(7)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    depth = plane_depth(K, 320, 240, elevation, 1.0, roll_deg=25.0)
    depth += rng.normal(0, 0.002, depth.shape) * depth  # noise growing with the distance
    depth[rng.random(depth.shape) < 0.3] = 0  # holes
    clutter = np.zeros(depth.shape, bool)
    clutter[40:110, 60:150] = True  # something standing on the plane, not an instance: outliers
    depth[clutter] *= rng.uniform(0.8, 0.95, clutter.sum())
    instance = np.zeros(depth.shape, bool)
    instance[150:220, 200:300] = True  # an instance: left out, even with a wild depth
    depth[instance] = 0.3
    found = stats.plane_elevation_deg(depth.astype(np.float32), K, ~instance, seed=0)
    assert found == pytest.approx(elevation, abs=1.0)


def test_no_plane_in_scattered_depth_nor_in_too_few_pixels():
    rng = np.random.default_rng(1)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    scattered = rng.uniform(0.5, 2.5, (240, 320)).astype(np.float32)
    assert stats.plane_elevation_deg(scattered, K, np.ones((240, 320), bool)) is None
    flat = plane_depth(K, 320, 240, 45.0, 1.0, 0.0).astype(np.float32)
    few = np.zeros(flat.shape, bool)
    few[:5, :30] = True  # 150 pixels
    assert stats.plane_elevation_deg(flat, K, few) is None


@pytest.fixture(scope="module")
def lmo_library(tmp_path_factory):
    """A library of the LM-O ape and can with FFB6D's keypoint files (no SIFT-FPS runs)."""
    lmo = asset(ASSETS / "bop_lmo_mini") / "models"
    path = tmp_path_factory.mktemp("library") / "library.toml"
    path.write_text("".join(
        f'[[object]]\nid = {i}\nname = "{name}"\nmesh = "{lmo / f"obj_{i:06d}.ply"}"\n'
        f'keypoints = "{asset(REFERENCE) / f"{name}_8_kps.txt"}"\n' for i, name in ((1, "ape"), (5, "can"))))
    return path


@pytest.fixture(scope="module")
def table_scenes(tmp_path_factory, lmo_library):
    """Six table scenes, elevation 40-50 degrees, at a small camera."""
    config = tmp_path_factory.mktemp("config") / "scenes.toml"
    config.write_text(f'placement = "table"\nelevation_deg = [40.0, 50.0]\nintrinsics = {SMALL_CAMERA}\n'
                      f'objects_per_scene = [1, 2]\ndistractors = [0, 1]\ncamera_distance = [0.7, 1.0]\n')
    out = tmp_path_factory.mktemp("table") / "data"
    result = CliRunner().invoke(main, ["scenes", "generate", "--objects", str(lmo_library), "--out", str(out),
                                       "--num-scenes", "6", "--config", str(config), "--seed", "4"])
    assert result.exit_code == 0, result.output
    return out


def test_synthetic_table_scenes_give_their_elevation_and_camera(table_scenes):
    target = fit_config.measure(table_scenes)
    fit = fit_config.geometry(target)
    assert fit.settings["intrinsics"] == SMALL_CAMERA
    low, high = fit.settings["elevation_deg"]
    assert 35.0 <= low <= high <= 55.0
    # each frame's estimate from the depth within a degree of the range its elevation was drawn from
    estimated = target.elevation_deg[np.isfinite(target.elevation_deg)]
    assert estimated.size >= 5 and np.all((39.0 <= estimated) & (estimated <= 51.0)), target.elevation_deg


@pytest.fixture(scope="module")
def ycbv(tmp_path_factory, renderer, ycbv_keypoints):
    from kpgen.datasets.convert.from_ycbv import from_ycbv

    out = tmp_path_factory.mktemp("ycbv") / "data"
    from_ycbv(asset(YCBV), out, renderer, keypoints_dir=ycbv_keypoints)
    return out


def ycbv_truth():
    """(K (3,3), (width, height), per-frame scene-centre distances |mean t| (F,), per-frame
    instance counts (F,), the master chef can's z axis elevation per frame (F,), degrees) read
    from the frames' own meta.mat and colour images."""
    frames = sorted((YCBV / "data" / "0001").glob("*-meta.mat"))
    metas = [scipy.io.loadmat(f) for f in frames]
    height, width = cv2.imread(str(frames[0]).replace("-meta.mat", "-color.png")).shape[:2]
    centres = [np.linalg.norm(m["poses"][:, 3, :].mean(axis=1)) for m in metas]
    counts = [m["cls_indexes"].size for m in metas]
    can = [np.degrees(np.arcsin(abs(m["poses"][2, 2, list(m["cls_indexes"].ravel()).index(1)]))) for m in metas]
    return metas[0]["intrinsic_matrix"], (width, height), np.array(centres), np.array(counts), np.array(can)


def test_real_ycbv_frames_give_their_camera_distances_counts_and_table(ycbv, tmp_path):
    K, (width, height), centres, counts, can_axis = ycbv_truth()
    out = tmp_path / "ycbv.toml"
    result = CliRunner().invoke(main, ["scenes", "fit-config", "--data", str(ycbv), "--out", str(out)])
    assert result.exit_code == 0, result.output
    written = tomllib.loads(out.read_text())
    fx, fy, cx, cy, w, h = written["intrinsics"]
    assert [fx, fy, cx, cy] == pytest.approx([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], abs=1e-3)
    assert (w, h) == (width, height)
    low, high = written["camera_distance"]  # rounded to the millimetre
    assert low - 5e-4 <= np.quantile(centres, 0.05) and np.quantile(centres, 0.95) <= high + 5e-4
    assert centres.min() - 5e-4 <= low <= high <= centres.max() + 5e-4
    low, high = written["objects_per_scene"]
    assert low <= counts.min() and counts.max() <= high
    assert written["repeats"] is False  # one instance per class per frame in YCB-Video
    # the can stands on the table: its axis' elevation is the table's
    low, high = written["elevation_deg"]
    assert (low + high) / 2 == pytest.approx(np.median(can_axis), abs=4.0)
    # the comment above each key states its target; the table prints target against fitted
    text = out.read_text()
    assert "# the camera of 5 of 5 frames" in text and "0 of 5 frames without a clear plane" in text
    assert result.stdout.splitlines()[0].split() == ["quantity", "target", "fitted"]


def test_written_config_is_read_by_scenes_generate_settings(ycbv, tmp_path):
    from kpgen.datasets.synth.settings import read_config

    out = tmp_path / "preset.toml"
    fit = fit_config.fit_config(ycbv)
    fit_config.write_config(fit, out, ycbv)
    settings = settings_from_dict(read_config(out), out)
    # the five frames: half the instances partly hidden, none below 0.5 visible: staged, not piled
    assert (settings.placement, settings.arrangement) == ("table", "staged")
    assert list(settings.intrinsics) == fit.settings["intrinsics"]
    assert list(settings.camera_distance) == fit.settings["camera_distance"]
    shares = fit_config.visible_shares(fit_config.measure(ycbv).visib_fract)
    assert settings.occlusion == fit_config.STAGED.levels[fit_config.nominal_level(fit_config.STAGED, shares)][
        "occlusion"]
    assert [p.name for p in tmp_path.iterdir()] == ["preset.toml"]  # no temporary file left


def blank_frames(depth_mm: int, instances: bool):
    """Two frames of test_stats' blank 6x8 images, with or without an instance."""
    rows = [(1, np.eye(3), [0.0, 0.0, 0.8], 0.9, [0, 0, 2, 2])] if instances else []
    frames = [sample(rows, holes=0) for _ in range(2)]
    for frame in frames:
        frame.depth[:] = depth_mm
    return frames


@pytest.mark.parametrize("fault, message", [
    ("not a dataset", "not a kpgen dataset"),
    ("no instances", "no object instances"),
    ("no depth", "no depth readings"),
])
def test_bad_input_is_one_line_naming_the_folder_and_writes_nothing(tmp_path, fault, message):
    folder = tmp_path / "data"
    if fault == "not a dataset":
        folder.mkdir()
        (folder / "frame.png").write_bytes(b"")
    else:
        write_dataset(folder, blank_frames(0 if fault == "no depth" else 700, fault == "no depth"), splits=())
    out = tmp_path / "preset.toml"
    result = CliRunner().invoke(main, ["scenes", "fit-config", "--data", str(folder), "--out", str(out)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and str(folder) in lines[0] and message in lines[0], result.stderr
    assert not out.exists() and not list(tmp_path.glob(".preset.toml*"))


def test_calibration_on_a_library_is_reproduced_by_the_written_config(table_scenes, lmo_library, tmp_path):
    """Two bisection trials of two physics scenes each; generating the same two scenes from the
    written TOML gives the visible shares the calibration reported for the level it kept."""
    out = tmp_path / "preset.toml"
    result = CliRunner().invoke(main, ["scenes", "fit-config", "--data", str(table_scenes), "--out", str(out),
                                       "--objects", str(lmo_library), "--calibrate-scenes", "2",
                                       "--calibrate-trials", "2"])
    assert result.exit_code == 0, result.output
    assert result.stderr.count("kpgen: calibration: level") == 2
    written = tomllib.loads(out.read_text())
    ladder = fit_config.ladder_for(fit_config.measure(table_scenes).shares())
    assert {key: written[key] for key in ladder.base} == ladder.base
    level = next(k for k, rung in enumerate(ladder.levels) if all(written[key] == v for key, v in rung.items()))
    assert f"calibrated on 2 scenes of {lmo_library}" in out.read_text()
    again = tmp_path / "again"
    made = CliRunner().invoke(main, ["scenes", "generate", "--objects", str(lmo_library), "--out", str(again),
                                     "--num-scenes", "2", "--config", str(out)])
    assert made.exit_code == 0, made.output
    shares = fit_config.visible_shares(stats.scene_values(again).array("visib_fract"))
    row = next(line for line in result.stdout.splitlines() if line.startswith("visible below"))
    assert row.endswith(f"{fit_config._shares_text(shares)} ({ladder.name}, level {level})")


def test_the_ladder_follows_how_deeply_the_target_hides_its_objects():
    # LM-O test scene 2 (issue 13): 54 % below 0.9 visible, 18 % below 0.5: piles
    assert fit_config.ladder_for((0.54, 0.18)) is fit_config.PILES
    # YCB-Video's ycbv_mini frames: 50 % and none: staged
    assert fit_config.ladder_for((0.50, 0.0)) is fit_config.STAGED
    for ladder in (fit_config.PILES, fit_config.STAGED):  # least occluded first
        below_09 = [shares[0] for shares in ladder.nominal]
        assert below_09 == sorted(below_09) and len(ladder.nominal) == len(ladder.levels)
