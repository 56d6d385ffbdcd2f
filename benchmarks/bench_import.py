"""Measure `kpgen shards from-ycbv` on the 20 real YCB-Video frames of ycbv_0001 (the five of
ycbv_mini where it is absent), with 1 and 2 workers, and project the full dataset.

For each hole-filling method of `kpgen.datasets.synth.holefill.METHODS`, the import runs ``--runs``
times into a fresh folder (`from_ycbv`, the library function the command calls, on this
process's renderer). Per method:

- frames per second: of the whole call (scan, library with SIFT-FPS keypoints on the meshes'
  shading, shards) and of the frame stages alone (the sum of the seconds `run_import` returns
  per stage), medians over the runs;
- the share of the frame stages' time per stage (read, masks, visibility, holefill, write);
- the ratio of the frame stages' time to a baseline timed in the same run: reading the
  frames' colour, depth and label PNGs (OpenCV) and their meta.mat (scipy), nothing else.

Then, with the default method and keypoint files given (plain FPS, so that no selection
runs), on the input's frames linked four times over as other videos (80 frames of ycbv_0001,
16 shards of 5), ``--runs`` rounds of imports with ``--workers`` 1 and 2, each of the first
half of the frames and of all of them: frames per second of the whole call,
the marginal rate (the extra frames over the extra seconds, so that the scan, the library and
the workers' start-up cancel) and the marginal CPU seconds per frame (this process and its
workers: what other jobs on the machine do not change), medians, and the ratio 2w/1w of the
marginal rates. The scan (`scan_ycbv`) is timed alone. The projection is for the full
YCB-Video, 133,827 real frames (data/) and 80,000 synthetic ones (data_syn/): hours per core
count, one worker per core, each at the marginal per-worker rate measured with 2 workers (with
1 core: the 1-worker rate), plus the scan each job makes of the whole dataset; and, for cores
that nothing else uses, from the CPU seconds per frame measured with 2 workers.

Prints a table, then ONE JSON line with the figures.

    python benchmarks/bench_import.py [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import scipy.io

from kpgen.datasets.convert.from_ycbv import from_ycbv, scan_ycbv
from kpgen.datasets.synth.holefill import DEFAULT_METHOD, METHODS
from kpgen.keypoints.files import points_text
from kpgen.keypoints.select import SelectSettings, plain_fps_keypoints
from kpgen.mesh import load_model
from kpgen.render.renderer import shared_renderer

ASSETS = Path(__file__).resolve().parent.parent.parent / "shared" / "assets"
YCBV = next((p for p in (ASSETS / "ycbv_0001", ASSETS / "ycbv_mini") if p.is_dir()), ASSETS / "ycbv_0001")
STAGES = ("read", "masks", "visibility", "holefill", "write")
FULL_YCBV = {"real": 133_827, "data_syn": 80_000}  # frames of data/ (videos 0000-0091) and data_syn/
CORES = (1, 2, 8, 16, 32)
COPIES = 4  # the input's videos linked this many times over for the workers' figures (80 frames, 16 shards)


def read_only(frames: list) -> float:
    """Seconds to read the frames' three PNGs and meta.mat, the baseline."""
    start = time.perf_counter()
    for stem in frames:
        for kind in ("color", "depth", "label"):
            cv2.imread(f"{stem}-{kind}.png", cv2.IMREAD_UNCHANGED)
        scipy.io.loadmat(f"{stem}-meta.mat")
    return time.perf_counter() - start


def cpu_seconds() -> float:
    """CPU seconds (user and system) of this process and of its children that have ended."""
    return sum(getattr(resource.getrusage(who), field) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
               for field in ("ru_utime", "ru_stime"))


