"""Scene presets against the real test sets they imitate: occlusion, distance, clutter.

Per preset, ``--scenes`` scenes of the preset (seed 5) and, the baseline, as many of the
default settings (same seed, same objects), full size (640x480), one worker (for their speed,
see bench_scenes.py):

- ``ycbv``: the four ``ycbv_mini`` objects (ids of YCB-Video's classes.txt), against the five
  real ``ycbv_mini`` frames, imported with ``from-ycbv`` and measured by the same code
  (`kpgen.datasets.analysis.stats`);
- ``lmo``: the LM-O ape, can and duck (``bop_lmo_mini`` meshes), against LM-O test scene 2 as
  measured on its 200 frames (the figures of issue 13: 54 % of the instances below 0.9
  visible, 18 % below 0.5, median distance 0.95 m, 7.6 instances per frame); the four frames
  here are too few to stand for it.

Tolerances (issue 13): share below 0.9 visible within 10 points, below 0.5 within 7, median
distance within 10 %, instances per frame within 1. Prints a table, whether each figure is
within, and one JSON line.

    python benchmarks/bench_presets.py [--scenes 96] [--presets ycbv,lmo] [--keep DIR]
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LMO_MODELS = ROOT.parent / "shared" / "assets" / "bop_lmo_mini" / "models"
LMO_SCENE_2 = {"visible_below_0.9": 0.54, "visible_below_0.5": 0.18, "median_distance_m": 0.95,
               "mean_instances_per_frame": 7.6}
TOLERANCES = {"visible_below_0.9": ("points", 0.10), "visible_below_0.5": ("points", 0.07),
              "median_distance_m": ("relative", 0.10), "mean_instances_per_frame": ("points", 1.0)}


def lmo_library(root: Path) -> Path:
    lines = [f'[[object]]\nid = {i}\nname = "{name}"\nmesh = "{LMO_MODELS / f"obj_{i:06d}.ply"}"\n'
             for i, name in ((1, "ape"), (5, "can"), (9, "duck"))]
    path = root / "objects.toml"
    path.write_text("\n".join(lines))
    return path


def generated(library: Path, out: Path, settings: dict, scenes: int, keypoints: Path) -> dict:
    """The summary of `dataset_stats` of ``scenes`` scenes of ``settings``; keypoints selected
    into ``keypoints`` once and reused."""
    import shutil

    from kpgen.datasets.analysis.stats import dataset_stats, scene_values
    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.settings import settings_from_dict

    out.mkdir(parents=True)
    if keypoints.is_dir():
        shutil.copytree(keypoints, out / "keypoints")
    generate(Job(library=library, out=out, num_scenes=scenes, settings=settings_from_dict(settings), seed=5,
                 shard_size=scenes, workers=1))
    if not keypoints.is_dir():
        shutil.copytree(out / "keypoints", keypoints)
    return dataset_stats(scene_values(out))["summary"]


def within(name: str, got: float, target: float) -> bool:
    kind, tolerance = TOLERANCES[name]
    return abs(got - target) <= (tolerance * target if kind == "relative" else tolerance) + 1e-9


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=96)
    parser.add_argument("--presets", default="ycbv,lmo")
    parser.add_argument("--keep", type=Path, help="keep the datasets in this folder")
    args = parser.parse_args()
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_sim2real import YCBV, import_real, write_library
    from kpgen.datasets.analysis.stats import dataset_stats, scene_values
    from kpgen.datasets.synth.presets import preset

    if not (YCBV / "classes.txt").is_file() or not LMO_MODELS.is_dir():
        sys.exit("bench_presets: the shared assets (ycbv_mini, bop_lmo_mini) are missing")
    root = args.keep or Path(tempfile.mkdtemp())
    rows = []
    for name in args.presets.split(","):
        folder = root / name
        folder.mkdir(parents=True)
        library, keypoints = (write_library if name == "ycbv" else lmo_library)(folder), folder / "keypoints"
        found = generated(library, folder / "preset", preset(name), args.scenes, keypoints)
        default = generated(library, folder / "defaults", {}, args.scenes, keypoints)
        if name == "ycbv":
            target = dataset_stats(scene_values(import_real(folder, keypoints)))["summary"]
        else:
            target = LMO_SCENE_2
        for key in TOLERANCES:
            rows.append({"preset": name, "figure": key, "real": round(target[key], 3), "preset_value": round(found[key], 3),
                         "defaults": round(default[key], 3), "within": within(key, found[key], target[key])})
    print(f"{args.scenes} scenes per setting (seed 5), 640x480, 1 worker")
    print(f"{'preset':<6} {'figure':<26} {'real':>6} {'preset':>7} {'defaults':>8}  within")
    for row in rows:
        print(f"{row['preset']:<6} {row['figure']:<26} {row['real']:>6.3f} {row['preset_value']:>7.3f} "
              f"{row['defaults']:>8.3f}  {'yes' if row['within'] else 'NO'}")
    print(json.dumps({"benchmark": "presets", "scenes": args.scenes, "rows": rows,
                      "all_within": all(r["within"] for r in rows)}))


if __name__ == "__main__":
    main()
