"""Benchmark of `kpgen scenes generate`: scenes per second, per stage, per realism feature,
bytes, hole filling.

640x480 (YCB-Video's camera), 5 objects per scene drawn from five shared meshes (LM-O ape,
can and duck, the YCB banana, fuze; the glTF duck has no real size), table placement, 0-3
distractors. Two picture settings: the photographic defaults (shadows, ambient occlusion,
GGX materials, procedural rooms, table materials, the camera model) and "plain", every one
of them off (uniform ambient light, pattern tables, an ideal camera).

1. Per stage, in this process, for both: sampling, rendering, shadows, occlusion, shading,
   camera, sensor model, hole filling (median per scene over ``--scenes`` scenes) and
   writing (shard bytes over the same samples).
2. Per feature: the median ms per scene with all features on and with that one feature off
   (``--feature-scenes`` scenes each); the difference is what the feature costs.
3. The whole job with 1 and 2 workers (``kpgen.datasets.synth.generate``), photographic and
   plain: scenes per second over ``--scenes`` scenes after the first ``--warm-scenes`` per
   worker (each worker makes its 16 rooms and 32 distractor shapes, with their stable poses,
   on first use: a long job's steady rate), and, beside it, over those first scenes; the
   speed-up of 2 workers over 1.
3. The same-process baseline: bare pyrender renders of comparable scenes (the five meshes
   over a plane, YCB-Video's camera, one light, new random poses and one colour + depth
   render per scene), scenes per second, median over repeats taken before and after each job
   (so that both see the same load); the whole job's rate over it, 1 worker (one process
   against one) and 2 workers. The goal is against pyrender's lit shader; the same scenes
   unlit (FLAT, the shader of kpgen's colour pass, about 4x cheaper on llvmpipe) are shown
   beside it: kpgen makes about four such renders per scene (colour; exact segmentation and
   depth; the objects' silhouettes alone, for visib_fract) and shades in numpy.
4. Physics on (``placement = "physics"``, same objects and distractors): the whole job with
   1 worker, and the settling's own cost per scene (the sample's "physics" stage, which is
   part of "sampling").
5. IP-Basic hole filling per 640x480 frame, ffb6d (the default) and multiscale-scaled, on generated depth.

Goals on a 2-core machine: the whole job at least 1x the bare lit pyrender rate when plain
and 0.75x when photographic (issue 23; issue 21 asked 0.5x); multiscale hole filling at most
20 ms per frame.

    python benchmarks/bench_scenes.py [--scenes 40] [--feature-scenes 12] [--warm-scenes 40] [--repeats 5]
"""

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
MESHES = [
    ("ape", ASSETS / "bop_lmo_mini/models/obj_000001.ply"),
    ("can", ASSETS / "bop_lmo_mini/models/obj_000005.ply"),
    ("duck", ASSETS / "bop_lmo_mini/models/obj_000009.ply"),
    ("banana", ASSETS / "meshes/ycb_banana/textured_simple_reoriented.obj"),
    ("fuze", ASSETS / "meshes/fuze/fuze.obj"),
]
CONFIG = {"objects_per_scene": [5, 5], "distractors": [0, 3]}
FEATURES = {  # each realism feature, and the settings that turn it off
    "shadows": {"shadows": False}, "ambient_occlusion": {"ambient_occlusion": 0.0}, "specular": {"specular": False},
    "environment": {"environments": "uniform"}, "table_materials": {"tables": "patterns"},
    "camera": {"colour_camera": "ideal"},
}
PLAIN_CONFIG = dict(CONFIG, **{k: v for off in FEATURES.values() for k, v in off.items()})
PHYSICS_CONFIG = dict(CONFIG, placement="physics")
RATIO_GOALS = {"photographic": 0.75, "plain": 1.0}  # whole job over bare lit pyrender renders


def write_library(folder: Path) -> Path:
    lines = [f'[[object]]\nid = {i}\nname = "{name}"\nmesh = "{path}"\n' for i, (name, path) in enumerate(MESHES, 1)]
    (folder / "objects.toml").write_text("\n".join(lines))
    return folder / "objects.toml"


