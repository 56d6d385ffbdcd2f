"""`scenes generate --into REAL_DS`: objects rendered into real RGB-D frames stand on the frames'
support plane, and the depth compositing hides exactly what lies behind the real surfaces.

The "real" frames are made here with known geometry: a tilted table plane and a box standing
on it, rendered exactly (their depth is what a perfect sensor reads), a flat grey photo."""

import numpy as np
import pytest
import trimesh

from kpgen.datasets.store.shards import FORMAT, FORMAT_VERSION, Sample, depth_to_mm, mm_to_depth, shard_name, \
    write_manifest, write_shard
from kpgen.datasets.synth.into import CONTACT_M, RealFrames, render_into
from kpgen.datasets.synth.scene import make_assets
from kpgen.datasets.synth.settings import settings_from_dict
from kpgen.errors import InputError
from kpgen.geometry import intrinsics, look_at, transform
from kpgen.mesh import model_from_trimesh

W, H = 320, 240
K = intrinsics(280.0, 280.0, 159.5, 119.5)


def _model(mesh, name):
    return model_from_trimesh(mesh, name)


TABLE = _model(trimesh.Trimesh([[-1.5, -1.5, 0], [1.5, -1.5, 0], [1.5, 1.5, 0], [-1.5, 1.5, 0]], [[0, 1, 2], [0, 2, 3]],
                               process=False), "table")
REAL_BOX = _model(trimesh.creation.box(extents=[0.12, 0.12, 0.25]), "realbox")
WALL = _model(trimesh.creation.box(extents=[0.03, 0.7, 0.06]), "wall")  # unannotated clutter, low and wide


def _real_frame(renderer, azimuth):
    """A frame looking down 40 degrees at the table, a box standing 10 cm behind the table's
    centre (annotated: instance 1, object 7) and a low wall across the view 12 cm in front of it
    (not annotated)."""
    eye = 0.9 * np.array([np.cos(azimuth) * np.cos(0.7), np.sin(azimuth) * np.cos(0.7), np.sin(0.7)])
    camera = look_at(eye, np.zeros(3))
    box_world = np.eye(4)
    towards = eye[:2] / np.linalg.norm(eye[:2])
    box_world[:2, 3] = -0.1 * towards
    box_world[2, 3] = 0.125
    box = camera @ box_world
    wall_world = np.eye(4)
    wall_world[:3, :3] = trimesh.transformations.rotation_matrix(azimuth, [0, 0, 1])[:3, :3]
    wall_world[:2, 3], wall_world[2, 3] = 0.12 * towards, 0.03
    result = renderer.render([(TABLE, camera), (REAL_BOX, box), (WALL, camera @ wall_world)], K, W, H)
    return Sample(rgb=np.full((H, W, 3), 128, np.uint8), depth=depth_to_mm(result.depth),
                  depth_filled=depth_to_mm(result.depth), instance=(result.instance == 2).astype(np.uint8),
                  K=K.astype(np.float32), obj_id=np.array([7], np.int16), pose=box[None, :3].astype(np.float32),
                  visib_fract=np.ones(1, np.float32), bbox_visib=np.zeros((1, 4), np.int32)), camera


@pytest.fixture(scope="module")
def real(renderer, tmp_path_factory):
    folder = tmp_path_factory.mktemp("real") / "frames"
    folder.mkdir()
    frames = [_real_frame(renderer, a) for a in (0.3, 2.0)]
    entry = write_shard(folder / shard_name(0), [f for f, _ in frames])
    write_manifest(folder, {"format": FORMAT, "format_version": FORMAT_VERSION, "seed": 0, "settings": {},
                            "objects": [{"id": 7, "name": "realbox"}], "shards": [entry]})
    return folder, frames


@pytest.fixture(scope="module")
def objects():
    can = trimesh.creation.cylinder(radius=0.035, height=0.11, sections=32)
    return {1: _model(can, "can"), 2: _model(trimesh.creation.box(extents=[0.1, 0.07, 0.05]), "brick")}


def _settings(folder, **extra):
    return settings_from_dict({"into": str(folder), "objects_per_scene": [2, 3], "distractors": [0, 0],
                               "sensor": "perfect", "colour_camera": "ideal", **extra})


def _frame_of(sample, frames):
    """The real frame a sample was rendered into: the one whose depth it keeps off the objects."""
    off = sample.instance == 0
    return min(frames, key=lambda f: np.abs(sample.depth[off].astype(int) - f[0].depth[off]).mean())


def test_composited_depth_hides_exactly_what_lies_behind_real_surfaces(renderer, real, objects):
    folder, frames = real
    settings = _settings(folder)
    assets = make_assets(objects, settings, 0)
    frames_in = RealFrames(folder, {1: "can", 2: "brick"}, "background")
    hidden_somewhere = 0
    for seed in range(6):
        sample = render_into(renderer, assets, settings, frames_in, seed)
        frame, camera = _frame_of(sample, frames)
        count = len(sample.obj_id)
        assert count >= 1
        placed = [(objects[int(i)], np.vstack([p, [0, 0, 0, 1]])) for i, p in zip(sample.obj_id, sample.pose)]
        ids, depth = renderer.render_masks(placed, K, W, H)
        real_depth = mm_to_depth(frame.depth)
        expected = (ids > 0) & ((real_depth <= 0) | (depth < real_depth + CONTACT_M))
        assert np.array_equal(sample.instance > 0, expected)
        np.testing.assert_array_equal(sample.instance[expected], ids[expected])
        composite = np.where(expected, depth, real_depth)
        assert np.abs(mm_to_depth(sample.depth) - composite).max() <= 0.0005 + 1e-6  # a perfect sensor, in mm
        hidden_somewhere += int(((ids > 0) & ~expected).sum())
        for model, pose in placed:  # standing on the table: the lowest point on the plane z = 0
            heights = transform(np.linalg.inv(camera) @ pose, model.vertices)[:, 2]
            assert abs(heights.min()) < 0.004
        alone = [(renderer.render_masks([p], K, W, H)[0] > 0).sum() for p in placed]
        np.testing.assert_allclose(sample.visib_fract, [(sample.instance == k).sum() / a for k, a in
                                                        enumerate(alone, start=1)], atol=1e-6)
    assert hidden_somewhere > 0  # the real wall stood in front of some object


def test_labelled_real_objects_keep_their_labels_minus_what_is_now_hidden(renderer, real, objects):
    folder, frames = real
    settings = _settings(folder, into_objects="labelled")
    library = {**objects, 3: REAL_BOX}
    frames_in = RealFrames(folder, {1: "can", 2: "brick", 3: "realbox"}, "labelled")
    for seed in range(3):
        sample = render_into(renderer, make_assets(library, settings, 0), settings, frames_in, seed)
        frame, _ = _frame_of(sample, frames)
        assert sample.obj_id[-1] == 3  # the real box, as the library's object 3
        np.testing.assert_allclose(sample.pose[-1], frame.pose[0], atol=1e-6)
        real_box = sample.instance == len(sample.obj_id)
        assert np.array_equal(real_box, (frame.instance == 1) & ~((sample.instance > 0) & ~real_box))
        assert sample.visib_fract[-1] == pytest.approx(real_box.sum() / (frame.instance == 1).sum(), abs=1e-6)
    with pytest.raises(InputError, match="missing: realbox"):
        RealFrames(folder, {1: "can"}, "labelled")


def test_into_needs_an_imported_dataset(tmp_path):
    with pytest.raises(InputError, match="not a kpgen dataset"):
        settings_from_dict({"into": str(tmp_path)})
