"""BOP import and export: the real LM-O slice, a synthetic round trip, and bad input."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from conftest import LMO, SHARED_MESHES, asset, mirror
from kpgen.datasets.convert.from_bop import from_bop
from kpgen.datasets.convert.to_bop import export_bop
from kpgen.datasets.formats.bop import bop_bbox, load_camera, shard_box
from kpgen.datasets.formats.ply import write_model_ply
from kpgen.datasets.library import LibraryObject, library_records
from kpgen.datasets.store.shards import (Dataset, FORMAT, FORMAT_VERSION, Sample, depth_to_mm, shard_name,
                                         write_manifest, write_shard)
from kpgen.errors import InputError
from kpgen.geometry import intrinsics, to_homogeneous
from kpgen.keypoints.files import points_text
from kpgen.mesh import load_model
from kpgen.render.silhouette import silhouettes
from meshes import write_box
from scipy.spatial.transform import Rotation

LINEMOD_K = intrinsics(572.4114, 573.57043, 325.2611, 242.04899)
W, H = 640, 480


def precreate_keypoints(mesh_path, units, name):
    """Keypoint files next to ``mesh_path`` that `existing_keypoints` accepts (the mesh's hash
    in the JSON record), so that `library_records` does not run SIFT-FPS; the corners serve
    as the 8 keypoints. Returns them."""
    model = load_model(mesh_path, units=units, name=name)
    folder = mesh_path.parent
    (folder / f"{name}_8_kps.txt").write_text(points_text(model.corners))
    (folder / f"{name}_keypoints.json").write_text(json.dumps({"mesh": {"sha256": model.mesh_hash}}))
    return model.corners


# --------------------------------------------------------------------------- the real LM-O slice


@pytest.fixture(scope="module")
def lmo(tmp_path_factory, renderer):
    """from_bop on a mirror of the LM-O slice made of symlinks to the shared files (read-only
    there), with keypoint files pre-created next to the model links."""
    source = asset(LMO)
    linked = mirror(source, tmp_path_factory.mktemp("lmo") / "bop_lmo_mini")
    keypoints = {i: precreate_keypoints(linked / "models" / f"obj_{i:06d}.ply", "mm", f"obj_{i:06d}")
                 for i in (1, 5, 9)}
    out = linked.parent / "dataset"
    calls = []
    summary = from_bop(linked, "test", out, renderer=renderer, progress=lambda *a: calls.append(a))
    assert calls == [(1, 1)]
    return {"summary": summary, "dataset": Dataset(out), "keypoints": keypoints}


def lmo_json(name):
    return json.loads((LMO / "test" / "000002" / name).read_text())


def test_lmo_frame_3_reproduces_the_bop_tables(lmo):
    dataset = lmo["dataset"]
    assert len(dataset) == 1
    sample = dataset[0]
    gt, camera = lmo_json("scene_gt.json")["3"], lmo_json("scene_camera.json")["3"]
    info = lmo_json("scene_gt_info.json")["3"]
    with_models = [g for g in gt if g["obj_id"] in (1, 5, 9)]
    assert sample.obj_id.tolist() == [g["obj_id"] for g in with_models] == [1, 5, 9]
    for pose, g in zip(sample.pose, with_models):
        assert np.array_equal(pose[:, :3], np.float32(np.reshape(g["cam_R_m2c"], (3, 3))))
        assert np.array_equal(pose[:, 3], np.float32(np.asarray(g["cam_t_m2c"]) / 1000.0))
    assert np.array_equal(sample.K, np.float32(np.reshape(camera["cam_K"], (3, 3))))
    kept = [i for i, g in enumerate(gt) if g["obj_id"] in (1, 5, 9)]
    assert np.array_equal(sample.visib_fract, np.float32([info[i]["visib_fract"] for i in kept]))
    # Shards count pixels (w = x_max - x_min + 1); BOP files hold x_max - x_min.
    assert sample.bbox_visib.tolist() == [shard_box(info[i]["bbox_visib"]) for i in kept]
    assert shard_box(info[0]["bbox_visib"]) == [401, 164, 21, 34] and shard_box([-1] * 4) == [-1] * 4
    assert sample.seed == -1


def test_lmo_images_depth_and_filled_depth(lmo):
    sample = lmo["dataset"][0]
    png = cv2.imread(str(LMO / "test" / "000002" / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and np.array_equal(sample.depth, png)  # depth_scale 1.0
    rgb = cv2.imread(str(LMO / "test" / "000002" / "rgb" / "000003.png"))[..., ::-1]
    assert np.array_equal(sample.rgb, rgb)
    # IP-Basic (multiscale, no extrapolation) fills every hole at or below the topmost
    # reading of each column that has one.
    valid = sample.depth > 0
    assert (~valid).sum() > 1000  # the Kinect frame has holes to fill
    below_top = (np.arange(H)[:, None] >= np.argmax(valid, axis=0)[None]) & valid.any(axis=0)[None]
    assert (sample.depth_filled[below_top] > 0).all()


def test_lmo_rendered_masks_cut_by_depth_match_bop_visible_pixel_counts(lmo):
    sample = lmo["dataset"][0]
    info = lmo_json("scene_gt_info.json")["3"]
    counts = {int(o): int((sample.instance == k + 1).sum()) for k, o in enumerate(sample.obj_id)}
    bop = {1: info[0]["px_count_visib"], 5: info[1]["px_count_visib"], 9: info[4]["px_count_visib"]}
    # Can and duck are > 90 % visible; the ape is 80 % hidden behind objects that have no
    # model here, which only the depth test removes from its mask.
    assert abs(counts[5] - bop[5]) <= 0.1 * bop[5]
    assert abs(counts[9] - bop[9]) <= 0.1 * bop[9]
    assert abs(counts[1] - bop[1]) <= 0.4 * bop[1]
    gt_index = {1: 0, 5: 1, 9: 4}
    for k, obj in enumerate(sample.obj_id):  # and in the same place
        box = bop_bbox(sample.instance == k + 1)
        assert np.abs(np.subtract(box, info[gt_index[int(obj)]]["bbox_visib"])).max() <= 4


def test_lmo_skips_frames_without_depth_and_drops_instances_without_models(lmo):
    summary = lmo["summary"]
    assert summary["frames_skipped"] == ["000002/000008", "000002/000017", "000002/000027"]
    for frame in ("000008", "000017", "000027"):
        assert any(frame in note and "no depth" in note for note in summary["notes"])
    missing = [n for n in summary["notes"] if "has no model" in n]
    assert len(missing) == 5  # one per object id: 6, 8, 10, 11, 12 (a note, not a Python warning)
    assert summary["instances_dropped"] == 5 and summary["objects"] == [1, 5, 9]
    assert summary["masks"] == {2: "rendered"}


def test_lmo_manifest(lmo):
    manifest = lmo["dataset"].manifest
    assert manifest["format"] == FORMAT and manifest["format_version"] == FORMAT_VERSION
    assert manifest["source"]["split"] == "test" and manifest["source"]["scenes"] == [2]
    assert [o["id"] for o in manifest["objects"]] == [1, 5, 9]
    assert [o["name"] for o in manifest["objects"]] == ["obj_000001", "obj_000005", "obj_000009"]
    info = json.loads((LMO / "models" / "models_info.json").read_text())
    for entry in manifest["objects"]:
        assert entry["units"] == "mm" and entry["symmetric"] is False
        assert abs(entry["diameter"] * 1000 - info[str(entry["id"])]["diameter"]) < 0.5
        np.testing.assert_allclose(entry["keypoints"], lmo["keypoints"][entry["id"]])


def test_rerun_resumes_and_refuses_another_dataset(lmo, renderer, tmp_path):
    out = lmo["dataset"].folder
    before = (out / shard_name(0)).read_bytes()
    source = lmo["dataset"].manifest["source"]["bop_dir"]
    summary = from_bop(source, "test", out, renderer=renderer)
    assert summary["shards_resumed"] == 1 and summary["shards_written"] == 0
    assert (out / shard_name(0)).read_bytes() == before
    with pytest.raises(InputError, match="another dataset"):
        from_bop(source, "test", out, shard_size=7, renderer=renderer)


# --------------------------------------------------------------------------- synthetic round trip


def poses():
    """Per frame, the (obj_id, 4x4 pose) of its instances: overlapping, one truncated."""
    R = lambda *angles: Rotation.from_euler("xyz", angles, degrees=True).as_matrix()  # noqa: E731
    return [
        [(1, to_homogeneous(R(20, 30, 10), [0.00, 0.00, 0.80])),
         (2, to_homogeneous(R(-10, 45, 60), [0.05, 0.03, 0.65]))],
        [(2, to_homogeneous(R(70, -20, 5), [-0.08, 0.02, 0.90])),
         (1, to_homogeneous(R(5, 5, 5), [0.40, -0.05, 0.75]))],  # cut by the right border
        [(1, to_homogeneous(R(0, 90, 0), [0.0, 0.0, 1.0]))],
    ]


@pytest.fixture(scope="module")
def round_trip(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("roundtrip")
    meshes = root / "meshes"
    meshes.mkdir()
    paths = {1: write_box(meshes, (0.10, 0.06, 0.04), name="box_a.ply"),
             2: write_box(meshes, (0.05, 0.05, 0.12), name="box_b.ply")}
    library = [LibraryObject(1, "box_a", paths[1], units="m"),
               LibraryObject(2, "box_b", paths[2], units="m", symmetric=True)]
    for obj in library:
        precreate_keypoints(obj.mesh, "m", obj.name)
    objects = [record.to_json() for record in library_records(library, 8, renderer)]
    models = {o.id: load_model(o.mesh, units="m", name=o.name) for o in library}
    samples = []
    for seed, frame in enumerate(poses()):
        result = renderer.render([(models[i], p) for i, p in frame], LINEMOD_K, W, H)
        depth = depth_to_mm(result.depth)
        whole = [shape.count for shape in silhouettes(renderer, [(models[i], p) for i, p in frame], LINEMOD_K, W, H)]
        visible = [np.count_nonzero(result.instance == k) for k in range(1, len(frame) + 1)]
        samples.append(Sample(
            rgb=result.rgb, depth=depth, depth_filled=depth, instance=result.instance,
            K=LINEMOD_K.astype(np.float32), obj_id=np.array([i for i, _ in frame], np.int16),
            pose=np.stack([p[:3] for _, p in frame]).astype(np.float32),
            visib_fract=np.divide(visible, whole, dtype=np.float32), bbox_visib=np.full((len(frame), 4), -1, np.int32),
            seed=seed))
    dataset = root / "dataset"
    dataset.mkdir()
    shards = [write_shard(dataset / shard_name(0), samples[:2]), write_shard(dataset / shard_name(1), samples[2:])]
    write_manifest(dataset, {"format": FORMAT, "format_version": FORMAT_VERSION, "objects": objects,
                             "settings": {}, "seed": 0, "shards": shards})
    bop = root / "bop"
    exported = export_bop(dataset, bop, renderer=renderer)
    reimported = root / "reimported"
    summary = from_bop(bop, "test", reimported, renderer=renderer)
    return {"original": Dataset(dataset), "bop": bop, "exported": exported, "summary": summary,
            "again": Dataset(reimported), "models": models, "frames": poses()}


def test_round_trip_keeps_poses_intrinsics_masks_and_depth(round_trip):
    original, again = round_trip["original"], round_trip["again"]
    assert len(again) == len(original) == 3
    assert round_trip["summary"]["masks"] == {0: "mask_visib", 1: "mask_visib"}
    for i in range(3):
        a, b = original[i], again[i]
        assert np.array_equal(a.pose, b.pose) and np.array_equal(a.K, b.K)
        assert np.array_equal(a.obj_id, b.obj_id)
        assert np.array_equal(a.instance, b.instance) and np.array_equal(a.depth, b.depth)
        assert np.array_equal(a.rgb, b.rgb)
        for k in range(len(a.obj_id)):
            assert b.bbox_visib[k].tolist() == shard_box(bop_bbox(a.instance == k + 1))
    assert [o["keypoints"] for o in again.objects] == [o["keypoints"] for o in original.objects]
    assert [o["symmetric"] for o in again.objects] == [False, True]


def test_interrupted_conversion_resumes_to_the_same_bytes(round_trip, renderer, tmp_path):
    out = tmp_path / "dataset"
    assert from_bop(round_trip["bop"], "test", out, shard_size=1, renderer=renderer)["shards"] == 3
    files = {p.name: p.read_bytes() for p in out.iterdir()}
    manifest = json.loads((out / "manifest.json").read_text())
    (out / shard_name(2)).unlink()  # killed before the last shard was listed
    write_manifest(out, dict(manifest, shards=manifest["shards"][:2]))
    summary = from_bop(round_trip["bop"], "test", out, shard_size=1, renderer=renderer)
    assert (summary["shards_resumed"], summary["shards_written"]) == (2, 1)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == files


def test_camera_files_read_as_linemod_and_round_trip(round_trip):
    real = load_camera(asset(LMO / "camera.json"))  # LM-O's Kinect, as LineMOD publishes it
    assert np.allclose(real["K"], LINEMOD_K, atol=1e-9) and (real["width"], real["height"]) == (640, 480)
    exported = load_camera(round_trip["bop"] / "camera.json")
    assert np.array_equal(exported["K"].astype(np.float32), round_trip["original"][0].K)
    assert exported["depth_scale"] == 1.0


def test_exported_gt_info_and_masks_are_exact(round_trip, renderer):
    bop, models = round_trip["bop"], round_trip["models"]
    frames = round_trip["frames"]
    for scene, images in ((0, [0, 1]), (1, [2])):
        folder = bop / "test" / f"{scene:06d}"
        info = json.loads((folder / "scene_gt_info.json").read_text())
        camera = json.loads((folder / "scene_camera.json").read_text())
        for im_id, frame in enumerate(images):
            assert camera[str(im_id)]["depth_scale"] == 1.0
            for k, (obj_id, pose) in enumerate(frames[frame]):
                alone = renderer.render([(models[obj_id], pose.astype(np.float32))], LINEMOD_K, W, H).instance == 1
                mask = cv2.imread(str(folder / "mask" / f"{im_id:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert np.array_equal(mask > 0, alone)
                entry = info[str(im_id)][k]
                truncated = frame == 1 and k == 1
                if truncated:  # counted over the whole silhouette, as the BOP toolkit does
                    assert entry["px_count_all"] > alone.sum() > 0
                    assert entry["bbox_obj"][0] + entry["bbox_obj"][2] >= W
                else:
                    assert entry["px_count_all"] == alone.sum()
                    assert entry["bbox_obj"] == bop_bbox(alone)
                visib = cv2.imread(str(folder / "mask_visib" / f"{im_id:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert entry["px_count_visib"] == (visib > 0).sum()
                assert entry["visib_fract"] == pytest.approx(entry["px_count_visib"] / entry["px_count_all"])
    occluded = info_of(bop, 0)["0"][0]
    assert 0 < occluded["visib_fract"] < 1  # box 2 in front of box 1 in frame 0


def info_of(bop, scene):
    return json.loads((bop / "test" / f"{scene:06d}" / "scene_gt_info.json").read_text())


def test_exported_models_are_mm_plys_with_bop_info(round_trip):
    bop, models = round_trip["bop"], round_trip["models"]
    info = json.loads((bop / "models" / "models_info.json").read_text())
    assert sorted(info) == ["1", "2"]
    for obj_id, model in models.items():
        assert info[str(obj_id)]["diameter"] == model.diameter * 1000
        assert info[str(obj_id)]["size_z"] == pytest.approx((model.bbox_max - model.bbox_min)[2] * 1000)
        ply = load_model(bop / "models" / f"obj_{obj_id:06d}.ply", units="mm")
        np.testing.assert_allclose(ply.vertices, model.vertices, atol=1e-6)
        np.testing.assert_array_equal(ply.parts[0].colors, model.parts[0].colors)
    assert info["2"].get("kpgen_symmetric") is True and "kpgen_symmetric" not in info["1"]
    header = (bop / "models" / "obj_000001.ply").read_bytes()[:400]
    assert b"binary_little_endian" in header and b"property uchar red" in header
    records = sorted((bop / "models").glob("*_keypoints.json"))
    assert len(records) == 2
    for record in records:  # each names the exported PLY, not the temporary folder it was written in
        assert json.loads(record.read_text())["mesh"]["path"] == str(bop / "models" / record.name.replace(
            "_keypoints.json", ".ply"))


def test_grey_images_depth_scale_and_rendered_masks_without_gt_info(round_trip, renderer, tmp_path):
    """The export made over: grey images, depth stored in 0.1 mm units, no mask_visib and
    no scene_gt_info, so that masks are rendered and visibility computed."""
    bop = tmp_path / "bop"
    shutil.copytree(round_trip["bop"], bop)
    exported_info = {s: info_of(bop, s) for s in (0, 1)}
    for scene in (0, 1):
        folder = bop / "test" / f"{scene:06d}"
        shutil.rmtree(folder / "mask_visib")
        shutil.rmtree(folder / "mask")
        (folder / "scene_gt_info.json").unlink()
        (folder / "gray").mkdir()
        for rgb in sorted((folder / "rgb").iterdir()):
            cv2.imwrite(str(folder / "gray" / rgb.name), cv2.imread(str(rgb), cv2.IMREAD_GRAYSCALE))
            depth = cv2.imread(str(folder / "depth" / rgb.name), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(folder / "depth" / rgb.name), depth * np.uint16(10))
        shutil.rmtree(folder / "rgb")
        camera = json.loads((folder / "scene_camera.json").read_text())
        for entry in camera.values():
            entry["depth_scale"] = 0.1
        (folder / "scene_camera.json").write_text(json.dumps(camera))
    summary = from_bop(bop, "test", tmp_path / "dataset", renderer=renderer)
    assert summary["masks"] == {0: "rendered", 1: "rendered"}
    original, again = round_trip["original"], Dataset(tmp_path / "dataset")
    for i, (scene, im_id) in enumerate([(0, 0), (0, 1), (1, 0)]):
        a, b = original[i], again[i]
        assert np.array_equal(a.depth, b.depth)
        grey = cv2.imread(str(bop / "test" / f"{scene:06d}" / "gray" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert grey.ndim == 2 and np.array_equal(b.rgb, np.repeat(grey[..., None], 3, axis=2))
        # Rendered again at the float32 poses: at most a few silhouette pixels differ.
        assert (a.instance != b.instance).sum() <= 20
        for k, entry in enumerate(exported_info[scene][str(im_id)]):
            assert b.visib_fract[k] == pytest.approx(entry["visib_fract"], abs=0.01)
            assert np.abs(b.bbox_visib[k] - shard_box(entry["bbox_visib"])).max() <= 1


def test_textured_model_ply_keeps_its_texture(tmp_path):
    model = load_model(asset(SHARED_MESHES["fuze"]), units="m")
    notes = write_model_ply(tmp_path / "obj_000003.ply", model)
    assert notes == [] and (tmp_path / "obj_000003.png").is_file()
    again = load_model(tmp_path / "obj_000003.ply", units="mm")
    assert again.textured
    np.testing.assert_allclose(again.vertices, model.vertices, atol=1e-6)
    np.testing.assert_allclose(again.parts[0].uv, model.parts[0].uv, atol=1e-6)
    assert np.array_equal(again.parts[0].texture, model.parts[0].texture)


# --------------------------------------------------------------------------- bad input


def minimal_bop(root, scene_gt='{"0": []}', scene_camera='{"0": {"cam_K": [1,0,0,0,1,0,0,0,1]}}'):
    scene = root / "test" / "000001"
    (scene / "rgb").mkdir(parents=True)
    (root / "models").mkdir()
    (scene / "scene_gt.json").write_text(scene_gt)
    (scene / "scene_camera.json").write_text(scene_camera)
    return root


def test_bad_bop_input_names_the_path(tmp_path, renderer):
    with pytest.raises(InputError) as error:
        from_bop(tmp_path / "nowhere", "test", tmp_path / "out", renderer=renderer)
    assert str(tmp_path / "nowhere") in str(error.value)
    root = minimal_bop(tmp_path / "bop")
    with pytest.raises(InputError, match="no split 'train_pbr'") as error:
        from_bop(root, "train_pbr", tmp_path / "out", renderer=renderer)
    assert str(root / "train_pbr") in str(error.value)
    with pytest.raises(InputError, match="no scene 7") as error:
        from_bop(root, "test", tmp_path / "out", scenes=[7], renderer=renderer)
    assert "000007" in str(error.value)
    (root / "test" / "000001" / "scene_gt.json").write_text('{"0": [{"cam_R_m2c": [1, 0]')
    with pytest.raises(InputError, match="cannot read JSON") as error:
        from_bop(root, "test", tmp_path / "out", renderer=renderer)
    assert str(root / "test" / "000001" / "scene_gt.json") in str(error.value)
    (root / "test" / "000001" / "scene_gt.json").write_text(
        '{"0": [{"cam_R_m2c": [1, 0], "cam_t_m2c": [0, 0, 1], "obj_id": 1}]}')
    with pytest.raises(InputError, match="cam_R_m2c must be 9") as error:
        from_bop(root, "test", tmp_path / "out", renderer=renderer)
    assert "scene_gt.json" in str(error.value)
    (root / "test" / "000001" / "scene_gt.json").write_text('{"0": []}')
    (root / "test" / "000001" / "scene_camera.json").write_text('{"0": {"cam_K": [1, 2, 3]}}')
    with pytest.raises(InputError, match="cam_K must be 9") as error:
        from_bop(root, "test", tmp_path / "out", renderer=renderer)
    assert "scene_camera.json" in str(error.value)
    os.remove(root / "test" / "000001" / "scene_camera.json")
    with pytest.raises(InputError, match="file not found") as error:
        from_bop(root, "test", tmp_path / "out", renderer=renderer)
    assert "scene_camera.json" in str(error.value)


def test_bad_export_input_names_the_path(tmp_path, round_trip, renderer):
    with pytest.raises(InputError, match="not a kpgen dataset") as error:
        export_bop(tmp_path, tmp_path / "bop", renderer)
    assert str(tmp_path) in str(error.value)
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "something").write_text("x")
    with pytest.raises(InputError, match="not empty") as error:
        export_bop(round_trip["original"].folder, taken, renderer)
    assert str(taken) in str(error.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # no temporary folder left


def test_from_bop_takes_ffb6d_keypoint_files_from_a_folder(tmp_path, renderer):
    """--keypoints DIR: the official FFB6D files of the LM-O ape, can and duck (metres), named
    as the BOP objects are, become the manifest's keypoints and corners exactly. Their
    keypoints lie on the BOP meshes; their corner boxes have the meshes' size but sit 11 to
    20 mm off the meshes' (centred) boxes, which the import says."""
    reference = asset(LMO.parent / "ffb6d_reference")
    folder = tmp_path / "kps"
    folder.mkdir()
    for obj_id, name in ((1, "ape"), (5, "can"), (9, "duck")):
        for kind in ("8_kps", "corners"):
            shutil.copy(reference / f"{name}_{kind}.txt", folder / f"obj_{obj_id:06d}_{kind}.txt")
    bop = mirror(asset(LMO), tmp_path / "bop")
    summary = from_bop(bop, "test", tmp_path / "data", renderer=renderer, keypoints_dir=folder)
    objects = {o["id"]: o for o in Dataset(tmp_path / "data").objects}
    assert sorted(objects) == summary["objects"] == [1, 5, 9]
    for obj_id, name in ((1, "ape"), (5, "can"), (9, "duck")):
        expected = np.loadtxt(reference / f"{name}_8_kps.txt")
        assert np.array_equal(np.asarray(objects[obj_id]["keypoints"]), expected)
        assert np.array_equal(np.asarray(objects[obj_id]["corners"]), np.loadtxt(reference / f"{name}_corners.txt"))
    warnings = [n for n in summary["notes"] if n.startswith("warning")]
    assert [w.split(":")[1].strip() for w in warnings] == ["obj_000001", "obj_000005", "obj_000009"], warnings
    assert all(" corners 0, 1, 2, 3, 4, 5, 6, 7 of " in w and "bounding box" in w for w in warnings), warnings
    with pytest.raises(InputError, match="obj_000001_8_kps.txt"):
        (folder / "obj_000001_8_kps.txt").unlink()
        from_bop(bop, "test", tmp_path / "other", renderer=renderer, keypoints_dir=folder)
    assert not (tmp_path / "other").exists()


def test_export_of_an_import_keeps_its_scene_and_image_ids(lmo, tmp_path, renderer):
    """LM-O test scene 2 image 3, imported and exported, is scene 000002 image 3 again, with
    the original poses (so a BOP results CSV fits both)."""
    out = tmp_path / "bop"
    summary = export_bop(lmo["dataset"].folder, out, renderer)
    assert summary["scenes"] == 1 and [p.name for p in (out / "test").iterdir()] == ["000002"]
    gt = json.loads((out / "test" / "000002" / "scene_gt.json").read_text())
    original = [g for g in lmo_json("scene_gt.json")["3"] if g["obj_id"] in (1, 5, 9)]
    assert list(gt) == ["3"] and [g["obj_id"] for g in gt["3"]] == [g["obj_id"] for g in original]
    np.testing.assert_allclose([g["cam_t_m2c"] for g in gt["3"]], [g["cam_t_m2c"] for g in original], atol=1e-3)
    assert (out / "test" / "000002" / "rgb" / "000003.png").is_file()
