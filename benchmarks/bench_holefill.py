"""Time IP-Basic hole filling (kpgen.datasets.holefill) per 640x480 depth frame.

Runs on the real LM-O Kinect frame ``shared/assets/bop_lmo_mini/test/000002/depth/000003.png``
next to the repository (uint16 mm) or, when it is absent, on a synthetic 640x480 frame (tilted
plane, box, random holes). Each variant is timed as the median of ``--runs`` calls after a
warm-up, next to a baseline run in the same process: one plain OpenCV pass
(``cv2.medianBlur`` 5x5 + ``cv2.dilate`` 5x5 on float32), the cost floor of any filter chain.

Prints a table, then ONE JSON line with the figures (ms per frame, ratio to the baseline).

    python benchmarks/bench_holefill.py [--runs 50] [--frame PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from kpgen.datasets.holefill import fill_depth

REPO = Path(__file__).resolve().parent.parent
LMO_FRAME = REPO.parent / "shared/assets/bop_lmo_mini/test/000002/depth/000003.png"

VARIANTS = {
    "multiscale (default, bilateral)": dict(method="multiscale", blur="bilateral"),
    "multiscale gaussian": dict(method="multiscale", blur="gaussian"),
    "multiscale extrapolate": dict(method="multiscale", blur="bilateral", extrapolate=True),
    "fast bilateral": dict(method="fast", blur="bilateral"),
    "fast gaussian": dict(method="fast", blur="gaussian"),
}


def synthetic_frame(seed: int = 0) -> np.ndarray:
    """``(480, 640) float32`` metres: tilted plane 0.8 .. 1.2 m, a box at 0.6 m, 20 % random
    holes and a 20-row missing stripe."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:480, 0:640].astype(np.float32)
    depth = 0.8 + 0.3 * u / 639 + 0.1 * v / 479
    depth[150:300, 250:420] = 0.6
    depth[rng.random(depth.shape) < 0.2] = 0
    depth[330:350] = 0
    return depth.astype(np.float32)


def load_frame(path: Path) -> tuple[np.ndarray, str]:
    """The frame to time, ``(H, W) float32`` metres, and a name saying which it is."""
    if path.exists():
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is not None and raw.dtype == np.uint16:
            return raw.astype(np.float32) / 1000.0, f"LM-O {path.name}"
    return synthetic_frame(), "synthetic 640x480 (LM-O frame not found)"


def baseline(depth: np.ndarray) -> np.ndarray:
    """One plain OpenCV pass over the frame: 5x5 median, then 5x5 dilation."""
    return cv2.dilate(cv2.medianBlur(depth, 5), np.ones((5, 5), np.uint8))


def median_ms(fn, runs: int, warmup: int = 3) -> float:
    """Median wall time of ``fn()`` in milliseconds over ``runs`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50, help="timed calls per variant")
    parser.add_argument("--frame", type=Path, default=LMO_FRAME, help="uint16 mm depth PNG")
    args = parser.parse_args()

    depth, frame_name = load_frame(args.frame)
    base_ms = median_ms(lambda: baseline(depth), args.runs)
    rows = []
    for name, options in VARIANTS.items():
        ms = median_ms(lambda: fill_depth(depth, **options), args.runs)
        holes = float((fill_depth(depth, **options) == 0).mean())
        rows.append(dict(variant=name, ms=round(ms, 3), ratio=round(ms / base_ms, 2),
                         holes_left=round(holes, 5), **options))

    print(f"frame: {frame_name}, {depth.shape[1]}x{depth.shape[0]}, "
          f"holes {float((depth == 0).mean()):.2%}")
    print(f"OpenCV threads: {cv2.getNumThreads()}, CPUs: {os.cpu_count()}, "
          f"median of {args.runs} runs")
    print(f"{'variant':34s} {'ms/frame':>9s} {'x baseline':>11s} {'holes left':>11s}")
    print(f"{'baseline (medianBlur + dilate)':34s} {base_ms:9.2f} {1.0:11.2f} {'-':>11s}")
    for row in rows:
        print(f"{row['variant']:34s} {row['ms']:9.2f} {row['ratio']:11.2f} "
              f"{row['holes_left']:11.3%}")
    goal = next(r for r in rows if r["variant"].startswith("multiscale (default"))
    print(f"goal multiscale <= 20 ms: {'met' if goal['ms'] <= 20 else 'NOT met'} "
          f"({goal['ms']:.2f} ms)")
    print(json.dumps(dict(
        benchmark="holefill", frame=frame_name, shape=list(depth.shape), runs=args.runs,
        threads=cv2.getNumThreads(), baseline_ms=round(base_ms, 3), variants=rows,
    )))


if __name__ == "__main__":
    main()
