"""The photographic renderer against geometry and radiometry worked out independently:
shadows against ray-sphere tests, environment lighting against numerical integration, a
mirror sphere against the environment it reflects, GGX against the published fit of its
integral, ambient occlusion on planes and contacts, and mesh materials as the files state them."""

import numpy as np
import pytest
import trimesh

from kpgen.datasets.synth.photo import temperature_colour
from kpgen.datasets.synth.rooms import Room, room_radiance
from kpgen.geometry import backproject_pixels, intrinsics
from kpgen.mesh import load_model, model_from_trimesh
from kpgen.render.environment import irradiance, load_environments, make_environment
from kpgen.render.occlusion import ambient_occlusion
from kpgen.render.shading import Ambient, Light, Surface, _direct, _Reflection, _reflectance_fit, shade, surfels
from kpgen.render.shadows import CASTER_TOLERANCE_M, shadow_caster, shadow_visibility

W, H = 320, 240
K = intrinsics(300.0, 300.0, 159.5, 119.5)


def _plane(half=1.0):
    vertices = [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]]
    return model_from_trimesh(trimesh.Trimesh(vertices, [[0, 1, 2], [0, 2, 3]], process=False), "plane")


def _pose(translation, rotation=np.eye(3)):
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, translation
    return pose


FACING = np.diag([1.0, -1.0, -1.0])  # the plane's +z normal towards the camera


def _sphere_on_plane():
    """A 10 cm sphere 20 cm in front of a plane 1.5 m from the camera: (instances, centre (3,))."""
    centre = np.array([0.0, 0.0, 1.3])
    sphere = model_from_trimesh(trimesh.creation.icosphere(4, radius=0.1), "sphere")
    return [(_plane(), _pose([0, 0, 1.5], FACING)), (sphere, _pose(centre))], centre


def _analytic_shadow(points, towards_light, centre, radius=0.1):
    """(N,) bool: the ray from each point (N,3) along ``towards_light`` ((3,) or (N,3) unit) hits the sphere."""
    oc = points - centre
    b = np.sum(oc * towards_light, axis=-1)
    c = np.sum(oc * oc, axis=-1) - radius ** 2
    disc = b * b - c
    return (disc > 0) & (-b - np.sqrt(np.maximum(disc, 0)) > 0)


@pytest.mark.parametrize("light", [Light("directional", (0.5, 0.2, 1.0)), Light("point", (-0.4, -0.3, 0.6))],
                         ids=["directional", "point"])
def test_shadows_fall_where_the_light_geometry_says(renderer, light):
    instances, centre = _sphere_on_plane()
    result = renderer.render(instances, K, W, H)
    visibility = shadow_visibility(renderer, instances, light, surfels(result.depth, K), (H, W), softness=1.5)
    rows, cols = np.nonzero(result.instance == 1)
    points = backproject_pixels(result.depth, K, rows, cols)
    if light.kind == "directional":
        towards = -np.asarray(light.vector) / np.linalg.norm(light.vector)
    else:
        towards = np.asarray(light.vector) - points
        towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    shadowed = _analytic_shadow(points, towards, centre)
    assert shadowed.sum() > 300  # the shadow is in view
    seen = visibility[rows, cols]
    # the sphere (5120 triangles) casts its simplified copy, within 1 mm of it: the outline may
    # move by a fifth of a pixel on this plane
    assert np.mean((seen < 0.5) == shadowed) > 0.994
    # soft edges: partial values only near the shadow's outline
    assert 0 < np.mean((seen > 0) & (seen < 1)) < 0.05


def test_a_dense_mesh_casts_a_simplified_copy_within_tolerance_and_a_small_one_itself():
    sphere = model_from_trimesh(trimesh.creation.icosphere(5, radius=0.1), "sphere")
    caster = shadow_caster(sphere)
    assert len(caster.faces) <= len(sphere.faces) // 4 and shadow_caster(sphere) is caster  # made once
    corners = caster.vertices[caster.faces]
    for points in (caster.vertices, corners.mean(axis=1), (corners[:, 0] + corners[:, 1]) / 2):
        assert np.abs(np.linalg.norm(points, axis=1) - 0.1).max() <= CASTER_TOLERANCE_M
    box = model_from_trimesh(trimesh.creation.box(extents=(0.1, 0.1, 0.1)), "box")
    assert shadow_caster(box) is box


