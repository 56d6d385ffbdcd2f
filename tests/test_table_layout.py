"""Placement "table": footprints never overlap, every object that fits is placed, and the
"staged" arrangement puts the tall objects behind the short ones, as YCB-Video's scenes are."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import trimesh

from conftest import ASSETS, asset
from kpgen.datasets.store.shards import Dataset
from kpgen.datasets.synth.presets import preset
from kpgen.datasets.synth.scene import make_assets, render_sample, sample_scene
from kpgen.datasets.synth.settings import settings_from_dict
from kpgen.errors import InputError
from kpgen.geometry import convex_outline, invert, outlines_apart
from kpgen.mesh import load_model, model_from_trimesh

YCBV_MODELS = ASSETS / "ycbv_mini" / "models"
YCBV_NAMES = ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "006_mustard_bottle")
SMALL_YCB_CAMERA = [266.7, 266.9, 78.2, 60.3, 160, 120]  # YCB-Video's K at a quarter of its size


def square(x0, y0, side=1.0):
    return np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]], dtype=float)


def test_outlines_apart_is_the_gap_along_the_separating_axis():
    a = square(0, 0)
    assert outlines_apart(a, square(1.5, 0), 0.49) and not outlines_apart(a, square(1.5, 0), 0.51)
    assert not outlines_apart(a, square(0.5, 0.5), 0.0)  # overlapping
    # a diamond whose left corner lies 0.1 right of the square: 0.1 apart along the square's edge normal
    diamond = np.array([[2.0, 0.5], [2.9, -0.4], [3.8, 0.5], [2.9, 1.4]]) - [0.9, 0]
    assert outlines_apart(a, diamond, 0.09) and not outlines_apart(a, diamond, 0.11)
    # diagonal neighbours: apart along a diamond edge normal only, by (1.5 - 1) / sqrt(2)
    corner = np.array([[1.0, 1.5], [1.5, 1.0], [2.5, 2.0], [2.0, 2.5]])
    assert outlines_apart(a, corner, 0.35) and not outlines_apart(a, corner, 0.36)
    points = np.random.default_rng(0).normal(size=(200, 2))
    outline = convex_outline(points)
    (ax, ay), (bx, by) = outline[1] - outline[0], outline[2] - outline[1]
    assert ax * by - ay * bx > 0  # counter-clockwise


def household_objects() -> dict:
    """Boxes and cylinders of YCB-Video sizes (metres): a cracker box, a sugar box, a can, a mug."""
    meshes = [trimesh.creation.box((0.16, 0.06, 0.21)), trimesh.creation.box((0.09, 0.04, 0.18)),
              trimesh.creation.cylinder(0.05, 0.14), trimesh.creation.cylinder(0.04, 0.08)]
    return {i: model_from_trimesh(mesh, f"object_{i}") for i, mesh in enumerate(meshes, start=1)}


def world_placement(scene) -> list:
    """(model, object-to-world (4,4)) of each object, and the camera's world position (3,)."""
    table_to_camera = scene.others[-1][1]
    return [(model, invert(table_to_camera) @ pose) for _, model, pose in scene.objects], invert(table_to_camera)[:3, 3]


def footprints(placed, mm=0.25) -> list:
    """(H,W) bool per (model, pose) of ``placed``: its footprint on the table, rasterised at
    ``mm`` per pixel over the box that holds them all."""
    outlines = [(m.vertices @ p[:3, :3].T + p[:3, 3])[:, :2] * 1000 / mm for m, p in placed]
    low = np.floor(np.min([o.min(axis=0) for o in outlines], axis=0))
    width, height = (np.ceil(np.max([o.max(axis=0) for o in outlines], axis=0) - low) + 1).astype(int)
    images = []
    for outline in outlines:
        image = np.zeros((height, width), np.uint8)
        cv2.fillConvexPoly(image, cv2.convexHull(np.round(outline - low).astype(np.int32)), 1)
        images.append(image.astype(bool))
    return images


