"""`PoseEstimator`: one checkpoint and one real LM-O frame give the same poses through `kpgen
eval` and `kpgen predict`, with no mesh file; the instance cap and --min-score; CLI defaults."""

import json
import shutil
from dataclasses import fields

import numpy as np
import pytest
import torch

from conftest import LMO, asset
from kpgen.datasets.convert.from_bop import from_bop
from kpgen.geometry import intrinsics
from kpgen.model.eval.evaluate import evaluate_checkpoint
from kpgen.model.pose.estimator import estimate_poses, kept_instances, oracle_outputs
from kpgen.model.pose.predict import predict
from kpgen.model.settings import EstimatorOptions
from kpgen.model.train.checkpoint import load_checkpoint
from kpgen.model.train.trainer import TrainConfig, train
from test_bop import precreate_keypoints

SCENE = LMO / "test" / "000002"
NO_LIMIT = EstimatorOptions(max_instances=0)


@pytest.fixture(scope="module")
def lmo(tmp_path_factory, renderer):
    """LM-O frame 3 imported with `from_bop` (models copied, the rest linked), a tiny network
    trained on it for two steps, and then the meshes deleted: everything after needs none."""
    source = asset(LMO)
    root = tmp_path_factory.mktemp("estimator")
    bop = root / "bop"
    for path in sorted(source.rglob("*")):
        target = bop / path.relative_to(source)
        target.parent.mkdir(parents=True, exist_ok=True)
        if path.is_dir():
            target.mkdir(exist_ok=True)
        elif path.suffix == ".ply":
            shutil.copy(path, target)
        else:
            target.symlink_to(path)
    for i in (1, 5, 9):  # the corners as keypoints: no SIFT-FPS run
        precreate_keypoints(bop / "models" / f"obj_{i:06d}.ply", "mm", f"obj_{i:06d}")
    from_bop(bop, "test", root / "data", renderer=renderer)
    config = TrainConfig(preset="tiny", max_steps=2, batch_size=1, workers=0, augment=False, lr_min=1e-3,
                         lr_max=3e-3)
    train([root / "data"], root / "data", root / "run", config, progress=False)
    for mesh in (bop / "models").glob("*.ply"):
        mesh.unlink()
    camera = json.loads((SCENE / "scene_camera.json").read_text())["3"]["cam_K"]
    return {"data": root / "data", "checkpoint": root / "run" / "last.pt", "root": root,
            "K": intrinsics(camera[0], camera[4], camera[2], camera[5])}


def run_eval(lmo, name: str, options: EstimatorOptions) -> list:
    """The estimates of `kpgen eval` for the frame: dicts with obj_id, R, t, score."""
    out = lmo["root"] / name
    evaluate_checkpoint(lmo["checkpoint"], lmo["data"], out, options)
    return json.loads((out / "poses.json").read_text())[0]["estimates"]


def run_predict(lmo, name: str, options: EstimatorOptions) -> list:
    """The poses of `kpgen predict` for the frame's RGB and depth PNGs (once per ``name``)."""
    done = lmo.setdefault("predicted", {})
    if name not in done:
        done[name] = predict(lmo["checkpoint"], SCENE / "rgb" / "000003.png", SCENE / "depth" / "000003.png",
                             lmo["K"], lmo["root"] / name, 1.0, options)
    return done[name]


def pose_rows(estimates: list) -> list:
    return [(e["obj_id"], e["R"], e["t"], e["score"]) for e in estimates]


def test_eval_and_predict_give_identical_poses_on_the_real_lmo_frame(lmo):
    for name, options in (("all", NO_LIMIT), ("capped", EstimatorOptions())):
        evaluated = run_eval(lmo, f"eval_{name}", options)
        predicted = run_predict(lmo, f"predict_{name}", options)
        assert evaluated, "the weak network finds nothing: the comparison would say nothing"
        assert pose_rows(evaluated) == pose_rows(predicted)  # to the last bit
    assert (lmo["root"] / "predict_all" / "overlay.png").is_file()
    assert not list((lmo["root"] / "bop" / "models").glob("*.ply"))  # and no mesh was there to read


def test_eval_of_a_checkpoint_under_the_lmo_protocol(lmo):
    """The paper's table of the same records: frame (2, 3) as BOP names it, each object's
    ADD(-S)-0.1d the one of kpgen's own table (no symmetric object here), their mean."""
    out = lmo["root"] / "eval_lmo"
    summary = evaluate_checkpoint(lmo["checkpoint"], lmo["data"], out, NO_LIMIT, protocol="lmo", reference="ffb6d")
    table = json.loads((out / "protocol.json").read_text())
    assert table["frames"] == 1 and json.loads((out / "poses.json").read_text())[0]["scene_id"] == 2
    own = {name: row["add_01d"] for name, row in summary["objects"].items()}
    assert {name: row["add_01d"] for name, row in table["objects"].items()} == own
    assert table["mean"]["add_01d"] == pytest.approx(np.mean(list(own.values())))
    assert table["reference"] == {"MEAN": {"add_01d": 66.2}}


