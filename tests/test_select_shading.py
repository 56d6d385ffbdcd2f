"""Keypoints for texture-less meshes from shading, views that model a real camera, and the
photometric degradation of rendered views."""

import json

import cv2
import numpy as np
import pytest
import trimesh

from conftest import SHARED_MESHES, asset
from kpgen.datasets.library import surface_distances
from kpgen.degrade import Degradation, add_noise, degrade, expose, gaussian_blur, jpeg_roundtrip
from kpgen.keypoints.appearance import crease_normals
from kpgen.keypoints.files import read_points
from kpgen.keypoints.job import JobSettings, camera_setup, holdout_poses, image_side, run_and_write, selection_poses
from kpgen.keypoints.viewpoints import elevations_deg
from kpgen.mesh import load_model

SMALL = dict(views=32, holdout_views=12, image_size=240)


def ring(u0, u1, v0, v1, centre, radius, segments=32):
    """(inner, outer) (K,2) loops of a rectangle's face around a round hole at ``centre``; the
    outer loop passes through the rectangle's four corners."""
    corners = np.array([[u1, v1], [u0, v1], [u0, v0], [u1, v0]]) - centre
    angles = np.sort(np.concatenate([np.linspace(0, 2 * np.pi, segments, endpoint=False),
                                     np.arctan2(corners[:, 1], corners[:, 0]) % (2 * np.pi)]))
    d = np.column_stack([np.cos(angles), np.sin(angles)])
    with np.errstate(divide="ignore"):
        su = np.where(d[:, 0] > 0, u1 - centre[0], u0 - centre[0]) / d[:, 0]
        sv = np.where(d[:, 1] > 0, v1 - centre[1], v0 - centre[1]) / d[:, 1]
    return centre + radius * d, centre + np.minimum(np.abs(su), np.abs(sv))[:, None] * d


def strip(a, b):
    """(2K,3,3) triangles joining two closed (K,3) loops."""
    a1, b1 = np.roll(a, -1, axis=0), np.roll(b, -1, axis=0)
    return np.concatenate([np.stack([a, b, b1], 1), np.stack([a, b1, a1], 1)])


def quad(*corners):
    return np.array([corners[:3], [corners[0], corners[2], corners[3]]], dtype=float)


def l_bracket(length=0.06, width=0.03, height=0.045, thick=0.006, radius=0.005) -> trimesh.Trimesh:
    """An L-bracket (metres): a horizontal arm along x, a vertical arm along z, each with a round
    through-hole; closed, no internal faces."""
    L, W, H, t = length, width, height, thick
    flat = lambda loop, z: np.column_stack([loop, np.full(len(loop), z)])
    upright = lambda loop, x: np.column_stack([np.full(len(loop), x), loop])
    inner, outer = ring(t, L, 0, W, np.array([(t + L) / 2, W / 2]), radius)
    tris = [strip(flat(inner, 0), flat(outer, 0)), strip(flat(inner, t), flat(outer, t)),
            strip(flat(inner, 0), flat(inner, t))]
    inner, outer = ring(0, W, t, H, np.array([W / 2, (t + H) / 2]), radius)
    tris += [strip(upright(inner, 0), upright(outer, 0)), strip(upright(inner, t), upright(outer, t)),
             strip(upright(inner, 0), upright(inner, t))]
    tris += [quad((0, 0, 0), (t, 0, 0), (t, W, 0), (0, W, 0)), quad((0, 0, 0), (0, W, 0), (0, W, t), (0, 0, t)),
             quad((L, 0, 0), (L, W, 0), (L, W, t), (L, 0, t)), quad((0, 0, H), (t, 0, H), (t, W, H), (0, W, H))]
    for y in (0.0, W):
        tris += [quad((0, y, 0), (L, y, 0), (L, y, t), (0, y, t)), quad((0, y, t), (t, y, t), (t, y, H), (0, y, H))]
    soup = np.concatenate(tris)
    return trimesh.Trimesh(soup.reshape(-1, 3), np.arange(3 * len(soup)).reshape(-1, 3))


@pytest.fixture(scope="module")
def bracket(tmp_path_factory):
    path = tmp_path_factory.mktemp("bracket") / "bracket.stl"
    l_bracket().export(path)  # binary STL, as CAD tools write it: nothing for SIFT but its shape
    return path


def run(mesh, out, renderer, **settings):
    out.mkdir()
    outcome = run_and_write(mesh, JobSettings(**{**SMALL, **settings}), None, out, False, renderer=renderer)
    assert outcome.error is None, outcome.error
    return outcome, json.loads((out / f"{outcome.name}_keypoints.json").read_text())


