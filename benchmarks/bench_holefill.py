"""Measure the hole-filling methods of kpgen.datasets.synth.holefill on real depth frames.

Frames: the LM-O Kinect frame ``shared/assets/bop_lmo_mini/test/000002/depth/000003.png`` (uint16
mm) and the five YCB-Video frames ``shared/assets/ycbv_mini/data/0001/00000N-depth.png`` (uint16,
1 / factor_depth m). Into each frame's valid depth the benchmark punches ``--discs`` discs of 2 to
12 px radius (seeded) and runs every method with its defaults (max_depth 3 m, bilateral, no
extrapolation; the KITTI multi-scale also at its published max_depth 100). Per method:

- error (mm) on the punched pixels that held a reading before and were filled: median and RMS;
- the fraction of those punched pixels left unfilled (0);
- how far the readings that were not punched move: median and 99th percentile of |change| (mm);
- agreement with ``ffb6d`` on the unpunched frames: the fraction of pixels within 1 mm;
- ms per frame: median over ``--runs`` calls per frame, and its ratio to two baselines timed in
  the same run: ``ffb6d`` and one ``cv2.medianBlur`` 5x5 of the frame.

Prints a table, then ONE JSON line with the figures.

    python benchmarks/bench_holefill.py [--runs 7] [--discs 300] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from kpgen.datasets.synth.holefill import DEFAULT_METHOD, METHODS, fill_depth

ASSETS = Path(__file__).resolve().parent.parent.parent / "shared" / "assets"
LMO_FRAME = ASSETS / "bop_lmo_mini/test/000002/depth/000003.png"
YCBV = ASSETS / "ycbv_mini/data/0001"

VARIANTS = {name: dict(method=name) for name in METHODS}
VARIANTS["multiscale max_depth=100"] = dict(method="multiscale", max_depth=100.0)


def load_frames() -> list[tuple[str, np.ndarray]]:
    """``[(name, (480, 640) float32 metres)]`` of the real frames; SystemExit if absent."""
    frames = []
    if LMO_FRAME.exists():
        frames.append(("lmo/000003", read_png(LMO_FRAME) * np.float32(1e-3)))
    for index in range(1, 6):
        png = YCBV / f"{index:06d}-depth.png"
        if png.exists():
            factor = scipy.io.loadmat(str(YCBV / f"{index:06d}-meta.mat"))["factor_depth"].item()
            frames.append((f"ycbv/0001/{index:06d}", read_png(png) / np.float32(factor)))
    if not frames:
        raise SystemExit(f"no real depth frames under {ASSETS} (../shared/assets not checked out)")
    return frames


def read_png(path: Path) -> np.ndarray:
    """A uint16 depth PNG as float32 counts."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise SystemExit(f"{path}: not a uint16 depth PNG")
    return raw.astype(np.float32)


def punch(depth: np.ndarray, discs: int, rng: np.random.Generator) -> np.ndarray:
    """``(H, W) bool``: ``discs`` filled discs of radius 2..12 px centred on valid readings."""
    ys, xs = np.nonzero(depth > 0)
    mask = np.zeros(depth.shape, np.uint8)
    for k in rng.choice(len(ys), size=discs, replace=False):
        cv2.circle(mask, (int(xs[k]), int(ys[k])), int(rng.integers(2, 13)), 1, thickness=-1)
    return mask.astype(bool)


def median_ms(fn, runs: int) -> float:
    """Median wall time of ``fn()`` in ms over ``runs`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def measure(frames, holes, options: dict, runs: int) -> dict:
    """The figures of one variant over all frames (see the module docstring)."""
    errors, unfilled, moved, agree, ms = [], [], [], [], []
    for (_, depth), punched in zip(frames, holes):
        holed = np.where(punched, 0, depth).astype(np.float32)
        out = fill_depth(holed, **options)
        truth = punched & (depth > 0)
        filled = truth & (out > 0)
        errors.append(1e3 * np.abs(out - depth)[filled])
        unfilled.append((truth & (out == 0)).sum() / truth.sum())
        kept = ~punched & (depth > 0)
        moved.append(1e3 * np.abs(out - depth)[kept])
        reference = fill_depth(depth)
        agree.append(float((np.abs(fill_depth(depth, **options) - reference) <= 1e-3).mean()))
        ms.append(median_ms(lambda: fill_depth(holed, **options), runs))
    errors, moved = np.concatenate(errors), np.concatenate(moved)
    return dict(
        error_median_mm=round(float(np.median(errors)), 2),
        error_rms_mm=round(float(np.sqrt(np.mean(errors.astype(np.float64) ** 2))), 1),
        unfilled=round(float(np.mean(unfilled)), 4),
        moved_median_mm=round(float(np.median(moved)), 2),
        moved_p99_mm=round(float(np.percentile(moved, 99)), 1),
        agree_ffb6d_1mm=round(float(np.mean(agree)), 4),
        agree_ffb6d_1mm_per_frame=[round(a, 4) for a in agree],
        ms=round(float(np.median(ms)), 2),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7, help="timed calls per method and frame")
    parser.add_argument("--discs", type=int, default=300, help="discs punched per frame")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    frames = load_frames()
    rng = np.random.default_rng(args.seed)
    holes = [punch(depth, args.discs, rng) for _, depth in frames]
    median_blur_ms = float(np.median([median_ms(lambda: cv2.medianBlur(d, 5), args.runs) for _, d in frames]))
    rows = {name: measure(frames, holes, options, args.runs) for name, options in VARIANTS.items()}
    base_ms = rows[DEFAULT_METHOD]["ms"]
    for row in rows.values():
        row["x_ffb6d"] = round(row["ms"] / base_ms, 2)
        row["x_median_blur"] = round(row["ms"] / median_blur_ms, 1)

    punched = sum(int((h & (d > 0)).sum()) for h, (_, d) in zip(holes, frames))
    print(f"{len(frames)} frames ({', '.join(n for n, _ in frames)}), {args.discs} discs of 2-12 px "
          f"each (seed {args.seed}): {punched} punched readings; OpenCV threads "
          f"{cv2.getNumThreads()}, CPUs {os.cpu_count()}, median of {args.runs} runs")
    header = (f"{'method':26s} {'err med':>8s} {'err RMS':>8s} {'unfilled':>9s} {'moved med':>10s} "
              f"{'moved p99':>10s} {'=ffb6d':>7s} {'ms':>7s} {'x ffb6d':>8s} {'x median':>9s}")
    print(header)
    for name, r in rows.items():
        print(f"{name:26s} {r['error_median_mm']:8.2f} {r['error_rms_mm']:8.1f} {r['unfilled']:9.2%} "
              f"{r['moved_median_mm']:10.2f} {r['moved_p99_mm']:10.1f} {r['agree_ffb6d_1mm']:7.1%} "
              f"{r['ms']:7.2f} {r['x_ffb6d']:8.2f} {r['x_median_blur']:9.1f}")
    print(f"{'cv2.medianBlur 5x5':26s} {'':>66s} {median_blur_ms:7.2f}")
    print("err: |filled - reading| (mm) on punched readings that were filled; moved: |change| (mm) "
          "of unpunched readings; =ffb6d: pixels within 1 mm of ffb6d on the unpunched frames")
    print(json.dumps(dict(
        benchmark="holefill", frames=[n for n, _ in frames], discs=args.discs, seed=args.seed,
        punched_readings=punched, runs=args.runs, threads=cv2.getNumThreads(),
        median_blur_ms=round(median_blur_ms, 3), methods=rows,
    )))


if __name__ == "__main__":
    main()