@pytest.mark.parametrize("arrangement", ["scatter", "staged"])
def test_footprints_never_overlap_and_all_objects_that_fit_are_placed(arrangement):
    objects = household_objects()
    settings = settings_from_dict({"arrangement": arrangement, "occlusion": 1.0, "objects_per_scene": [4, 4],
                                   "repeats": False, "distractors": [0, 0], "camera_distance": [0.9, 1.1]})
    assets = make_assets(objects, settings, seed=0)
    rng = np.random.default_rng(1)
    for _ in range(12):
        scene = sample_scene(assets, settings, rng)
        assert sorted(i for i, _, _ in scene.objects) == [1, 2, 3, 4]  # at 1 m they all fit
        placed, _ = world_placement(scene)
        shapes = footprints(placed)
        for i in range(len(shapes)):
            for j in range(i):
                assert not (shapes[i] & shapes[j]).any()
        for model, pose in placed:  # resting on the table
            assert abs((model.vertices @ pose[:3, :3].T + pose[:3, 3])[:, 2].min()) < 1e-6


def tall_behind_short(settings, scenes=30) -> float:
    """Share of scenes whose tallest object stands further from the camera than its shortest."""
    assets = make_assets(household_objects(), settings, seed=0)
    rng, behind = np.random.default_rng(2), []
    for _ in range(scenes):
        placed, eye = world_placement(sample_scene(assets, settings, rng))
        heights = [np.ptp((m.vertices @ p[:3, :3].T)[:, 2]) for m, p in placed]
        ranges = [np.linalg.norm(p[:2, 3] + p[:2, :3] @ m.center - eye[:2]) for m, p in placed]
        behind.append(ranges[int(np.argmax(heights))] > ranges[int(np.argmin(heights))])
    return float(np.mean(behind))


def test_staged_puts_the_tall_objects_behind_the_short_ones():
    base = {"occlusion": 1.0, "objects_per_scene": [4, 4], "repeats": False, "distractors": [0, 0]}
    staged = tall_behind_short(settings_from_dict({**base, "arrangement": "staged"}))
    scattered = tall_behind_short(settings_from_dict(base))
    assert staged >= 0.85
    assert scattered <= 0.65  # by chance about half


def test_staged_needs_the_table_and_a_known_arrangement():
    with pytest.raises(InputError, match="arrangement = 'staged' needs placement = 'table'"):
        settings_from_dict({"arrangement": "staged", "placement": "floating"})
    with pytest.raises(InputError, match="arrangement 'rows' is not one of scatter, staged"):
        settings_from_dict({"arrangement": "rows"})


def test_ycbv_preset_hides_objects_in_part_but_seldom_wholly(renderer):
    """The five ycbv_mini frames: 50 % of the instances below 0.9 visible, none below 0.5."""
    objects = {i: load_model(asset(YCBV_MODELS / name / "textured_simple.obj"), "m")
               for i, name in enumerate(YCBV_NAMES, start=1)}
    settings = settings_from_dict({**preset("ycbv"), "intrinsics": SMALL_YCB_CAMERA})
    assets = make_assets(objects, settings, seed=5)
    visible = np.concatenate([render_sample(renderer, assets, settings, seed).visib_fract for seed in range(12)])
    assert len(visible) == 12 * 4
    assert 0.3 <= np.mean(visible < 0.9) <= 0.7
    assert np.mean(visible < 0.5) <= 0.1


def test_generate_with_the_ycbv_preset_from_bare_meshes(tmp_path):
    """A new user's first run: the built-in example meshes, no keypoint files, --preset ycbv."""
    meshes, out = tmp_path / "meshes", tmp_path / "ds"
    kpgen = [sys.executable, "-m", "kpgen.cli.main"]
    assert subprocess.run([*kpgen, "examples", meshes], capture_output=True).returncode == 0
    config = tmp_path / "small.toml"
    config.write_text(f"intrinsics = {SMALL_YCB_CAMERA}\n")
    done = subprocess.run([*kpgen, "scenes", "generate", "--objects", meshes, "--out", out, "--num-scenes", "2",
                           "--preset", "ycbv", "--config", config], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    settings = json.loads((out / "manifest.json").read_text())["settings"]
    assert (settings["placement"], settings["arrangement"], settings["occlusion"]) == ("table", "staged", 1.0)
    assert all((out / "keypoints" / f"{name}_8_kps.txt").is_file() for name in ("box", "can"))  # selected
    dataset = Dataset(out)
    assert len(dataset) == 2
    assert [int((dataset.read(i).obj_id >= 0).sum()) for i in range(2)] == [2, 2]  # both objects, no repeats