def test_a_cad_part_without_colour_gets_repeatable_keypoints_on_its_shape(bracket, tmp_path, renderer):
    outcome, record = run(bracket, tmp_path / "a", renderer)
    model = load_model(bracket)
    keypoints = read_points(tmp_path / "a" / "bracket_8_kps.txt")
    assert not model.has_appearance and record["appearance"] == "shading"
    assert record["method"] == "sift-fps" and "shading" in outcome.summary["method"]
    assert surface_distances(model, keypoints).max() < 0.005 * model.diameter
    held_out = record["repeatability"]
    assert held_out["selected_mean"] == held_out["keypoints_mean"] > held_out["baseline_mean"] + 0.05
    # Two-thirds of the keypoints sit on a crease or a hole's rim: within 1.5 mm of one.
    L, W, H, t = 0.06, 0.03, 0.045, 0.006
    x, y, z = keypoints.T
    to_crease = np.min([np.minimum(np.abs(x), np.abs(x - t)), np.minimum(np.abs(x - L), np.abs(x - t)),
                        np.minimum(np.abs(y), np.abs(y - W)), np.minimum(np.abs(z), np.abs(z - t)),
                        np.abs(z - H)], axis=0)
    rim = np.minimum(np.abs(np.hypot(x - (t + L) / 2, y - W / 2) - 0.005),
                     np.abs(np.hypot(y - W / 2, z - (t + H) / 2) - 0.005))
    assert np.mean(np.minimum(to_crease, rim) < 0.0015) >= 2 / 3
    again, _ = run(bracket, tmp_path / "b", renderer)
    other, _ = run(bracket, tmp_path / "c", renderer, seed=1)
    files = lambda folder: {p.name: p.read_bytes() for p in folder.iterdir()}
    assert files(tmp_path / "a") == files(tmp_path / "b")
    assert files(tmp_path / "a")["bracket_fps_8_kps.txt"] != files(tmp_path / "c")["bracket_fps_8_kps.txt"]


def test_texture_is_refused_for_a_mesh_without_it(bracket, tmp_path, renderer):
    outcome = run_and_write(bracket, JobSettings(**SMALL, appearance="texture"), None, tmp_path, False,
                            renderer=renderer)
    assert "no vertex colours or texture" in outcome.error and "--appearance shading" in outcome.error
    assert not any(tmp_path.iterdir())


def test_a_shared_mesh_with_its_colours_stripped_selects_on_shading(tmp_path, renderer):
    duck = trimesh.load(asset(SHARED_MESHES["duck"]), process=False)
    bare = trimesh.Trimesh(duck.vertices, duck.faces, process=False)
    bare.export(tmp_path / "duck.ply")
    outcome, record = run(tmp_path / "duck.ply", tmp_path / "out", renderer, units="mm")
    model = load_model(tmp_path / "duck.ply", units="mm")
    assert record["appearance"] == "shading" and not model.has_appearance
    keypoints = read_points(tmp_path / "out" / "duck_8_kps.txt")
    assert surface_distances(model, keypoints).max() < 0.005 * model.diameter
    held_out = record["repeatability"]
    assert held_out["keypoints_mean"] == max(held_out["selected_mean"], held_out["baseline_mean"])
    assert record["fallback"] == (held_out["selected_mean"] < held_out["baseline_mean"])


def test_crease_normals_are_sharp_across_a_cube_edge_and_smooth_on_a_sphere():
    cube = trimesh.creation.box((1, 1, 1))
    normals = crease_normals(cube.vertices, cube.faces)
    np.testing.assert_allclose(normals, np.repeat(cube.face_normals[:, None], 3, axis=1), atol=1e-12)
    sphere = trimesh.creation.icosphere(3)
    normals = crease_normals(sphere.vertices, sphere.faces)
    exact = sphere.vertices[sphere.faces] / np.linalg.norm(sphere.vertices[sphere.faces], axis=2, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.sum(normals * exact, axis=2), -1, 1))).max() < 1.0
    flipped = sphere.faces.copy()
    flipped[::2] = flipped[::2, ::-1]  # half the faces wound the other way
    turned = crease_normals(sphere.vertices, flipped)
    exact = sphere.vertices[flipped] / np.linalg.norm(sphere.vertices[flipped], axis=2, keepdims=True)
    assert np.abs(np.sum(turned * exact, axis=2)).min() > np.cos(np.radians(1.0))


def test_views_stay_inside_the_elevation_and_distance_ranges(renderer):
    model = load_model(asset(SHARED_MESHES["duck"]))
    settings = JobSettings(views=40, holdout_views=20, elevation_deg=(15.0, 70.0), distance_m=(0.5, 1.1))
    K, fill = camera_setup(model, settings)
    for poses in (selection_poses(model, settings, fill), holdout_poses(model, settings, fill)):
        eyes = -np.einsum("nji,nj->ni", poses[:, :3, :3], poses[:, :3, 3])  # camera centres, object frame
        offsets = eyes - model.center
        assert np.all((elevations_deg(offsets) >= 15.0 - 1e-9) & (elevations_deg(offsets) <= 70.0 + 1e-9))
        distance = np.linalg.norm(offsets, axis=1)
        assert np.all((distance >= 0.5) & (distance <= 1.1)) and np.ptp(distance) > 0.3
        centre_uv = (K @ (poses[:, :3, :3] @ model.center + poses[:, :3, 3]).T).T
        np.testing.assert_allclose(centre_uv[:, :2] / centre_uv[:, 2:], K[0, 2], atol=1e-6)  # looking at it
    held = holdout_poses(model, settings, fill)
    assert np.min(np.linalg.norm(held[:, None, :3, 3] - selection_poses(model, settings, fill)[None, :, :3, 3],
                                 axis=2)) > 1e-6


