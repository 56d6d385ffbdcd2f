"""export-ycbv: generated scenes exported and imported again with from-ycbv, the export read as
FFB6D's YCB loader reads a frame (plain scipy.io / OpenCV / numpy), the real ycbv_mini frames
imported and exported against their original files, the naming and splitting rules, and bad
input through the real CLI."""

import json
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import scipy.io

from conftest import ASSETS, asset
from kpgen.datasets.convert.from_ycbv import from_ycbv
from kpgen.datasets.convert.to_ycbv import export_ycbv
from kpgen.datasets.formats.ycbv import YCBV_CLASSES
from kpgen.datasets.store.shards import Dataset, read_manifest
from kpgen.mesh import load_model
from meshes import example_library, scene_dataset

YCBV = ASSETS / "ycbv_mini"
CAMERA = [1066.778, 1067.487, 312.9869, 241.3109, 640, 480]


def samples(folder):
    dataset = Dataset(folder)
    return [dataset[i] for i in range(len(dataset))]


def read_frame(root, name):
    """FFB6D's ycb_dataset.py reading of one frame (``name`` as its lists hold it, e.g.
    data/0000/000001): no kpgen code."""
    stem = root / name
    meta = scipy.io.loadmat(f"{stem}-meta.mat")
    with open(f"{stem}-depth.png", "rb") as handle:
        depth = cv2.imdecode(np.frombuffer(handle.read(), np.uint8), cv2.IMREAD_UNCHANGED)
    label = cv2.imread(f"{stem}-label.png", cv2.IMREAD_UNCHANGED)
    rgb = cv2.imread(f"{stem}-color.png")[..., ::-1]
    K = meta["intrinsic_matrix"]
    cam_scale = meta["factor_depth"].astype(np.float32)[0][0]
    cls_ids = meta["cls_indexes"].flatten().astype(np.uint32)
    poses = [meta["poses"][:, :, i] for i in range(len(cls_ids))]
    masks = [label == cls for cls in cls_ids]
    return {"meta": meta, "rgb": rgb, "depth_m": depth / cam_scale, "depth_raw": depth, "label": label, "K": K,
            "cls_ids": cls_ids, "poses": poses, "masks": masks}


def read_boxes(path):
    return [(line.split()[0], [float(v) for v in line.split()[1:]]) for line in path.read_text().splitlines()]


# --------------------------------------------------------------------------- generated scenes


@pytest.fixture(scope="module")
def generated(tmp_path_factory, renderer):
    """Three generated scenes (the can and the box, both in every scene, packed tightly)
    exported with vertmap and imported again with kpgen's own from-ycbv."""
    root = tmp_path_factory.mktemp("ycbv_export")
    library = example_library(root / "library", renderer)
    data = scene_dataset(root / "data", library, 3, seed=11, intrinsics=CAMERA, objects_per_scene=[2, 2],
                         repeats=False, occlusion=1.0)
    out = root / "ycbv"
    summary = export_ycbv(data, out, renderer, vertmap=True)
    again = root / "again"
    imported = from_ycbv(out, again, renderer, split="train", keypoints_dir=out / "ycb_kps")
    return {"root": root, "library": library, "data": data, "out": out, "summary": summary, "again": again,
            "imported": imported}


def test_from_ycbv_of_the_export_gives_the_same_samples(generated):
    original, again = samples(generated["data"]), samples(generated["again"])
    assert len(again) == len(original) == 3 and generated["summary"]["frames"] == 3
    # synthetic frames: video = shard index (0), frame = position in the shard + 1
    assert [f for s in read_manifest(generated["again"])["shards"] for f in s["frames"]] == [[0, 1], [0, 2], [0, 3]]
    occluded = 0
    for a, b in zip(original, again):
        np.testing.assert_array_equal(b.pose, a.pose)
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_array_equal(b.obj_id, a.obj_id)  # library ids 1..n are the class ids
        np.testing.assert_array_equal(b.instance, a.instance)  # the visible mask of each instance
        np.testing.assert_array_equal(b.depth, a.depth)  # mm x 10 in 0.1 mm read back as mm
        np.testing.assert_array_equal(b.rgb, a.rgb)
        np.testing.assert_array_equal(b.bbox_visib, a.bbox_visib)
        np.testing.assert_allclose(b.visib_fract, a.visib_fract, atol=0.01)
        occluded += int((a.visib_fract < 0.99).sum())
        assert (a.depth == 0).any()  # sensor depth with holes, exported as it is
    assert occluded > 0  # some instance hides part of another: the masks are not whole silhouettes
    before = {o["name"]: o for o in read_manifest(generated["data"])["objects"]}
    after = {o["name"]: o for o in read_manifest(generated["again"])["objects"]}
    assert sorted(after) == sorted(before) == ["box", "can"]
    for name in before:
        assert after[name]["id"] == before[name]["id"]
        assert after[name]["keypoints"] == before[name]["keypoints"]  # from ycb_kps/, as they were
        assert after[name]["corners"] == before[name]["corners"]
        assert after[name]["diameter"] == pytest.approx(before[name]["diameter"], abs=1e-7)


