"""LineMOD's preprocessed layout (`kpgen shards from-linemod`) and FFB6D's own keypoint files.

The real data: LM-O frame 3 of the shared BOP slice, written into the preprocessed layout
here (folder 02 as LineMOD-Occluded's frames are stored there, and folder 01 holding the
same frame as an object folder with its own mask), converted by the real CLI and compared
with `from_bop` on the same frame. The keypoint files are FFB6D's own for ape, can and duck.
"""

import json
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ASSETS, LMO, asset, mirror
from test_bop import precreate_keypoints
from kpgen.datasets.convert.from_bop import from_bop
from kpgen.datasets.convert.from_linemod import from_linemod, scan_linemod
from kpgen.datasets.formats.linemod import (OBJECT_NAMES, load_gt, load_info, load_models_info, load_split, save_gt,
                                            save_info, save_models_info, save_split)
from kpgen.datasets.library import (LibraryObject, OFF_MESH_TOLERANCE, ffb6d_point_files, library_records,
                                    read_library, surface_distances)
from kpgen.datasets.store.shards import Dataset, shard_name, write_manifest
from kpgen.errors import InputError
from kpgen.keypoints.files import points_text, read_points
from kpgen.mesh import load_model

FFB6D = ASSETS / "ffb6d_reference"
SCENE = LMO / "test" / "000002"
FRAME = 3
WITH_MODELS = (1, 5, 9)  # ape, can, duck: the objects of the slice that have models


def lmo_json(name):
    return json.loads((SCENE / name).read_text())


def write_layout(root, own_masks: dict):
    """LM-O frame 3 in the preprocessed layout under ``root``: folders ``own_masks`` (NN ->
    (H,W) bool mask of object NN), each with a gt.yml listing the objects with models (as
    folder 02 lists LM-O's objects), info.yml, test.txt, rgb and depth linked to the BOP
    images; models/obj_NN.ply linked to the BOP models, and models_info.yml."""
    gt = lmo_json("scene_gt.json")[str(FRAME)]
    info = lmo_json("scene_gt_info.json")[str(FRAME)]
    entries = [(g["obj_id"], np.reshape(g["cam_R_m2c"], (3, 3)), g["cam_t_m2c"], box["bbox_obj"])
               for g, box in zip(gt, info) if g["obj_id"] in WITH_MODELS]
    K = np.reshape(lmo_json("scene_camera.json")[str(FRAME)]["cam_K"], (3, 3))
    for folder, mask in own_masks.items():
        folder_dir = root / "data" / f"{folder:02d}"
        for kind in ("rgb", "depth", "mask"):
            (folder_dir / kind).mkdir(parents=True)
        (folder_dir / "rgb" / "0003.png").symlink_to(SCENE / "rgb" / "000003.png")
        (folder_dir / "depth" / "0003.png").symlink_to(SCENE / "depth" / "000003.png")
        # Masks as the preprocessed layout stores them: three channels, 255 on the object.
        cv2.imwrite(str(folder_dir / "mask" / "0003.png"), np.repeat(mask[..., None], 3, axis=2).astype(np.uint8) * 255)
        save_gt(folder_dir / "gt.yml", {FRAME: entries})
        save_info(folder_dir / "info.yml", {FRAME: K})
        save_split(folder_dir / "test.txt", [FRAME])
        save_split(folder_dir / "train.txt", [])
    (root / "models").mkdir()
    for obj_id in WITH_MODELS:
        (root / "models" / f"obj_{obj_id:02d}.ply").symlink_to(LMO / "models" / f"obj_{obj_id:06d}.ply")
    bop_info = json.loads((LMO / "models" / "models_info.json").read_text())
    save_models_info(root / "models" / "models_info.yml",
                     {i: {k: v for k, v in bop_info[str(i)].items() if k == "diameter" or k[:4] in ("min_", "size")}
                      for i in WITH_MODELS})
    return root