def test_no_light_no_shadow_on_a_plane_alone(renderer):
    instances = [(_plane(), _pose([0, 0, 1.0], FACING))]
    result = renderer.render(instances, K, W, H)
    light = Light("directional", (0.3, 0.3, 1.0))
    visibility = shadow_visibility(renderer, instances, light, surfels(result.depth, K), (H, W), 2)
    assert visibility.min() == 1.0  # a surface never shadows itself


def _equirect(function, h=64, w=128):
    """(h,w,3) image of ``function`` (3,N directions) -> (N,3), at the pixel centres."""
    theta = (np.arange(h) + 0.5) / h * np.pi
    phi = (np.arange(w) + 0.5) / w * 2 * np.pi - np.pi
    st = np.sin(theta)[:, None]
    d = np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), np.cos(theta)[:, None]))
    return function(d.reshape(3, -1)).reshape(h, w, 3), d.reshape(3, -1), (st * np.pi / h * 2 * np.pi / w).repeat(w, 1)


def test_irradiance_equals_numerical_integration_of_the_environment():
    def smooth(d):  # order <= 2 in the direction: spherical harmonics hold it exactly
        value = 1.0 + 0.5 * d[2] + 0.3 * d[0] ** 2 - 0.2 * d[0] * d[1]
        return np.stack([value, 0.8 * value, 1.2 - 0.1 * d[1]], axis=-1)

    image, directions, area = _equirect(smooth, 128, 256)
    env = make_environment(image)
    mean = np.sum(image.mean(axis=-1) * area) / (4 * np.pi)
    normals = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, -0.6, 0.8], [-0.5, 0.5, -np.sqrt(0.5)]]).T
    cosine = np.maximum(normals.T @ directions, 0)  # (4, N)
    expected = (cosine * area.ravel()) @ image.reshape(-1, 3) / np.pi / mean
    np.testing.assert_allclose(irradiance(env, normals).T, expected, rtol=0.01)


def test_a_mirror_sphere_shows_the_environment_and_a_diffuse_one_blurs_it(renderer):
    def halves(d):  # red where the environment's x > 0, blue where x < 0
        return np.where(d[0][:, None] > 0, [[1.0, 0.05, 0.05]], [[0.05, 0.05, 1.0]])

    env = make_environment(_equirect(halves)[0])
    sphere = model_from_trimesh(trimesh.creation.icosphere(4, radius=0.2), "sphere")
    result = renderer.render([(sphere, _pose([0, 0, 1.0]))], K, W, H)
    white = np.full_like(result.rgb, 255)
    ambient = Ambient(1.0, env, np.eye(3))  # camera frame = environment frame
    mirror = shade(white, surfels(result.depth, K), [], ambient, result.instance, [Surface(0.05, 1.0)])
    matte = shade(white, surfels(result.depth, K), [], ambient, result.instance, [Surface(1.0, 0.0, 0.0)])
    rows, cols = np.nonzero(result.depth > 0)
    right, left = cols > 159.5 + 5, cols < 159.5 - 5
    # at normal n the mirror reflects the view ray to x = sin(2 theta) > 0 on the right half
    red_right = mirror[rows[right], cols[right]]
    blue_left = mirror[rows[left], cols[left]]
    assert np.mean(red_right[:, 0] > 3 * red_right[:, 2]) > 0.95
    assert np.mean(blue_left[:, 2] > 3 * blue_left[:, 0]) > 0.95
    contrast = lambda image, part: np.mean(np.abs(image[rows[part], cols[part], 0] - image[rows[part], cols[part], 2]))
    assert contrast(matte, right) < 0.5 * contrast(mirror, right)


def test_lambert_plane_facing_the_light_reflects_its_albedo_times_intensity(renderer):
    result = renderer.render([(_plane(), _pose([0, 0, 1.0], FACING))], K, W, H)
    grey = np.full_like(result.rgb, 188)  # sRGB 188 is linear 0.5029
    light = Light("directional", (0.0, 0.0, 1.0), intensity=0.8)
    radiance = shade(grey, surfels(result.depth, K), [light], Ambient(0.0), result.instance, [Surface(1.0, 0.0, 0.0)])
    inner = radiance[40:-40, 40:-40]
    np.testing.assert_allclose(inner, 0.8 * ((188 / 255 + 0.055) / 1.055) ** 2.4, rtol=1e-4)
    uniform = shade(grey, surfels(result.depth, K), [], Ambient(0.3), result.instance, [Surface(1.0, 0.0, 0.0)])
    np.testing.assert_allclose(uniform[40:-40, 40:-40], 0.3 * ((188 / 255 + 0.055) / 1.055) ** 2.4, rtol=1e-4)