def test_exported_meshes_are_the_library_meshes_in_metres(generated):
    for name in ("box", "can"):
        source = load_model(generated["library"] / f"{name}.glb", units="m")
        folder = generated["out"] / "models" / name
        written = load_model(folder / "textured_simple.obj", units="m")
        assert written.textured and (folder / "texture_map.png").is_file()
        np.testing.assert_allclose(written.vertices, source.vertices, atol=1e-8)
        np.testing.assert_array_equal(written.parts[0].texture, source.parts[0].texture)
        points = np.loadtxt(folder / "points.xyz")
        assert points.shape == (len(source.vertices), 3)  # fewer than 10000 vertices: all of them
        np.testing.assert_allclose(points, source.vertices, atol=5e-7)  # six decimals


def test_the_export_reads_as_ffb6d_reads_a_frame(generated):
    """Plain scipy.io / OpenCV / numpy, as FFB6D's ycb_dataset.py: loadmat of meta,
    cls_indexes, poses[:, :, i], label == cls, depth / factor_depth."""
    out = generated["out"]
    names = (out / "classes.txt").read_text().split()
    assert names == ["box", "can"] == (out / "image_sets" / "classes.txt").read_text().split()
    listed = (out / "image_sets" / "train.txt").read_text().split()
    assert listed == ["0000/000001", "0000/000002", "0000/000003"]
    objects = {o["id"]: o for o in read_manifest(generated["data"])["objects"]}
    for line, sample in zip(listed, samples(generated["data"])):
        f = read_frame(out, f"data/{line}")
        assert f["meta"]["factor_depth"].item() == 10000 and f["depth_raw"].dtype == np.uint16
        assert f["meta"]["poses"].shape == (3, 4, len(sample.obj_id)) and f["label"].dtype == np.uint8
        assert f["cls_ids"].tolist() == sample.obj_id.tolist()
        np.testing.assert_array_equal(f["K"], sample.K.astype(np.float64))
        np.testing.assert_array_equal(f["rgb"], sample.rgb)
        np.testing.assert_allclose(f["depth_m"], sample.depth / 1000.0, rtol=1e-6, atol=1e-7)
        assert set(np.unique(f["label"])) <= {0, *f["cls_ids"].tolist()}
        boxes = read_boxes(out / f"data/{line}-box.txt")
        for k, cls in enumerate(f["cls_ids"]):
            np.testing.assert_array_equal(f["poses"][k], sample.pose[k].astype(np.float64))
            np.testing.assert_array_equal(f["masks"][k], sample.instance == k + 1)
            t = f["poses"][k][:, 3]
            centre = (f["K"] @ t)[:2] / t[2]
            np.testing.assert_allclose(f["meta"]["center"][k], centre, atol=1e-9)
            # box.txt: the class name and the projected mesh's extent, which holds the visible box
            name, (x1, y1, x2, y2) = boxes[k]
            assert name == names[cls - 1] == objects[int(sample.obj_id[k])]["name"]
            x, y, w, h = sample.bbox_visib[k]
            assert x1 - 0.5 <= x and y1 - 0.5 <= y and x + w - 1 <= x2 + 0.5 and y + h - 1 <= y2 + 0.5
            assert (x2 - x1) <= 1.5 * w + 20 and (y2 - y1) <= 1.5 * h + 20
            # vertmap: object coordinates whose projection at the pose is the pixel itself
            vertmap = f["meta"]["vertmap"]
            rows, cols = np.nonzero(f["masks"][k])
            seen = np.abs(vertmap[rows, cols]).sum(axis=1) > 0
            assert seen.mean() > 0.99
            camera = vertmap[rows, cols][seen].astype(np.float64) @ f["poses"][k][:, :3].T + t
            uv = camera @ f["K"].T
            uv = uv[:, :2] / uv[:, 2:]
            assert np.abs(uv - np.stack([cols, rows], axis=1)[seen]).max() < 0.01
        assert not np.abs(f["meta"]["vertmap"][f["label"] == 0]).any()
    for name in names:  # FFB6D's keypoint files
        entry = next(o for o in objects.values() if o["name"] == name)
        np.testing.assert_array_equal(np.loadtxt(out / "ycb_kps" / f"{name}_8_kps.txt"), entry["keypoints"])
        np.testing.assert_array_equal(np.loadtxt(out / "ycb_kps" / f"{name}_corners.txt"), entry["corners"])


