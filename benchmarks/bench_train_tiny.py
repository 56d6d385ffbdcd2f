"""Proof that the bundled FFB6D learns: train the tiny network on this CPU, evaluate held out.

1. A library of two shared meshes (LM-O ape and duck), keypoints by SIFT-FPS.
2. Synthetic scenes at 160x128 (YCB-Video's focal length): ``--train-scenes`` for training,
   ``--test-scenes`` held out (another seed).
3. The tiny configuration trained for ``--minutes`` of wall time.
4. ADD-S AUC and ADD(S) AUC on the held-out scenes for: the trained network, the oracle
   (ground-truth labels and offsets through the same voting and fitting), and a constant
   prediction (each object's mean training pose, whatever the image).

    python benchmarks/bench_train_tiny.py [--minutes 10]

With ``--step-times`` it measures instead what a training step costs on this machine, the
question of "which runs need a GPU": seconds per step (median of ``--timed-steps`` steps after
``--warmup-steps``, all in one epoch, from the step times in metrics.jsonl, data loading included, the
TrainConfig defaults otherwise: batch 4, 2 workers) of the tiny and the full (ycb) network on
640x480 scenes, natively and downscaled (``resolution``); ``ratio`` is each row's time over
the same preset's native 640x480 time in the same run. Also the seconds of a validation of
``--val-frames`` frames (its DataLoader workers' start-up included).

    python benchmarks/bench_train_tiny.py --step-times [--presets tiny,ycb] [--timed-steps 5]
"""

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets" / "bop_lmo_mini" / "models"
MESHES = {"ape": ASSETS / "obj_000001.ply", "duck": ASSETS / "obj_000009.ply"}
CAMERA = [266.7, 266.9, 79.5, 63.5, 160, 128]  # YCB-Video's focal length, a 160x128 crop
VGA_CAMERA = [1066.8, 1067.5, 312.99, 241.31, 640, 480]  # YCB-Video's camera
STEP_RESOLUTIONS = {"tiny": [(480, 640), (240, 320), (120, 160)], "ycb": [(480, 640), (240, 320)]}
SCENES = {"intrinsics": CAMERA, "objects_per_scene": [1, 2], "camera_distance": [0.55, 0.9],
          "distractors": [0, 1], "occlusion": 0.2}


def make_data(root: Path, train_scenes: int, test_scenes: int, workers: int, camera=CAMERA, val_scenes=16):
    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.settings import settings_from_dict

    library = root / "library"
    library.mkdir()
    for name, path in MESHES.items():
        shutil.copy(path, library / f"{name}.ply")
    settings = settings_from_dict({**SCENES, "intrinsics": camera})
    folders = {}
    for split, count, seed in (("train", train_scenes, 1), ("val", val_scenes, 2), ("test", test_scenes, 3)):
        out = root / split
        out.mkdir(exist_ok=True)
        generate(Job(library=library, out=out, num_scenes=count, settings=settings, seed=seed,
                     shard_size=250, workers=workers))
        if split == "train":  # the keypoints computed for train serve the others
            shutil.copytree(out / "keypoints", root / "val" / "keypoints", dirs_exist_ok=True)
            shutil.copytree(out / "keypoints", root / "test" / "keypoints", dirs_exist_ok=True)
        folders[split] = out
    return folders


def oracle_auc(test: Path) -> dict:
    from kpgen.datasets.store.shards import Dataset
    from kpgen.model.data.dataset import FFB6DDataset
    from kpgen.model.eval import metrics
    from kpgen.model.eval.evaluate import estimate_dict, frame_ids, score_frame
    from kpgen.model.net.config import FFB6DConfig, pipeline_config
    from kpgen.model.pose.estimator import estimate_poses, keypoint_table, oracle_outputs

    dataset = Dataset(test)
    models = {r.id: r for r in dataset.records()}
    table = keypoint_table(models.values())
    inputs = FFB6DDataset([test], pipeline_config(FFB6DConfig.tiny(n_points=2048)), augment=None)
    records = []
    for index, frame in enumerate(frame_ids(dataset)):
        item = inputs[index]
        outputs = oracle_outputs(item["labels"], item["keypoint_offset"], item["center_offset"],
                                 max(models) + 1)
        estimates = [estimate_dict(e) for e in estimate_poses(item["points"][:, :3], *outputs, table, min_points=10)]
        records += score_frame(frame, dataset[index], estimates, models)
    return metrics.per_object_table(records)["all"]


