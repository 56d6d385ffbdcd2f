"""The procedural example objects: geometry, UVs, texture, determinism and SIFT richness."""

import cv2
import numpy as np
import pytest
import trimesh

from kpgen import examples
from kpgen.geometry import look_at, square_intrinsics
from kpgen.keypoints.viewpoints import fill_distance
from kpgen.mesh import load_model

# documented extents, metres (x, y, z)
EXTENTS = {"can": (0.066, 0.066, 0.122), "box": (0.150, 0.050, 0.100)}
VIEW_SIZE = 480


@pytest.fixture(scope="module")
def glb_dirs(tmp_path_factory):
    """Example GLBs written twice with seed 0 and once with seed 1."""
    dirs = {}
    for key, seed in (("a", 0), ("b", 0), ("c", 1)):
        d = tmp_path_factory.mktemp(f"examples_{key}")
        paths = examples.write_examples(d, seed=seed)
        assert sorted(p.name for p in paths) == ["box.glb", "can.glb"]
        dirs[key] = d
    return dirs


@pytest.fixture(scope="module")
def loaded(glb_dirs):
    """name -> mesh loaded back from the seed-0 GLB."""
    return {name: trimesh.load(glb_dirs["a"] / f"{name}.glb", force="mesh") for name in EXTENTS}


def texture_of(mesh) -> np.ndarray:
    """The base-colour texture as RGB uint8 (H, W, 3)."""
    material = mesh.visual.material
    image = getattr(material, "baseColorTexture", None) or material.image
    return np.asarray(image.convert("RGB"))


def render(renderer, path, direction, size=VIEW_SIZE):
    """Unlit render of the GLB at ``path`` from ``direction``, through kpgen's loader and
    renderer, the object filling 92% of the view: RGB uint8 (size, size, 3), depth float32 m."""
    model = load_model(path)
    K = square_intrinsics(size, fov_deg=35.0)
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    distance = fill_distance(model.radius, K, (size, size), 0.92)
    pose = look_at(model.center + distance * direction, model.center)
    result = renderer.render([(model, pose)], K, size, size)
    return result.rgb, result.depth


def sift_in_silhouette(colour, depth, margin=5):
    """SIFT keypoints inside the silhouette shrunk by `margin` px (no outline keypoints)."""
    mask = (depth > 0).astype(np.uint8) * 255
    mask = cv2.erode(mask, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8))
    gray = cv2.cvtColor(colour, cv2.COLOR_RGB2GRAY)
    return cv2.SIFT_create().detect(gray, mask)


VIEWS = {
    "can": [(1, 0, 0.3), (-0.5, 0.8, 0.2), (-0.3, -1, 0.4), (0.2, 0.1, 1), (0.3, -0.2, -1)],
    "box": [(0.3, -1, 0.4), (-0.4, 1, 0.3), (1, -0.3, 0.5), (-1, -0.6, 0.5), (0.2, -0.3, 1),
            (0.3, 0.4, -1)],
}


@pytest.mark.parametrize("name", sorted(EXTENTS))
def test_closed_outward_geometry(loaded, name):
    mesh = loaded[name]
    closed = trimesh.Trimesh(mesh.vertices, mesh.faces)  # merge the UV-seam duplicates by position
    assert closed.is_watertight
    assert closed.is_winding_consistent
    assert closed.volume > 0
    # both objects are convex and centred at 0: every face must point away from the origin
    assert np.all(np.einsum("ij,ij->i", closed.face_normals, closed.triangles_center) > 0)


@pytest.mark.parametrize("name", sorted(EXTENTS))
def test_extents_centred(loaded, name):
    mesh = loaded[name]
    np.testing.assert_allclose(mesh.extents, EXTENTS[name], atol=1e-3)
    np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-3)


@pytest.mark.parametrize("name", sorted(EXTENTS))
def test_uv_and_texture(loaded, name):
    mesh = loaded[name]
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
    uv = mesh.visual.uv
    assert uv.shape == (len(mesh.vertices), 2)
    assert uv.min() >= 0.0 and uv.max() <= 1.0
    image = texture_of(mesh)
    assert image.shape == (examples.TEXTURE_SIZE, examples.TEXTURE_SIZE, 3)
    assert image.dtype == np.uint8
    # rich: SIFT finds many keypoints on the atlas
    keypoints = cv2.SIFT_create().detect(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
    assert len(keypoints) > 300


def test_same_seed_same_bytes(glb_dirs):
    for name in EXTENTS:
        a = (glb_dirs["a"] / f"{name}.glb").read_bytes()
        assert a == (glb_dirs["b"] / f"{name}.glb").read_bytes()
        assert a != (glb_dirs["c"] / f"{name}.glb").read_bytes()


def test_seed_accepts_generator():
    a = examples.make_box(np.random.default_rng(3)).visual.material.baseColorTexture
    b = examples.make_box(3).visual.material.baseColorTexture
    assert np.array_equal(np.asarray(a), np.asarray(b))


def test_in_memory_meshes():
    can, box = examples.make_can(), examples.make_box()
    assert len(box.vertices) == 24 and len(box.faces) == 12
    n = len(can.faces) // 4
    assert len(can.vertices) == 4 * n + 4  # 2 (n + 1) side with seam + 2 (n + 1) lids
    assert set(examples.EXAMPLES) == {"can", "box"}


@pytest.mark.parametrize("name", sorted(EXTENTS))
def test_rendered_views_rich_in_sift(glb_dirs, renderer, name):
    for direction in VIEWS[name]:
        colour, depth = render(renderer, glb_dirs["a"] / f"{name}.glb", direction)
        assert colour.shape == (VIEW_SIZE, VIEW_SIZE, 3)
        fill = (depth > 0).mean()
        assert fill > 0.15, f"{name} {direction}: object fills only {fill:.0%}"
        n = len(sift_in_silhouette(colour, depth))
        assert n > 100, f"{name} from {direction}: only {n} SIFT keypoints"