def test_data_syn_and_video_naming(generated, tmp_path, renderer):
    data = generated["data"]
    syn = export_ycbv(data, tmp_path / "syn", layout="data_syn")
    assert syn["frames"] == 3 and syn["videos"] == []
    assert (tmp_path / "syn" / "image_sets" / "train.txt").read_text().split() == [
        "data_syn/000001", "data_syn/000002", "data_syn/000003"]
    assert not (tmp_path / "syn" / "data").exists()
    from_ycbv(tmp_path / "syn", tmp_path / "syn_again", renderer, split="data_syn",
              keypoints_dir=tmp_path / "syn" / "ycb_kps")
    assert [f for s in read_manifest(tmp_path / "syn_again")["shards"] for f in s["frames"]] == [
        [10000, 1], [10000, 2], [10000, 3]]
    for a, b in zip(samples(data), samples(tmp_path / "syn_again")):
        np.testing.assert_array_equal(b.pose, a.pose)
        np.testing.assert_array_equal(b.instance, a.instance)
    export_ycbv(data, tmp_path / "v48", video=48)
    assert sorted(p.name for p in (tmp_path / "v48" / "data").iterdir()) == ["0048"]
    assert (tmp_path / "v48" / "image_sets" / "train.txt").read_text().split() == [
        "0048/000001", "0048/000002", "0048/000003"]
    assert (tmp_path / "v48" / "data" / "0048" / "000003-meta.mat").is_file()


@pytest.fixture(scope="module")
def repeated(generated):
    """Two scenes of three instances of the two objects: one of them twice in each."""
    return scene_dataset(generated["root"] / "repeated", generated["library"], 2, seed=4, intrinsics=CAMERA,
                         objects_per_scene=[3, 3], repeats=True)


def test_two_instances_of_a_class_are_refused_or_split(repeated, tmp_path):
    original = samples(repeated)
    first = original[0].obj_id.tolist()
    twice = next(i for i in first if first.count(i) > 1)
    name = {1: "box", 2: "can"}[twice]
    result = run_kpgen("shards", "export-ycbv", repeated, tmp_path / "out")
    assert result.returncode == 2, result.stderr
    errors = error_lines(result.stderr)
    assert len(errors) == 1 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "frame 0000/000001" in errors[0] and f"class {twice} ({name})" in errors[0], errors
    assert sorted(os.listdir(tmp_path)) == []  # nothing written, no temporary folder left

    result = run_kpgen("shards", "export-ycbv", repeated, tmp_path / "out", "--split-instances")
    assert result.returncode == 0, result.stderr
    out = tmp_path / "out"
    listed = (out / "image_sets" / "train.txt").read_text().split()
    assert listed == ["0000/000001", "0000/000002", "0000/000003", "0000/000004"]  # the extra ones after the last
    parts = {line: read_frame(out, f"data/{line}") for line in listed}
    for sample, main, extra in zip(original, ("0000/000001", "0000/000002"), ("0000/000003", "0000/000004")):
        ids = sample.obj_id.tolist()
        firsts = [k for k, i in enumerate(ids) if ids.index(i) == k]
        seconds = [k for k in range(len(ids)) if k not in firsts]
        assert len(seconds) == 1  # three instances of two objects
        for f, ks in ((parts[main], firsts), (parts[extra], seconds)):
            assert f["cls_ids"].tolist() == [ids[k] for k in ks]
            for j, k in enumerate(ks):
                np.testing.assert_array_equal(f["poses"][j], sample.pose[k].astype(np.float64))
                np.testing.assert_array_equal(f["masks"][j], sample.instance == k + 1)
            np.testing.assert_array_equal(f["rgb"], sample.rgb)
            assert (f["label"] > 0).sum() == sum(int((sample.instance == k + 1).sum()) for k in ks)


