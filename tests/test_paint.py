"""Paint for meshes without appearance: a solid texture fixed to the object (the colour at a
pixel is the paint at the object point that analytic geometry puts there, from any pose),
hard bands of palette colours or a blend between two, and never on a mesh that has its own
appearance."""

import numpy as np
import pytest
import trimesh

from kpgen.datasets.synth.paint import draw_paint, paint_colours, painted_albedo
from kpgen.datasets.synth.photo import sample_paints
from kpgen.datasets.synth.settings import settings_from_dict
from kpgen.geometry import intrinsics
from kpgen.mesh import model_from_trimesh

W, H = 320, 240
K = intrinsics(300.0, 300.0, 159.5, 119.5)
HALF = np.array([0.1, 0.1, 0.05])  # the box's half extents, m


def _spin(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _face_points(pose: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N,3) object-frame points of the pixels (rows, cols) on the box face z = -HALF[2], which
    faces the camera under a pose that spins the box about the optical axis: the ray through
    each pixel meets the plane at camera depth t_z - HALF[2]."""
    depth = pose[2, 3] - HALF[2]
    camera = np.column_stack([(cols - K[0, 2]) / K[0, 0] * depth, (rows - K[1, 2]) / K[1, 1] * depth,
                              np.full(len(rows), depth)])
    return (camera - pose[:3, 3]) @ pose[:3, :3]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paint_is_fixed_to_the_object_in_every_pose(renderer, seed):
    box = model_from_trimesh(trimesh.creation.box(extents=2 * HALF), "box")
    paint = draw_paint(np.random.default_rng(seed))
    for angle, translation in ((0.0, [0.0, 0.0, 0.6]), (0.7, [0.05, -0.03, 0.7]), (2.1, [-0.04, 0.02, 0.5])):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = _spin(angle), translation
        rendered = renderer.render([(box, pose)], K, W, H)
        albedo = painted_albedo(rendered, K, [pose], [paint])
        rows, cols = np.nonzero(rendered.instance == 1)
        expected = paint_colours(paint, _face_points(pose, rows, cols))
        same = np.all(albedo[rows, cols] == expected, axis=1)
        assert len(rows) > 5000 and same.mean() > 0.99, (angle, same.mean())
        assert np.array_equal(albedo[rendered.instance == 0], rendered.rgb[rendered.instance == 0])


def test_bands_are_palette_colours_and_blends_lie_between_two():
    points = np.random.default_rng(0).uniform(-0.2, 0.2, (20000, 3))
    kinds = set()
    for seed in range(40):
        paint = draw_paint(np.random.default_rng(seed))
        colours = paint_colours(paint, points).astype(int)
        assert 2 <= len(paint.palette) <= 4
        if paint.bands:
            found = {tuple(c) for c in np.unique(colours, axis=0)}
            assert found <= {tuple(int(v) for v in c) for c in paint.palette}
            assert len(found) >= 2  # bands of more than one colour over a 40 cm cube
        else:
            a, b = paint.palette[:2].astype(int)
            low, high = np.minimum(a, b), np.maximum(a, b)
            assert np.all((colours >= low) & (colours <= high))
        kinds.add(bool(paint.bands))
    assert kinds == {True, False}


def test_only_meshes_without_appearance_are_painted():
    flat = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    flat.visual.vertex_colors = [200, 40, 40, 255]
    varied = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    varied.visual.vertex_colors = np.random.default_rng(0).integers(0, 256, (len(varied.vertices), 4))
    models = [model_from_trimesh(flat, "flat"), model_from_trimesh(varied, "varied"),
              model_from_trimesh(trimesh.creation.icosphere(2, radius=0.05), "bare")]
    painted = sample_paints(models, settings_from_dict({}), np.random.default_rng(0))
    assert [p is not None for p in painted] == [True, False, True]
    as_is = sample_paints(models, settings_from_dict({"untextured": "as_is"}), np.random.default_rng(0))
    assert as_is == [None, None, None]
