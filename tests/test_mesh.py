"""Mesh loading against the shared assets and their published figures."""

import json
import shutil

import numpy as np
import pytest

from conftest import ASSETS, LMO, SHARED_MESHES, asset
from kpgen.errors import InputError
from kpgen.geometry import look_at, square_intrinsics
from kpgen.mesh import load_model
from meshes import write_box


@pytest.mark.parametrize("obj_id", [1, 5, 9])
def test_lmo_models_match_bop_models_info(obj_id):
    info = json.loads(asset(LMO / "models" / "models_info.json").read_text())[str(obj_id)]
    model = load_model(LMO / "models" / f"obj_{obj_id:06d}.ply")
    assert model.units == "mm" and any("guessed mm" in n for n in model.notes)
    ours = model.bop_info()
    assert ours["diameter"] == pytest.approx(info["diameter"], abs=1e-3)
    for key in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z"):
        assert ours[key] == pytest.approx(info[key], abs=1e-3)
    assert model.parts[0].colors is not None and not model.textured


def test_corners_centre_and_radius_follow_ffb6d(tmp_path):
    model = load_model(write_box(tmp_path, extents=(0.1, 0.2, 0.3)), units="m")
    expected = [[x, y, z] for x in (-0.05, 0.05) for y in (-0.1, 0.1) for z in (-0.15, 0.15)]
    np.testing.assert_allclose(model.corners, expected)
    np.testing.assert_allclose(model.center, 0.0, atol=1e-12)
    assert model.radius == pytest.approx(np.sqrt(0.1**2 + 0.2**2 + 0.3**2) / 2)
    assert model.diameter == pytest.approx(2 * model.radius)


def test_ffb6d_reference_corners_use_the_same_order():
    corners = np.loadtxt(asset(ASSETS / "ffb6d_reference" / "ape_corners.txt"))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    bits = (np.arange(8)[:, None] >> np.array([2, 1, 0])) & 1
    np.testing.assert_allclose(corners, np.where(bits == 1, hi, lo))


def test_textured_meshes_load_with_their_textures():
    banana = load_model(asset(SHARED_MESHES["banana"]))
    assert banana.units == "m" and banana.textured
    assert banana.parts[0].texture.shape == (4096, 4096, 3)
    fuze = load_model(SHARED_MESHES["fuze"])
    assert fuze.textured and fuze.parts[0].texture.shape[2] == 3 and len(fuze.faces) == 1000


def test_glb_scene_transforms_are_applied():
    duck = load_model(asset(SHARED_MESHES["gltf_duck"]))
    # The duck's vertices are about 165 units across; its scene node scales them by 0.01.
    assert 1.0 < duck.diameter < 3.0
    assert duck.textured


def test_mtl_tr_1_does_not_make_an_object_invisible(renderer):
    fuze = load_model(asset(SHARED_MESHES["fuze"]))
    assert "Tr 1.0" in (SHARED_MESHES["fuze"].parent / "fuze.obj.mtl").read_text().replace("000000", "0")
    K = square_intrinsics(200)
    pose = look_at(fuze.center + [0.6, 0, 0], fuze.center)
    result = renderer.render([(fuze, pose)], K, 200, 200, background=(0, 0, 0))
    inside = result.instance > 0
    assert inside.sum() > 2000
    assert result.rgb[inside].mean() > 40  # the texture shows, not the black background


def test_mesh_hash_covers_the_texture(tmp_path):
    source = asset(SHARED_MESHES["fuze"]).parent
    copy = tmp_path / "fuze"
    shutil.copytree(source, copy)
    before = load_model(copy / "fuze.obj").mesh_hash
    assert before == load_model(source / "fuze.obj").mesh_hash
    texture = copy / "fuze_uv.jpg"
    data = bytearray(texture.read_bytes())
    data[-100] ^= 0xFF
    texture.write_bytes(bytes(data))
    assert load_model(copy / "fuze.obj").mesh_hash != before


def test_units_that_do_not_fit_the_size_are_refused(tmp_path):
    with pytest.raises(InputError, match="does not fit units m"):
        load_model(asset(SHARED_MESHES["ape"]), units="m")
    with pytest.raises(InputError, match="does not fit units mm"):
        load_model(write_box(tmp_path, extents=(0.1, 0.1, 0.1)), units="mm")
    forced = load_model(SHARED_MESHES["ape"], units="mm")
    assert forced.notes == () and forced.diameter == pytest.approx(0.10209866, abs=1e-6)
