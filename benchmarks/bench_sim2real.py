"""Sim-to-real figure of merit: does a generator setting make the FFB6D network better on real frames?

The pose network's counterpart of ``bench_segmentation.py``, with its library, real test set
and settings:

1. Library: the seven objects of ``bench_segmentation`` (ids 1-7): the four YCB-Video objects
   of ``ycbv_0001``, whose meshes show one grey (their texture file is absent; the generator
   paints them, ``untextured = "painted"``), and the LM-O ape, can and duck. Keypoints: 8 mesh
   vertices by farthest point sampling, the same for every setting.
2. Real test set, 21 frames: the 20 frames of YCB-Video video 0001 and LM-O scene 2 frame 3 (the
   one LM-O frame with depth), imported by ``from-ycbv`` and ``from-bop``.
3. Settings (``--settings``): ``all_on`` (the photographic defaults), each realism feature off
   alone (``shadows``, ``ambient_occlusion``, ``specular``, ``environment``,
   ``table_materials``, ``camera``, ``paint``) and ``plain`` (all off), in the ``ycbv`` preset's
   staged table scenes. Per setting and training seed s (1..``--seeds``): ``--scenes`` training
   scenes of dataset seed s and 16 held out (seed 1000 + s), which are also the trainer's
   validation frames (the last checkpoint is scored, so they select nothing).
4. Budget (``--device``), the same for every setting: on a CPU the tiny network, 600 steps of
   batch 8 at 160x120 (YCB-Video's Kinect scaled by 1/4), 240 scenes: about 14 min per setting
   on 2 cores at the rates measured with 900 steps on 2026-12-22 (scenes 2 min, 0.92 s a step,
   0.8 min to score each of 4 checkpoints; 20 min in all at 900 steps); on ``cuda`` the full
   network (``ycb`` preset), 6000 steps at 320x240, 1000 scenes. The rest of `TrainConfig` at
   its defaults (augmentation on), one triangular learning-rate cycle over the budget. The run
   is trained in ``--curve-points`` equal parts (resumed from ``last.pt``), and each part's
   checkpoint is scored on the real and the held-out frames: the learning curve, whose last
   change shows whether the budget was enough.
5. Figures, on the real frames and the held-out synthetic ones: ADD-S AUC and ADD(S) AUC (VOCap,
   0 to 10 cm, as YCB-Video reports them); the segmentation of the network's point labels, per
   object IoU over the sampled points, their mean (mIoU) and the class-agnostic objects IoU;
   the keypoint error, mean distance of the voted keypoints to the true ones, cm, over the
   instances found. 95 % bootstrap intervals (1000 resamples, seeded, paired between
   settings): frames resampled within each real test set, training seeds too. Baselines on
   the real frames: a constant pose (each object's mean training pose, whatever the image)
   and the oracle (true labels and offsets through the same voting and fitting).
6. The ablation compares each setting with ``all_on`` on the real ADD-S AUC, point mIoU and
   keypoint error: "helps" or "hurts" only where the intervals do not overlap, else "not shown
   to help", beside the paired difference and its interval.

    python benchmarks/bench_sim2real.py [--settings all_on,plain] [--seeds 1] [--device cpu|cuda]
        [--steps N] [--scenes N] [--curve-points 4] [--keep DIR]

Prints the tables and ends with one JSON line of all the figures.
"""

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_segmentation as segmentation  # noqa: E402  (the library, real frames, settings and intervals)

HELD_OUT = 16
KINECT = (1066.778, 1067.487, 312.9869, 241.3109)  # YCB-Video's colour camera at 640x480
BUDGETS = {"cpu": {"preset": "tiny", "steps": 600, "scenes": 240, "scale": 0.25, "n_points": 2048},
           "cuda": {"preset": "ycb", "steps": 6000, "scenes": 1000, "scale": 0.5, "n_points": 0}}
BATCH = 8
# figure -> (what it is called, higher is better)
ABLATED = {"adds_auc": ("real ADD-S AUC", True), "point_miou": ("real point mIoU", True),
           "keypoint_error_cm": ("real keypoint error, cm", False)}


def camera(scale: float) -> list:
    """[fx, fy, cx, cy, width, height] of YCB-Video's Kinect scaled by ``scale``, edges kept."""
    fx, fy, cx, cy = KINECT
    return [fx * scale, fy * scale, (cx + 0.5) * scale - 0.5, (cy + 0.5) * scale - 0.5,
            round(640 * scale), round(480 * scale)]


