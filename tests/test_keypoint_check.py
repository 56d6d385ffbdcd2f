"""kpgen keypoints check: keypoints scored against SIFT detections on the real LM-O frame 3
and the five real ycbv_mini frames, against truths made from the frames themselves
(back-projected detections, points moved off them, points behind the surface), the chance
level on a constructed mask, the official FFB6D files through the CLI, and bad input."""

import json

import cv2
import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner

from conftest import ASSETS, LMO, asset, mirror
from kpgen.cli.main import main
from kpgen.constants import VISIB_TOLERANCE_MM
from kpgen.datasets.analysis.keypoint_check import (chance_level, check_keypoints, detection_region, hits,
                                                    read_keypoint_file, visible_keypoints)
from kpgen.datasets.convert.from_bop import from_bop
from kpgen.datasets.convert.from_ycbv import from_ycbv
from kpgen.datasets.library import surface_distances
from kpgen.datasets.store.shards import Dataset, Sample, mm_to_depth, shard_name, write_manifest, write_shard
from kpgen.errors import InputError
from kpgen.geometry import invert, pixel_rays, to_homogeneous, transform
from kpgen.keypoints.detect import detect, make_detector
from kpgen.keypoints.lift import SurfaceCaster
from kpgen.objects import ObjectRecord

REFERENCE = ASSETS / "ffb6d_reference"
LMO_OBJECTS = {1: "ape", 5: "can", 9: "duck"}
RADIUS = 3.0


@pytest.fixture(scope="module")
def lmo(tmp_path_factory, renderer):
    """LM-O frame 3 imported with from_bop, the official FFB6D keypoint files as its keypoints."""
    root = tmp_path_factory.mktemp("lmo")
    folder = root / "kps"
    folder.mkdir()
    for obj_id, name in LMO_OBJECTS.items():
        (folder / f"obj_{obj_id:06d}_8_kps.txt").symlink_to(asset(REFERENCE) / f"{name}_8_kps.txt")
    from_bop(mirror(asset(LMO), root / "bop"), "test", root / "data", renderer=renderer, keypoints_dir=folder)
    return root / "data"


@pytest.fixture(scope="module")
def ycbv(tmp_path_factory, renderer, ycbv_keypoints):
    """The five real ycbv_mini frames imported with from_ycbv."""
    out = tmp_path_factory.mktemp("ycbv") / "data"
    from_ycbv(asset(ASSETS / "ycbv_mini"), out, renderer, keypoints_dir=ycbv_keypoints)
    return out


def instance_of(dataset_dir, obj_id: int, index: int = 0):
    """(sample, k, pose (4,4), K (3,3), mask (H,W) bool, real depth (H,W) m) of ``obj_id`` in sample ``index``."""
    sample = Dataset(dataset_dir)[index]
    k = int(np.nonzero(sample.obj_id == obj_id)[0][0])
    pose = to_homogeneous(sample.pose[k][:, :3].astype(float), sample.pose[k][:, 3].astype(float))
    return sample, k, pose, sample.K.astype(float), sample.instance == k + 1, mm_to_depth(sample.depth)


def sift_detections(sample, mask) -> np.ndarray:
    """(D,2) SIFT detections of the real image on the mask dilated by the radius, as the check
    finds them (kpgen.keypoints.detect with kpgen select's detector)."""
    return detect(make_detector("sift"), sample.rgb, detection_region(mask, RADIUS)).uv


def back_project(uv, depth, K, pose) -> np.ndarray:
    """(N,3) object-frame points: the sub-pixels ``uv`` (N,2) at the real depth of their nearest pixel."""
    pixel = np.rint(uv).astype(int)
    z = depth[pixel[:, 1], pixel[:, 0]]
    return transform(invert(pose), pixel_rays(K, uv) * z[:, None])


def score(dataset_dir, obj_id, points, name="points"):
    report, _ = check_keypoints(dataset_dir, obj_id, {name: points}, radius_px=RADIUS)
    return report["keypoint_sets"][0]


# --------------------------------------------------------------------------- pure functions