def per_stage(library: Path, cache: Path, count: int, config: dict) -> dict:
    from kpgen.datasets.library import library_records, read_library
    from kpgen.datasets.store.shards import ShardWriter
    from kpgen.datasets.synth.generate import sample_seed
    from kpgen.datasets.synth.scene import make_assets, render_sample
    from kpgen.datasets.synth.settings import settings_from_dict
    from kpgen.render.renderer import shared_renderer
    from kpgen.timing import StageTimer

    settings = settings_from_dict(config)
    renderer = shared_renderer()
    records = library_records(read_library(library), 8, renderer, cache_dir=cache)
    models = {record.id: record.model() for record in records}
    assets = make_assets(models, settings, 0)
    for i in range(3):  # warm-up: uploads every model once
        render_sample(renderer, assets, settings, sample_seed(0, 10_000 + i))
    stages, samples = [], []
    for i in range(count):
        timer = StageTimer()
        samples.append(render_sample(renderer, assets, settings, sample_seed(0, i), timer))
        stages.append(timer.seconds)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        writer = ShardWriter(Path(tmp) / "shard.h5", len(samples), 480, 640, settings.max_instances)
        for i, sample in enumerate(samples):
            writer.write(i, sample)
        entry = writer.close()
        write_s = (time.perf_counter() - start) / len(samples)
        shard_bytes = (Path(tmp) / entry["file"]).stat().st_size
    figures = {k: 1000 * statistics.median(s[k] for s in stages) for k in stages[0]}
    figures["writing"] = 1000 * write_s
    return {"ms_per_scene": {k: round(v, 1) for k, v in figures.items()},
            "bytes_per_1000_scenes": int(shard_bytes / len(samples) * 1000),
            "depth_samples": [s.depth for s in samples[:10]]}


def whole_job(library: Path, cache: Path, workers: int, count: int, config: dict, warm: int) -> tuple:
    """Scenes per second of the job: (of its first ``warm`` scenes per worker, timed from each
    worker's first finished scene, start-up excluded; of the ``count`` scenes after them).
    Each worker makes its pools of rooms and distractor shapes (and their stable poses) on
    first use, so the first scenes pay for them and the later ones show the steady rate of a
    long job."""
    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.settings import settings_from_dict

    total = count + warm * workers
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        out.mkdir()
        shutil.copytree(cache, out / "keypoints")
        stamps = []
        job = Job(library=library, out=out, num_scenes=total, settings=settings_from_dict(config),
                  shard_size=total, workers=workers)
        generate(job, progress=lambda n: stamps.append(time.perf_counter()))
    first, steady = stamps[workers - 1:warm * workers], stamps[warm * workers - 1:]
    return tuple((len(part) - 1) / (part[-1] - part[0]) for part in (first, steady))