def run_kpgen(*args, cwd):
    """The real `kpgen` command in a subprocess, so that a traceback would show."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    return subprocess.run([sys.executable, "-m", "kpgen.cli.main", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def converted(tmp_path_factory, renderer):
    """from_bop on the LM-O slice, then `kpgen shards from-linemod` on the frame written into
    the preprocessed layout: folder 02 (the mask of object 2, which has no model in the slice,
    is written empty: see `test_folder_02_equals_from_bop`) and folder 01 (ape's mask: the
    one from_bop made)."""
    base = tmp_path_factory.mktemp("linemod")
    bop_dir = mirror(asset(LMO), base / "bop_lmo_mini")
    for obj_id in WITH_MODELS:
        precreate_keypoints(bop_dir / "models" / f"obj_{obj_id:06d}.ply", "mm", f"obj_{obj_id:06d}")
    from_bop(bop_dir, "test", base / "from_bop", renderer=renderer)
    bop = Dataset(base / "from_bop")[0]
    empty = np.zeros(bop.instance.shape, bool)
    root = write_layout(base / "Linemod_preprocessed", {1: bop.instance == 1, 2: empty})
    out = base / "from_linemod"
    result = run_kpgen("shards", "from-linemod", root, "--out", out, "--split", "test", "--shard-size", "1",
                       "--keypoints", asset(FFB6D), cwd=base)
    assert result.returncode == 0, result.stderr
    return {"bop": bop, "dataset": Dataset(out), "summary": json.loads(result.stdout), "stderr": result.stderr,
            "root": root, "out": out}


# --------------------------------------------------------------------------- the real frame


def test_the_layout_reads_back_as_written(converted):
    folder = converted["root"] / "data" / "02"
    gt = load_gt(folder / "gt.yml")
    bop_gt = [g for g in lmo_json("scene_gt.json")[str(FRAME)] if g["obj_id"] in WITH_MODELS]
    assert [obj_id for obj_id, _, _ in gt[FRAME]] == list(WITH_MODELS)
    for (_, R, t), g in zip(gt[FRAME], bop_gt):
        assert R.reshape(-1).tolist() == g["cam_R_m2c"] and t.tolist() == g["cam_t_m2c"]
    K, scale = load_info(folder / "info.yml")[FRAME]
    assert K.reshape(-1).tolist() == lmo_json("scene_camera.json")[str(FRAME)]["cam_K"] and scale == 1.0
    assert load_split(folder / "test.txt") == [FRAME] and load_split(folder / "train.txt") == []
    assert (folder / "test.txt").read_text() == "0003\n"
    assert load_models_info(converted["root"] / "models" / "models_info.yml")[1]["diameter"] == 102.099


def test_folder_02_equals_from_bop(converted):
    """LM-O's frame in folder 02 gives what from_bop gives. Its mask/0003.png would be object
    2's (benchvise) mask; the slice has no model and no mask of object 2, so gt.yml lists only
    the objects with models and the mask file is written empty: no pixel of this frame belongs
    to an instance of it, which is what from_bop's sample says too (object 2 is dropped there
    for want of a model). The importer reads the mask only when gt.yml lists object 2."""
    dataset, bop = converted["dataset"], converted["bop"]
    assert len(dataset) == 2 and converted["summary"]["folders"] == [1, 2]
    assert [frame for s in dataset.manifest["shards"] for frame in s["frames"]] == [[1, FRAME], [2, FRAME]]
    sample = dataset[1]
    assert sample.obj_id.tolist() == bop.obj_id.tolist() == list(WITH_MODELS)
    for field in ("pose", "K", "rgb", "depth", "depth_filled", "instance"):
        assert np.array_equal(getattr(sample, field), getattr(bop, field)), field
    # from_bop takes visib_fract and the boxes from scene_gt_info.json (the BOP toolkit's
    # renderer); from_linemod counts them on its own masks and silhouettes.
    np.testing.assert_allclose(sample.visib_fract, bop.visib_fract, atol=0.02)
    assert np.abs(sample.bbox_visib - bop.bbox_visib).max() <= 4


def test_an_object_folder_takes_its_own_mask_and_renders_the_others(converted):
    """Folder 01 holds the frame with the ape's mask stored: the ape's pixels are exactly the
    mask file's, the other objects rendered as in folder 02 (so the whole map is from_bop's)."""
    sample, bop = converted["dataset"][0], converted["bop"]
    stored = cv2.imread(str(converted["root"] / "data" / "01" / "mask" / "0003.png"), cv2.IMREAD_UNCHANGED)
    assert stored.ndim == 3 and np.array_equal(sample.instance == 1, stored[..., 0] == 255)
    assert np.array_equal(sample.instance, bop.instance) and np.array_equal(sample.pose, bop.pose)
    assert (sample.instance == 1).sum() > 100  # the ape shows (80 % of it is hidden)


def test_library_uses_ffb6d_keypoint_files(converted):
    objects = converted["dataset"].manifest["objects"]
    assert [(o["id"], o["name"], o["symmetric"]) for o in objects] == [(1, "ape", False), (5, "can", False),
                                                                       (9, "duck", False)]
    for entry in objects:
        assert np.array_equal(entry["keypoints"], read_points(FFB6D / f"{entry['name']}_8_kps.txt"))
        assert np.array_equal(entry["corners"], read_points(FFB6D / f"{entry['name']}_corners.txt"))
    notes = converted["stderr"].splitlines()
    assert f"kpgen: ape: keypoints from {FFB6D / 'ape_8_kps.txt'}" in notes
    assert [line for line in notes if line.startswith("kpgen: warning:") and ": keypoints" in line] == []
    assert "kpgen: the frames also show can, duck: their masks are rendered at their poses and cut by the depth" \
        in notes


def test_objects_and_splits_choose_the_frames(converted):
    root = converted["root"]
    assert [f.name for f in scan_linemod(root, ["ape"], "test").frames] == [(1, FRAME)]
    assert [f.name for f in scan_linemod(root, None, "all").frames] == [(1, FRAME), (2, FRAME)]
    with pytest.raises(InputError, match="the train split of object folders 01, 02 lists no frames"):
        scan_linemod(root, None, "train")
    with pytest.raises(InputError, match=r"data/15: no folder of object 'phone'"):
        scan_linemod(root, ["ape", "phone"], "test")
    assert scan_linemod(root, ["benchvise"], "test").symmetric == {1: False, 5: False, 9: False}


def test_eggbox_and_glue_are_symmetric(converted, tmp_path):
    root = broken_copy(converted, tmp_path)
    gt = load_gt(root / "data" / "02" / "gt.yml")
    _, R, t = gt[FRAME][2]
    for obj_id in (10, 11):  # the duck's mesh and pose stand in for them
        (root / "models" / f"obj_{obj_id}.ply").symlink_to(LMO / "models" / "obj_000009.ply")
    (root / "data" / "02" / "gt.yml").unlink()
    save_gt(root / "data" / "02" / "gt.yml", {FRAME: [(o, R_, t_, [0, 0, 1, 1]) for o, R_, t_ in gt[FRAME]]
                                              + [(10, R, t, [0, 0, 1, 1]), (11, R, t, [0, 0, 1, 1])]})
    scan = scan_linemod(root, ["benchvise"], "test")
    assert scan.symmetric == {1: False, 5: False, 9: False, 10: True, 11: True}


def test_rerun_resumes_to_the_same_bytes(converted, renderer):
    out = converted["out"]
    files = {p.name: p.read_bytes() for p in out.iterdir()}
    manifest = json.loads((out / "manifest.json").read_text())
    (out / shard_name(1)).unlink()  # killed before the last shard was listed
    write_manifest(out, dict(manifest, shards=manifest["shards"][:1]))
    summary = from_linemod(converted["root"], out, renderer, split="test", shard_size=1, keypoints_dir=FFB6D)
    assert (summary["shards_resumed"], summary["shards_written"]) == (1, 1)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == files
    with pytest.raises(InputError, match="another dataset"):
        from_linemod(converted["root"], out, renderer, split="test", shard_size=2, keypoints_dir=FFB6D)


# --------------------------------------------------------------------------- bad input


def broken_copy(converted, tmp_path):
    """A copy of the layout to break (links to the shared files; a test replaces a link)."""
    return mirror(converted["root"], tmp_path / "Linemod_preprocessed")


def replace(path, content: bytes):
    path.unlink()
    path.write_bytes(content)


def damage_frame_file(root):
    (root / "data" / "02" / "depth" / "0003.png").unlink()
    return "02/depth/0003.png", "depth image is missing"


def damage_gt_entry(root):
    text = (root / "data" / "02" / "gt.yml").read_text()
    replace(root / "data" / "02" / "gt.yml", text.replace("cam_t_m2c", "cam_t", 1).encode())
    return "02/gt.yml", "frame 3, entry 0: needs cam_R_m2c, cam_t_m2c and obj_id"


def damage_model_missing(root):
    (root / "models" / "obj_05.ply").unlink()
    return "models/obj_05.ply", "object 5 of frame 3"


def damage_model_points(root):
    replace(root / "models" / "obj_05.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
            b"property float y\nproperty float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n")
    return "models/obj_05.ply", "has no points"


def damage_depth_size(root):
    path = root / "data" / "01" / "depth" / "0003.png"
    path.unlink()
    cv2.imwrite(str(path), np.zeros((240, 320), np.uint16))
    return "01/depth/0003.png", "depth image is 320x240, colour image 640x480"


def damage_yaml(root):
    replace(root / "data" / "01" / "info.yml", b"3: {cam_K: [1, 2\n")
    return "01/info.yml", "cannot read YAML"


def damage_split(root):
    replace(root / "data" / "01" / "test.txt", b"0003\nframe4\n")
    return "01/test.txt", "line 2: 'frame4' is not a frame number"


def damage_split_frame(root):
    replace(root / "data" / "01" / "test.txt", b"0003\n0004\n")
    return "01/test.txt", "frame 4 is not in gt.yml"


@pytest.mark.parametrize("damage", [damage_frame_file, damage_gt_entry, damage_model_missing, damage_model_points,
                                    damage_depth_size, damage_yaml, damage_split, damage_split_frame],
                         ids=lambda f: f.__name__[7:])
def test_bad_input_is_one_line_naming_the_file_and_writes_nothing(converted, renderer, tmp_path, damage):
    root = broken_copy(converted, tmp_path)
    names, words = damage(root)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError) as caught:
        from_linemod(root, out, renderer, keypoints_dir=FFB6D)
    message = str(caught.value)
    assert "\n" not in message and names in message and words in message, message
    assert list(out.iterdir()) == []  # the output folder left as found


def test_cli_unknown_object_and_bad_keypoint_file(converted, tmp_path):
    result = run_kpgen("shards", "from-linemod", converted["root"], "--out", tmp_path / "a", "--objects", "ape,camera",
                       cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("kpgen: error: unknown LineMOD object 'camera'")
    keypoints = mirror(FFB6D, tmp_path / "kps")
    replace(keypoints / "can_8_kps.txt", points_text(read_points(FFB6D / "can_8_kps.txt")[:7]).encode())
    with pytest.raises(InputError, match=r"can_8_kps.txt.*must hold 8 lines of 3 finite numbers.*it has 7 lines"):
        from_linemod(converted["root"], tmp_path / "b", None, keypoints_dir=keypoints)
    assert not (tmp_path / "b").exists() and not (tmp_path / "a").exists()


# --------------------------------------------------------------------------- FFB6D keypoint files


def reference_objects(folder=FFB6D, names=("ape", "can", "duck")):
    """Library objects of the LM-O meshes (mm) with FFB6D's files for them in ``folder``."""
    ids = {"ape": 1, "can": 5, "duck": 9}
    return [LibraryObject(ids[name], name, asset(LMO / "models" / f"obj_{ids[name]:06d}.ply"), units="mm",
                          **ffb6d_point_files(name, folder, 8)) for name in names]


