"""`kpgen predict`: poses of the library's objects in one RGB-D image, and an overlay picture."""

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from kpgen.errors import InputError
from kpgen.geometry import intrinsics, project, to_homogeneous
from kpgen.datasets.holefill import fill_depth
from kpgen.datasets.shards import Sample, depth_to_mm
from kpgen.model.estimate import estimate_poses


def read_rgbd(rgb_path, depth_path, depth_scale: float):
    """(rgb (H,W,3) uint8, depth (H,W) float32 m) with clear errors for wrong files."""
    rgb = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
    if rgb is None:
        raise InputError("cannot read colour image", rgb_path)
    raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError("cannot read depth image", depth_path)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise InputError(f"expected a single-channel uint16 depth PNG, got {raw.dtype} with shape {raw.shape}",
                         depth_path)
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
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--K must be fx,fy,cx,cy (four numbers), got {text!r}") from None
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
    net, config = network_from_checkpoint(ck)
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
    models = object_models(ck["objects"])
    estimates = estimate_poses(item["points"][:, :3], out["seg"][0], out["center_offset"][0],
                               out["keypoint_offset"][0], keypoint_table(models), min_points=min_instance_points(config))
    poses = [{"obj_id": e.obj_id, "name": models[e.obj_id]["name"], "R": e.R.tolist(), "t": e.t.tolist(),
              "score": e.score} for e in estimates]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "poses.json").write_text(json.dumps(poses, indent=1) + "\n")
    picture = overlay(rgb, K, estimates, models, renderer)
    cv2.imwrite(str(out_dir / "overlay.png"), picture[..., ::-1])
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
