"""Placement "physics": objects settled by pybullet rest on the table and on each other,
deterministically, and the presets named after test sets hide more of the objects."""

import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from conftest import SHARED_MESHES, asset
from kpgen.errors import InputError
from kpgen.mesh import load_model, model_from_trimesh

pytest.importorskip("pybullet", reason="placement 'physics' needs pybullet")

from kpgen.datasets.synth.physics import HULL_TOLERANCE_M, collision_hull, drop_poses, settle  # noqa: E402
from kpgen.datasets.synth.presets import PRESETS, preset  # noqa: E402
from kpgen.datasets.synth.scene import make_assets, render_sample, sample_scene  # noqa: E402
from kpgen.datasets.synth.settings import settings_from_dict  # noqa: E402
from kpgen.timing import StageTimer  # noqa: E402

TOLERANCE_M = 0.003
SMALL_CAMERA = [286.2, 286.8, 161.6, 120.5, 320, 240]  # LineMOD's K at half resolution


@pytest.fixture(scope="module")
def lmo_models():
    return [load_model(asset(SHARED_MESHES[name])) for name in ("ape", "can", "duck")]


def _pile(models, seed=3, count=9):
    """``count`` instances of ``models`` dropped in random orientations over a 12 cm square."""
    rng = np.random.default_rng(seed)
    chosen = [models[i % len(models)] for i in range(count)]
    rotations = [Rotation.random(random_state=rng).as_matrix() for _ in chosen]
    return chosen, drop_poses(chosen, rotations, rng.uniform(-0.06, 0.06, (count, 2)))


def _world_vertices(model, pose):
    return model.vertices @ pose[:3, :3].T + pose[:3, 3]


def _depth_inside(points, equations):
    """(N,) metres each point lies inside the convex hull whose facet ``equations`` (scipy's
    ConvexHull.equations) are given (<= 0: outside)."""
    return -(points @ equations[:, :3].T + equations[:, 3]).max(axis=1)


