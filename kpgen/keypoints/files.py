"""FFB6D-compatible keypoint files and the JSON record of a `kpgen select` run.

Files per object NAME (metres, object frame): NAME_N_kps.txt, NAME_fps_N_kps.txt,
NAME_corners.txt, NAME_center.txt, NAME_radius.txt, NAME_keypoints.json and, optionally,
NAME_keypoints.png. All of a run's files appear together or not at all.
"""

import json
from importlib import metadata
from pathlib import Path

import numpy as np

from kpgen import __version__
from kpgen.errors import InputError

FORMAT = "kpgen-keypoints"
FORMAT_VERSION = 1
_VERSIONED = ("numpy", "opencv-contrib-python-headless", "open3d", "pyrender", "trimesh")


def points_text(points: np.ndarray) -> str:
    """(N,3) metres as N lines ``x y z``, each number in the shortest form that reads back as
    the same float64, so that `read_points` returns exactly the points written."""
    return "".join(" ".join(repr(float(c)) for c in p) + "\n" for p in np.atleast_2d(points))


def read_points(path) -> np.ndarray:
    """(N,3) float64 points of a ``x y z`` text file (FFB6D's keypoint and corner files)."""
    path = Path(path)
    try:
        points = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as error:
        raise InputError(f"cannot read points ({error})", path) from None
    if points.shape[1] != 3:
        raise InputError(f"expected 3 numbers per line, found {points.shape[1]}", path)
    return points


def package_versions() -> dict:
    versions = {"kpgen": __version__}
    for name in _VERSIONED:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def build_record(model, selection, report: dict, settings: dict) -> dict:
    """The JSON record of one run: keypoints with their figures, the baseline, settings,
    provenance. No timings, so that the same inputs and seed give the same bytes."""
    held_kp, held_base = report["keypoints"], report["baseline"]
    keypoints = [
        {"xyz": p.tolist(), "score": float(s), "repeatability_selection": float(r),
         "response": float(q), "repeatability_holdout": float(h), "holdout_views_seeing": int(v)}
        for p, s, r, q, h, v in zip(selection.keypoints, selection.scores, selection.repeatability,
                                    selection.responses, held_kp["per_point"], held_kp["seen_views"])
    ]
    baseline = [
        {"xyz": p.tolist(), "repeatability_holdout": float(h), "holdout_views_seeing": int(v)}
        for p, h, v in zip(selection.baseline, held_base["per_point"], held_base["seen_views"])
    ]
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": model.name,
        "mesh": {"path": str(model.path), "sha256": model.mesh_hash, "units": model.units,
                 "scale_to_m": model.scale, "diameter_m": model.diameter},
        "method": "plain-fps-fallback" if selection.fallback else "sift-fps",
        "fallback": selection.fallback,
        "keypoints": keypoints,
        "baseline_fps": baseline,
        "repeatability": {"views": report["views"], "radius_px": report["radius_px"],
                          "keypoints_mean": held_kp["mean"], "baseline_mean": held_base["mean"]},
        "center": model.center.tolist(),
        "radius": model.radius,
        "corners": model.corners.tolist(),
        "candidates": selection.stats,
        "warnings": list(selection.warnings),
        "notes": list(model.notes),
        "settings": settings,
        "versions": package_versions(),
    }


def keypoint_files(name: str, model, selection, record: dict, picture_png: bytes | None = None) -> dict:
    """File name -> bytes of everything one run writes."""
    n = len(selection.keypoints)
    files = {
        f"{name}_{n}_kps.txt": points_text(selection.keypoints),
        f"{name}_fps_{n}_kps.txt": points_text(selection.baseline),
        f"{name}_corners.txt": points_text(model.corners),
        f"{name}_center.txt": points_text(model.center),
        f"{name}_radius.txt": f"{float(model.radius)!r}\n",
        f"{name}_keypoints.json": json.dumps(record, indent=1) + "\n",
    }
    files = {k: v.encode() for k, v in files.items()}
    if picture_png is not None:
        files[f"{name}_keypoints.png"] = picture_png
    return files