def one_import(renderer, method: str, workers: int = 1, split: str = "all", shard_size: int = 500,
               keypoints_dir=None, root: Path = YCBV) -> dict:
    """wall and cpu (seconds of the call; cpu counts the workers, which end with it), seconds
    (per stage) and samples of one from_ycbv into a fresh folder."""
    with tempfile.TemporaryDirectory() as tmp:
        cpu, start = cpu_seconds(), time.perf_counter()
        summary = from_ycbv(root, Path(tmp) / "out", renderer, split=split, shard_size=shard_size,
                            holefill=method, keypoints_dir=keypoints_dir, workers=workers)
        return {"wall": time.perf_counter() - start, "cpu": cpu_seconds() - cpu, "seconds": summary["seconds"],
                "samples": summary["samples"]}


def plain_keypoints(folder: Path) -> Path:
    """``folder`` with plain-FPS keypoint files of the input's meshes (as FFB6D's ycb_kps/ holds them)."""
    for mesh in sorted((YCBV / "models").glob("*/textured_simple.obj")):
        points = plain_fps_keypoints(load_model(mesh, units="m"), SelectSettings(n=8))
        (folder / f"{mesh.parent.name}_8_kps.txt").write_text(points_text(points))
    return folder


def per_method(renderer, frames: list, runs: int) -> dict:
    """The figures of each hole-filling method (see the module docstring)."""
    results = {}
    for method in METHODS:
        imports, baselines = [], []
        for _ in range(runs):
            baselines.append(read_only(frames))
            imports.append(one_import(renderer, method))
        count = imports[0]["samples"]
        per_stage = {s: statistics.median(run["seconds"].get(s, 0.0) for run in imports) for s in STAGES}
        frame_time, baseline = sum(per_stage.values()), statistics.median(baselines)
        results[method] = {
            "fps_wall": round(count / statistics.median(run["wall"] for run in imports), 3),
            "fps_frames": round(count / frame_time, 3),
            "share": {s: round(v / frame_time, 3) for s, v in per_stage.items()},
            "seconds_per_frame": {s: round(v / count, 4) for s, v in per_stage.items()},
            "baseline_read_s_per_frame": round(baseline / count, 4),
            "ratio_to_baseline": round(frame_time / baseline, 2),
        }
    return results


def linked_copies(folder: Path, copies: int) -> Path:
    """A YCB-Video folder made in ``folder`` whose data/ holds the input's videos ``copies`` times
    over (symbolic links, numbered on), beside its classes.txt and models/."""
    (folder / "data").mkdir(parents=True)
    for name in ("classes.txt", "models"):
        (folder / name).symlink_to(YCBV / name)
    videos = sorted(p for p in (YCBV / "data").iterdir() if p.is_dir())
    for k in range(copies * len(videos)):
        (folder / "data" / f"{k + 1:04d}").symlink_to(videos[k % len(videos)])
    return folder


