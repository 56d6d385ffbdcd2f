"""`kpgen shards export-linemod`: the preprocessed LineMOD layout read back two ways.

The source is `synthetic_bop.synthetic_dataset` (two boxes, four frames: overlapping, cut by
the border, box 2 wholly hidden, a sliver of box 2) plus a fifth frame, in a shard of its own,
that shows box 1 twice (so it belongs in folder 02 only); box 2 is marked symmetric.

Read back (1) by kpgen's own `from_linemod`, compared with the source samples, and (2) with
plain PyYAML, OpenCV, numpy and plyfile exactly as the LineMOD loaders of FFB6D
(datasets/linemod/linemod_dataset.py, utils/basic_utils.py) and DenseFusion read a frame: the
frame's first gt.yml entry (folder 02: the first with obj_id 2), ``np.resize(cam_R_m2c, (3,
3))``, ``cam_t_m2c / 1000``, ``mask > 0``, depth in mm, the model through their ``ply_vtx``.
"""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from plyfile import PlyData
from scipy.spatial.transform import Rotation

from conftest import mirror
from synthetic_bop import FRAMES, H, K, W, synthetic_dataset
from test_linemod import run_kpgen
from kpgen.datasets.convert.from_linemod import from_linemod
from kpgen.datasets.store.shards import Dataset, Sample, depth_to_mm, read_manifest, shard_name, write_manifest, \
    write_shard
from kpgen.geometry import to_homogeneous

# Sample 4: box 1 twice (to the left and to the right) and box 2 between them.
REPEATED = [(1, to_homogeneous(Rotation.from_euler("xyz", (10, 40, -20), degrees=True).as_matrix(), (-0.15, 0, 0.7))),
            (2, to_homogeneous(Rotation.from_euler("xyz", (30, 0, 15), degrees=True).as_matrix(), (0.0, 0.02, 0.8))),
            (1, to_homogeneous(Rotation.from_euler("xyz", (-25, 5, 70), degrees=True).as_matrix(), (0.15, 0, 0.7)))]
SOURCE_FRAMES = [*FRAMES, REPEATED]
FOLDER_FRAMES = {1: [0, 1, 2, 3], 2: [0, 1, 2, 3, 4]}  # sample 4 shows box 1 twice: not in folder 01