# --------------------------------------------------------------------------- the real ycbv_mini frames


@pytest.fixture(scope="module")
def real(tmp_path_factory, renderer, ycbv_keypoints):
    root = tmp_path_factory.mktemp("ycbv_real")
    from_ycbv(asset(YCBV), root / "imported", renderer, keypoints_dir=ycbv_keypoints)
    summary = export_ycbv(root / "imported", root / "out", renderer, vertmap=True)
    return root / "out", summary


def test_real_frames_exported_equal_the_original_files(real, ycbv_keypoints):
    out, summary = real
    assert summary["frames"] == 5 and summary["videos"] == [1]
    original_classes = (YCBV / "classes.txt").read_text().split()
    assert (out / "classes.txt").read_text().split() == original_classes == list(YCBV_CLASSES)
    assert (out / "image_sets" / "train.txt").read_text().split() == [f"0001/{n:06d}" for n in range(1, 6)]
    for n in range(1, 6):
        name = f"data/0001/{n:06d}"
        mine, theirs = read_frame(out, name), read_frame(YCBV, name)
        assert mine["cls_ids"].tolist() == theirs["cls_ids"].tolist() == [1, 2, 3, 5]
        assert mine["meta"]["cls_indexes"].dtype == theirs["meta"]["cls_indexes"].dtype == np.uint8
        assert mine["meta"]["factor_depth"].tolist() == theirs["meta"]["factor_depth"].tolist() == [[10000]]
        np.testing.assert_allclose(mine["meta"]["poses"], theirs["meta"]["poses"], rtol=0, atol=1e-6)  # float32
        np.testing.assert_allclose(mine["K"], theirs["K"], rtol=1e-7)
        np.testing.assert_allclose(mine["meta"]["center"], theirs["meta"]["center"], atol=1e-3)
        np.testing.assert_array_equal(mine["label"], theirs["label"])  # every class has a mesh here
        np.testing.assert_array_equal(mine["rgb"], theirs["rgb"])
        diff = np.abs(mine["depth_raw"].astype(np.int64) - theirs["depth_raw"].astype(np.int64))
        assert diff.max() <= 5  # mm x 10 against the original 0.1 mm
        np.testing.assert_array_equal(mine["depth_raw"] == 0, theirs["depth_raw"] == 0)
        boxes, original_boxes = read_boxes(out / f"{name}-box.txt"), read_boxes(YCBV / f"{name}-box.txt")
        assert [b[0] for b in boxes] == [b[0] for b in original_boxes]
        np.testing.assert_allclose([b[1] for b in boxes], [b[1] for b in original_boxes], atol=1.5)
        # vertmap: the same object coordinates at the same pixels, within the meshes' difference
        vm, original_vm = mine["meta"]["vertmap"], theirs["meta"]["vertmap"]
        assert vm.shape == original_vm.shape == (480, 640, 3) and vm.dtype == original_vm.dtype == np.float32
        ours, real_ = np.abs(vm).sum(axis=2) > 0, np.abs(original_vm).sum(axis=2) > 0
        assert (ours & real_).sum() >= 0.98 * real_.sum() and not (ours & ~real_).any()
        assert np.median(np.linalg.norm(vm[ours & real_] - original_vm[ours & real_], axis=1)) < 0.002
    for kps in sorted(ycbv_keypoints.glob("*_8_kps.txt")):
        np.testing.assert_array_equal(np.loadtxt(out / "ycb_kps" / kps.name), np.loadtxt(kps))
    for name in ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "006_mustard_bottle"):
        mesh = load_model(out / "models" / name / "textured_simple.obj", units="m")
        np.testing.assert_allclose(mesh.vertices, load_model(YCBV / "models" / name / "textured_simple.obj",
                                                             units="m").vertices, atol=1e-8)
    assert sorted(p.name for p in (out / "models").iterdir()) == [
        "002_master_chef_can", "003_cracker_box", "004_sugar_box", "006_mustard_bottle"]


# --------------------------------------------------------------------------- bad input, through the CLI