def test_chance_level_is_the_share_of_mask_pixels_within_the_radius():
    mask = np.zeros((40, 40), dtype=bool)
    mask[10:30, 10:30] = True  # 400 pixels
    # Lattice points within 3 px of a lattice point: 29 (Gauss's circle problem, r = 3).
    assert chance_level(mask, np.array([[20.0, 20.0]]), 3.0) == 29 / 400
    # Two discs far apart add; the same disc twice does not.
    assert chance_level(mask, np.array([[14.0, 14.0], [25.0, 25.0]]), 3.0) == 58 / 400
    assert chance_level(mask, np.array([[20.0, 20.0], [20.0, 20.0]]), 3.0) == 29 / 400
    # At the mask's corner pixel only the quarter disc x, y >= 0, x^2 + y^2 <= 9 counts: 4 + 3 + 3 + 1.
    assert chance_level(mask, np.array([[10.0, 10.0]]), 3.0) == 11 / 400
    # Between pixel centres, radius 1: the disc around (20.5, 20.5) holds the 4 nearest pixels.
    assert chance_level(mask, np.array([[20.5, 20.5]]), 1.0) == 4 / 400
    assert chance_level(mask, np.zeros((0, 2)), 3.0) == 0.0
    assert chance_level(np.zeros((5, 5), bool), np.array([[2.0, 2.0]]), 3.0) == 0.0


def test_hits_and_the_detection_region():
    detections = np.array([[10.0, 10.0], [30.0, 12.0]])
    uv = np.array([[12.9, 10.0], [13.1, 10.0], [30.0, 15.0], [50.0, 50.0]])
    assert hits(uv, detections, 3.0).tolist() == [True, False, True, False]
    assert hits(uv, np.zeros((0, 2)), 3.0).tolist() == [False] * 4
    mask = np.zeros((30, 30), dtype=bool)
    mask[15, 15] = True
    # the pixels at most 2.5 from pixel (15, 15): 5 + 2 x 5 + 2 x 3
    region = detection_region(mask, 2.5)
    assert region.sum() == 21 and region[15, 17] and region[16, 17] and not region[17, 17] and not region[15, 18]
    assert detection_region(mask, 3.0).sum() == 29


def test_visibility_uses_real_depth_and_the_model_where_it_has_a_hole():
    mask = np.zeros((10, 10), dtype=bool)
    mask[2:8, 2:8] = True
    depth = np.full((10, 10), 0.5)
    depth[5, 5] = 0.0  # a hole
    uv = np.array([[3.0, 3.0], [3.0, 3.0], [5.2, 4.8], [5.2, 4.8], [0.0, 0.0], [12.0, 3.0], [3.4, 2.6]])
    z = np.array([0.51, 0.53, 0.70, 0.70, 0.5, 0.5, 0.5])
    model = np.array([9.0, 0.5, 0.69, 0.60, 0.5, 0.5, np.inf])
    visible = visible_keypoints(uv, z, mask, depth, model, 0.02)
    # real depth decides where there is one (whatever the model says), the model at the hole;
    # off the mask, outside the image: not visible; (3.4, 2.6) rounds to pixel (3, 3), on the mask.
    assert visible.tolist() == [True, False, True, False, False, False, True]


def test_keypoint_files_that_are_not_n_by_3_numbers_are_refused(tmp_path):
    for name, text, problem in (("two.txt", "1 2\n3 4\n", "3 numbers per line"), ("empty.txt", "", "no keypoints"),
                                ("words.txt", "a b c\n", "cannot read"), ("nan.txt", "0 0 nan\n", "finite")):
        (tmp_path / name).write_text(text)
        with pytest.raises(InputError, match=problem) as error:
            read_keypoint_file(tmp_path / name)
        assert str(error.value).startswith(str(tmp_path / name)) and "\n" not in str(error.value)
    (tmp_path / "good.txt").write_text("0 0 0.1\n")
    assert read_keypoint_file(tmp_path / "good.txt").shape == (1, 3)


# --------------------------------------------------------------------------- on real frames