def _specular_albedo(roughness, nv):
    """The directional albedo of the GGX lobe with F0 = 1: the integral of BRDF x cos over the
    hemisphere, numerically (200 x 400 directions)."""
    theta = (np.arange(200) + 0.5) / 200 * (np.pi / 2)
    phi = (np.arange(400) + 0.5) / 400 * 2 * np.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    l = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)]).reshape(3, -1).astype(np.float32)
    d_omega = (np.sin(t) * (np.pi / 2 / 200) * (2 * np.pi / 400)).ravel()
    count = l.shape[1]
    n = np.tile(np.float32([[0], [0], [1]]), count)
    v = np.tile(np.float32([[np.sqrt(1 - nv * nv)], [0], [nv]]), count)
    rough = np.full(count, roughness, dtype=np.float32)
    mirror = _Reflection(np.ones((3, count), np.float32), np.ones(count, np.float32), rough, np.zeros(count, np.int64))
    reflected = _direct(n, v, l, np.full(count, nv, np.float32), np.zeros((3, count), np.float32), mirror)
    return float(np.sum(reflected[0] * d_omega) / np.pi)


@pytest.mark.parametrize("nv", [0.4, 0.7, 1.0])
def test_ggx_conserves_energy_and_agrees_with_the_published_fit(nv):
    roughnesses = (0.25, 0.4, 0.6, 0.9)  # smoother lobes are too narrow for the integration grid
    albedos = [_specular_albedo(roughness, nv) for roughness in roughnesses]
    assert all(0.3 < a <= 1.0 for a in albedos)  # a smooth lobe reflects nearly all, never more
    assert albedos[0] > 0.85 and albedos == sorted(albedos, reverse=True)  # rougher loses more to masking
    for roughness, albedo in zip(roughnesses, albedos):
        # Karis' mobile fit, used for environment light: within 0.2 of the integral (0.15 at worst here)
        scale, bias = _reflectance_fit(np.float32([roughness]), np.float32([nv]))
        assert albedo == pytest.approx(float(scale[0] + bias[0]), abs=0.2)


def test_ambient_occlusion_is_open_on_a_plane_and_dark_at_a_contact(renderer):
    plane_pose = _pose([0, 0, 1.5], FACING)
    box = model_from_trimesh(trimesh.creation.box(extents=[0.2, 0.2, 0.03]), "slab")  # its top within reach
    result = renderer.render([(_plane(), plane_pose), (box, _pose([0.0, 0.0, 1.485]))], K, W, H)
    occlusion = ambient_occlusion(result.depth, K, radius=0.05)
    on_plane = result.instance == 1
    box_columns = np.nonzero((result.instance == 2).any(axis=0))[0]
    centre_row = int(np.median(np.nonzero(result.instance == 2)[0]))
    right_edge = box_columns.max()
    profile = occlusion[centre_row, right_edge + 1:right_edge + 40]
    darkest = int(np.argmin(profile))
    assert occlusion[5, 5] == 1.0 and occlusion[on_plane].max() == 1.0  # flat and far: fully open
    assert darkest <= 3 and profile[darkest] < 0.95  # the crease where the slab meets the plane
    assert profile[-1] == 1.0  # beyond the radius
    assert np.all(np.diff(profile[darkest:]) >= -1e-3)  # brightening away from the contact
    assert ambient_occlusion(result.depth, K, radius=0.05, strength=0.0).min() == 1.0


def test_colour_temperature_is_white_at_6500k_and_warm_below():
    np.testing.assert_allclose(temperature_colour(6500.0), (1, 1, 1), atol=1e-9)
    r, g, b = temperature_colour(2700.0)
    assert r == 1.0 and r > g > b
    assert temperature_colour(3500.0)[2] > b  # less warm
    r, g, b = temperature_colour(10000.0)
    assert b == 1.0 and b > g > r