class BareRenders:
    """Bare pyrender: one OffscreenRenderer (EGL) at 640x480 with the five meshes (loaded once,
    centred on their bounding boxes) over a 2.4 m plane, YCB-Video's intrinsics, one
    directional light. A scene is new random poses, seeded, and one colour + depth render.

    Its GL context stays open until the process ends: deleting it would end the EGL display
    that kpgen's renderer in this process shares.
    """

    def __init__(self):
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        import numpy as np
        import pyrender
        import trimesh

        from kpgen.datasets.synth.settings import INTRINSICS
        from kpgen.geometry import CV_TO_GL, look_at, to_homogeneous

        fx, fy, cx, cy, width, height = INTRINSICS["ycb"]
        self.scene = pyrender.Scene(ambient_light=[0.3, 0.3, 0.3])
        self.nodes, self.heights = [], []
        for _, path in MESHES:
            mesh = trimesh.load(path, force="mesh")
            if mesh.extents.max() > 10:  # the BOP models are in millimetres
                mesh.apply_scale(0.001)
            mesh.apply_translation(-mesh.bounds.mean(axis=0))
            self.nodes.append(self.scene.add(pyrender.Mesh.from_trimesh(mesh)))
            self.heights.append(float(np.linalg.norm(mesh.extents)) / 2)
        plane = trimesh.creation.box((2.4, 2.4, 0.01))
        self.scene.add(pyrender.Mesh.from_trimesh(plane), pose=to_homogeneous(np.eye(3), np.array([0, 0, -0.005])))
        eye = 1.0 * np.array([0.0, -np.cos(np.radians(50)), np.sin(np.radians(50))])
        camera_pose = np.linalg.inv(look_at(eye, np.zeros(3))) @ CV_TO_GL  # OpenGL camera-to-world
        self.scene.add(pyrender.IntrinsicsCamera(fx, fy, cx + 0.5, cy + 0.5, znear=0.05, zfar=5.0), pose=camera_pose)
        self.scene.add(pyrender.DirectionalLight(intensity=3.0), pose=camera_pose)
        self.renderer = pyrender.OffscreenRenderer(width, height)
        self.renderer.render(self.scene)  # warm-up: uploads the meshes
        self.seed = 0

    def scenes_per_second(self, count: int, flat: bool = False) -> float:
        """Rate of ``count`` scenes, each with new seeded random poses over a 0.4 m square;
        ``flat``: unlit (pyrender's FLAT shader, which kpgen's colour pass uses), else lit."""
        import numpy as np
        import pyrender
        from scipy.spatial.transform import Rotation

        from kpgen.geometry import to_homogeneous

        rng = np.random.default_rng(self.seed)
        self.seed += 1
        flags = pyrender.RenderFlags.FLAT if flat else pyrender.RenderFlags.NONE
        start = time.perf_counter()
        for _ in range(count):
            for node, height in zip(self.nodes, self.heights):
                R = Rotation.random(random_state=rng).as_matrix()
                self.scene.set_pose(node, to_homogeneous(R, np.array([*rng.uniform(-0.2, 0.2, 2), height])))
            self.renderer.render(self.scene, flags=flags)
        return count / (time.perf_counter() - start)


def hole_filling(depth_mm: list) -> dict:
    import numpy as np

    from kpgen.datasets.synth.holefill import fill_depth

    frames = [d.astype(np.float32) / 1000.0 for d in depth_mm]
    figures = {}
    for method in ("ffb6d", "multiscale-scaled"):
        times = []
        for _ in range(3):
            for frame in frames:
                start = time.perf_counter()
                fill_depth(frame, method=method)
                times.append(time.perf_counter() - start)
        figures[method] = round(1000 * statistics.median(times), 2)
    return figures


