"""Throughput of the FFB6D input pipeline (kpgen.model.data.pipeline).

Builds a small synthetic 640x480 dataset (analytic planes, spheres and boxes with textured
colours, written with `write_shard`), then measures with the default `InputConfig`
(12288 points):

- per stage, in this process (median seconds per sample over several passes): read (HDF5),
  augment, points (choice + normals + xyz), knn (pyramids), fusion (r2p/p2r), targets;
  with augmentation on and off;
- samples per second through a `torch.utils.data.DataLoader` with 1 and 2 workers
  (augmentation on, `collate`, batch size 4; median of several passes);
- the baseline: every 3D index search of one sample (KNN pyramids, r2p, p2r) with scipy's
  `cKDTree` (one thread; what the pipeline used before `CameraKNN`) against `CameraKNN`, each
  building its structure and querying, median of several passes, and their ratio;

and ends with one JSON line. The goal is >= 10 samples per second per core.

    .venv/bin/python benchmarks/bench_input.py [--samples 24] [--runs 3]
"""

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from kpgen.datasets.store.shards import FORMAT, FORMAT_VERSION, Sample, mm_to_depth, write_manifest, write_shard
from kpgen.datasets.synth.textures import procedural_image
from kpgen.model.data.augment import AugmentConfig
from kpgen.model.data.camera_knn import CameraKNN
from kpgen.model.data.dataset import FFB6DDataset, collate
from kpgen.model.data.pipeline import CNNMap, InputConfig, ObjectTable, STAGES, build_inputs
from kpgen.timing import StageTimer

