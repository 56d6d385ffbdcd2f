"""Benchmark of the physics settling of the ``lmo`` preset: the settings of today against
those before 2026-12-22, on the same piles.

The piles: the drop poses of ``--scenes`` scenes of the ``lmo`` preset (7-8 of the LM-O ape,
can and duck, 1-3 distractors and 4-6 occluders), as `physics_layout` pours them (seed 5).
Each pile is settled ``--repeats`` times with each setting, alternating:

- today: steps of `TIME_STEP_S` (1/120 s), collision hulls within `HULL_TOLERANCE_M` (2 mm);
- the baseline, the settings until 2026-12-21: steps of 1/240 s, exact hulls;

and for each the median seconds per pile, and the ratio. A pile is chaotic: any change of
the simulation settles it differently, so that the scenes keep LM-O's figures (occlusion,
distance, clutter) is bench_presets.py's to show.

    python benchmarks/bench_physics.py [--scenes 12] [--repeats 3]
"""

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
BASELINE = {"time_step_s": 1.0 / 240.0, "hull_tolerance_m": 0.0}


def piles(count: int) -> list:
    """[(models, start poses)] of ``count`` lmo-preset scenes, as `physics_layout` pours them."""
    from bench_presets import lmo_library
    from kpgen.datasets.library import read_library
    from kpgen.datasets.synth import physics
    from kpgen.datasets.synth.generate import sample_seed
    from kpgen.datasets.synth.presets import preset
    from kpgen.datasets.synth.scene import make_assets, sample_scene
    from kpgen.datasets.synth.settings import settings_from_dict
    from kpgen.mesh import load_model

    settings = settings_from_dict(preset("lmo"))
    with tempfile.TemporaryDirectory() as tmp:
        library = read_library(lmo_library(Path(tmp)))
    assets = make_assets({obj.id: load_model(obj.mesh, units=obj.units, name=obj.name) for obj in library},
                         settings, 5)
    found, settle = [], physics.settle
    physics.settle = lambda models, poses, **_: found.append((models, poses)) or [np.eye(4) for _ in models]
    try:
        for index in range(count):
            rng = np.random.default_rng(np.random.SeedSequence(sample_seed(5, index)).spawn(5)[0])
            sample_scene(assets, settings, rng)
    finally:
        physics.settle = settle
    return found


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    from kpgen.datasets.synth.physics import HULL_TOLERANCE_M, TIME_STEP_S, settle

    found = piles(args.scenes)
    today = {"time_step_s": TIME_STEP_S, "hull_tolerance_m": HULL_TOLERANCE_M}
    for models, poses in found:  # untimed: the collision hulls of every model, for both settings
        settle(models, poses, **today)
        settle(models, poses, **BASELINE)
    seconds = {"today": [], "baseline": []}
    for models, poses in found:
        runs = {"today": [], "baseline": []}
        for _ in range(args.repeats):
            for name, setting in (("today", today), ("baseline", BASELINE)):
                start = time.perf_counter()
                settle(models, poses, **setting)
                runs[name].append(time.perf_counter() - start)
        for name in seconds:
            seconds[name].append(statistics.median(runs[name]))
    per_pile = {name: statistics.median(values) for name, values in seconds.items()}
    bodies = statistics.mean(len(models) for models, _ in found)
    figures = {"benchmark": "physics", "scenes": args.scenes, "repeats": args.repeats, "bodies_per_pile": bodies,
               "today_s_per_pile": round(per_pile["today"], 3), "baseline_s_per_pile": round(per_pile["baseline"], 3),
               "speedup": round(per_pile["baseline"] / per_pile["today"], 2), "goal_speedup": 3.0, "today": today, "baseline": BASELINE}
    print(f"{args.scenes} lmo piles of {bodies:.1f} bodies, median of {args.repeats} runs each")
    print(f"settling: today {per_pile['today']:.3f} s per pile, baseline (1/240 s steps, exact hulls) "
          f"{per_pile['baseline']:.3f} s: {figures['speedup']:.2f}x faster (goal 3x)")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