def run_kpgen(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("PYTHONWARNINGS", None)
    return subprocess.run([sys.executable, "-m", "kpgen.cli.main", *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=300)


def error_lines(stderr: str) -> list:
    return [line for line in stderr.splitlines() if line.startswith("kpgen: error:")]


def with_objects(generated, folder, change):
    """A copy of the generated dataset whose manifest objects ``change`` rewrote."""
    shutil.copytree(generated["data"], folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["objects"] = change(manifest["objects"])
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def renamed(objects):
    objects[0]["name"] = "my box"
    return objects


def many(objects):
    return [dict(objects[0], id=i, name=f"object_{i:03d}") for i in range(1, 257)]


@pytest.mark.parametrize("case", ["not_empty", "no_class_name", "too_many_classes"])
def test_bad_input_is_one_line_exit_2_and_nothing_written(generated, tmp_path, case):
    data, out, words = generated["data"], tmp_path / "work" / "out", None
    (tmp_path / "work").mkdir()
    if case == "not_empty":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
        words = "exists and is not empty"
    elif case == "no_class_name":
        data = with_objects(generated, tmp_path / "data", renamed)
        words = "object 1 has no name usable as a YCB-Video class name ('my box'"
    else:
        data = with_objects(generated, tmp_path / "data", many)
        words = "256 objects; label.png (uint8) holds at most 255 classes"
    result = run_kpgen("shards", "export-ycbv", data, out)
    assert result.returncode == 2, (result.returncode, result.stderr)
    errors = error_lines(result.stderr)
    assert len(errors) == 1 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert words in errors[0] and "Traceback" not in result.stderr, errors
    assert result.stdout == ""
    if case == "not_empty":
        assert str(out) in errors[0]
        assert sorted(os.listdir(out)) == ["notes.txt"] and (out / "notes.txt").read_text() == "mine"
        assert os.listdir(tmp_path / "work") == ["out"]
    else:
        assert str(data / "manifest.json") in errors[0]
        assert os.listdir(tmp_path / "work") == []  # no output folder, no temporary sibling


def test_a_mesh_the_obj_writer_cannot_hold_is_refused_and_leaves_nothing(generated, tmp_path):
    """A GLB of a textured part and a vertex-coloured one: trimesh's OBJ writer loses the
    texture, so `save_model` says so (the export then copies the mesh as it is)."""
    import trimesh

    from kpgen.datasets.formats.ycbv import save_model

    can = trimesh.load(generated["library"] / "can.glb", force="mesh", process=False)
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    box.visual.vertex_colors = np.tile([200, 20, 20, 255], (len(box.vertices), 1))
    box.apply_translation([0.1, 0, 0])
    trimesh.Scene([can, box]).export(tmp_path / "two.glb")
    model = load_model(tmp_path / "two.glb", units="m")
    assert len(model.parts) == 2 and model.textured
    (tmp_path / "out").mkdir()
    assert save_model(tmp_path / "out", model) is False
    assert os.listdir(tmp_path / "out") == []
    single = load_model(generated["library"] / "can.glb", units="m")
    assert save_model(tmp_path / "out", single) is True
    assert sorted(os.listdir(tmp_path / "out")) == ["texture_map.png", "textured_simple.obj",
                                                     "textured_simple.obj.mtl"]


def test_frame_naming_rule():
    from kpgen.datasets.convert.to_ycbv import frame_names
    from kpgen.datasets.formats.ycbv import FrameId
    from kpgen.errors import InputError

    shown = lambda names: [str(n) for n in names]  # noqa: E731
    ycbv = [(48, 1), (48, 7), (59, 2)]  # 1-based image ids are kept
    assert shown(frame_names(ycbv, "data", None, "m")) == ["0048/000001", "0048/000007", "0059/000002"]
    bop = [(2, 0), (2, 3), (5, 1)]  # some id 0: every frame one up
    assert shown(frame_names(bop, "data", None, "m")) == ["0002/000001", "0002/000004", "0005/000002"]
    assert shown(frame_names(bop, "data", 7, "m")) == ["0007/000001", "0007/000002", "0007/000003"]
    assert shown(frame_names(bop, "data_syn", None, "m")) == ["data_syn/000001", "data_syn/000002",
                                                               "data_syn/000003"]  # several scenes: in order
    assert frame_names([(10000, 4), (10000, 9)], "data_syn", None, "m") == [FrameId(None, 4), FrameId(None, 9)]
    with pytest.raises(InputError, match=r"frame \[10000, 4\] of sample 0 is a data_syn frame.*--as data_syn"):
        frame_names([(10000, 4)], "data", None, "m")
    with pytest.raises(InputError, match="data_syn frames have none"):
        frame_names(ycbv, "data_syn", 3, "m")