# =========================================================================== training


def train_parts(train: Path, held: Path, run: Path, budget: dict, seed: int, parts: int):
    """Train ``budget``'s network on ``train`` in ``parts`` equal parts, resuming from ``last.pt``;
    yields (step, seconds of training) after each part, its checkpoint at ``run/last.pt``."""
    from kpgen.model.settings import TrainConfig
    from kpgen.model.train.trainer import train as train_network

    steps, size = budget["steps"], camera(budget["scale"])
    for part in range(1, parts + 1):
        step = round(steps * part / parts)
        config = TrainConfig(preset=budget["preset"], max_steps=step, batch_size=BATCH, workers=2,
                             resolution=(size[5], size[4]), n_points=budget["n_points"],
                             cycle_steps=max(10, steps // 2), lr_max=2e-3, lr_min=1e-4, validate_every=steps,
                             checkpoint_every=step, seed=seed)
        start = time.perf_counter()
        train_network([train], held, run, config, resume=part > 1, progress=False)
        yield step, time.perf_counter() - start


# =========================================================================== scoring


def frame_scores(checkpoint: Path, folder: Path, constant: dict | None = None) -> list:
    """Per frame of the dataset ``folder``: {"records": the `score_frame` records of the
    checkpoint's poses (with keypoint errors), "points": `segmentation.frame_counts` of its
    point labels (C+1,3)}, and "constant": the records of the poses ``constant`` (obj_id ->
    (R, t)) when given."""
    import torch

    from kpgen.datasets.store.shards import Dataset, frame_ids, mm_to_depth, read_sample
    from kpgen.model.data.dataset import FFB6DDataset, collate
    from kpgen.model.eval.evaluate import estimate_dict, score_frame, true_keypoints
    from kpgen.model.net.config import pipeline_config
    from kpgen.model.net.inputs import FFB6DInputs
    from kpgen.model.pose.estimator import PoseEstimator

    estimator = PoseEstimator.from_checkpoint(checkpoint)
    dataset = Dataset(folder)
    to_library = library_ids(dataset)
    points = FFB6DDataset([folder], pipeline_config(estimator.config), augment=None)
    scores = []
    for index, frame in enumerate(frame_ids(dataset)):
        sample = read_sample(dataset, index, skip=("depth",))
        sample.obj_id = to_library[sample.obj_id]
        estimates = [estimate_dict(e) for e in estimator.estimate(sample.rgb, mm_to_depth(sample.depth_filled),
                                                                  sample.K, folder)]
        score = {"records": score_frame(frame, sample, estimates, estimator.objects,
                                        true_keypoints(sample, estimator.objects))}
        item = points[index]
        with torch.no_grad():
            out = estimator.net(FFB6DInputs.from_batch(collate([item])).to(estimator.device))
        score["points"] = segmentation.frame_counts(out["seg"][0].argmax(0).cpu().numpy(), to_library[item["labels"]])
        if constant is not None:
            guesses = [{"obj_id": o, "R": constant[o][0], "t": constant[o][1], "score": 1.0}
                       for o in sorted(set(int(i) for i in sample.obj_id)) if o in constant]
            score["constant"] = score_frame(frame, sample, guesses, estimator.objects)
        scores.append(score)
    return scores


def library_ids(dataset) -> np.ndarray:
    """(max id + 1,) int64: a dataset's object id -> the library's (by name; 0 stays 0). The real
    frames keep their datasets' own ids (YCB-Video's class ids, BOP's), which clash."""
    index = {name: k for k, (name, _, _, _) in enumerate(segmentation.OBJECTS, 1)}
    lut = np.zeros(max(int(o["id"]) for o in dataset.objects) + 1, np.int64)
    for entry in dataset.objects:
        lut[int(entry["id"])] = index[entry["name"]]
    return lut


def pose_figures(records: list) -> dict:
    """ADD-S AUC, ADD(S) AUC (VOCap, percent) and the mean keypoint error (cm) of records."""
    from kpgen.model.eval import metrics

    adds = metrics.as_errors([r["adds"] for r in records])
    add_s = metrics.as_errors([r["adds"] if r["symmetric"] else r["add"] for r in records])
    found = [r["keypoint_error"] for r in records if "keypoint_error" in r]
    return {"adds_auc": metrics.auc(adds), "add_s_auc": metrics.auc(add_s),
            "keypoint_error_cm": 100.0 * float(np.mean(found)) if found else float("nan")}


def figures(frames: list) -> dict:
    """The figures of frames (a list of `frame_scores` entries, of any seeds)."""
    counts = np.stack([f["points"] for f in frames])
    found = pose_figures([r for f in frames for r in f["records"]])
    return {**found, "point_miou": segmentation.miou(counts), "point_objects_iou": segmentation.objects_iou(counts)}


def resamples(seeds: int, strata: np.ndarray, count: int = segmentation.RESAMPLES, seed: int = 0) -> list:
    """``count`` bootstrap draws, each a list of (training seed, frame) pairs: seeds with
    replacement, and frames with replacement within each stratum (``strata`` (F,) labels), the
    same frames for every drawn seed. The same for every setting of one run: paired."""
    rng = np.random.default_rng(seed)
    groups = [np.flatnonzero(strata == s) for s in np.unique(strata)]
    draws = []
    for _ in range(count):
        frames = np.concatenate([g[rng.integers(len(g), size=len(g))] for g in groups])
        draws.append([(int(s), int(f)) for s in rng.integers(seeds, size=seeds) for f in frames])
    return draws


def bootstrap(per_seed: list, draws: list) -> dict:
    """figure -> (resamples,) values of `figures` over each draw of `resamples`; per_seed[s][f]
    the `frame_scores` entry of seed s and frame f."""
    values = [figures([per_seed[s][f] for s, f in draw]) for draw in draws]
    return {k: np.array([v[k] for v in values]) for k in values[0]}


def interval(values: np.ndarray) -> list:
    """[2.5 %, 97.5 %] percentiles of the finite values, rounded; [None, None] when there are none
    (no instance found, so no keypoint error)."""
    finite = values[np.isfinite(values)]
    return [rounded(v) for v in np.percentile(finite, [2.5, 97.5])] if len(finite) else [None, None]


def rounded(value, digits: int = 3):
    """``value`` rounded, None when it is not finite (JSON has no NaN)."""
    return round(float(value), digits) if np.isfinite(value) else None


# =========================================================================== one setting


def run_setting(name: str, root: Path, library: Path, real: list, args) -> dict:
    """Scenes, training, learning curve and scores of one setting over seeds 1..args.seeds."""
    from bench_train_tiny import mean_poses

    settings = {**segmentation.scene_settings(name), "intrinsics": camera(args.budget["scale"])}
    runs, seconds = [], {"data": 0.0, "train": 0.0, "eval": 0.0}
    for seed in range(1, args.seeds + 1):
        start = time.perf_counter()
        folder = root / name / f"seed{seed}"
        train = segmentation.make_scenes(folder / "train", library, settings, args.budget["scenes"], seed,
                                         args.workers)
        held = segmentation.make_scenes(folder / "held", library, settings, HELD_OUT, 1000 + seed, args.workers)
        seconds["data"] += time.perf_counter() - start
        curve = []
        for step, train_s in train_parts(train, held, folder / "run", args.budget, seed, args.curve_points):
            seconds["train"] += train_s
            start = time.perf_counter()
            checkpoint = folder / "run" / "last.pt"
            constant = mean_poses(train) if step == args.budget["steps"] else None
            scores = {"real": [s for f in real for s in frame_scores(checkpoint, f, constant)],
                      "held_out": frame_scores(checkpoint, held)}
            seconds["eval"] += time.perf_counter() - start
            point = {"step": step, **{f"{split}_{k}": rounded(v) for split, frames in scores.items()
                                      for k, v in figures(frames).items()}}
            curve.append(point)
            print(f"    {name} seed {seed} step {step}: real ADD-S AUC {point['real_adds_auc']}, point mIoU "
                  f"{point['real_point_miou']}, keypoint error {point['real_keypoint_error_cm']} cm; held-out "
                  f"ADD-S AUC {point['held_out_adds_auc']} ({seconds['train'] / 60:.1f} min training)", flush=True)
        runs.append({"scores": scores, "curve": curve})
        if not args.keep:
            shutil.rmtree(folder)
    return {"runs": runs, "seconds": {k: round(v, 1) for k, v in seconds.items()}}


def summary(result: dict, draws: list, held_draws: list) -> dict:
    """The figures of one setting (JSON-ready), with the real draws under "draws"."""
    runs = result["runs"]
    real = [r["scores"]["real"] for r in runs]
    held = [r["scores"]["held_out"] for r in runs]
    constant = [r for frames in real for f in frames for r in f["constant"]]
    real_draws, held_out_draws = bootstrap(real, draws), bootstrap(held, held_draws)
    curve = mean_curve([r["curve"] for r in runs])
    last = curve[-2:] if len(curve) > 1 else curve * 2
    return {"real": {k: rounded(v) for k, v in figures([f for frames in real for f in frames]).items()},
            "real_intervals": {k: interval(v) for k, v in real_draws.items()},
            "real_per_object_iou": per_object_iou(real),
            "held_out": {k: rounded(v) for k, v in figures([f for frames in held for f in frames]).items()},
            "held_out_intervals": {k: interval(v) for k, v in held_out_draws.items()},
            "constant_real": {k: rounded(v) for k, v in pose_figures(constant).items() if k != "keypoint_error_cm"},
            "curve": curve, "last_change": {k: difference(last[1][k], last[0][k]) for k in last[0] if k != "step"},
            "seconds": result["seconds"], "draws": real_draws}


def mean_curve(curves: list) -> list:
    """The per-step mean over seeds of learning curves (lists of {step, figure: value or None})."""
    return [{k: points[0][k] if k == "step" else rounded(np.mean([np.nan if p[k] is None else p[k] for p in points]))
             for k in points[0]} for points in zip(*curves)]


def difference(a, b):
    """a - b, rounded; None when either is None."""
    return None if a is None or b is None else rounded(a - b)


def per_object_iou(real: list) -> dict:
    """name -> point IoU of each object over the real frames, mean over seeds."""
    pooled = np.stack([np.stack([f["points"] for f in frames])[:, :-1].sum(0) for frames in real])  # (S,C,3)
    return {n: rounded(v) for n, v in zip(segmentation.NAMES, np.nanmean(segmentation.iou(pooled), axis=0))}


def ablation(rows: dict) -> dict:
    """{setting: {figure: delta (all_on - setting), its paired interval, verdict}} for `ABLATED`."""
    base, out = rows["all_on"], {}
    for name, row in rows.items():
        if name == "all_on":
            continue
        out[name] = {}
        for figure, (_, higher) in ABLATED.items():
            bounds, base_bounds = row["real_intervals"][figure], base["real_intervals"][figure]
            if None in (bounds[0], base_bounds[0]):
                out[name][figure] = {"delta": None, "delta_interval": [None, None], "verdict": "not measured"}
                continue
            out[name][figure] = {"delta": rounded(base["real"][figure] - row["real"][figure]),
                                 "delta_interval": interval(base["draws"][figure] - row["draws"][figure]),
                                 "verdict": segmentation.verdict(base_bounds, bounds, higher)}
    return out


# =========================================================================== main


def oracle(real: list) -> dict:
    """{test set: ADD-S AUC, ADD(S) AUC} of the true labels and offsets through the same voting."""
    from bench_train_tiny import oracle_auc

    return {Path(f).name: {k: round(float(v), 1) for k, v in oracle_auc(f).items() if k in ("adds_auc", "add_s_auc")}
            for f in real}


def cell(value, bounds=None, digits: int = 1) -> str:
    """"value [low, high]" with ``digits`` decimals, "n/a" for what was not measured."""
    def number(v):
        return "n/a" if v is None else f"{v:.{digits}f}"

    return number(value) + (f" [{number(bounds[0])}, {number(bounds[1])}]" if bounds else "")


def print_tables(rows: dict, verdicts: dict, args):
    budget = args.budget
    print(f"\nbudget: {budget['steps']} steps of batch {BATCH}, {budget['preset']} network at "
          f"{camera(budget['scale'])[4]}x{camera(budget['scale'])[5]}, {budget['scenes']} scenes per setting and "
          f"seed, {args.seeds} seed(s), {args.device}")
    print(f"{'setting':<18} {'real ADD-S AUC':<20} {'ADD(S)':>6} {'point mIoU':<21} {'objects':>7} "
          f"{'keypoint error cm':<20} {'const':>6} {'held ADD-S':>10} {'held mIoU':>9} {'last d':>7} {'min':>5}")
    for name, row in rows.items():
        real, bounds, change = row["real"], row["real_intervals"], row["last_change"]["real_adds_auc"]
        print(f"{name:<18} {cell(real['adds_auc'], bounds['adds_auc']):<20} {cell(real['add_s_auc']):>6} "
              f"{cell(real['point_miou'], bounds['point_miou'], 3):<21} {cell(real['point_objects_iou'], digits=3):>7} "
              f"{cell(real['keypoint_error_cm'], bounds['keypoint_error_cm']):<20} "
              f"{cell(row['constant_real']['adds_auc']):>6} {cell(row['held_out']['adds_auc']):>10} "
              f"{cell(row['held_out']['point_miou'], digits=3):>9} {cell(change):>7} "
              f"{sum(row['seconds'].values()) / 60:>5.1f}")
    if verdicts:
        print(f"\ngain of the feature(s), all_on - this, paired\n{'setting':<18} " +
              " ".join(f"{label:<42}" for label, _ in ABLATED.values()))
    for name, figures_of in verdicts.items():
        cells = [f"{cell(v['delta'], v['delta_interval'], 3)} {v['verdict']}" for v in figures_of.values()]
        print(f"{name:<18} " + " ".join(f"{c:<42}" for c in cells))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", default=",".join(segmentation.SETTINGS),
                        help=f"comma-separated, of {', '.join(segmentation.SETTINGS)}")
    parser.add_argument("--device", choices=sorted(BUDGETS), default="cpu", help="the budget, and where it trains")
    parser.add_argument("--steps", type=int, help="training steps (default: the device's budget)")
    parser.add_argument("--scenes", type=int, help="training scenes per setting and seed (default: the budget's)")
    parser.add_argument("--seeds", type=int, default=1, help="training seeds per setting")
    parser.add_argument("--curve-points", type=int, default=4, help="checkpoints scored along the training")
    parser.add_argument("--workers", type=int, default=2, help="scene generation processes")
    parser.add_argument("--keep", type=Path, help="keep the scenes, runs and real shards in this folder")
    args = parser.parse_args()
    names = args.settings.split(",")
    unknown = [n for n in names if n not in segmentation.SETTINGS]
    if unknown:
        sys.exit(f"bench_sim2real: unknown settings {', '.join(unknown)}; known: {', '.join(segmentation.SETTINGS)}")
    if not all(mesh.is_file() for _, _, mesh, _ in segmentation.OBJECTS):
        sys.exit(f"bench_sim2real: shared assets missing under {segmentation.ASSETS}")
    import torch

    from kpgen.datasets.store.shards import Dataset

    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("bench_sim2real: --device cuda, but torch sees no CUDA device")
    args.budget = {**BUDGETS[args.device], **{k: v for k, v in (("steps", args.steps), ("scenes", args.scenes)) if v}}

    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_sim2real_"))
    root.mkdir(parents=True, exist_ok=True)
    keypoints = segmentation.write_keypoints(root / "keypoints")
    library = segmentation.write_library(root, keypoints)
    folders = segmentation.import_real(root, keypoints)
    real = [folders["ycbv"], folders["lmo"]]
    counts = {k: len(Dataset(f)) for k, f in folders.items()}
    strata = np.array([0] * counts["ycbv"] + [1] * counts["lmo"])
    draws = resamples(args.seeds, strata)
    held_draws = resamples(args.seeds, np.zeros(HELD_OUT, int))

    rows = {}
    for name in names:
        rows[name] = summary(run_setting(name, root, library, real, args), draws, held_draws)
    verdicts = ablation(rows) if "all_on" in rows and len(rows) > 1 else {}
    print_tables(rows, verdicts, args)
    baseline = oracle(real)
    print("oracle on the real frames (true labels and offsets): " +
          ", ".join(f"{k} ADD-S AUC {v['adds_auc']:.1f}" for k, v in baseline.items()))
    print("\nreal point IoU per object\n" + f"{'setting':<18} " + " ".join(f"{n:>15}" for n in segmentation.NAMES))
    for name, row in rows.items():
        print(f"{name:<18} " + " ".join(f"{row['real_per_object_iou'][n]:>15.3f}" for n in segmentation.NAMES))
    for row in rows.values():
        del row["draws"]
    print(json.dumps({"benchmark": "sim2real", "device": args.device, "budget": args.budget, "batch": BATCH,
                      "seeds": args.seeds, "real_frames": counts, "held_out_scenes": HELD_OUT,
                      "objects": segmentation.NAMES, "settings": rows, "ablation": verdicts, "oracle_real": baseline}))
    if not args.keep:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