def test_a_room_returns_its_wall_floor_and_light_radiance():
    albedo = {k: np.full((8, 8, 3), value, np.float32) for k, value in (("floor", 0.5), ("wall", 0.4), ("ceiling", 0.9))}
    room = Room(np.array([-2.0, -3.0, -1.0]), np.array([2.0, 3.0, 2.0]), albedo,
                panels=np.array([[-0.5, -0.5, 0.5, 0.5, 20.0]]), windows=np.zeros((0, 6)), sky=np.ones(3))
    up, down, side = np.array([[0, 0, 1.0], [0, 0, -1.0], [0.3, 0, 1.0]]) / np.array([[1], [1], [np.hypot(0.3, 1)]])
    out = room_radiance(room, np.zeros(3), np.stack([up, down, side, [1.0, 0, 0]]).T)
    np.testing.assert_allclose(out[0], 20.0)  # the panel straight above
    np.testing.assert_allclose(out[1], 0.5 * 0.8, rtol=1e-5)  # the floor
    np.testing.assert_allclose(out[2], 0.9 * 0.55, rtol=1e-5)  # ceiling beside the panel (x = 0.6)
    # the wall at x = 2, z = 0: albedo x (0.65 + 0.35 x height share)
    np.testing.assert_allclose(out[3], 0.4 * (0.65 + 0.35 * 1 / 3), rtol=1e-5)


def test_environment_images_load_from_a_folder_and_bad_folders_are_refused(tmp_path):
    import cv2

    from kpgen.errors import InputError

    image = np.zeros((32, 64, 3), np.uint8)
    image[:16] = 200
    cv2.imwrite(str(tmp_path / "sky.png"), image)
    (env,) = load_environments(str(tmp_path))
    up, down = irradiance(env, np.array([[0, 0, 1.0], [0, 0, -1.0]]).T).T
    assert up.mean() > 3 * down.mean()  # bright above, dark below
    with pytest.raises(InputError, match="no environment images"):
        load_environments(str(tmp_path / "empty") if (tmp_path / "empty").mkdir() is None else "")
    with pytest.raises(InputError, match="not found"):
        load_environments(str(tmp_path / "missing"))


def _write_obj(folder, mtl_lines):
    (folder / "m.mtl").write_text("newmtl coat\nKd 0.5 0.5 0.5\n" + "".join(line + "\n" for line in mtl_lines))
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    lines = ["mtllib m.mtl", "usemtl coat"] + [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces]
    (folder / "m.obj").write_text("\n".join(lines) + "\n")
    return folder / "m.obj"


def test_mesh_materials_are_taken_from_the_file(tmp_path):
    obj = _write_obj(tmp_path, ["Ns 98", "Ks 0.25 0.25 0.25"])
    roughness, metal, specular = load_model(obj, units="m").material
    assert roughness == pytest.approx((2 / 100) ** 0.25) and metal == 0 and specular == pytest.approx(0.5, abs=0.01)
    (tmp_path / "b").mkdir()
    assert load_model(_write_obj(tmp_path / "b", ["Ns 0", "Ks 1 1 1"]), units="m").material is None
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    box.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
        metallicFactor=0.9, roughnessFactor=0.2, baseColorFactor=[200, 200, 200, 255]))
    box.export(tmp_path / "m.glb")
    assert load_model(tmp_path / "m.glb", units="m").material == pytest.approx((0.2, 0.9, 0.5))


FEATURES_OFF = {"shadows": False, "ambient_occlusion": 0.0, "specular": False, "environments": "uniform",
                "tables": "patterns", "colour_camera": "ideal", "untextured": "as_is"}


@pytest.fixture(scope="module")
def scene_objects():
    can = trimesh.creation.cylinder(radius=0.04, height=0.12, sections=32)
    can.visual.vertex_colors = [200, 40, 40, 255]
    box = trimesh.creation.box(extents=[0.12, 0.08, 0.05])
    box.visual.vertex_colors = [40, 160, 220, 255]
    return {1: model_from_trimesh(can, "can"), 2: model_from_trimesh(box, "box")}


def _sample(renderer, objects, seed=3, **settings):
    from kpgen.datasets.synth.scene import make_assets, render_sample
    from kpgen.datasets.synth.settings import settings_from_dict

    values = settings_from_dict({"intrinsics": [300.0, 300.0, 159.5, 119.5, 320, 240], "distractors": [1, 1],
                                 "camera_distance": [0.7, 0.8], **settings})
    return render_sample(renderer, make_assets(objects, values, 0), values, seed)


def test_each_feature_changes_the_picture_but_never_the_ground_truth(renderer, scene_objects):
    photo = _sample(renderer, scene_objects)
    again = _sample(renderer, scene_objects)
    assert np.array_equal(photo.rgb, again.rgb)  # a seed gives the same bytes
    for key, off in FEATURES_OFF.items():
        other = _sample(renderer, scene_objects, **{key: off})
        assert not np.array_equal(other.rgb, photo.rgb), key
        for field in ("instance", "pose", "visib_fract", "bbox_visib"):
            assert np.array_equal(getattr(other, field), getattr(photo, field)), (key, field)


