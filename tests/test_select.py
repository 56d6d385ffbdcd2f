"""`kpgen select` end to end on every shared mesh and on made-up ones."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh

from conftest import SHARED_MESHES, asset
from kpgen.examples import write_examples
from kpgen.keypoints.files import read_points
from kpgen.keypoints.job import JobSettings, run_and_write
from kpgen.mesh import load_model

FAST = ["--views", "32", "--holdout-views", "12"]
TEXTURED = ["fuze", "banana", "gltf_duck"]


def kpgen(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "kpgen.cli.main", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd)


def surface_distance(model, points):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(model.vertices.astype(np.float32)),
                        o3d.core.Tensor(model.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.fixture(scope="module")
def shared_run(tmp_path_factory):
    """One batch run of `kpgen select` over every shared mesh, two worker processes."""
    for path in SHARED_MESHES.values():
        asset(path)
    out = tmp_path_factory.mktemp("keypoints")
    names = {"banana": "banana"}
    args = []
    for key, path in SHARED_MESHES.items():
        args += ["--mesh", path]
    result = kpgen("select", *args, "-n", 8, *FAST, "--workers", 2, "--vis", "--out", out)
    assert result.returncode == 0, result.stderr
    return out, result, names


@pytest.mark.parametrize("key", list(SHARED_MESHES))
def test_every_shared_mesh_gets_keypoints_on_its_surface(shared_run, key):
    out, _, _ = shared_run
    model = load_model(SHARED_MESHES[key])
    name = model.name
    for suffix in ("_8_kps.txt", "_fps_8_kps.txt", "_corners.txt", "_center.txt", "_radius.txt",
                   "_keypoints.json", "_keypoints.png"):
        assert (out / f"{name}{suffix}").is_file(), suffix
    keypoints = read_points(out / f"{name}_8_kps.txt")
    baseline = read_points(out / f"{name}_fps_8_kps.txt")
    assert keypoints.shape == (8, 3) and baseline.shape == (8, 3)
    assert len(np.unique(keypoints, axis=0)) == 8
    for points in (keypoints, baseline):
        assert surface_distance(model, points).max() < 0.005 * model.diameter
    np.testing.assert_allclose(read_points(out / f"{name}_corners.txt"), model.corners, atol=1e-8)
    np.testing.assert_allclose(read_points(out / f"{name}_center.txt")[0], model.center, atol=1e-8)
    assert float((out / f"{name}_radius.txt").read_text()) == pytest.approx(model.radius, abs=1e-8)
    record = json.loads((out / f"{name}_keypoints.json").read_text())
    assert record["mesh"]["sha256"] == model.mesh_hash
    np.testing.assert_allclose([k["xyz"] for k in record["keypoints"]], keypoints, atol=1e-8)
    picture = cv2.imread(str(out / f"{name}_keypoints.png"))
    assert picture is not None and picture.shape[0] > 200


@pytest.mark.parametrize("key", TEXTURED)
def test_sift_fps_beats_plain_fps_on_textured_meshes(shared_run, key):
    out, _, _ = shared_run
    record = json.loads((out / f"{load_model(SHARED_MESHES[key]).name}_keypoints.json").read_text())
    assert record["method"] == "sift-fps"
    ours, baseline = record["repeatability"]["keypoints_mean"], record["repeatability"]["baseline_mean"]
    assert ours > baseline + 0.15 and ours > 2 * baseline


def test_texture_poor_lmo_meshes_degrade_gracefully(shared_run):
    """Tens of SIFT keypoints per view: either SIFT-FPS on candidates that did repeat, or the
    plain-FPS fallback (too few candidates, or plain FPS repeats more often on the held-out
    views), announced in the record and on stderr."""
    out, result, _ = shared_run
    for key in ("ape", "can", "duck"):
        name = load_model(SHARED_MESHES[key]).name
        record = json.loads((out / f"{name}_keypoints.json").read_text())
        held_out = record["repeatability"]
        if record["method"] == "sift-fps":
            assert all(k["repeatability_selection"] > 0 for k in record["keypoints"])
            assert held_out["selected_mean"] == held_out["keypoints_mean"] >= held_out["baseline_mean"]
        else:
            few = any("falling back" in w for w in record["warnings"])
            worse = any("keeping plain FPS" in w for w in record["warnings"])
            assert record["fallback"] and (few or worse)
            assert f"warning: {name}: {'only' if few else 'plain FPS repeats more often'}" in result.stderr
            assert few or held_out["selected_mean"] < held_out["baseline_mean"] == held_out["keypoints_mean"]
            assert [k["xyz"] for k in record["keypoints"]] == [k["xyz"] for k in record["baseline_fps"]]


def test_the_batch_prints_one_summary_line_per_mesh(shared_run):
    _, result, _ = shared_run
    lines = [line for line in result.stdout.splitlines() if "held-out repeatability" in line]
    assert len(lines) == len(SHARED_MESHES)


def test_built_in_examples_beat_plain_fps_clearly(tmp_path, renderer):
    settings = JobSettings(views=32, holdout_views=12)
    for path in write_examples(tmp_path / "examples"):
        outcome = run_and_write(path, settings, None, tmp_path, vis=False, renderer=renderer)
        assert outcome.error is None
        assert outcome.summary["repeatability"] > 0.5
        assert outcome.summary["repeatability"] > 3 * outcome.summary["baseline"]


def test_same_seed_gives_byte_identical_files_and_another_seed_does_not(tmp_path, renderer):
    mesh = asset(SHARED_MESHES["fuze"])
    runs = {}
    for label, seed in (("a", 3), ("b", 3), ("c", 4)):
        out = tmp_path / label
        out.mkdir()
        outcome = run_and_write(mesh, JobSettings(views=24, holdout_views=8, seed=seed), None, out, False,
                                renderer=renderer)
        runs[label] = {Path(f).name: Path(f).read_bytes() for f in outcome.files}
    assert runs["a"] == runs["b"]
    assert runs["a"]["fuze_fps_8_kps.txt"] != runs["c"]["fuze_fps_8_kps.txt"]


def test_a_texture_less_mesh_falls_back_to_plain_fps_and_says_so(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    sphere.visual.vertex_colors = np.tile([180, 180, 180, 255], (len(sphere.vertices), 1)).astype(np.uint8)
    sphere.export(tmp_path / "plain.ply")
    result = kpgen("select", "--mesh", tmp_path / "plain.ply", "-n", 6, *FAST, "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    assert "falling back to plain FPS" in result.stderr and "warning" in result.stderr
    record = json.loads((tmp_path / "out" / "plain_keypoints.json").read_text())
    assert record["fallback"] is True and record["method"] == "plain-fps-fallback"
    np.testing.assert_array_equal(read_points(tmp_path / "out" / "plain_6_kps.txt"),
                                  read_points(tmp_path / "out" / "plain_fps_6_kps.txt"))


def test_info_prints_the_bop_models_info_entry():
    result = kpgen("info", "--mesh", asset(SHARED_MESHES["ape"]))
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["units"] == "mm"
    assert info["models_info"]["diameter"] == pytest.approx(102.09865663, abs=1e-3)
    assert info["faces"] == 11678 and info["vertex_colors"] and not info["textured"]


def test_a_missing_gl_platform_names_the_packages_to_install(tmp_path):
    import ctypes.util

    if ctypes.util.find_library("OSMesa"):
        pytest.skip("OSMesa is installed here, so --gl osmesa may work")
    box = tmp_path / "box.glb"
    from kpgen.examples import make_box

    make_box(0).export(box)
    result = kpgen("select", "--mesh", box, "--gl", "osmesa", *FAST, "--out", tmp_path / "out")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "libosmesa6" in result.stderr and "PyOpenGL>=3.1.7" in result.stderr
    assert not any((tmp_path / "out").iterdir())
