"""Real sensor depth against kpgen's simulated sensor, on the same ground-truth scenes.

Imports the real frames of ``shared/assets`` (LM-O frame 3, Kinect, via ``from_bop``; the five
ycbv_mini frames, Asus Xtion, via ``from_ycbv``) into a temporary folder, renders each frame's
exact depth at its ground-truth poses, and measures (`kpgen.datasets.analysis.sensor_fit`) on the
modelled objects' pixels: noise (robust std of real - rendered) by distance, the missing share
by distance to a rendered depth edge, and interior hole sizes. The same statistics of simulated
depth (the sensor applied to the exact depth of the same frames, seeded) come beside them:
the previous structured-light default, the current default, and the model `fit_dataset`
fits to the frames. Prints a table per dataset, writes a PNG plot (``--plot``), and ends with
ONE JSON line.

    python benchmarks/bench_sensor.py [--plot sensor_stats.png] [--seed 0]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from kpgen.datasets.analysis.sensor_fit import (MAX_EDGE_PX, comparison_table, edge_profile, fit_dataset, noise_table,
                                                sensor_stats, sensor_summary)
from kpgen.datasets.convert.from_bop import from_bop
from kpgen.datasets.convert.from_ycbv import from_ycbv
from kpgen.datasets.synth.sensor import SensorModel
from kpgen.render.renderer import shared_renderer

ASSETS = Path(__file__).resolve().parent.parent.parent / "shared" / "assets"
REFERENCE = ASSETS / "ffb6d_reference"
LMO_NAMES = {1: "ape", 5: "can", 9: "duck"}
# The structured-light defaults before this benchmark tuned them (issue 13).
PREVIOUS = dict(sigma_base_m=0.0005, sigma_quadratic=0.0015, edge_dropout=0.5, edge_width_px=2, hole_fraction=0.02, hole_size_px=12.0)
COLOURS = {"real": (0, 0, 0), "previous default": (40, 40, 220), "default": (220, 120, 0), "fitted": (0, 160, 0)}


def import_real(root: Path, renderer) -> dict:
    """{name: dataset folder} of the shared real frames imported under ``root``."""
    keypoints = root / "kps"
    keypoints.mkdir()
    for obj_id, name in LMO_NAMES.items():  # the official files: no SIFT-FPS run needed
        (keypoints / f"obj_{obj_id:06d}_8_kps.txt").symlink_to(REFERENCE / f"{name}_8_kps.txt")
    from_bop(ASSETS / "bop_lmo_mini", "test", root / "lmo", renderer, keypoints_dir=keypoints)
    from_ycbv(ASSETS / "ycbv_mini", root / "ycbv", renderer)
    return {"lmo (Kinect)": root / "lmo", "ycbv (Xtion)": root / "ycbv"}


def plot(results: dict, path: Path, size: int = 360):
    """Per dataset a row: noise (mm) vs depth, missing share vs edge distance; one line per column."""
    rows = []
    for name, columns in results.items():
        panels = [_panel(f"{name}: noise clipped std mm vs z m",
                         {k: [(r["z_mean"], r["clipped_std_mm"]) for r in noise_table(s) if r["pixels"] >= 200]
                          for k, s in columns.items()}, size, (0.8, 1.2), (0, 5)),
                  _panel(f"{name}: missing share vs edge px",
                         {k: list(enumerate(edge_profile(s)[:-1], 1)) for k, s in columns.items()}, size,
                         (1, MAX_EDGE_PX), (0, 0.6))]
        rows.append(np.hstack(panels))
    image = np.vstack(rows)
    for k, (label, colour) in enumerate(COLOURS.items()):
        cv2.putText(image, label, (10 + 150 * k, image.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
    cv2.imwrite(str(path), image)


def _panel(title, lines: dict, size, xr, yr) -> np.ndarray:
    """A white ``size`` square with axes ranges xr, yr, a title and one polyline per entry."""
    img = np.full((size, size, 3), 255, np.uint8)
    margin = 40
    to_px = lambda x, y: (int(margin + (x - xr[0]) / (xr[1] - xr[0]) * (size - 2 * margin)),  # noqa: E731
                          int(size - margin - (y - yr[0]) / (yr[1] - yr[0]) * (size - 2 * margin)))
    cv2.rectangle(img, to_px(xr[0], yr[0]), to_px(xr[1], yr[1]), (160, 160, 160), 1)
    for x, y in ((xr[0], yr[0]), (xr[1], yr[0])):
        cv2.putText(img, f"{x:g}", (to_px(x, y)[0] - 8, size - margin + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 0, 1)
    for y in (yr[0], yr[1]):
        cv2.putText(img, f"{y:g}", (4, to_px(xr[0], y)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 0, 1)
    cv2.putText(img, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.42, 0, 1)
    for label, points in lines.items():
        points = [to_px(x, y) for x, y in points if np.isfinite(y)]
        if points:
            cv2.polylines(img, [np.array(points, np.int32)], False, COLOURS[label], 2)
            for p in points:
                cv2.circle(img, p, 3, COLOURS[label], -1)
    return img


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plot", type=Path, default=Path("sensor_stats.png"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    renderer = shared_renderer()
    previous = dataclasses.replace(SensorModel.structured_light(), **PREVIOUS)
    results, record = {}, {"seed": args.seed}
    with tempfile.TemporaryDirectory() as tmp:
        for name, folder in import_real(Path(tmp), renderer).items():
            real, old = sensor_stats(folder, renderer, previous, args.seed)
            _, new = sensor_stats(folder, renderer, SensorModel.structured_light(), args.seed)
            fitted, _, fit_sim = fit_dataset(folder, renderer, seed=args.seed)
            results[name] = {"real": real, "previous default": old, "default": new, "fitted": fit_sim}
            print(f"== {name}")
            print(comparison_table(results[name]))
            fit = {k: getattr(fitted, k) for k in ("sigma_base_m", "sigma_quadratic", "edge_width_px", "edge_dropout",
                                                   "hole_fraction", "hole_size_px")}
            print("fitted:", json.dumps(fit))
            record[name] = {"fitted": fit, **{k: sensor_summary(v) for k, v in results[name].items()}}
    plot(results, args.plot)
    print(f"plot: {args.plot}", file=sys.stderr)
    print(json.dumps(record))


if __name__ == "__main__":
    main()