def on_object(detections, mask, depth) -> np.ndarray:
    """Those of (D,2) detections whose nearest pixel is on the mask and has a real depth."""
    pixel = np.rint(detections).astype(int)
    return detections[mask[pixel[:, 1], pixel[:, 0]] & (depth[pixel[:, 1], pixel[:, 0]] > 0)]


@pytest.mark.parametrize("obj_id", [2, 3])  # cracker box, sugar box: hundreds of SIFT features
def test_back_projected_detections_are_hit_and_points_away_from_them_are_not(ycbv, obj_id):
    """Per frame, 30-odd SIFT detections on the object lifted with the real depth: every one is
    visible and hit in its own frame; mask pixels more than radius + 1 from every detection,
    lifted the same way, are visible and never hit there."""
    made, away = {}, {}
    for index in range(5):
        sample, _, pose, K, mask, depth = instance_of(ycbv, obj_id, index)
        detections = sift_detections(sample, mask)
        chosen = on_object(detections, mask, depth)
        made[f"frame {index}"] = back_project(chosen[:: max(1, len(chosen) // 30)], depth, K, pose)
        rows, cols = np.nonzero(mask & (depth > 0))
        pixels = np.column_stack([cols, rows]).astype(float)
        far = pixels[~hits(pixels, detections, RADIUS + 1.0)]
        away[f"frame {index}"] = back_project(far[:: max(1, len(far) // 30)], depth, K, pose)
    for sets, hit_all in ((made, True), (away, False)):
        report, _ = check_keypoints(ycbv, obj_id, sets, radius_px=RADIUS)
        assert report["instances"] == 5
        for index, entry in enumerate(report["keypoint_sets"][:5]):
            own = entry["per_instance"][index]
            assert own["visible"] == entry["n"] >= 30
            assert own["hits"] == (entry["n"] if hit_all else 0)


def last_exits(model, K, pose, uv) -> np.ndarray:
    """(N,3) object-frame points where the camera rays through ``uv`` (N,2) last leave the
    model: its triangles ray-cast from 10 m behind, back along each ray."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(model.vertices.astype(np.float32)),
                        o3d.core.Tensor(model.faces.astype(np.uint32)))
    cam_to_obj = invert(pose)
    directions = pixel_rays(K, uv) @ cam_to_obj[:3, :3].T
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    behind = cam_to_obj[:3, 3] + directions * 10.0
    t = scene.cast_rays(o3d.core.Tensor(np.hstack([behind, -directions]).astype(np.float32)))["t_hit"].numpy()
    return behind - directions * t.astype(np.float64)[:, None]


def test_a_point_on_the_far_side_of_the_object_is_not_visible(lmo):
    """The can (LM-O object 5, 10 cm thick): a front surface point and the point where the same
    ray leaves the can project to the same pixel of its mask; only the front one is visible,
    where the sensor reads the depth and where it has a hole (the model's depth decides)."""
    sample, _, pose, K, mask, depth = instance_of(lmo, 5)
    model = ObjectRecord.from_json(next(o for o in Dataset(lmo).objects if o["id"] == 5)).model()
    model_depth = SurfaceCaster(model).depth_map(K, pose, mask.shape[1], mask.shape[0])
    agreeing = mask & (model_depth > 0) & (np.abs(model_depth - depth) < 0.01)
    hole = mask & (model_depth > 0) & (depth == 0)
    for pixels in (agreeing, hole):
        rows, cols = np.nonzero(pixels)
        uv = np.column_stack([cols, rows])[:: max(1, len(rows) // 30)].astype(float)
        front = back_project(uv, model_depth, K, pose)
        back = last_exits(model, K, pose, uv)
        # behind the front by more than the depth tolerance (rays grazing the rim are thinner)
        thick = transform(pose, back)[:, 2] - transform(pose, front)[:, 2] > VISIB_TOLERANCE_MM / 1000.0
        assert thick.sum() >= 10
        assert score(lmo, 5, front[thick])["visible"] == thick.sum()
        assert score(lmo, 5, back[thick])["visible"] == 0


def test_official_ffb6d_files_through_the_cli(lmo, tmp_path):
    files = [asset(REFERENCE) / f"{name}_8_kps.txt" for name in LMO_OBJECTS.values()]
    for obj_id, path in zip(LMO_OBJECTS, files):
        record = ObjectRecord.from_json(next(o for o in Dataset(lmo).objects if o["id"] == obj_id))
        # in the frame of the centred BOP meshes: on their surface
        assert surface_distances(record.model(), read_keypoint_file(path)).max() < 1e-4
    results = {}
    for obj_id, path in zip(LMO_OBJECTS, files):
        out = tmp_path / str(obj_id)
        run = CliRunner().invoke(main, ["keypoints", "check", "--data", str(lmo), "--object", str(obj_id), str(path),
                                        "--out", str(out)])
        assert run.exit_code == 0, run.output
        name = f"obj_{obj_id:06d}"
        report = json.loads((out / f"{name}_check.json").read_text())
        assert sorted(p.name for p in out.iterdir()) == [f"{name}_check.json", f"{name}_check.png"]
        picture = cv2.imread(str(out / f"{name}_check.png"))
        assert picture.shape == (36 + 2 * 192, 4 * 192, 3)  # a row for the file, one for plain FPS
        assert report["frames"] == 1 and report["instances"] == 1 and report["per_instance"][0]["frame"] == [2, 3]
        official, baseline = report["keypoint_sets"]
        assert official["keypoints"] == str(path) and official["n"] == 8 and not official["baseline"]
        assert baseline["keypoints"] == "plain FPS 8" and baseline["baseline"] and baseline["n"] == 8
        for entry in (official, baseline):
            per_keypoint = entry["per_keypoint"]
            assert entry["visible"] == sum(p["visible"] for p in per_keypoint) <= 8
            assert entry["hits"] == sum(p["hits"] for p in per_keypoint) <= entry["visible"]
        assert np.allclose([p["xyz"] for p in official["per_keypoint"]], np.loadtxt(path))
        assert report["settings"]["radius_px"] == 3.0 and report["settings"]["detector"] == "sift"
        assert 0 < report["chance"]["mean"] < 1
        assert "visible" in run.output and "chance" in run.output and "plain FPS 8" in run.output
        results[LMO_OBJECTS[obj_id]] = (official["hits"], official["visible"], baseline["hits"], baseline["visible"],
                                        report["chance"]["mean"])
    print("LM-O frame 3 (hits/visible official, plain FPS, chance):", results)


def test_bad_input_is_one_line_naming_the_file(lmo, tmp_path):
    kps = asset(REFERENCE) / "ape_8_kps.txt"
    runner = CliRunner()

    def fails(args, problem, path):
        run = runner.invoke(main, ["keypoints", "check", *args, "--out", str(tmp_path / "out")])
        assert run.exit_code == 2, run.output
        line = run.output.strip()
        assert line.startswith("kpgen: error: ") and "\n" not in line and problem in line and str(path) in line, line

    fails(["--data", str(lmo), "--object", "7", str(kps)], "no object 7", lmo / "manifest.json")
    (tmp_path / "bad.txt").write_text("1 2\n")
    fails(["--data", str(lmo), "--object", "1", str(kps), str(tmp_path / "bad.txt")], "3 numbers", tmp_path / "bad.txt")
    fails(["--data", str(tmp_path), "--object", "1", str(kps)], "not a kpgen dataset", tmp_path)
    # a dataset whose only sample of object 1 is synthetic (seed 7)
    synthetic = tmp_path / "synthetic"
    synthetic.mkdir()
    real = Dataset(lmo)
    sample = real[0]
    entry = write_shard(synthetic / shard_name(0), [Sample(**{**sample.__dict__, "seed": 7})])
    write_manifest(synthetic, {**real.manifest, "shards": [{k: v for k, v in entry.items()}]})
    fails(["--data", str(synthetic), "--object", "1", str(kps)], "no real frames of object 1", synthetic)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
