"""Poses from network outputs, `kpgen eval` and `kpgen predict` on synthetic scenes."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from kpgen.datasets.store.shards import Dataset
from kpgen.model.data.dataset import FFB6DDataset
from kpgen.model.eval import bop_csv, metrics
from kpgen.model.eval.evaluate import estimate_dict, evaluate_csv, frame_ids, score_frame
from kpgen.model.net.config import FFB6DConfig, pipeline_config
from kpgen.model.pose.estimator import estimate_poses, keypoint_table, oracle_outputs
from kpgen.model.train.trainer import TrainConfig, train
from meshes import example_library, scene_dataset

CAMERA = [266.6, 266.8, 79.5, 63.5, 160, 128]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory, renderer):
    """Six 160x128 scenes of the two built-in examples, and a tiny network trained for 2 steps."""
    root = tmp_path_factory.mktemp("eval")
    library = example_library(root / "library", renderer)
    data = scene_dataset(root / "data", library, 6, seed=5, intrinsics=CAMERA, objects_per_scene=[2, 3],
                         camera_distance=[0.5, 0.8], distractors=[0, 0])
    config = TrainConfig(preset="tiny", max_steps=2, batch_size=2, workers=0, augment=False)
    train([data], data, root / "run", config, progress=False)
    return data, root / "run" / "last.pt"


def kpgen(*args):
    return subprocess.run([sys.executable, "-m", "kpgen.cli.main", *map(str, args)], capture_output=True, text=True)


def test_the_oracle_reaches_add_below_1_mm_on_synthetic_scenes(scenes):
    """Ground-truth labels and offsets through clustering, voting and least squares."""
    data, _ = scenes
    dataset = Dataset(data)
    models = {r.id: r for r in dataset.records()}
    table = keypoint_table(models.values())
    inputs = FFB6DDataset([data], pipeline_config(FFB6DConfig.tiny(n_points=2048)), augment=None)
    checked = 0
    for index, frame in enumerate(frame_ids(dataset)):
        item = inputs[index]
        seg, center, keypoints = oracle_outputs(item["labels"], item["keypoint_offset"], item["center_offset"],
                                                n_classes=3)
        estimates = estimate_poses(item["points"][:, :3], seg, center, keypoints, table, min_points=10)
        as_dicts = [estimate_dict(e) for e in estimates]
        for record, visib in zip(score_frame(frame, dataset[index], as_dicts, models), dataset[index].visib_fract):
            if visib > 0.5:
                assert record["add"] < 0.001, record
                checked += 1
    assert checked >= 6


def test_eval_of_shifted_ground_truth_poses_gives_the_shift(scenes, tmp_path):
    data, _ = scenes
    dataset = Dataset(data)
    rows, shift = [], np.array([0.005, 0.0, 0.0])
    for index, (scene_id, im_id) in enumerate(frame_ids(dataset)):
        sample = dataset[index]
        for obj_id, pose in zip(sample.obj_id, sample.pose):
            rows.append({"scene_id": scene_id, "im_id": im_id, "obj_id": int(obj_id), "score": 1.0,
                         "R": pose[:, :3], "t": pose[:, 3] + shift, "time": 0.1})
    missing = rows.pop()  # one instance without an estimate: a failure
    rows.append(dict(missing, scene_id=99))  # and an estimate for a frame the dataset lacks
    bop_csv.write_bop_csv(tmp_path / "shifted.csv", rows)
    summary = evaluate_csv(tmp_path / "shifted.csv", data, tmp_path / "out")
    n = summary["instances"]
    errors = [0.005] * (n - 1) + [np.inf]
    assert summary["all"]["add_auc"] == pytest.approx(metrics.auc(errors), abs=1e-3)
    assert summary["all"]["add_01d"] == pytest.approx(100.0 * (n - 1) / n)
    assert "not in the dataset" in summary["notes"][0]
    for name in ("table.json", "table.txt", "accuracy_threshold.png", "poses.json", "results.csv"):
        assert (tmp_path / "out" / name).is_file()
    written = bop_csv.read_bop_csv(tmp_path / "out" / "results.csv")
    assert len(written) == n - 1
    assert cv2.imread(str(tmp_path / "out" / "accuracy_threshold.png")) is not None


def test_eval_and_predict_with_a_checkpoint(scenes, tmp_path):
    data, checkpoint = scenes
    result = kpgen("eval", "--checkpoint", checkpoint, "--data", data, "--out", tmp_path / "eval")
    assert result.returncode == 0, result.stderr
    assert "ADD-S AUC" in result.stdout and "ALL" in result.stdout
    frames = json.loads((tmp_path / "eval" / "poses.json").read_text())
    assert len(frames) == 6 and all("gt" in f for f in frames)

    sample = Dataset(data)[0]
    cv2.imwrite(str(tmp_path / "rgb.png"), sample.rgb[..., ::-1])
    cv2.imwrite(str(tmp_path / "depth.png"), sample.depth)
    K = ",".join(str(v) for v in CAMERA[:4])
    result = kpgen("predict", "--checkpoint", checkpoint, "--rgb", tmp_path / "rgb.png", "--depth",
                   tmp_path / "depth.png", "--K", K, "--out", tmp_path / "pred")
    assert result.returncode == 0, result.stderr
    assert isinstance(json.loads((tmp_path / "pred" / "poses.json").read_text()), list)
    assert cv2.imread(str(tmp_path / "pred" / "overlay.png")).shape[:2] == (128, 160)


def test_predict_and_eval_report_bad_input_in_one_line(scenes, tmp_path):
    data, checkpoint = scenes
    sample = Dataset(data)[0]
    cv2.imwrite(str(tmp_path / "rgb.png"), sample.rgb[..., ::-1])
    cv2.imwrite(str(tmp_path / "empty.png"), np.zeros_like(sample.depth))
    cv2.imwrite(str(tmp_path / "colour_depth.png"), sample.rgb)
    cv2.imwrite(str(tmp_path / "small.png"), sample.depth[:64, :80])
    K = ",".join(str(v) for v in CAMERA[:4])
    base = ["predict", "--checkpoint", checkpoint, "--rgb", tmp_path / "rgb.png", "--out", tmp_path / "p"]
    cases = [
        (base + ["--depth", tmp_path / "empty.png", "--K", K], "no valid pixels"),
        (base + ["--depth", tmp_path / "colour_depth.png", "--K", K], "uint16"),
        (base + ["--depth", tmp_path / "small.png", "--K", K], "colour image is 160x128"),
        (base + ["--depth", tmp_path / "empty.png", "--K", "1,2,3"], "fx,fy,cx,cy"),
        (["predict", "--checkpoint", tmp_path / "none.pt", "--rgb", tmp_path / "rgb.png", "--depth",
          tmp_path / "small.png", "--K", K, "--out", tmp_path / "p"], "no such checkpoint"),
        (["eval", "--checkpoint", tmp_path / "none.pt", "--poses", tmp_path / "x.csv", "--data", data,
          "--out", tmp_path / "e"], "exactly one"),
    ]
    for args, words in cases:
        result = kpgen(*args)
        assert result.returncode == 2, (args, result.stderr)
        assert words in result.stderr and "Traceback" not in result.stderr, result.stderr
        assert len([l for l in result.stderr.splitlines() if l.startswith("kpgen: error")]) == 1


def test_a_checkpoint_of_another_library_is_refused(scenes, tmp_path):
    data, checkpoint = scenes
    manifest = json.loads((data / "manifest.json").read_text())
    other = tmp_path / "other"
    other.mkdir()
    for path in data.iterdir():
        if path.suffix == ".h5":
            (other / path.name).write_bytes(path.read_bytes())
    manifest["objects"][0]["mesh_sha256"] = "0" * 64
    (other / "manifest.json").write_text(json.dumps(manifest))
    result = kpgen("eval", "--checkpoint", checkpoint, "--data", other, "--out", tmp_path / "e")
    assert result.returncode == 2 and "object 1:box of the dataset has another mesh in the checkpoint" in result.stderr


def test_a_checkpoint_scores_a_test_set_of_some_of_its_objects(scenes, tmp_path):
    """As each YCB-Video test video shows some of the 21 objects: a dataset of the can alone
    (id 2, as in the checkpoint's library of box and can) is scored; one whose can has
    another id or other keypoints is refused, naming the object."""
    data, checkpoint = scenes
    library = data.parent / "library"
    (library / "can_only.toml").write_text('[[object]]\nid = 2\nname = "can"\nmesh = "can.glb"\n')
    only = scene_dataset(tmp_path / "can", library / "can_only.toml", 2, seed=6, intrinsics=CAMERA,
                         objects_per_scene=[1, 1], camera_distance=[0.5, 0.8], distractors=[0, 0])
    result = kpgen("eval", "--checkpoint", checkpoint, "--data", only, "--out", tmp_path / "eval")
    assert result.returncode == 0, result.stderr
    table = json.loads((tmp_path / "eval" / "table.json").read_text())
    assert list(table["objects"]) == ["can"] and table["instances"] == 2
    manifest = json.loads((only / "manifest.json").read_text())
    for change, words in ((dict(id=3), "object 3:can of the dataset is not in the checkpoint's library (1:box, 2:can)"),
                          (dict(keypoints=[[0.0, 0.0, 0.0]] * 8), "object 2:can of the dataset has other keypoints")):
        (only / "manifest.json").write_text(json.dumps(dict(manifest, objects=[dict(manifest["objects"][0], **change)])))
        result = kpgen("eval", "--checkpoint", checkpoint, "--data", only, "--out", tmp_path / "refused")
        assert result.returncode == 2 and words in result.stderr, result.stderr
        assert not any((tmp_path / "refused").glob("*"))  # nothing written
