"""`kpgen predict`: poses of the library's objects in one RGB-D image, and an overlay picture.

poses.json and overlay.png appear together or not at all (`staged_outputs`)."""

import json

import cv2
import numpy as np
import torch

from kpgen.errors import InputError
from kpgen.geometry import intrinsics, project, to_homogeneous
from kpgen.datasets.holefill import fill_depth
from kpgen.datasets.shards import Sample, depth_to_mm
from kpgen.model.checkpoint import staged_outputs
from kpgen.model.estimate import estimate_poses


def read_rgbd(rgb_path, depth_path, depth_scale: float):
    """(rgb (H,W,3) uint8, depth (H,W) float32 m) with clear errors for wrong files.
    ``depth_scale``: millimetres per unit of the depth image."""
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"--depth-scale must be a positive number of millimetres per depth unit, "
                         f"got {depth_scale}")
    rgb = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
    if rgb is None:
        raise InputError("cannot read colour image", rgb_path)
    raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError("cannot read depth image", depth_path)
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
    depth = raw.astype(np.float32) * np.float32(depth_scale / 1000.0)
    if not (depth > 0).any():
        raise InputError("depth image has no valid pixels", depth_path)
    return cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB), depth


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


def predict(checkpoint, rgb_path, depth_path, K: np.ndarray, out_dir, depth_scale: float = 1.0,
            renderer=None) -> list:
    """Estimate the poses in one frame; writes poses.json and overlay.png; the poses as dicts."""
    from kpgen.datasets.ffb6d_input import build_inputs, collate
    from kpgen.model.checkpoint import load_checkpoint
    from kpgen.model.evaluate import keypoint_table, min_instance_points, object_models
    from kpgen.model.inputs import FFB6DInputs, pipeline_config
    from kpgen.model.train import network_from_checkpoint

    ck = load_checkpoint(checkpoint)
    rgb, depth = read_rgbd(rgb_path, depth_path, depth_scale)
    try:
        models = object_models(ck["objects"])
    except InputError as error:
        raise InputError(f"cannot load the object library it was trained for: {error}", checkpoint) from None
    net, config = network_from_checkpoint(ck, checkpoint)
    net.eval()
    filled = fill_depth(depth)
    empty = np.zeros(0)
    sample = Sample(rgb=rgb, depth=depth_to_mm(depth), depth_filled=depth_to_mm(filled),
                    instance=np.zeros(depth.shape, np.uint8), K=K.astype(np.float32),
                    obj_id=empty.astype(np.int16), pose=np.zeros((0, 3, 4), np.float32),
                    visib_fract=empty.astype(np.float32), bbox_visib=np.zeros((0, 4), np.int32))
    try:
        item = build_inputs(sample, ck["objects"], pipeline_config(config), rng=0, name=str(depth_path))
    except ValueError as error:
        raise InputError(str(error), depth_path) from None
    with torch.no_grad():
        out = net(FFB6DInputs.from_batch(collate([item])))
    estimates = estimate_poses(item["points"][:, :3], out["seg"][0], out["center_offset"][0],
                               out["keypoint_offset"][0], keypoint_table(models), min_points=min_instance_points(config))
    poses = [{"obj_id": e.obj_id, "name": models[e.obj_id]["name"], "R": e.R.tolist(), "t": e.t.tolist(),
              "score": e.score} for e in estimates]
    picture = overlay(rgb, K, estimates, models, renderer)
    with staged_outputs(out_dir, "predictions") as stage:
        (stage / "poses.json").write_text(json.dumps(poses, indent=1) + "\n")
        if not cv2.imwrite(str(stage / "overlay.png"), picture[..., ::-1]):
            raise OSError(f"cannot write {stage / 'overlay.png'}")
    return poses


def overlay(rgb: np.ndarray, K: np.ndarray, estimates, models: dict, renderer=None) -> np.ndarray:
    """(H,W,3) RGB: each estimate's outline (the model rendered at its pose) and keypoints."""
    from kpgen.render.renderer import shared_renderer

    renderer = renderer or shared_renderer()
    image = np.ascontiguousarray(rgb.copy())
    h, w = rgb.shape[:2]
    for k, e in enumerate(estimates):
        color = tuple(int(c) for c in cv2.cvtColor(np.uint8([[[k * 47 % 180, 220, 255]]]), cv2.COLOR_HSV2RGB)[0, 0])
        pose = to_homogeneous(e.R, e.t)
        ids, _ = renderer.render_masks([(models[e.obj_id]["model"], pose)], K, w, h)
        contours, _ = cv2.findContours((ids > 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(image, contours, -1, color, 2, cv2.LINE_AA)
        uv, _ = project(K, pose, models[e.obj_id]["keypoints"])
        for u, v in uv:
            cv2.circle(image, (int(round(u)), int(round(v))), 3, color, -1, cv2.LINE_AA)
        if contours:
            x, y, _, _ = cv2.boundingRect(np.vstack(contours))
            cv2.putText(image, models[e.obj_id]["name"], (x, max(12, y - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        color, 1, cv2.LINE_AA)
    return image