def test_settled_pile_rests_on_the_table_and_on_itself(lmo_models):
    models, start = _pile(lmo_models)
    settled = settle(models, start)
    assert all(p is not None for p in settled)
    # Objects collide as their convex hulls: the hulls' corners tell contact and penetration.
    hulls = [ConvexHull(_world_vertices(m, p)) for m, p in zip(models, settled)]
    points = [hull.points[hull.vertices] for hull in hulls]
    hulls = [hull.equations for hull in hulls]
    for pose in settled:
        R = pose[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
    for i, mine in enumerate(points):
        assert mine[:, 2].min() > -TOLERANCE_M  # nothing sinks into the table
        others = [_depth_inside(mine, theirs) for j, theirs in enumerate(hulls) if j != i]
        assert max(d.max() for d in others) < TOLERANCE_M  # no interpenetration
        on_table = mine[:, 2].min() < TOLERANCE_M
        mine_in_theirs = max(d.max() for d in others)
        theirs_in_mine = max(_depth_inside(theirs, hulls[i]).max() for j, theirs in enumerate(points) if j != i)
        on_another = max(mine_in_theirs, theirs_in_mine) > -TOLERANCE_M  # a corner on a face, either way
        assert on_table or on_another, f"instance {i} floats {mine[:, 2].min():.3f} m above the table"
    moved = [np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(start, settled)]
    assert min(moved) > 0.01  # they did fall from where they started


def test_a_tilted_box_falls_flat_on_a_face():
    box = model_from_trimesh(trimesh.creation.box(extents=(0.2, 0.1, 0.04)), "slab")
    tilt = Rotation.from_euler("xyz", [25, 10, 40], degrees=True).as_matrix()
    (pose,) = settle([box], drop_poses([box], [tilt], np.zeros((1, 2))))
    # the thinnest axis (z, 4 cm) ends vertical and the centre 2 cm above the table
    assert abs(abs(pose[2, 2]) - 1.0) < 1e-3
    assert abs(pose[2, 3] - 0.02) < TOLERANCE_M
    assert abs(_world_vertices(box, pose)[:, 2].min()) < TOLERANCE_M


def test_collision_hulls_are_few_points_within_the_tolerance_of_the_mesh_hull(lmo_models):
    for model in lmo_models:
        points, centroid, volume = collision_hull(model)
        exact = ConvexHull(model.vertices)
        assert volume == pytest.approx(exact.volume, rel=1e-9)  # the mass is the exact hull's
        solid = exact.points[exact.vertices]
        assert np.allclose(centroid, solid.mean(axis=0), atol=0.02)  # inside, near the middle
        assert len(points) <= len(solid) / 4
        simple = ConvexHull(points + centroid)
        gaps = np.linalg.norm((points + centroid)[:, None] - solid[None], axis=2).min(axis=1)
        assert gaps.max() < 1e-9  # a subset of the hull's vertices: never larger than it
        # every vertex of the exact hull lies within the tolerance of the simple hull
        assert _depth_inside(solid, simple.equations).min() >= -HULL_TOLERANCE_M
        assert simple.volume > 0.95 * exact.volume


DETERMINISM = """
import sys, numpy as np
sys.path.insert(0, 'tests')
from test_physics import _pile
from conftest import SHARED_MESHES
from kpgen.datasets.synth.physics import settle
from kpgen.mesh import load_model
models, start = _pile([load_model(SHARED_MESHES[n]) for n in ("ape", "can", "duck")])
sys.stdout.buffer.write(np.stack(settle(models, start)).tobytes())
"""


def test_same_start_same_bytes_in_this_and_another_process(lmo_models):
    models, start = _pile(lmo_models)
    here = np.stack(settle(models, start))
    assert np.stack(settle(models, start)).tobytes() == here.tobytes()
    other = subprocess.run([sys.executable, "-c", DETERMINISM], capture_output=True, check=True).stdout
    assert other == here.tobytes()  # and nothing else: pybullet's build-time line is dropped
    models, start = _pile(lmo_models, seed=4)
    assert np.stack(settle(models, start)).tobytes() != here.tobytes()


def test_importing_pybullet_prints_nothing():
    # pybullet's C code prints "pybullet build time: ..." on import (stderr today, stdout in
    # older versions), into the output of every kpgen process that places objects by physics.
    code = "from kpgen.datasets.synth.physics import _pybullet; p = _pybullet(); p.disconnect(p.connect(p.DIRECT))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, check=True)
    assert (result.stdout, result.stderr) == (b"", b"")


def test_the_stage_timer_hears_the_settling_and_only_with_physics(lmo_models):
    objects = dict(zip((1, 5, 9), lmo_models))
    seconds = {}
    for placement in ("table", "physics"):
        settings = settings_from_dict({"placement": placement, "objects_per_scene": [3, 3], "distractors": [0, 0]})
        timer, start = StageTimer(), time.perf_counter()
        sample_scene(make_assets(objects, settings, 0), settings, np.random.default_rng(0), timer)
        seconds[placement] = (dict(timer.seconds), time.perf_counter() - start)
    assert seconds["table"][0] == {}
    physics, total = seconds["physics"][0]["physics"], seconds["physics"][1]
    assert 0 < physics <= total


def test_presets_load_and_bad_ones_are_refused():
    placements = {name: settings_from_dict(preset(name), f"preset {name}").placement for name in PRESETS}
    assert placements == {"lmo": "physics", "ycbv": "table"}
    with pytest.raises(InputError, match="unknown scene preset 'bop'; known: lmo, ycbv"):
        preset("bop")
    with pytest.raises(InputError, match="occluders .* need placement = 'physics'"):
        settings_from_dict({"placement": "table", "occluders": [1, 2]})


def _visibility(objects, config, seeds, renderer):
    settings = settings_from_dict({**config, "intrinsics": SMALL_CAMERA})
    assets = make_assets(objects, settings, seed=5)
    samples = [render_sample(renderer, assets, settings, seed) for seed in seeds]
    return samples, np.concatenate([s.visib_fract for s in samples])


def test_lmo_preset_hides_more_than_the_defaults_and_repeats_its_bytes(lmo_models, renderer):
    objects = dict(zip((1, 5, 9), lmo_models))
    seeds = range(3)
    _, default = _visibility(objects, {}, seeds, renderer)
    samples, lmo = _visibility(objects, preset("lmo"), seeds, renderer)
    assert np.mean(lmo < 0.9) > np.mean(default < 0.9) + 0.05
    assert np.mean(lmo) < np.mean(default)
    assert min(len(s.obj_id) for s in samples) >= 6  # a pile of 7-8 objects, few fall off
    again, _ = _visibility(objects, preset("lmo"), seeds[:1], renderer)
    assert again[0].rgb.tobytes() == samples[0].rgb.tobytes()
    assert again[0].pose.tobytes() == samples[0].pose.tobytes()
