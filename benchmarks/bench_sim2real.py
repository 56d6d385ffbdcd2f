"""Sim-to-real figure of merit: does a generator setting make a network better on real frames?

1. The four objects of ``ycbv_mini`` (002_master_chef_can, 003_cracker_box, 004_sugar_box,
   006_mustard_bottle) under their YCB-Video class ids, from their shipped meshes. Their
   texture file is absent, so they render in the meshes' own vertex colours, one uniform grey
   (0.753) for all four: appearance does not tell them apart, the synthetic and the real
   objects differ in colour, and the settings compete on geometry, clutter and sensor alone.
   Keypoints: `kpgen select` (shading, 8) once, shared by every setting and the real frames.
2. Per generator setting (``--settings``; default: today's defaults, the ``ycbv`` preset (staged
   table scenes), the ``ycbv`` preset with its objects poured in loose piles by physics instead,
   ``placement = "physics"``, ``occlusion = 0.3``): ``--train-scenes`` synthetic
   scenes (seed 1), 16 for validation (seed 2) and ``--test-scenes`` held out (seed 3), all at
   160x120 with YCB-Video's camera scaled by 1/4, the size the real 640x480 frames are scaled
   down to for the network.
3. The budget, the same for every setting: the tiny network trained for ``--steps`` steps of
   batch 8 (2048 points) at 160x120, the rest of `TrainConfig` at its defaults; the last
   checkpoint is evaluated.
4. ADD-S AUC and ADD(S) AUC (VOCap, 0 to 10 cm, as YCB-Video reports them) of each trained network on
   the five real ``ycbv_mini`` frames (imported with ``from-ycbv``, the same keypoints) and on
   its own held-out synthetic scenes; beside them, per setting, a constant prediction (each
   object's mean training pose, whatever the image) on the real frames, and once the oracle
   (ground-truth labels and offsets through the same voting and fitting) on the real frames.
   Also per setting how far its scenes' statistics are from the real frames' (`shards stats`).

    python benchmarks/bench_sim2real.py [--steps 1200] [--train-scenes 300] [--keep DIR]

Five real frames (20 instances) make a coarse figure: a difference of a few AUC points is noise.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
YCBV = ROOT.parent / "shared" / "assets" / "ycbv_mini"
OBJECTS = ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "006_mustard_bottle")
CAMERA = [266.6945, 266.8718, 77.8717, 59.9527, 160, 120]  # YCB-Video's Kinect at 640x480 scaled by 1/4 as
# the network scales the real frames (`scaled_intrinsics`: edges kept)
RESOLUTION = (CAMERA[5], CAMERA[4])
BATCH = 8


def generator_settings(names: list) -> dict:
    """{name: settings table} of the settings to compare (module docstring)."""
    from kpgen.datasets.synth.presets import preset

    known = {"defaults": {}, "ycbv": preset("ycbv"),
             "ycbv-physics": {**preset("ycbv"), "placement": "physics", "arrangement": "scatter", "occlusion": 0.3}}
    unknown = [n for n in names if n not in known]
    if unknown:
        sys.exit(f"bench_sim2real: unknown settings {', '.join(unknown)}; known: {', '.join(known)}")
    return {name: {**known[name], "intrinsics": CAMERA} for name in names}


def write_library(root: Path) -> Path:
    """objects.toml of the four objects, ids as in YCB-Video's classes.txt."""
    classes = (YCBV / "classes.txt").read_text().split()
    lines = [f'[[object]]\nid = {classes.index(name) + 1}\nname = "{name}"\n'
             f'mesh = "{YCBV / "models" / name / "textured_simple.obj"}"\nunits = "m"\n' for name in OBJECTS]
    path = root / "objects.toml"
    path.write_text("\n".join(lines))
    return path


def make_scenes(root: Path, library: Path, settings: dict, counts: dict, keypoints: Path, workers: int) -> dict:
    """{split: dataset folder} of train (seed 1), val (2) and test (3) scenes of ``settings``;
    the keypoint files are computed into ``keypoints`` once and copied into every dataset."""
    import shutil

    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.settings import settings_from_dict

    folders = {}
    for split, seed in (("train", 1), ("val", 2), ("test", 3)):
        out = root / split
        out.mkdir(parents=True)
        if keypoints.is_dir():
            shutil.copytree(keypoints, out / "keypoints")
        generate(Job(library=library, out=out, num_scenes=counts[split], settings=settings_from_dict(settings),
                     seed=seed, shard_size=500, workers=workers))
        if not keypoints.is_dir():
            shutil.copytree(out / "keypoints", keypoints)
        folders[split] = out
    return folders


def import_real(root: Path, keypoints: Path) -> Path:
    """The five ycbv_mini frames as shards, with the keypoint files of the synthetic library
    (``keypoints``, the generate cache: NAME_8_kps.txt and NAME_corners.txt side by side)."""
    from kpgen.datasets.convert.from_ycbv import from_ycbv
    from kpgen.render.renderer import shared_renderer

    out = root / "real"
    from_ycbv(YCBV, out, shared_renderer(), split="all", keypoints_dir=keypoints)
    return out