def test_ffb6d_keypoints_lie_on_the_mesh_surface(renderer):
    lines = []
    records = library_records(reference_objects(), 8, renderer, notify=lines.append)
    for record in records:
        assert np.array_equal(record.keypoints, read_points(FFB6D / f"{record.name}_8_kps.txt"))
        assert np.array_equal(record.corners, read_points(FFB6D / f"{record.name}_corners.txt"))
        # metres against the millimetre mesh: within micrometres of its surface
        assert surface_distances(record.model(), record.keypoints).max() < 1e-4 * record.diameter
    assert [line for line in lines if "warning" in line and "keypoints" in line] == []
    assert f"ape: keypoints from {FFB6D / 'ape_8_kps.txt'}" in lines


def test_ffb6d_corners_do_not_bound_the_mesh_and_say_so(renderer):
    """FFB6D's corner files are not the box of its own models_info.yml (nor of the meshes,
    whose box is the same): they are offset by 1 to 2 cm. That is reported, and used."""
    lines = []
    library_records(reference_objects(), 8, renderer, notify=lines.append)
    info = load_models_info(FFB6D / "linemod_models_info.yml")
    for name, obj_id in (("ape", 1), ("can", 5), ("duck", 9)):
        corners = read_points(FFB6D / f"{name}_corners.txt")
        low = np.array([info[obj_id][f"min_{a}"] for a in "xyz"]) / 1000
        assert np.abs(corners.min(axis=0) - low).max() > OFF_MESH_TOLERANCE * info[obj_id]["diameter"] / 1000
        assert any(line.startswith(f"warning: {name}: corners") and "bounding box" in line for line in lines)