@pytest.fixture(scope="module")
def export(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("linemod_export")
    made = synthetic_dataset(root, renderer)
    folder, models = made["dataset"], made["models"]
    result = renderer.render([(models[i], p) for i, p in REPEATED], K, W, H)
    depth = depth_to_mm(result.depth)
    extra = Sample(rgb=result.rgb, depth=depth, depth_filled=depth, instance=result.instance, K=K.astype(np.float32),
                   obj_id=np.array([i for i, _ in REPEATED], np.int16),
                   pose=np.stack([p[:3] for _, p in REPEATED]).astype(np.float32),
                   visib_fract=np.ones(3, np.float32), bbox_visib=np.full((3, 4), -1, np.int32), seed=4)
    manifest = read_manifest(folder)
    manifest["shards"].append(write_shard(folder / shard_name(2), [extra]))
    manifest["objects"][1]["symmetric"] = True
    write_manifest(folder, manifest)
    out = root / "Linemod_preprocessed"
    run = run_kpgen("shards", "export-linemod", folder, out, cwd=root)
    assert run.returncode == 0, run.stderr
    return {"source": Dataset(folder), "out": out, "summary": json.loads(run.stdout), "stderr": run.stderr,
            "root": root, "dataset": folder}


def source_instance(sample, obj_id: int) -> int:
    """The index of the one instance of ``obj_id`` in a source sample."""
    [k] = np.flatnonzero(sample.obj_id == obj_id)
    return int(k)


def test_the_source_is_what_the_checks_need(export):
    """Rotations that are not symmetric (a transposed R fails), a frame whose object is wholly
    hidden, and a frame with an object twice: the cases the checks below tell apart."""
    source = export["source"]
    assert len(source) == 5 and source[4].obj_id.tolist() == [1, 2, 1]
    rotations = [pose[:, :3] for sample in source for pose in sample.pose]
    assert sum(np.abs(R - R.T).max() > 0.1 for R in rotations) >= 6
    assert not np.any(source[2].instance == source_instance(source[2], 2) + 1)  # box 2 wholly hidden


def test_summary_and_notes(export):
    summary = export["summary"]
    assert summary["frames"] == 5 and summary["folders"] == {"01": 4, "02": 5} and summary["objects"] == [1, 2]
    assert summary["left_out"] == {"01": 1} and summary["split"] == "train"
    assert "kpgen: object 1 (box_1): 1 sample that shows it more than once is left out of data/01" \
        in export["stderr"]
    assert "obj_01.ply has 24 vertices; FFB6D's get_pointxyz samples 2000" in export["stderr"]


# --------------------------------------------------------------------------- (1) kpgen's own reader


@pytest.fixture(scope="module")
def reimported(export, renderer):
    out = export["root"] / "reimported"
    summary = from_linemod(export["out"], out, renderer, split="train", shard_size=4)
    return {"dataset": Dataset(out), "summary": summary}


def test_from_linemod_reads_back_the_source_samples(export, reimported):
    """Every frame of folder NN is its source sample: rgb, depth and K as they were, every pose
    exact (object NN first, then the others in the source's order), and object NN's pixels
    exactly the source's visible mask of it."""
    source, back = export["source"], reimported["dataset"]
    names = [tuple(f) for s in back.manifest["shards"] for f in s["frames"]]
    expected = [(folder, index) for folder, indices in FOLDER_FRAMES.items() for index in indices]
    assert names == expected
    for n, (folder, index) in enumerate(names):
        got, want = back[n], source[index]
        own = source_instance(want, folder)
        order = [own] + [k for k in range(len(want.obj_id)) if k != own]
        assert got.obj_id.tolist() == want.obj_id[order].tolist(), (folder, index)
        assert np.array_equal(got.pose, want.pose[order]), (folder, index)
        assert np.array_equal(got.K, want.K) and np.array_equal(got.depth, want.depth)
        assert np.array_equal(got.rgb, want.rgb)
        assert np.array_equal(got.instance == 1, want.instance == own + 1), (folder, index)
    # the repeated box 1 of sample 4 is listed twice among the others of folder 02
    assert back[len(FOLDER_FRAMES[1]) + 4].obj_id.tolist() == [2, 1, 1]


def test_from_linemod_reuses_the_library(export, reimported):
    """Keypoints, corners' source, symmetry and the mesh come back: from_linemod finds the
    keypoint files next to the exported models, so it runs no SIFT-FPS."""
    source = {r.id: r for r in export["source"].records()}
    back = {r.id: r for r in reimported["dataset"].records()}
    assert sorted(back) == [1, 2]
    for obj_id, record in back.items():
        assert np.array_equal(record.keypoints, source[obj_id].keypoints)
        assert record.symmetric == (obj_id == 2)
        assert abs(record.diameter - source[obj_id].diameter) < 1e-6
        assert np.abs(record.model().vertices - source[obj_id].model().vertices).max() < 1e-6


# --------------------------------------------------------------------------- (2) the loaders' reading


def read_yaml(path: Path):
    with open(path) as handle:
        return yaml.safe_load(handle)


def loader_meta(gt: dict, frame: str, cls_id: int) -> dict:
    """The gt.yml entry FFB6D's (and DenseFusion's) LineMOD loader takes for a frame."""
    meta = gt[int(frame)]
    if cls_id == 2:
        for entry in meta:
            if entry["obj_id"] == 2:
                return entry
        raise AssertionError("no obj_id 2")
    return meta[0]


def ply_vtx(path: Path) -> np.ndarray:
    """FFB6D's and DenseFusion's ply_vtx: the count from the fourth line, x y z per line."""
    with open(path) as f:
        assert f.readline().strip() == "ply"
        f.readline()
        f.readline()
        n = int(f.readline().split()[-1])
        while f.readline().strip() != "end_header":
            continue
        return np.array([np.float32(f.readline().split()[:3]) for _ in range(n)])


def test_frames_read_as_the_linemod_loaders_read_them(export):
    source, data = export["source"], export["out"] / "data"
    assert sorted(p.name for p in data.iterdir()) == ["01", "02"]
    for cls_id, indices in FOLDER_FRAMES.items():
        folder = data / f"{cls_id:02d}"
        lines = [line.strip() for line in (folder / "train.txt").read_text().splitlines()]
        assert lines == [f"{i:04d}" for i in indices] and (folder / "test.txt").read_text() == ""
        gt, info = read_yaml(folder / "gt.yml"), read_yaml(folder / "info.yml")
        assert sorted(gt) == sorted(info) == indices
        for item in lines:
            sample = source[int(item)]
            k = source_instance(sample, cls_id)
            meta = loader_meta(gt, item, cls_id)
            assert meta["obj_id"] == cls_id
            R = np.resize(np.array(meta["cam_R_m2c"]), (3, 3))
            T = np.array(meta["cam_t_m2c"]) / 1000.0
            assert np.array_equal(R, sample.pose[k][:, :3].astype(np.float64)), (cls_id, item)
            assert np.array_equal(T, sample.pose[k][:, 3].astype(np.float64)), (cls_id, item)
            assert np.array_equal(np.reshape(info[int(item)]["cam_K"], (3, 3)), sample.K.astype(np.float64))
            assert info[int(item)]["depth_scale"] == 1.0
            visible = sample.instance == k + 1
            mask = cv2.imread(str(folder / "mask" / f"{item}.png"), cv2.IMREAD_UNCHANGED)
            assert mask.shape == (H, W, 3) and mask.dtype == np.uint8
            assert np.array_equal(mask[:, :, 0] > 0, visible), (cls_id, item)
            # DenseFusion: ma.masked_equal(label, [255, 255, 255])[:, :, 0]
            assert np.array_equal(np.all(mask == 255, axis=2), visible) and set(np.unique(mask)) <= {0, 255}
            depth = cv2.imread(str(folder / "depth" / f"{item}.png"), cv2.IMREAD_UNCHANGED)
            assert depth.dtype == np.uint16 and np.array_equal(depth, sample.depth)
            rgb = cv2.imread(str(folder / "rgb" / f"{item}.png"), cv2.IMREAD_UNCHANGED)[:, :, ::-1]
            assert np.array_equal(rgb, sample.rgb)
            x, y, w, h = meta["obj_bb"]
            if visible.any():  # the tight box of the visible pixels, w and h counting pixels
                ys, xs = np.nonzero(visible)
                assert [x, y, w, h] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
                assert visible[y:y + h, x:x + w].sum() == visible.sum()  # DenseFusion's crop keeps it all
            else:
                assert [x, y, w, h] == [0, 0, 0, 0]


def test_every_instance_is_listed_after_the_folders_object(export):
    source, gt = export["source"], read_yaml(export["out"] / "data" / "02" / "gt.yml")
    for index, entries in gt.items():
        sample = source[index]
        own = source_instance(sample, 2)
        order = [own] + [k for k in range(len(sample.obj_id)) if k != own]
        assert [e["obj_id"] for e in entries] == sample.obj_id[order].tolist()
        for entry, k in zip(entries, order):
            assert np.array_equal(np.reshape(entry["cam_R_m2c"], (3, 3)), sample.pose[k][:, :3].astype(np.float64))


def test_models_read_as_the_loaders_read_them(export):
    """obj_NN.ply: FFB6D's ply_vtx and plyfile read the same millimetre vertices, the source
    mesh x 1000; models_info.yml: the brute-force diameter and the box of those vertices."""
    models = export["out"] / "models"
    info = read_yaml(models / "models_info.yml")
    assert sorted(info) == [1, 2]
    for record in export["source"].records():
        ply = models / f"obj_{record.id:02d}.ply"
        vertices = ply_vtx(ply)
        data = PlyData.read(str(ply))
        assert data.text  # ASCII
        element = data["vertex"].data
        assert np.array_equal(vertices, np.stack([element["x"], element["y"], element["z"]], axis=1))
        assert np.abs(vertices / 1000.0 - record.model().vertices).max() < 1e-7
        points = vertices.astype(np.float64)
        diameter = max(np.linalg.norm(p - q) for p in points for q in points)
        entry = info[record.id]
        assert abs(entry["diameter"] - diameter) < 1e-9
        assert abs(entry["diameter"] / 1000.0 - record.diameter) < 1e-6
        for axis, a in enumerate("xyz"):
            assert entry[f"min_{a}"] == points[:, axis].min()
            assert abs(entry[f"size_{a}"] - np.ptp(points[:, axis])) < 1e-9
        assert entry.get("kpgen_symmetric", False) == (record.id == 2)
        assert len(data["face"].data) == len(record.model().faces)


def test_keypoint_files_as_ffb6d_names_them(export):
    """kps_orb9_fps/NAME_8_kps.txt and NAME_corners.txt (metres), NAME the library's name; FFB6D
    takes the centre as the corners' mean."""
    folder = export["out"] / "kps_orb9_fps"
    assert sorted(p.name for p in folder.iterdir()) == ["box_1_8_kps.txt", "box_1_corners.txt", "box_2_8_kps.txt",
                                                       "box_2_corners.txt"]
    for record in export["source"].records():
        kps = np.loadtxt(folder / f"{record.name}_8_kps.txt", dtype=np.float32)
        corners = np.loadtxt(folder / f"{record.name}_corners.txt", dtype=np.float32)
        assert np.array_equal(kps, record.keypoints.astype(np.float32))
        assert np.array_equal(corners, record.corners.astype(np.float32))
        assert np.allclose(corners.mean(0), record.center, atol=1e-7)


def test_split_test_lists_the_frames_in_test_txt(export, tmp_path):
    from kpgen.datasets.convert.to_linemod import export_linemod

    summary = export_linemod(export["dataset"], tmp_path / "lm", split="test")
    assert summary["split"] == "test"
    for cls_id, indices in FOLDER_FRAMES.items():
        folder = tmp_path / "lm" / "data" / f"{cls_id:02d}"
        assert (folder / "test.txt").read_text() == "".join(f"{i:04d}\n" for i in indices)
        assert (folder / "train.txt").read_text() == ""


# --------------------------------------------------------------------------- (3) bad input


def edited_copy(export, tmp_path, edit) -> Path:
    """The dataset's shards linked into a new folder, its manifest's first object edited."""
    folder = mirror(export["dataset"], tmp_path / "dataset")
    manifest = read_manifest(folder)
    edit(manifest["objects"][0])
    write_manifest(folder, manifest)  # replaces the link, not the file behind it
    return folder


def assert_refused(run, words: str, tmp_path: Path, before: list):
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    assert len(lines) == 1 and lines[0].startswith("kpgen: error: ") and words in lines[0], run.stderr
    assert run.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no output folder, no temporary one


@pytest.mark.parametrize("edit, words", [
    (lambda o: o.update(id=100), "object 100: LineMOD names its folders and models by two-digit object ids, so ids "
                                 "must be 1..99"),
    (lambda o: o.pop("name"), "object 1 has no name"),
    (lambda o: o.update(name=""), "object 1 has no name"),
], ids=["id-100", "no-name", "empty-name"])
def test_bad_objects_are_refused_and_nothing_is_written(export, tmp_path, edit, words):
    folder = edited_copy(export, tmp_path, edit)
    out = tmp_path / "lm"
    before = sorted(p.name for p in tmp_path.iterdir())
    run = run_kpgen("shards", "export-linemod", folder, out, cwd=tmp_path)
    assert_refused(run, words, tmp_path, before)
    assert not out.exists()


def test_a_non_empty_output_folder_is_refused(export, tmp_path):
    out = tmp_path / "lm"
    out.mkdir()
    (out / "keep.txt").write_text("mine\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    run = run_kpgen("shards", "export-linemod", export["dataset"], out, cwd=tmp_path)
    assert_refused(run, f"{out}: LineMOD output folder exists and is not empty", tmp_path, before)
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "mine\n"


def test_cli_split_option_is_the_librarys():
    """The command restates the default and the choices (it imports the library lazily)."""
    import inspect

    import click

    from kpgen.cli.main import main
    from kpgen.datasets.convert.to_linemod import SPLITS, export_linemod

    cmd = main.commands["shards"].commands["export-linemod"]
    [option] = [p for p in cmd.params if isinstance(p, click.Option) and p.name == "split"]
    assert option.get_default(click.Context(cmd)) == inspect.signature(export_linemod).parameters["split"].default
    assert tuple(option.type.choices) == SPLITS