def mean_poses(train: Path) -> dict:
    """obj_id -> (R (3,3), t (3,) m): each object's mean pose over the training dataset
    ``train`` (chordal mean rotation, mean translation)."""
    from kpgen.datasets.store.shards import Dataset

    poses = {}
    data = Dataset(train)
    for i in range(len(data)):
        sample = data.read(i, skip=("rgb", "depth", "depth_filled", "instance"))
        for obj, pose in zip(sample.obj_id, sample.pose):
            poses.setdefault(int(obj), []).append(pose.astype(np.float64))
    return {o: (Rotation.from_matrix([p[:, :3] for p in ps]).mean().as_matrix(), np.mean([p[:, 3] for p in ps], 0))
            for o, ps in poses.items()}


def constant_auc(train: Path, test: Path, out: Path) -> dict:
    """Each object's mean training pose (`mean_poses`) for every frame."""
    from kpgen.datasets.store.shards import Dataset
    from kpgen.model.eval import bop_csv
    from kpgen.model.eval.evaluate import evaluate_csv, frame_ids

    mean = mean_poses(train)
    test_set = Dataset(test)
    rows = [{"scene_id": s, "im_id": i, "obj_id": o, "score": 1.0, "R": mean[o][0], "t": mean[o][1], "time": 0.0}
            for index, (s, i) in enumerate(frame_ids(test_set)) for o in set(test_set[index].obj_id.tolist())]
    bop_csv.write_bop_csv(out / "constant.csv", rows)
    return evaluate_csv(out / "constant.csv", test, out / "constant")["all"]


def step_times(args, root: Path):
    """Seconds per training step at 640x480 and downscaled, per preset (module docstring)."""
    from kpgen.model.train.trainer import TrainConfig, train

    steps = args.warmup_steps + args.timed_steps + 1
    batch = TrainConfig.batch_size
    # One epoch holds every step: no epoch boundary (new DataLoader workers) among the timed ones.
    folders = make_data(root, batch * steps, 1, args.workers, camera=VGA_CAMERA, val_scenes=args.val_frames)
    rows = []
    for preset in args.presets.split(","):
        for resolution in STEP_RESOLUTIONS[preset]:
            run = root / f"{preset}-{resolution[1]}x{resolution[0]}"
            config = TrainConfig(preset=preset, max_steps=steps, resolution=resolution, workers=args.workers,
                                 validate_every=10 ** 6, checkpoint_every=10 ** 6, val_frames=args.val_frames)
            train([folders["train"]], folders["val"], run, config, progress=False)
            records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
            stamps = [r["time"] for r in records if r["split"] == "train"]
            per_step = np.diff(stamps)[args.warmup_steps:]  # diff k: step k + 2, its data wait included
            val_s = next(r["time"] for r in records if r["split"] == "val") - stamps[-1]
            rows.append({"preset": preset, "resolution": f"{resolution[1]}x{resolution[0]}",
                         "batch": config.batch_size, "s_per_step": float(np.median(per_step)),
                         "min_s_per_step": float(per_step.min()), "timed_steps": len(per_step),
                         "val_s": val_s, "val_frames": args.val_frames})
            native = next(r for r in rows if r["preset"] == preset)
            rows[-1]["ratio"] = rows[-1]["s_per_step"] / native["s_per_step"]
            print(f"{preset:<5} {rows[-1]['resolution']:>8} batch {config.batch_size}: "
                  f"{rows[-1]['s_per_step']:7.2f} s/step (min {rows[-1]['min_s_per_step']:.2f}, "
                  f"x{rows[-1]['ratio']:.2f} of native), validating {args.val_frames} frames {val_s:.1f} s",
                  flush=True)
    print(json.dumps({"benchmark": "train_step_times", "baseline": "the same preset at 640x480 in this run",
                      "cpus": os.cpu_count(), "torch_threads": torch_threads(), "load_avg": os.getloadavg()[0],
                      "rows": rows}))


def torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--train-scenes", type=int, default=600)
    parser.add_argument("--test-scenes", type=int, default=60)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--keep", type=Path, help="keep the data and run in this folder")
    parser.add_argument("--step-times", action="store_true", help="time training steps instead (docstring)")
    parser.add_argument("--presets", default="tiny,ycb", help="with --step-times: presets to time")
    parser.add_argument("--warmup-steps", type=int, default=2)
    parser.add_argument("--timed-steps", type=int, default=5)
    parser.add_argument("--val-frames", type=int, default=4)
    args = parser.parse_args()
    if not all(p.exists() for p in MESHES.values()):
        sys.exit(f"bench_train_tiny: shared meshes missing under {ASSETS}")
    if args.step_times:
        root = args.keep or Path(tempfile.mkdtemp())
        root.mkdir(parents=True, exist_ok=True)
        return step_times(args, root)
    from kpgen.model.eval.evaluate import evaluate_checkpoint
    from kpgen.model.train.trainer import TrainConfig, train

    root = args.keep or Path(tempfile.mkdtemp())
    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    folders = make_data(root, args.train_scenes, args.test_scenes, args.workers)
    data_s = time.perf_counter() - start

    # Steps fitting the budget: measured on a first short run, then the real one.
    config = dict(preset="tiny", n_points=2048, batch_size=8, workers=args.workers, lr_min=1e-4, lr_max=2e-3,
                  augment=True, checkpoint_every=200, validate_every=200)
    train([folders["train"]], folders["val"], root / "probe", TrainConfig(**config, max_steps=12), progress=False)
    stamps = [json.loads(line)["time"] for line in (root / "probe" / "metrics.jsonl").read_text().splitlines()
              if json.loads(line)["split"] == "train"]
    per_step = float(np.median(np.diff(stamps)))
    steps = max(20, int(args.minutes * 60 / per_step))
    config.update(cycle_steps=max(10, steps // 2), validate_every=max(10, steps // 5),
                  checkpoint_every=max(10, steps // 5))
    begin = time.perf_counter()
    train([folders["train"]], folders["val"], root / "run", TrainConfig(**config, max_steps=steps), progress=False)
    train_s = time.perf_counter() - begin

    trained = evaluate_checkpoint(root / "run" / "best.pt", folders["test"], root / "eval")["all"]
    oracle = oracle_auc(folders["test"])
    constant = constant_auc(folders["train"], folders["test"], root)
    print(f"data: {args.train_scenes} train / {args.test_scenes} test scenes in {data_s:.0f} s")
    print(f"training: {steps} steps of batch {config['batch_size']} in {train_s / 60:.1f} min on this CPU")
    print(f"{'held out':<12} {'ADD-S AUC':>10} {'ADD(S) AUC':>11} {'ADD-S<2cm':>10}")
    for name, row in (("trained", trained), ("oracle", oracle), ("constant", constant)):
        print(f"{name:<12} {row['adds_auc']:>10.2f} {row['add_s_auc']:>11.2f} {row['adds_2cm']:>10.2f}")
    print(json.dumps({"benchmark": "train_tiny", "steps": steps, "train_minutes": round(train_s / 60, 2),
                      "trained": trained, "oracle": oracle, "constant": constant}, default=float))


if __name__ == "__main__":
    main()