def test_given_camera_centres_are_reused_with_a_small_jitter_and_a_real_focal_length(renderer):
    model = load_model(asset(SHARED_MESHES["duck"]))
    rng = np.random.default_rng(0)
    centres = model.center + rng.normal(size=(5, 3)) * [0.3, 0.3, 0.2] + [0, 0, 0.8]
    settings = JobSettings(views=20, holdout_views=10, camera_centres=tuple(map(tuple, centres)), focal_px=572.4)
    K, fill = camera_setup(model, settings)
    size = image_side(model, settings)
    nearest = np.linalg.norm(centres - model.center, axis=1).min()
    # the object's sphere at the nearest centre fills 85 % of the image, a camera of f = 572.4 px shows it so
    assert size == pytest.approx(2 * 572.4 * np.tan(np.arcsin(model.radius / nearest)) / 0.85, abs=1.0)
    assert K[0, 0] == 572.4 and size < 200
    for poses in (selection_poses(model, settings, fill), holdout_poses(model, settings, fill)):
        eyes = -np.einsum("nji,nj->ni", poses[:, :3, :3], poses[:, :3, 3]) - model.center
        given = centres - model.center
        cosine = (eyes / np.linalg.norm(eyes, axis=1, keepdims=True)) @ (given / np.linalg.norm(given, axis=1,
                                                                                                   keepdims=True)).T
        angle = np.degrees(np.arccos(np.clip(cosine.max(axis=1), -1, 1)))
        assert np.all(angle <= 5.0 + 1e-6) and np.all(angle > 0)
        np.testing.assert_allclose(np.sort(np.linalg.norm(eyes, axis=1))[[0, -1]],
                                   np.linalg.norm(given, axis=1)[[np.argmin(np.linalg.norm(given, axis=1)),
                                                                  np.argmax(np.linalg.norm(given, axis=1))]],
                                   rtol=1e-9)


def test_degradation_is_seeded_and_does_what_it_says():
    rng = np.random.default_rng(0)
    grey = np.full((200, 200, 3), 128, dtype=np.uint8)
    noisy = add_noise(grey, 5.0, 7)
    assert np.std(noisy.astype(float) - 128) == pytest.approx(5.0, rel=0.03)
    np.testing.assert_array_equal(noisy, add_noise(grey, 5.0, 7))
    assert not np.array_equal(noisy, add_noise(grey, 5.0, 8))
    impulse = np.zeros((41, 41, 3), dtype=np.uint8)
    impulse[20, 20] = 255
    blurred = gaussian_blur(impulse, 2.0)[..., 0].astype(float)
    expected = np.exp(-(np.arange(-3, 4) ** 2) / (2 * 2.0 ** 2))
    expected = np.outer(expected, expected) / np.exp(-(np.arange(-6, 7) ** 2) / 8.0).sum() ** 2 * 255
    np.testing.assert_allclose(blurred[17:24, 17:24], expected, atol=1.0)  # the kernel: a Gaussian of sigma 2
    assert expose(grey, 1.5)[0, 0, 0] == 192 and expose(grey, 3.0)[0, 0, 0] == 255
    photo = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    compressed = jpeg_roundtrip(photo, 50)
    assert compressed.shape == photo.shape and compressed.dtype == np.uint8 and not np.array_equal(compressed, photo)
    decoded = cv2.imdecode(cv2.imencode(".jpg", photo[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 50])[1], 1)[..., ::-1]
    np.testing.assert_array_equal(compressed, decoded)
    settings = Degradation(blur_sigma_px=1.0, exposure=(0.7, 1.3), noise_std=3.0, jpeg_quality=80)
    assert np.array_equal(degrade(photo, settings, [3, 1]), degrade(photo, settings, [3, 1]))
    assert not np.array_equal(degrade(photo, settings, [3, 1]), degrade(photo, settings, [3, 2]))
    assert degrade(photo, Degradation(), 0) is photo and not Degradation().active


def test_degraded_views_reach_the_record_and_the_contact_sheet(bracket, tmp_path, renderer):
    outcome = run_and_write(bracket, JobSettings(**SMALL, degradation=Degradation(1.0, (0.8, 1.2), 3.0, 85)),
                            None, tmp_path, True, renderer=renderer)
    assert outcome.error is None, outcome.error
    record = json.loads((tmp_path / "bracket_keypoints.json").read_text())
    assert record["settings"]["degradation"] == {"blur_sigma_px": 1.0, "exposure": [0.8, 1.2], "noise_std": 3.0,
                                                 "jpeg_quality": 85}
    sheet = cv2.imread(str(tmp_path / "bracket_keypoints.png"))
    assert sheet is not None and sheet.shape[0] > 200
