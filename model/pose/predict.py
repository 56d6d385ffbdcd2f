"""`kpgen predict`: poses of the library's objects in one RGB-D image, and an overlay picture.

The frame goes through the same `kpgen.model.pose.estimator.PoseEstimator` as ``kpgen eval``, and
its depth is prepared as ``kpgen shards from-bop`` stores a frame (whole millimetres, holes
filled by IP-Basic and kept on the shards' 1 mm grid), so that a frame gives the same poses
here as in an evaluation of a dataset imported from it. Everything comes from the checkpoint
(weights, object records with their model points): no mesh file is read.

poses.json and overlay.png appear together or not at all (`write_all_or_nothing`)."""

import json

import cv2
import numpy as np

from kpgen.datasets.store.shards import MAX_DEPTH_MM, depth_to_mm, mm_to_depth
from kpgen.datasets.synth.holefill import fill_depth
from kpgen.errors import InputError
from kpgen.geometry import intrinsics, project, to_homogeneous
from kpgen.io import encode_image, prepare_output_dir, read_image, write_all_or_nothing
from kpgen.model.pose.estimator import EstimatorOptions, PoseEstimator


def read_rgbd(rgb_path, depth_path, depth_scale: float):
    """(rgb (H,W,3) uint8, depth (H,W) uint16 mm) with clear errors for wrong files.
    ``depth_scale``: millimetres per unit of the depth image; the depth is rounded to whole
    millimetres and clipped, as ``kpgen shards from-bop`` reads a BOP depth image."""
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"--depth-scale must be a positive number of millimetres per depth unit, "
                         f"got {depth_scale}")
    rgb = read_image(rgb_path, cv2.IMREAD_COLOR, "colour image")
    raw = read_image(depth_path, cv2.IMREAD_UNCHANGED, "depth image")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        channels = "one channel" if raw.ndim == 2 else f"{raw.shape[2]} channels"
        to_uint16 = " (save depth as uint16 millimetres, or in other units with --depth-scale)"
        hint = {np.dtype(np.uint8): " (8 bits cannot hold depth: save it as 16-bit)",
                np.dtype(np.float32): to_uint16, np.dtype(np.float64): to_uint16}
        raise InputError(f"expected a single-channel uint16 depth image (PNG or TIFF), got {raw.dtype} with "
                         f"{channels}{hint.get(raw.dtype, '') if raw.ndim == 2 else ''}", depth_path)
    if raw.shape != rgb.shape[:2]:
        raise InputError(f"depth is {raw.shape[1]}x{raw.shape[0]} but the colour image is "
                         f"{rgb.shape[1]}x{rgb.shape[0]}", depth_path)
    if rgb.shape[0] % 8 or rgb.shape[1] % 8:
        raise InputError(f"image size {rgb.shape[1]}x{rgb.shape[0]} must be a multiple of 8 (crop or pad it)",
                         rgb_path)
    depth = raw if depth_scale == 1.0 else np.clip(np.rint(raw * float(depth_scale)), 0, MAX_DEPTH_MM).astype(
        np.uint16)
    if not depth.any():
        raise InputError("depth image has no valid pixels", depth_path)
    return cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB), depth


def filled_depth(depth_mm: np.ndarray) -> np.ndarray:
    """(H,W) float32 m: the hole-filled depth of a (H,W) uint16 mm sensor depth as the network
    reads it from a dataset: IP-Basic (`fill_depth`, in metres) stored in whole millimetres, as
    ``kpgen shards from-bop`` stores it, then read as the input pipeline reads it."""
    return mm_to_depth(depth_to_mm(fill_depth(mm_to_depth(depth_mm))))


def parse_K(text: str) -> np.ndarray:
    """--K "fx,fy,cx,cy" (pixels) -> K (3,3) float64; `InputError` unless four finite numbers
    with positive focal lengths."""
    values = text.split(",")
    try:
        fx, fy, cx, cy = (float(v) for v in values)
    except ValueError:
        got = f"{len(values)} values" if len(values) != 4 else "a value that is not a number"
        raise InputError(f"--K must be fx,fy,cx,cy (four numbers), got {got}: {text!r}") from None
    if not np.isfinite([fx, fy, cx, cy]).all() or fx <= 0 or fy <= 0:
        raise InputError(f"--K needs finite numbers and positive focal lengths fx, fy, got {text!r}")
    return intrinsics(fx, fy, cx, cy)


def predict(checkpoint, rgb_path, depth_path, K: np.ndarray, out_dir, depth_scale: float,
            options: EstimatorOptions = EstimatorOptions()) -> list:
    """Estimate the poses in one frame; writes poses.json and overlay.png; the poses as dicts."""
    estimator = PoseEstimator.from_checkpoint(checkpoint, options)
    rgb, depth = read_rgbd(rgb_path, depth_path, depth_scale)
    estimates = estimator.estimate(rgb, filled_depth(depth), K, depth_path)
    objects = estimator.objects
    poses = [{"obj_id": e.obj_id, "name": objects[e.obj_id].name, "R": e.R.tolist(), "t": e.t.tolist(),
              "score": e.score} for e in estimates]
    picture = overlay(rgb, K, estimates, objects)
    write_all_or_nothing(prepare_output_dir(out_dir), {"poses.json": (json.dumps(poses, indent=1) + "\n").encode(),
                                   "overlay.png": encode_image("overlay.png", picture[..., ::-1])}, "predictions")
    return poses


def overlay(rgb: np.ndarray, K: np.ndarray, estimates, objects: dict) -> np.ndarray:
    """(H,W,3) RGB: each estimate's outline (the convex hull of its model points projected at its
    pose), keypoints and name; ``objects``: id -> `ObjectRecord` with model points."""
    image = np.ascontiguousarray(rgb.copy())
    for k, e in enumerate(estimates):
        color = tuple(int(c) for c in cv2.cvtColor(np.uint8([[[k * 47 % 180, 220, 255]]]), cv2.COLOR_HSV2RGB)[0, 0])
        record = objects[e.obj_id]
        pose = to_homogeneous(e.R, e.t)
        uv, z = project(K, pose, record.model_points())
        front = np.clip(uv[(z > 0) & np.isfinite(uv).all(1)], -1e5, 1e5)  # int32 for OpenCV
        if len(front) >= 3:
            hull = cv2.convexHull(np.round(front).astype(np.int32))
            cv2.polylines(image, [hull], True, color, 2, cv2.LINE_AA)
            x, y, _, _ = cv2.boundingRect(hull)
            cv2.putText(image, record.name, (x, max(12, y - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1,
                        cv2.LINE_AA)
        keypoints, _ = project(K, pose, record.keypoints)
        for u, v in keypoints[np.isfinite(keypoints).all(1)]:
            cv2.circle(image, (int(round(u)), int(round(v))), 3, color, -1, cv2.LINE_AA)
    return image
