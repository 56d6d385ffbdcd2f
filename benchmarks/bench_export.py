"""Benchmark of the exports: `kpgen shards export-bop` (with its COCO file) and `export-ycbv`,
frames per second beside `from-bop`'s on the same frames, and what the BOP masks cost.

The frames: ``--scenes`` generated scenes of the ``ycbv`` preset's layout (staged table
scenes, 4-5 objects, some hiding others) at 640x480 with the five meshes of bench_scenes.py
and plain pictures (the look does not matter to an export), and the first half of them as a
second dataset (the same seed makes the same scenes). Each export and import runs
``--runs`` times, on both datasets, into fresh folders, with this process's renderer:

- frames per second of the whole call (models, keypoint files and frames) and the marginal
  rate: the extra frames of the full dataset over its extra seconds, so that the fixed costs
  cancel; medians over the runs;
- from-bop of the BOP export (the export's keypoint files are reused, so no SIFT-FPS runs):
  the same figures, and the ratio of each export's marginal rate to from-bop's;
- the BOP ``mask/`` silhouettes: the share of instances export-bop renders (those not wholly
  in view; one window render each), and, on the same samples, ms per frame of the silhouettes as export-bop makes them against the
  baseline of one window render per instance (`rendered_silhouette`, what every instance
  cost before); and ms per frame of the COCO annotations (RLE of the visible masks).

Prints a table, then ONE JSON line with the figures.

    python benchmarks/bench_export.py [--scenes 40] [--runs 3]
"""

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def make_datasets(root: Path, scenes: int) -> dict:
    """{"half": folder, "full": folder}: the first ``scenes // 2`` and all ``scenes`` scenes."""
    from bench_scenes import FEATURES, write_library
    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.presets import preset
    from kpgen.datasets.synth.settings import settings_from_dict

    config = dict(preset("ycbv"), **{k: v for off in FEATURES.values() for k, v in off.items()})
    library = write_library(root)
    folders = {}
    for name, count in (("half", scenes // 2), ("full", scenes)):
        folders[name] = root / name
        folders[name].mkdir()
        if name == "full":  # the keypoints of the first dataset: no second selection
            shutil.copytree(folders["half"] / "keypoints", folders[name] / "keypoints")
        generate(Job(library=library, out=folders[name], num_scenes=count, settings=settings_from_dict(config),
                     shard_size=count))
    return folders


def timed(call, folder: Path, work: Path, runs: int) -> float:
    """Median seconds of ``call(folder, out)`` over ``runs`` fresh output folders ``out``."""
    seconds = []
    for _ in range(runs):
        out = work / "out"
        start = time.perf_counter()
        call(folder, out)
        seconds.append(time.perf_counter() - start)
        shutil.rmtree(out)
    return statistics.median(seconds)


def rates(call, folders: dict, counts: dict, work: Path, runs: int) -> dict:
    """Frames per second of the whole call on the full dataset, and the marginal rate."""
    seconds = {name: timed(call, folder, work, runs) for name, folder in folders.items()}
    return {"whole_fps": counts["full"] / seconds["full"],
            "marginal_fps": (counts["full"] - counts["half"]) / (seconds["full"] - seconds["half"])}


def mask_stages(folder: Path, renderer) -> dict:
    """On every sample of ``folder``, after an untimed pass: ms per frame of export-bop's
    silhouettes, of the baseline (one window render per instance) and of the COCO
    annotations; the share of instances in view (not rendered)."""
    import numpy as np

    from kpgen.datasets.convert.export import load_models, object_entries
    from kpgen.datasets.convert.to_bop import _silhouettes
    from kpgen.datasets.formats.coco import instance_annotation
    from kpgen.datasets.store.shards import MANIFEST, Dataset
    from kpgen.geometry import to_homogeneous
    from kpgen.render.silhouette import rendered_silhouette

    dataset = Dataset(folder)
    models, _ = load_models(object_entries(dataset, folder / MANIFEST), folder / MANIFEST, bop_names=True)
    samples = [dataset[i] for i in range(len(dataset))]
    for sample in samples:  # untimed: the models' first renders upload them
        _silhouettes(sample, models, renderer)
    clock = {"export_ms": 0.0, "per_instance_ms": 0.0, "coco_ms": 0.0}
    instances = in_view = 0
    for sample in samples:
        height, width = sample.instance.shape
        start = time.perf_counter()
        shapes = [shape.bop_figures(width, height) for shape in _silhouettes(sample, models, renderer)]
        clock["export_ms"] += time.perf_counter() - start
        start = time.perf_counter()
        for obj_id, pose in zip(sample.obj_id, sample.pose.astype(np.float64)):
            rendered_silhouette(renderer, models[int(obj_id)], to_homogeneous(pose[:, :3], pose[:, 3]),
                                sample.K.astype(np.float64), width, height)
        clock["per_instance_ms"] += time.perf_counter() - start
        start = time.perf_counter()
        for k, (obj_id, (mask, _, _), fraction) in enumerate(zip(sample.obj_id, shapes, sample.visib_fract)):
            instance_annotation(0, int(obj_id), sample.instance == k + 1, mask, float(fraction))
        clock["coco_ms"] += time.perf_counter() - start
        instances += len(sample.obj_id)
        in_view += int(np.sum(sample.visib_fract == 1.0))
    figures = {key: 1000.0 * value / len(samples) for key, value in clock.items()}
    figures.update(rendered_share=1 - in_view / instances, in_view_share=in_view / instances,
                   instances_per_frame=instances / len(samples),
                   silhouettes_ratio=figures["export_ms"] / figures["per_instance_ms"])
    return figures


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    from kpgen.datasets.convert.from_bop import from_bop
    from kpgen.datasets.convert.to_bop import export_bop
    from kpgen.datasets.convert.to_ycbv import export_ycbv
    from kpgen.render.renderer import shared_renderer

    renderer = shared_renderer()
    root = Path(tempfile.mkdtemp(prefix="bench_export-"))
    try:
        print(f"making {args.scenes} scenes ...", flush=True)
        folders = make_datasets(root, args.scenes)
        counts = {"half": args.scenes // 2, "full": args.scenes}
        work = root / "work"
        work.mkdir()
        bop = {name: work / f"bop-{name}" for name in folders}
        for name, folder in folders.items():  # the BOP folders that from-bop reads
            export_bop(folder, bop[name], renderer)
        jobs = {
            "export_bop": lambda folder, out: export_bop(folder, out, renderer),
            "export_ycbv": lambda folder, out: export_ycbv(folder, out),
            "from_bop": lambda folder, out: from_bop(folder, "test", out, renderer),
        }
        figures = {}
        for job, call in jobs.items():
            sources = bop if job == "from_bop" else folders
            figures[job] = rates(call, {name: sources[name] for name in folders}, counts, work, args.runs)
        for job in ("export_bop", "export_ycbv"):
            figures[job]["over_from_bop"] = figures[job]["marginal_fps"] / figures["from_bop"]["marginal_fps"]
        masks = mask_stages(folders["full"], renderer)
    finally:
        shutil.rmtree(root, ignore_errors=True)

    print(f"{args.scenes} scenes of the ycbv preset's layout, 640x480; medians of {args.runs} runs")
    print(f"{'job':<12} {'whole fps':>10} {'marginal fps':>13} {'over from-bop':>14}")
    for job, row in figures.items():
        ratio = f"{row['over_from_bop']:>14.2f}" if "over_from_bop" in row else f"{'1 (baseline)':>14}"
        print(f"{job:<12} {row['whole_fps']:>10.2f} {row['marginal_fps']:>13.2f} {ratio}")
    print(f"BOP masks: {masks['instances_per_frame']:.2f} instances per frame, {masks['in_view_share']:.0%} wholly in "
          f"view, {masks['rendered_share']:.2f} rendered")
    print(f"  silhouettes {masks['export_ms']:.1f} ms per frame against {masks['per_instance_ms']:.1f} ms with one "
          f"render per instance (ratio {masks['silhouettes_ratio']:.2f}); COCO annotations {masks['coco_ms']:.1f} ms")
    print(json.dumps({"benchmark": "export", "scenes": args.scenes, "runs": args.runs, **figures, "masks": masks}))


if __name__ == "__main__":
    main()