def train_budget(folders: dict, run: Path, steps: int, workers: int) -> float:
    """Train the tiny network for ``steps`` steps; wall seconds."""
    from kpgen.model.settings import TrainConfig
    from kpgen.model.train.trainer import train

    config = TrainConfig(preset="tiny", max_steps=steps, batch_size=BATCH, workers=workers, resolution=RESOLUTION,
                         n_points=2048,
                         cycle_steps=max(10, steps // 2), lr_max=2e-3, lr_min=1e-4, validate_every=steps,
                         checkpoint_every=steps)
    start = time.perf_counter()
    train([folders["train"]], folders["val"], run, config, progress=False)
    return time.perf_counter() - start


def figures(summary: dict) -> dict:
    row = summary["all"]
    return {"adds_auc": round(float(row["adds_auc"]), 2), "add_s_auc": round(float(row["add_s_auc"]), 2)}


def statistics_gap(synthetic: Path, real: Path) -> dict:
    """Share below 0.9 visible, median distance, instances per frame of ``synthetic``, and its
    Wasserstein-1 distances to ``real`` in visible fraction and distance."""
    from kpgen.datasets.analysis.stats import compare, dataset_stats, scene_values

    found, target = scene_values(synthetic), scene_values(real)
    summary, distances = dataset_stats(found)["summary"], compare(found, target)["distances"]
    return {"visible_below_0.9": round(summary["visible_below_0.9"], 3),
            "median_distance_m": round(summary["median_distance_m"], 3),
            "instances_per_frame": round(summary["mean_instances_per_frame"], 2),
            "w1_visib_fract": round(distances["visib_fract"]["wasserstein"], 3),
            "w1_distance_m": round(distances["distance_m"]["wasserstein"], 3)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", default="defaults,ycbv,ycbv-physics")
    parser.add_argument("--steps", type=int, default=1200, help="training steps of batch 8 per setting")
    parser.add_argument("--train-scenes", type=int, default=300)
    parser.add_argument("--test-scenes", type=int, default=40)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--keep", type=Path, help="keep the data and the runs in this folder")
    args = parser.parse_args()
    if not (YCBV / "classes.txt").is_file():
        sys.exit(f"bench_sim2real: shared assets missing: {YCBV}")
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_train_tiny import constant_auc, oracle_auc
    from kpgen.model.eval.evaluate import evaluate_checkpoint

    root = args.keep or Path(tempfile.mkdtemp())
    root.mkdir(parents=True, exist_ok=True)
    library, keypoints = write_library(root), root / "keypoints"
    counts = {"train": args.train_scenes, "val": 16, "test": args.test_scenes}
    rows, real = [], None
    for name, settings in generator_settings(args.settings.split(",")).items():
        start = time.perf_counter()
        folders = make_scenes(root / name, library, settings, counts, keypoints, args.workers)
        data_s = time.perf_counter() - start
        real = real or import_real(root, keypoints)
        train_s = train_budget(folders, root / name / "run", args.steps, args.workers)
        checkpoint = root / name / "run" / "last.pt"
        row = {"setting": name, "data_s": round(data_s, 1), "train_s": round(train_s, 1),
               "real": figures(evaluate_checkpoint(checkpoint, real, root / name / "eval_real")),
               "synthetic": figures(evaluate_checkpoint(checkpoint, folders["test"], root / name / "eval_synthetic")),
               "constant_real": figures({"all": constant_auc(folders["train"], real, root / name)}),
               "statistics": statistics_gap(folders["train"], real)}
        rows.append(row)
        print(f"{name}: data {data_s:.0f} s, training {train_s / 60:.1f} min; real ADD-S AUC "
              f"{row['real']['adds_auc']:.1f} (constant {row['constant_real']['adds_auc']:.1f}), held-out synthetic "
              f"{row['synthetic']['adds_auc']:.1f}", flush=True)
    oracle = figures({"all": oracle_auc(real)})
    print(f"\nbudget: {args.steps} steps of batch {BATCH} at {RESOLUTION[1]}x{RESOLUTION[0]}, tiny network, "
          f"{args.train_scenes} training scenes per setting, on {os.cpu_count()} CPUs")
    print(f"{'setting':<16} {'real ADD-S':>10} {'real ADD(S)':>11} {'const ADD-S':>11} {'synth ADD-S':>11} "
          f"{'<0.9 vis':>8} {'dist m':>7} {'W1 vis':>7} {'W1 dist':>7}")
    for row in rows:
        s = row["statistics"]
        print(f"{row['setting']:<16} {row['real']['adds_auc']:>10.1f} {row['real']['add_s_auc']:>11.1f} "
              f"{row['constant_real']['adds_auc']:>11.1f} {row['synthetic']['adds_auc']:>11.1f} "
              f"{s['visible_below_0.9']:>8.2f} {s['median_distance_m']:>7.2f} {s['w1_visib_fract']:>7.3f} "
              f"{s['w1_distance_m']:>7.3f}")
    print(f"oracle on the real frames (ground-truth labels and offsets): ADD-S AUC {oracle['adds_auc']:.1f}, "
          f"ADD(S) AUC {oracle['add_s_auc']:.1f}")
    print(json.dumps({"benchmark": "sim2real", "steps": args.steps, "batch": BATCH,
                      "resolution": list(RESOLUTION), "train_scenes": args.train_scenes,
                      "real_frames": 5, "rows": rows, "oracle_real": oracle}))


if __name__ == "__main__":
    main()