H, W = 480, 640
K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def scene(seed: int) -> Sample:
    """A table plane with 2-4 objects (spheres id 1, boxes id 2), textured, depth exact in mm."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    n = np.array([rng.uniform(-0.2, 0.2), -0.6, -1.0])
    n /= np.linalg.norm(n)
    depth = (n @ [0, 0, rng.uniform(0.9, 1.3)]) / (d @ n)
    depth[depth <= 0] = np.inf
    inst = np.zeros((H, W), np.uint8)
    ids, poses = [], []
    for m in range(int(rng.integers(2, 5))):
        R = Rotation.random(random_state=rng).as_matrix()
        t = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.6, 0.9)])
        if m % 2 == 0:
            dd = d / np.linalg.norm(d, axis=-1, keepdims=True)
            b = dd @ t
            disc = b * b - (t @ t - 0.05 ** 2)
            z = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) * dd[..., 2], np.inf)
        else:
            half, o, db = np.array([0.05, 0.04, 0.03]), -R.T @ t, d @ R
            with np.errstate(divide="ignore", invalid="ignore"):
                lo, hi = (-half - o) / db, (half - o) / db
            near, far = np.minimum(lo, hi).max(-1), np.maximum(lo, hi).min(-1)
            z = np.where((near < far) & (near > 0), near, np.inf)
        hit = z < depth
        depth = np.where(hit, z, depth)
        inst[hit] = m + 1
        ids.append(1 + m % 2)
        poses.append(np.column_stack([R, t]))
    depth = np.where(np.isfinite(depth), depth, 0.0)
    mm = np.clip(np.rint(depth * 1000), 0, 65535).astype(np.uint16)
    rgb = procedural_image(rng, H, W)
    for m in range(len(ids)):
        rgb[inst == m + 1] = procedural_image(rng, H, W)[inst == m + 1]
    holes = mm.copy()
    holes[rng.random((H, W)) < 0.03] = 0
    return Sample(rgb=rgb, depth=holes, depth_filled=mm, instance=inst, K=K.astype(np.float32),
                  obj_id=np.array(ids, np.int16), pose=np.stack(poses).astype(np.float32),
                  visib_fract=np.ones(len(ids), np.float32), bbox_visib=np.zeros((len(ids), 4), np.int32),
                  seed=seed)


def library() -> list:
    """Manifest "objects" entries of the two analytic objects (ids 1 and 2), 8 keypoints each."""
    rng = np.random.default_rng(0)
    return [{"id": i, "name": f"obj{i}", "keypoints": (rng.normal(size=(8, 3)) * 0.03).tolist(),
             "center": [0.0, 0.0, 0.0], "corners": []} for i in (1, 2)]


def make_dataset(folder: Path, count: int) -> Path:
    objects = library()
    entry = write_shard(folder / "shard-00000.h5", [scene(s) for s in range(count)])
    write_manifest(folder, {"format": FORMAT, "format_version": FORMAT_VERSION, "objects": objects,
                            "shards": [entry]})
    return folder


def stage_times(folder, augment, runs):
    """Median seconds per sample of each stage over ``runs`` passes, and of the total."""
    ds = FFB6DDataset(folder, InputConfig(), augment=augment, seed=0)
    per_run = []
    for run in range(runs + 1):  # the first pass warms caches and is dropped
        ds.set_epoch(run)
        ds.timings = StageTimer()
        start = time.perf_counter()
        for i in range(len(ds)):
            ds[i]
        total = time.perf_counter() - start
        if run:
            per_run.append({**{k: v / len(ds) for k, v in ds.timings.seconds.items()}, "total": total / len(ds)})
    keys = ["read", *(s for s in STAGES if s != "read"), "total"]
    return {k: statistics.median(r.get(k, 0.0) for r in per_run) for k in keys}


def loader_rate(folder, workers, runs, batch_size=4):
    """Median samples per second through a DataLoader with ``workers`` persistent workers
    (augmentation on), over ``runs`` epochs after a warm-up epoch (worker start-up excluded)."""
    ds = FFB6DDataset(folder, InputConfig(), augment=AugmentConfig(), seed=0)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, num_workers=workers,
                                         collate_fn=collate, persistent_workers=True)
    rates = []
    for run in range(runs + 1):
        start = time.perf_counter()
        count = sum(len(batch["index"]) for batch in loader)
        if run:
            rates.append(count / (time.perf_counter() - start))
    return statistics.median(rates)


def index_searches(sample: Sample, config: InputConfig) -> list:
    """(points (N,3), queries (Q,3), k) of every 3D index search `build_inputs` runs on ``sample``."""
    x = build_inputs(sample, ObjectTable(library()), config, rng=0)
    depth = mm_to_depth(sample.depth_filled)
    xyz, k = x["xyz"], config.knn
    searches = []
    for i in range(config.n_stages):
        searches += [(xyz[i], xyz[i], k), (xyz[i + 1], xyz[i], 1)]
    for stride, stage in config.enc_fusions + config.dec_fusions:
        pixels = CNNMap(depth, sample.K.astype(np.float64), stride).xyz
        searches += [(pixels, xyz[stage], k), (xyz[stage], pixels, 1)]
    return searches


def search_times(sample: Sample, runs: int) -> dict:
    """Median seconds of all index searches of ``sample`` with cKDTree and with CameraKNN."""
    searches = index_searches(sample, InputConfig())
    K = sample.K.astype(np.float64)
    backends = {"ckdtree": lambda p, q, k: cKDTree(p).query(q, k=k, workers=1),
                "camera_knn": lambda p, q, k: CameraKNN(p, K).query(q, k)}
    times = {name: [] for name in backends}
    for _ in range(runs + 1):  # the first pass warms up (and compiles) and is dropped
        for name, search in backends.items():
            start = time.perf_counter()
            for points, queries, k in searches:
                search(points, queries, k)
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t[1:]) for name, t in times.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=24)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cores = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory() as tmp:
        folder = make_dataset(Path(tmp), args.samples)
        result = {"benchmark": "ffb6d_input", "image": [H, W], "n_points": InputConfig().n_points,
                  "samples": args.samples, "runs": args.runs, "cores": cores}
        for label, augment in (("no_augment", None), ("augment", AugmentConfig())):
            times = stage_times(folder, augment, args.runs)
            result[f"stage_ms_{label}"] = {k: round(v * 1e3, 2) for k, v in times.items()}
            result[f"samples_per_s_1core_{label}"] = round(1.0 / times["total"], 2)
            print(f"{label}: " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in times.items())
                  + f"  -> {1.0 / times['total']:.1f} samples/s on one core", file=sys.stderr)
        for workers in (1, 2):
            rate = loader_rate(folder, workers, args.runs)
            result[f"loader_samples_per_s_{workers}_workers"] = round(rate, 2)
            result[f"loader_samples_per_s_per_worker_{workers}_workers"] = round(rate / workers, 2)
            print(f"DataLoader, {workers} worker(s): {rate:.1f} samples/s", file=sys.stderr)
        searches = search_times(scene(0), args.runs)
        result["index_search_ms"] = {name: round(t * 1e3, 2) for name, t in searches.items()}
        result["index_search_speedup_vs_ckdtree"] = round(searches["ckdtree"] / searches["camera_knn"], 2)
        print(f"index searches of one sample: cKDTree {searches['ckdtree'] * 1e3:.1f} ms, CameraKNN "
              f"{searches['camera_knn'] * 1e3:.1f} ms ({result['index_search_speedup_vs_ckdtree']:.2f}x)",
              file=sys.stderr)
        result["goal_samples_per_s_per_core"] = 10
        # per core: in this process on one core, and through 2 workers on all cores
        result["meets_goal"] = (result["samples_per_s_1core_augment"] >= 10
                                and result["loader_samples_per_s_2_workers"] / min(cores, 2) >= 10)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
