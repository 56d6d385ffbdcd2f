"""Measure `kpgen shards from-ycbv` on the five real YCB-Video frames of ycbv_mini.

For each hole-filling method of `kpgen.datasets.synth.holefill.METHODS`, the import runs ``--runs``
times into a fresh folder (`from_ycbv`, the library function the command calls, on this
process's renderer). Per method:

- frames per second: of the whole call (scan, library with its plain-FPS keypoints, shards)
  and of the frame stages alone (the sum of the seconds `run_import` returns per stage),
  medians over the runs;
- the share of the frame stages' time per stage (read, masks, visibility, holefill, write);
- the ratio of the frame stages' time to a baseline timed in the same run: reading the
  frames' colour, depth and label PNGs (OpenCV) and their meta.mat (scipy), nothing else.

Prints a table, then ONE JSON line with the figures.

    python benchmarks/bench_import.py [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import scipy.io

from kpgen.datasets.convert.from_ycbv import from_ycbv
from kpgen.datasets.synth.holefill import METHODS
from kpgen.render.renderer import shared_renderer

YCBV = Path(__file__).resolve().parent.parent.parent / "shared" / "assets" / "ycbv_mini"
STAGES = ("read", "masks", "visibility", "holefill", "write")


def read_only(frames: list) -> float:
    """Seconds to read the frames' three PNGs and meta.mat, the baseline."""
    start = time.perf_counter()
    for stem in frames:
        for kind in ("color", "depth", "label"):
            cv2.imread(f"{stem}-{kind}.png", cv2.IMREAD_UNCHANGED)
        scipy.io.loadmat(f"{stem}-meta.mat")
    return time.perf_counter() - start


def one_import(renderer, method: str) -> tuple:
    """(wall seconds, seconds per stage) of one from_ycbv into a fresh folder."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        summary = from_ycbv(YCBV, Path(tmp) / "out", renderer, holefill=method)
        return time.perf_counter() - start, summary["seconds"], summary["samples"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    if not YCBV.is_dir():
        raise SystemExit(f"{YCBV} is absent (../shared/assets not checked out)")
    frames = sorted(str(p)[: -len("-meta.mat")] for p in (YCBV / "data").glob("*/*-meta.mat"))
    renderer = shared_renderer()
    one_import(renderer, METHODS[0])  # warm-up: GL context, imports, first mesh uploads
    results = {}
    for method in METHODS:
        walls, stage_runs, baselines = [], [], []
        for _ in range(args.runs):
            baselines.append(read_only(frames))
            wall, seconds, count = one_import(renderer, method)
            walls.append(wall)
            stage_runs.append(seconds)
        per_stage = {s: statistics.median(run.get(s, 0.0) for run in stage_runs) for s in STAGES}
        frame_time, baseline = sum(per_stage.values()), statistics.median(baselines)
        results[method] = {
            "fps_wall": round(count / statistics.median(walls), 3),
            "fps_frames": round(count / frame_time, 3),
            "share": {s: round(v / frame_time, 3) for s, v in per_stage.items()},
            "seconds_per_frame": {s: round(v / count, 4) for s, v in per_stage.items()},
            "baseline_read_s_per_frame": round(baseline / count, 4),
            "ratio_to_baseline": round(frame_time / baseline, 2),
        }
    print(f"{'method':<20}{'fps wall':>9}{'fps frames':>11}{'x read':>8}  " + "  ".join(f"{s:>10}" for s in STAGES))
    for method, r in results.items():
        print(f"{method:<20}{r['fps_wall']:>9.2f}{r['fps_frames']:>11.2f}{r['ratio_to_baseline']:>8.1f}  "
              + "  ".join(f"{r['share'][s]:>10.1%}" for s in STAGES))
    print(json.dumps({"benchmark": "import_ycbv", "frames": len(frames), "runs": args.runs,
                      "cpus": os.cpu_count(), "renderer": type(renderer).__name__, "methods": results}))


if __name__ == "__main__":
    main()
