"""Sensor statistics (datasets/sensor_stats.py) on inputs with known answers, the fit's round
trip through apply_sensor, and the real LM-O / YCB-Video frames."""

import dataclasses

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ASSETS, LMO, asset, mirror
from kpgen.cli.main import main
from kpgen.datasets.analysis.sensor_fit import (MAX_EDGE_PX, edge_distance, edge_profile, fit_dataset, fit_sensor,
                                                frame_stats, hole_areas, noise_table, sensor_stats)
from kpgen.datasets.convert.from_bop import from_bop
from kpgen.datasets.convert.from_ycbv import from_ycbv
from kpgen.datasets.synth.camera import camera_from_toml
from kpgen.datasets.synth.sensor import SensorModel, apply_sensor, sensor_from_toml
from kpgen.errors import InputError

H, W = 240, 320


def stepped(z_back=1.2, z_front=1.0):
    """(depth (H,W) float32 m, labels (H,W) uint8): a plane with a square 20 cm in front of it."""
    depth = np.full((H, W), z_back, np.float32)
    labels = np.ones((H, W), np.uint8)
    depth[60:180, 100:220] = z_front
    labels[60:180, 100:220] = 2
    return depth, labels


def test_edge_distance_counts_window_half_widths():
    depth, _ = stepped()
    distance = edge_distance(depth, 0.02)
    row = distance[120]
    assert row[99] == 1 and row[100] == 1 and row[98] == 2 and row[101] == 2  # both sides of the step
    assert row[95] == 5 and row[160] == MAX_EDGE_PX + 1
    assert distance[0, 160] == MAX_EDGE_PX + 1  # the image border is no edge
    assert edge_distance(np.zeros((5, 5), np.float32), 0.02).max() == 0