def test_shifted_keypoints_warn(renderer, tmp_path):
    """The ape's keypoints moved outwards by 5 % of the diameter: each lies off the surface."""
    model = load_model(asset(LMO / "models" / "obj_000001.ply"), units="mm")
    points = read_points(FFB6D / "ape_8_kps.txt")
    outward = (points - model.center) / np.linalg.norm(points - model.center, axis=1, keepdims=True)
    (tmp_path / "ape_8_kps.txt").write_text(points_text(points + 0.05 * model.diameter * outward))
    lines = []
    library_records(reference_objects(tmp_path, ["ape"]), 8, renderer, notify=lines.append)
    warnings = [line for line in lines if line.startswith("warning: ape: keypoints 0, 1, 2, 3, 4, 5, 6, 7 of")]
    assert len(warnings) == 1 and "off the mesh's surface" in warnings[0], lines


@pytest.mark.parametrize("content, words", [
    (b"0 0 0\n" * 7, "it has 7 lines"), (b"0 0 0\n" * 7 + b"0 nan 0\n", "non-finite"),
    (b"0 0\n" * 8, "expected 3 numbers per line"), (b"", "it has 0 lines"),
    (b"0 0 0\n" * 9, "it has 9 lines")])
def test_malformed_keypoint_files(renderer, tmp_path, content, words):
    """n_keypoints is the dataset's: a file of another count is refused, not cut or padded
    (the network's head has one output per keypoint)."""
    (tmp_path / "ape_8_kps.txt").write_bytes(content)
    with pytest.raises(InputError, match=words) as caught:
        library_records(reference_objects(tmp_path, ["ape"]), 8, renderer)
    assert "ape_8_kps.txt" in str(caught.value) and "\n" not in str(caught.value)