def test_at_most_as_many_instances_of_an_object_as_a_training_frame_held(lmo):
    ck = load_checkpoint(lmo["checkpoint"])
    assert ck["most_instances"] == {1: 1, 5: 1, 9: 1}  # frame 3 holds one ape, one can, one duck
    assert all(len(o["points"]) > 100 for o in ck["objects"])  # the model points travel along
    everything = pose_rows(run_predict(lmo, "predict_all", NO_LIMIT))
    capped = pose_rows(run_predict(lmo, "predict_capped", EstimatorOptions()))
    ids = [row[0] for row in capped]
    assert len(ids) == len(set(ids)) >= 1
    for obj_id in ids:  # the one kept is the largest
        best = max((row for row in everything if row[0] == obj_id), key=lambda row: row[3])
        assert best in capped
    two = pose_rows(run_predict(lmo, "predict_two", EstimatorOptions(max_instances=2)))
    assert all(sum(row[0] == i for row in two) <= 2 for i in ids) and len(two) >= len(capped)


def test_min_score_drops_the_small_instances(lmo):
    everything = pose_rows(run_predict(lmo, "predict_all", NO_LIMIT))
    threshold = float(np.median([row[3] for row in everything]))
    kept = pose_rows(run_predict(lmo, "predict_min", EstimatorOptions(max_instances=0, min_score=threshold)))
    assert kept == [row for row in everything if row[3] >= threshold] and len(kept) < len(everything)


def three_boxes(sizes=(300, 200, 100)):
    """Oracle outputs of one class (id 1) in three separate clusters of ``sizes`` points, and
    background: (points (N,3), logits, centre offsets, keypoint offsets, objects)."""
    rng = np.random.default_rng(0)
    points, labels = [rng.uniform([-1, -1, 2], [1, 1, 2.5], (400, 3))], [np.zeros(400, np.int64)]
    centers = []
    for k, n in enumerate(sizes):
        center = np.array([0.4 * k - 0.4, 0.0, 1.0])
        points.append(center + rng.uniform(-0.03, 0.03, (n, 3)))
        labels.append(np.ones(n, np.int64))
        centers.append(np.repeat(center[None], n, 0))
    points, labels = np.concatenate(points).astype(np.float32), np.concatenate(labels)
    center = np.concatenate([np.zeros((400, 3))] + centers)
    keypoints = np.array([[0.02, 0, 0], [0, 0.02, 0], [0, 0, 0.02]])
    kp_offset = (center[None] + keypoints[:, None] - points[None]) * (labels > 0)[None, :, None]
    ctr_offset = (center - points) * (labels > 0)[:, None]
    logits, ctr, kp = oracle_outputs(labels, kp_offset.astype(np.float32), ctr_offset.astype(np.float32), 2)
    return points, logits, ctr, kp, {1: (keypoints, np.zeros(3))}


def test_the_cap_keeps_the_largest_instances_and_min_score_the_large_ones():
    points, logits, ctr, kp, objects = three_boxes()
    all_three = estimate_poses(points, logits, ctr, kp, objects)
    assert sorted(round(e.score * 1000) for e in all_three) == [100, 200, 300]
    one = estimate_poses(points, logits, ctr, kp, objects, limits={1: 1})
    assert [round(e.score * 1000) for e in one] == [300]
    assert np.allclose(one[0].t, [-0.4, 0.0, 1.0], atol=1e-3)
    big = estimate_poses(points, logits, ctr, kp, objects, min_score=0.15)
    assert sorted(round(e.score * 1000) for e in big) == [200, 300]
    masks = [(1, torch.zeros(10, dtype=torch.bool)), (2, torch.ones(10, dtype=torch.bool))]
    assert kept_instances(masks, 0.0, {1: 0}) == masks[1:]  # other classes are not limited


def test_the_cli_options_take_the_estimator_defaults():
    from kpgen.cli.model import eval_command, predict_command

    defaults = EstimatorOptions()
    for command in (eval_command, predict_command):
        options = {p.name: p.default for p in command.params}
        for field in fields(EstimatorOptions):
            if field.name != "seed":  # not an option: one frame, one point choice
                assert options[field.name] == getattr(defaults, field.name), (command.name, field.name)