def feature_costs(library: Path, cache: Path, count: int) -> dict:
    """Median ms per scene (all stages but writing) with every feature on, and with each one off."""
    def total(config):
        return round(sum(v for k, v in per_stage(library, cache, count, config)["ms_per_scene"].items()
                         if k != "writing"), 1)

    figures = {"all_on": total(CONFIG)}
    for name, off in FEATURES.items():
        figures[f"{name}_off"] = total(dict(CONFIG, **off))
    return figures


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40, help="scenes per measurement")
    parser.add_argument("--feature-scenes", type=int, default=12, help="scenes per setting of the feature table")
    parser.add_argument("--warm-scenes", type=int, default=40,
                        help="scenes per worker of each whole job before its steady rate is timed")
    parser.add_argument("--repeats", type=int, default=5,
                        help="bare pyrender repeats: before and after each table job, the rest at the end (at least 4)")
    args = parser.parse_args()
    missing = [str(p) for _, p in MESHES if not p.exists()]
    if missing:
        sys.exit(f"bench_scenes: shared assets missing: {', '.join(missing)}")
    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        library, cache = write_library(tmp), tmp / "keypoints"
        stages = {"photographic": per_stage(library, cache, args.scenes, CONFIG),
                  "plain": per_stage(library, cache, args.scenes, PLAIN_CONFIG)}
        features = feature_costs(library, cache, args.feature_scenes)
        bare = BareRenders()
        bare_rates = {False: [], True: []}  # flat? -> scenes per second of each repeat

        def bare_repeat():
            for flat, repeats in bare_rates.items():
                repeats.append(bare.scenes_per_second(args.scenes, flat))

        bare_repeat()
        rates, first_rates = {}, {}
        for look, config in (("photographic", CONFIG), ("plain", PLAIN_CONFIG)):
            for workers in (1, 2):
                first_rates[look, workers], rates[look, workers] = whole_job(library, cache, workers, args.scenes,
                                                                              config, args.warm_scenes)
                bare_repeat()
        physics_ms = per_stage(library, cache, args.scenes, PHYSICS_CONFIG)["ms_per_scene"]["physics"]
        physics_rate = whole_job(library, cache, 1, args.scenes, PHYSICS_CONFIG, args.warm_scenes)[1]
        for _ in range(max(args.repeats - 5, 1)):
            bare_repeat()
    fill = hole_filling(stages["photographic"].pop("depth_samples"))
    stages["plain"].pop("depth_samples")
    bare_rate, flat_rate = (statistics.median(bare_rates[flat]) for flat in (False, True))
    ratios = {key: rate / bare_rate for key, rate in rates.items()}
    print("ms per scene, per stage (median):        photographic   plain")
    for stage in stages["photographic"]["ms_per_scene"]:
        plain = stages["plain"]["ms_per_scene"].get(stage)
        print(f"  {stage:<13} {stages['photographic']['ms_per_scene'][stage]:24.1f} "
              f"{'' if plain is None else f'{plain:7.1f}'}")
    print(f"ms per scene with each feature off ({args.feature_scenes} scenes each; all on: {features['all_on']}):")
    for name in FEATURES:
        off = features[f"{name}_off"]
        print(f"  {name:<18} off {off:7.1f}   (the feature costs {features['all_on'] - off:6.1f})")
    print(f"bytes per 1000 scenes: {stages['photographic']['bytes_per_1000_scenes'] / 1e9:.2f} GB")
    for look in ("photographic", "plain"):
        print(f"{look}: scenes per second 1 worker {rates[look, 1]:.2f}, 2 workers {rates[look, 2]:.2f} "
              f"(speed-up {rates[look, 2] / rates[look, 1]:.2f}x); over bare lit pyrender "
              f"{ratios[look, 1]:.2f}x and {ratios[look, 2]:.2f}x (goal {RATIO_GOALS[look]}x); over the first "
              f"{args.warm_scenes} scenes per worker {first_rates[look, 1]:.2f} and {first_rates[look, 2]:.2f}")
    print(f"bare pyrender, same process: lit {bare_rate:.2f} scenes/s (median of "
          f"{', '.join(f'{r:.2f}' for r in bare_rates[False])}), unlit {flat_rate:.2f}")
    print(f"physics on, 1 worker: {physics_rate:.2f} scenes/s ({physics_rate / rates['photographic', 1]:.2f}x the "
          f"table's); settling {physics_ms:.1f} ms per scene")
    print(f"hole filling per frame: ffb6d {fill['ffb6d']} ms, multiscale-scaled {fill['multiscale-scaled']} ms "
          f"(goal 20)")
    print(f"load average (1 min): {load_start:.2f} at the start, {os.getloadavg()[0]:.2f} at the end")
    print(json.dumps({"benchmark": "scenes", "scenes": args.scenes,
                      "ms_per_scene": {look: stages[look]["ms_per_scene"] for look in stages},
                      "bytes_per_1000_scenes": stages["photographic"]["bytes_per_1000_scenes"],
                      "feature_ms_per_scene": features,
                      "scenes_per_s": {f"{look}_{w}_workers": round(r, 2) for (look, w), r in rates.items()},
                      "warm_scenes": args.warm_scenes,
                      "first_scenes_per_s": {f"{look}_{w}_workers": round(r, 2) for (look, w), r in first_rates.items()},
                      "ratio_vs_bare_lit": {f"{look}_{w}_workers": round(r, 2) for (look, w), r in ratios.items()},
                      "ratio_goals": RATIO_GOALS,
                      "speedup_2_vs_1": {look: round(rates[look, 2] / rates[look, 1], 2) for look in RATIO_GOALS},
                      "bare_pyrender_scenes_per_s": round(bare_rate, 2),
                      "bare_pyrender_repeats": [round(r, 2) for r in bare_rates[False]],
                      "bare_pyrender_flat_scenes_per_s": round(flat_rate, 2),
                      "physics_scenes_per_s_1_worker": round(physics_rate, 2),
                      "physics_ms_per_scene": round(physics_ms, 1),
                      "holefill_ms": fill,
                      "load_average_1min": [round(load_start, 2), round(os.getloadavg()[0], 2)]}))


if __name__ == "__main__":
    main()