def test_library_file_names_point_files_relative_to_itself(renderer, tmp_path):
    shutil.copy(FFB6D / "duck_8_kps.txt", tmp_path / "duck_8_kps.txt")
    mesh = LMO / "models" / "obj_000009.ply"
    (tmp_path / "lib.toml").write_text(f'[[object]]\nid = 9\nname = "duck"\nmesh = "{mesh}"\nunits = "mm"\n'
                                       f'keypoints = "duck_8_kps.txt"\n')
    [obj] = read_library(tmp_path / "lib.toml")
    assert obj.keypoints == tmp_path / "duck_8_kps.txt" and obj.corners is None
    [record] = library_records([obj], 8, renderer)
    assert np.array_equal(record.keypoints, read_points(FFB6D / "duck_8_kps.txt"))
    assert np.array_equal(record.corners, record.model().corners)  # no corners file: the mesh's box
    (tmp_path / "lib.toml").write_text((tmp_path / "lib.toml").read_text().replace("duck_8_kps", "gone_8_kps"))
    with pytest.raises(InputError, match="keypoints file of object 'duck' not found"):
        read_library(tmp_path / "lib.toml")


def test_ffb6d_point_files_by_object_name(tmp_path):
    found = ffb6d_point_files("can", FFB6D, 8)
    assert found == {"keypoints": FFB6D / "can_8_kps.txt", "corners": FFB6D / "can_corners.txt"}
    shutil.copy(FFB6D / "can_8_kps.txt", tmp_path)
    assert ffb6d_point_files("can", tmp_path, 8)["corners"] is None
    with pytest.raises(InputError, match="no can_16_kps.txt for object 'can'"):
        ffb6d_point_files("can", FFB6D, 16)
    with pytest.raises(InputError, match="no such keypoints folder"):
        ffb6d_point_files("can", tmp_path / "nowhere", 8)
    assert set(OBJECT_NAMES.values()) >= {"ape", "cam", "eggbox", "glue", "holepuncher"}