def per_workers(renderer, runs: int) -> dict:
    """Frames per second of the whole call and marginal, and CPU seconds per frame (see the
    module docstring), with 1 and 2 workers, medians over ``runs`` rounds, and the ratio 2w/1w
    of the marginal rates."""
    with tempfile.TemporaryDirectory() as tmp:
        root = linked_copies(Path(tmp) / "ycbv", COPIES)
        frames = sorted((root / "data").glob("*/*-meta.mat"))
        counts, shard_size = (len(frames) // 2, len(frames)), max(1, len(frames) // 16)
        lists = {n: Path(tmp) / f"first_{n}.txt" for n in counts}
        for n, path in lists.items():
            path.write_text("".join(f"{p.parent.name}/{p.name[:6]}\n" for p in frames[:n]))
        keypoints = plain_keypoints(Path(tmp))
        runs_of = {(workers, n): [] for workers in (1, 2) for n in counts}
        for _ in range(runs):
            for workers, n in runs_of:
                runs_of[workers, n].append(one_import(renderer, DEFAULT_METHOD, workers, str(lists[n]), shard_size,
                                                      keypoints, root))
    rates, extra = {}, counts[1] - counts[0]
    for workers in (1, 2):
        (small, whole), (cpu_small, cpu_whole) = ([statistics.median(run[key] for run in runs_of[workers, n])
                                                    for n in counts] for key in ("wall", "cpu"))
        rates[str(workers)] = {"fps_wall": round(counts[1] / whole, 3),
                               "fps_marginal": round(extra / (whole - small), 3),
                               "cpu_s_per_frame_marginal": round((cpu_whole - cpu_small) / extra, 4)}
    return {**rates, "frames": list(counts), "shard_size": shard_size,
            "ratio_2w_1w": round(rates["2"]["fps_marginal"] / rates["1"]["fps_marginal"], 3)}


def scan_seconds_per_frame(runs: int = 5) -> float:
    """Median seconds per frame of `scan_ycbv` on the input (after one run that warms the caches)."""
    frames = len(scan_ycbv(YCBV).frames)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        scan_ycbv(YCBV)
        times.append(time.perf_counter() - start)
    return statistics.median(times) / frames


def projection(workers: dict, scan_s: float) -> dict:
    """Hours to import the full YCB-Video per core count (see the module docstring), from the
    measured rates and, for a machine whose cores are free, from the CPU seconds per frame."""
    frames, fps_1 = sum(FULL_YCBV.values()), workers["1"]["fps_marginal"]
    per_worker = fps_1 * workers["ratio_2w_1w"] / 2
    cpu = workers["2"]["cpu_s_per_frame_marginal"]
    hours = {str(c): round((frames / (fps_1 if c == 1 else per_worker * c) + frames * scan_s) / 3600, 2)
             for c in CORES}
    free = {str(c): round((frames * cpu / c + frames * scan_s) / 3600, 2) for c in CORES}
    return {"frames": frames, **FULL_YCBV, "per_worker_fps": round(per_worker, 3),
            "scan_hours_per_job": round(frames * scan_s / 3600, 3), "hours_per_cores": hours,
            "hours_per_cores_free": free}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    if not YCBV.is_dir():
        raise SystemExit(f"{YCBV} is absent (../shared/assets not checked out)")
    frames = sorted(str(p)[: -len("-meta.mat")] for p in (YCBV / "data").glob("*/*-meta.mat"))
    load = os.getloadavg()[0]
    renderer = shared_renderer()
    one_import(renderer, METHODS[0])  # warm-up: GL context, imports, first mesh uploads
    methods = per_method(renderer, frames, args.runs)
    workers = per_workers(renderer, args.runs)
    scan_s = scan_seconds_per_frame()
    projected = projection(workers, scan_s)
    print(f"{'method':<20}{'fps wall':>9}{'fps frames':>11}{'x read':>8}  " + "  ".join(f"{s:>10}" for s in STAGES))
    for method, r in methods.items():
        print(f"{method:<20}{r['fps_wall']:>9.2f}{r['fps_frames']:>11.2f}{r['ratio_to_baseline']:>8.1f}  "
              + "  ".join(f"{r['share'][s]:>10.1%}" for s in STAGES))
    for count in ("1", "2"):
        print(f"{count} worker(s), {DEFAULT_METHOD}: {workers[count]['fps_wall']:.2f} frames/s whole call, "
              f"{workers[count]['fps_marginal']:.2f} marginal, "
              f"{workers[count]['cpu_s_per_frame_marginal']:.3f} CPU s per frame")
    print(f"ratio 2w/1w (marginal): {workers['ratio_2w_1w']:.2f}; scan {scan_s * 1e3:.2f} ms per frame")
    for key, what in (("hours_per_cores", "measured rates"), ("hours_per_cores_free", "CPU s per frame, free cores")):
        print(f"full YCB-Video, {projected['frames']} frames ({what}): "
              + ", ".join(f"{c} cores {h} h" for c, h in projected[key].items()))
    print(json.dumps({"benchmark": "import_ycbv", "input": YCBV.name, "frames": len(frames), "runs": args.runs,
                      "cpus": os.cpu_count(), "load_1min": [load, os.getloadavg()[0]],
                      "renderer": type(renderer).__name__, "methods": methods, "workers": workers,
                      "scan_ms_per_frame": round(scan_s * 1e3, 3), "full_ycbv": projected}))


if __name__ == "__main__":
    main()