def test_shadows_only_darken(renderer, scene_objects):
    lit = _sample(renderer, scene_objects, **dict(FEATURES_OFF, shadows=False))
    shadowed = _sample(renderer, scene_objects, **dict(FEATURES_OFF, shadows=True))
    darker = shadowed.rgb.astype(int).sum(-1) < lit.rgb.astype(int).sum(-1) - 3
    assert darker.any() and not (shadowed.rgb.astype(int) > lit.rgb.astype(int) + 1).any()
    assert darker[shadowed.instance == 0].mean() > darker[shadowed.instance > 0].mean()  # mostly on the table


@pytest.mark.parametrize("key, value, message", [
    ("roughness", [0.2, 1.5], "roughness must lie in"), ("metallic_share", 2.0, "metallic_share"),
    ("environments", "/no/such/folder", "environments"), ("tables", "marble", "tables"),
    ("colour_camera", "nikon", "camera 'nikon'"), ("light_temperature_k", [100.0, 5000.0], "light_temperature_k"),
    ("backgrounds", "/no/such/folder", "backgrounds"), ("untextured", "random", "untextured 'random'")])
def test_bad_picture_settings_are_refused(key, value, message):
    from kpgen.datasets.synth.settings import settings_from_dict
    from kpgen.errors import InputError

    with pytest.raises(InputError, match=message):
        settings_from_dict({key: value}, "scenes.toml")


def test_photographic_views_are_seeded_by_the_view_and_shade_a_colourless_mesh(renderer):
    from kpgen.datasets.synth.photo import PhotographicViews

    views = PhotographicViews(renderer)
    sphere = model_from_trimesh(trimesh.creation.icosphere(3, radius=0.1), "grey")  # no colours: plain grey albedo
    pose = _pose([0, 0, 0.6])
    first, depth = views.render_colour([(sphere, pose)], K, W, H)
    again, _ = views.render_colour([(sphere, pose)], K, W, H)
    flat, _ = renderer.render_colour([(sphere, pose)], K, W, H)
    assert np.array_equal(first, again)
    grey = first[depth > 0].astype(float).mean(axis=1)
    assert grey.std() > 2 * flat[depth > 0].astype(float).mean(axis=1).std() + 5  # lit and shadowed, not flat
    turned, _ = views.render_colour([(sphere, _pose([0, 0, 0.6], trimesh.transformations.rotation_matrix(
        0.5, [0, 1, 0])[:3, :3]))], K, W, H)
    assert not np.array_equal(turned, first)  # another view draws other lights


def test_select_photographic_writes_keypoints_of_a_colourless_mesh(tmp_path):
    from click.testing import CliRunner

    from kpgen.cli.main import main

    mesh = tmp_path / "block.ply"
    trimesh.creation.box(extents=[0.08, 0.05, 0.12]).export(mesh)
    result = CliRunner().invoke(main, ["select", "--mesh", str(mesh), "-n", "4", "--views", "12", "--holdout-views",
                                      "4", "--image-size", "160", "--photographic", "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    assert "on photographic" in result.output
    assert np.loadtxt(tmp_path / "out" / "block_4_kps.txt").shape == (4, 3)


def test_lambert_only_surfaces_give_the_general_model_figures(renderer):
    sphere = model_from_trimesh(trimesh.creation.icosphere(3, radius=0.2), "sphere")
    instances = [(_plane(), _pose([0, 0, 1.2], FACING)), (sphere, _pose([0.1, 0, 1.0]))]
    result = renderer.render(instances, K, W, H)
    env = make_environment(_equirect(lambda d: np.stack([1 + d[2], 1 - d[0], 0.5 + 0 * d[1]], axis=-1))[0])
    lights = [Light("directional", (0.3, 0.2, 1.0)), Light("point", (-0.3, -0.2, 0.4), (1.0, 0.8, 0.6), 0.5)]
    ambient = Ambient(0.4, env, np.eye(3))
    colour = np.full_like(result.rgb, 150)
    lambert = shade(colour, surfels(result.depth, K), lights, ambient, result.instance, [Surface(0.6, 0.0, 0.0)] * 2)
    barely = shade(colour, surfels(result.depth, K), lights, ambient, result.instance, [Surface(0.6, 0.0, 1e-9)] * 2)
    np.testing.assert_allclose(lambert, barely, atol=1e-6)