def test_noise_of_known_std_recovered_by_distance():
    rng = np.random.default_rng(3)
    zs = (0.6, 1.0, 1.6)
    exact = np.repeat(np.array(zs, np.float32), H * W // 3).reshape(H, W)
    labels = np.repeat(np.arange(1, 4, dtype=np.uint8), H * W // 3).reshape(H, W)
    sigma = 0.002 * exact**2
    measured = exact + sigma * rng.standard_normal((H, W)).astype(np.float32) + 0.004  # a pose offset
    rows = {round(r["z_low"], 1): r for r in noise_table(frame_stats(measured, exact, labels, 0.02))}
    for z in zs:
        row = rows[round(z, 1)]
        assert row["mad_std_mm"] == pytest.approx(2.0 * z * z, rel=0.05)
        assert row["std_mm"] == pytest.approx(2.0 * z * z, rel=0.05)


def test_known_edge_dropout_and_holes():
    exact, labels = stepped()
    rng = np.random.default_rng(5)
    distance = edge_distance(exact, 0.02)
    measured = exact.copy()
    measured[(distance <= 2) & (rng.random((H, W)) < 0.4)] = 0
    holes = [(20, 20, 3), (200, 30, 5), (130, 160, 4)]  # interior squares: centre y, x, side
    for y, x, side in holes:
        measured[y:y + side, x:x + side] = 0
    stats = frame_stats(measured, exact, labels, 0.02)
    rates = edge_profile(stats)
    assert rates[0] == pytest.approx(0.4, abs=0.04) and rates[1] == pytest.approx(0.4, abs=0.04)
    assert (rates[2:MAX_EDGE_PX] == 0).all()
    assert sorted(stats.holes) == sorted(side * side for *_, side in holes)
    assert rates[-1] == pytest.approx(sum(s * s for *_, s in holes) / stats.edge_pixels[-1])
    fitted = fit_sensor(stats)
    assert fitted.edge_width_px == 2 and fitted.edge_dropout == pytest.approx(0.4, abs=0.04)


def test_hole_areas_are_8_connected_components():
    mask = np.zeros((10, 10), bool)
    mask[1, 1] = mask[2, 2] = True  # diagonal neighbours: one hole
    mask[5:8, 5:9] = True
    assert sorted(hole_areas(mask)) == [2, 12]
    assert hole_areas(np.zeros((4, 4), bool)).size == 0


def test_fit_recovers_noise_growth_on_planes_at_several_depths():
    truth = SensorModel(sigma_base_m=0.001, sigma_quadratic=0.003, edge_dropout=0.0, hole_fraction=0.0)
    exact = np.repeat(np.array([0.6, 0.9, 1.3, 1.8], np.float32), H * W // 4).reshape(H, W)
    labels = np.repeat(np.arange(1, 5, dtype=np.uint8), H * W // 4).reshape(H, W)
    stats = frame_stats(apply_sensor(exact, truth, 11), exact, labels, 0.02)
    fitted = fit_sensor(stats)
    assert fitted.sigma_quadratic == pytest.approx(0.003, rel=0.15)
    assert fitted.sigma_base_m == pytest.approx(0.001, abs=0.0005)
    assert fitted.kind == "custom"


@pytest.fixture(scope="module")
def real(tmp_path_factory, renderer, ycbv_keypoints):
    """{"lmo": LM-O frame 3, "ycbv": the five ycbv_mini frames} imported as kpgen datasets."""
    root = tmp_path_factory.mktemp("sensor")
    kps = root / "kps"
    kps.mkdir()
    for obj_id, name in {1: "ape", 5: "can", 9: "duck"}.items():
        (kps / f"obj_{obj_id:06d}_8_kps.txt").symlink_to(asset(ASSETS / "ffb6d_reference") / f"{name}_8_kps.txt")
    from_bop(mirror(asset(LMO), root / "bop"), "test", root / "lmo", renderer=renderer, keypoints_dir=kps)
    from_ycbv(asset(ASSETS / "ycbv_mini"), root / "ycbv", renderer, keypoints_dir=ycbv_keypoints)
    return {"lmo": root / "lmo", "ycbv": root / "ycbv"}


def test_fit_round_trip_on_rendered_depth_of_real_scenes(real, renderer):
    truth = SensorModel.structured_light(sigma_base_m=0.002, edge_dropout=0.6, edge_width_px=1,
                                         hole_fraction=0.03, hole_size_px=6.0)
    _, simulated = sensor_stats(real["ycbv"], renderer, simulate=truth, seed=2)
    fitted = fit_sensor(simulated)  # its base keeps sigma_quadratic 0.0015: frames span 0.85-1.15 m
    assert fitted.sigma_base_m == pytest.approx(0.002, abs=0.0003)
    assert fitted.edge_width_px == 1 and fitted.edge_dropout == pytest.approx(0.6, abs=0.05)
    assert fitted.hole_fraction == pytest.approx(0.03, rel=0.2)
    assert fitted.hole_size_px == pytest.approx(6.0, rel=0.35)


def test_real_frames_give_plausible_figures(real, renderer):
    for name, folder in real.items():
        stats, _ = sensor_stats(folder, renderer)
        rows = [r for r in noise_table(stats) if r["pixels"] >= 1000]
        assert rows, name
        for row in rows:  # Kinect / Xtion at about 1 m: a few millimetres
            assert 0.8 <= row["z_mean"] <= 1.2 and 1.0 < row["mad_std_mm"] < 6.0, (name, row)
        rates = edge_profile(stats)
        assert np.isfinite(rates).all() and (rates >= 0).all() and (rates <= 1).all()
        assert rates[0] > rates[-1]  # more readings are missing next to depth edges than inside
    model, real_stats, fitted_stats = fit_dataset(real["ycbv"], renderer)
    assert 0.001 < model.sigma_base_m < 0.004 and 1 <= model.edge_width_px <= 4
    assert 0.1 < model.edge_dropout < 0.6 and 0.002 < model.hole_fraction < 0.05 and 2 < model.hole_size_px < 20
    assert edge_profile(fitted_stats)[-1] == pytest.approx(edge_profile(real_stats)[-1], rel=0.2)


def test_cli_fit_writes_a_loadable_sensor_file(real, tmp_path):
    out = tmp_path / "sensor.toml"
    result = CliRunner().invoke(main, ["sensor", "fit", "--data", str(real["lmo"]), "--out", str(out)])
    assert result.exit_code == 0, result.output
    model = sensor_from_toml(out)
    assert model.kind == "custom" and 0.0005 < model.sigma_base_m < 0.004
    camera = camera_from_toml(out)  # the same file holds the colour camera fitted to the RGB frames
    assert camera.kind == "custom" and camera.noise_a > 0 and "colour camera" in result.output
    assert dataclasses.replace(model) == model
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor]\nnoise = 1\n")
    with pytest.raises(InputError, match="unknown: noise"):
        sensor_from_toml(bad)
    result = CliRunner().invoke(main, ["sensor", "fit", "--data", str(tmp_path / "none")])
    assert result.exit_code == 2 and "kpgen: error:" in result.output and not (tmp_path / "none").exists()


def test_scene_settings_take_a_fitted_sensor_file(tmp_path):
    """`sensor = "x.toml"` in the scene settings is that file's SensorModel; a bad one is one line."""
    from kpgen.datasets.synth.sensor import sensor_toml
    from kpgen.datasets.synth.settings import sensor_model, settings_from_dict

    fitted = dataclasses.replace(SensorModel.structured_light(), sigma_base_m=0.004, hole_fraction=0.05)
    path = tmp_path / "sensor.toml"
    path.write_text(sensor_toml(fitted))
    settings = settings_from_dict({"sensor": str(path)})
    assert sensor_model(settings.sensor) == fitted
    with pytest.raises(InputError, match="nor a sensor .toml file"):
        settings_from_dict({"sensor": "kinect"})
    (tmp_path / "bad.toml").write_text("[sensor]\nsigma_base_m = 'loud'\n")
    with pytest.raises(InputError):
        settings_from_dict({"sensor": str(tmp_path / "bad.toml")})
