"""The BOP file formats: one ``load_*``/``save_*`` pair per file, the checks they make, and the
box convention that the BOP import (`kpgen.datasets.convert.from_bop`) and export
(`kpgen.datasets.convert.to_bop`) share.

The BOP layout (https://bop.felk.cvut.cz/datasets/, all lengths in millimetres on disk)::

    BOP_DIR/camera.json                   {cx, cy, depth_scale, fx, fy, height, width}
    BOP_DIR/models/obj_XXXXXX.ply         mesh, mm
    BOP_DIR/models/models_info.json       {obj_id: {diameter, min_x.., size_x.., symmetries_*}}
    BOP_DIR/SPLIT/SCENE/rgb/IMAGE.png     (or gray/, or .jpg/.tif)
    BOP_DIR/SPLIT/SCENE/depth/IMAGE.png   uint16, depth_mm = value * depth_scale
    BOP_DIR/SPLIT/SCENE/mask/IMAGE_GT.png, mask_visib/IMAGE_GT.png
    BOP_DIR/SPLIT/SCENE/scene_gt.json     {im_id: [{cam_R_m2c (9, row-major), cam_t_m2c (mm), obj_id}]}
    BOP_DIR/SPLIT/SCENE/scene_camera.json {im_id: {cam_K (9, row-major), depth_scale}}
    BOP_DIR/SPLIT/SCENE/scene_gt_info.json {im_id: [{bbox_obj, bbox_visib, px_count_*, visib_fract}]}

Boxes in BOP files follow the BOP toolkit: ``[x, y, w, h]`` with ``w = x_max - x_min`` and
``h = y_max - y_min`` over the pixels of the mask (a one-pixel mask has ``w = h = 0``),
``[-1, -1, -1, -1]`` for an empty mask. Shards count pixels instead (``w = x_max - x_min + 1``,
as the synthetic scenes write ``bbox_visib``): `shard_box` adds 1 to w and h of BOP boxes.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np

from kpgen.constants import MAX_OBJECT_ID, ROTATION_TOLERANCE
from kpgen.errors import InputError
from kpgen.geometry import mask_extent
from kpgen.io import read_image, write_atomic

__all__ = ["load_scene_gt", "save_scene_gt", "load_scene_camera", "save_scene_camera", "load_scene_gt_info",
           "save_scene_gt_info", "load_models_info", "save_models_info", "load_camera", "save_camera",
           "check_depth_scale", "check_gt_info_entry", "is_symmetric", "bop_bbox", "shard_box", "load_rgb",
           "load_depth_mm", "load_rgbd"]

RGB_FOLDERS = ("rgb", "gray")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff")
SCENE_NAME = re.compile(r"[0-9]{6}")  # BOP scene folders: 000000 .. 999999
BOP_MODEL = re.compile(r"obj_([0-9]{6})")  # BOP model file stems: obj_000001 ...
FLOAT32_MAX = float(np.finfo(np.float32).max)


# =========================================================================== images


def load_rgb(path: Path) -> np.ndarray:
    """(H,W,3) uint8 RGB of a BOP colour image (8 or 16 bit, colour or grey)."""
    image = read_image(path, cv2.IMREAD_UNCHANGED, "colour image")
    if image.dtype == np.uint16:
        image = (image.astype(np.float64) / 257.0).round().astype(np.uint8)
    elif image.dtype != np.uint8:
        raise InputError(f"unsupported colour image type {image.dtype}", path)
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    return np.ascontiguousarray(cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2RGB))


def load_depth_mm(path: Path, scale: float) -> np.ndarray:
    """(H,W) uint16 mm: the image times depth_scale, rounded and clipped."""
    raw = read_image(path, cv2.IMREAD_UNCHANGED, "depth image")
    if raw.ndim != 2:
        raise InputError(f"depth image must have one channel, has shape {raw.shape}", path)
    if scale == 1.0 and raw.dtype == np.uint16:
        return raw
    with np.errstate(over="ignore", invalid="ignore"):
        mm = np.nan_to_num(raw.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0) * scale
        return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)


def load_rgbd(rgb_path: Path, depth_path: Path, depth_scale: float) -> tuple:
    """(rgb (H,W,3) uint8, depth (H,W) uint16 mm) of one BOP frame's images (`load_rgb`,
    `load_depth_mm`); `InputError` naming the image that cannot be decoded or whose size
    differs from the other's."""
    rgb = load_rgb(rgb_path)
    depth = load_depth_mm(depth_path, depth_scale)
    if depth.shape != rgb.shape[:2]:
        raise InputError(f"depth image is {depth.shape[1]}x{depth.shape[0]}, colour image "
                         f"{rgb.shape[1]}x{rgb.shape[0]}", depth_path)
    return rgb, depth


# =========================================================================== JSON files


def read_json(path: Path):
    """The JSON document in ``path``; `InputError` naming it when missing or malformed."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, ValueError, RecursionError) as error:  # UnicodeDecodeError is a ValueError
        reason = error.strerror if isinstance(error, OSError) and error.strerror else str(error)[:200]
        raise InputError(f"cannot read JSON ({reason})", path) from None


def write_json(path: Path, content):
    """``content`` as BOP writes JSON here: indent 1, sorted keys, a final newline."""
    write_atomic(path, (json.dumps(content, indent=1, sort_keys=True) + "\n").encode())


def f32(value) -> float:
    """A float32 as the shortest decimal that reads back as the same float32."""
    return float(str(np.float32(value)))


def _id_table(path: Path, what: str) -> dict:
    """A BOP table keyed by ``what`` id ({"7": value}) with int keys; InputError when malformed."""
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise InputError(f"expected an object keyed by {what} id", path)
    table = {}
    for key, value in doc.items():
        if not re.fullmatch(r"[0-9]{1,9}", key):
            raise InputError(f"key {key!r} is not an {what} id", path)
        table[int(key)] = value
    return table


def _numbers(value, count: int, what: str, path: Path, where: str) -> np.ndarray:
    """``value`` as (count,) float64; `InputError` unless it is ``count`` finite numbers that
    a float32 holds (shards store them as float32)."""
    array = None
    if isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        try:
            array = np.asarray(value, dtype=np.float64).reshape(-1)
        except OverflowError:
            array = None
    if array is None or array.size != count or not np.all(np.abs(array) <= FLOAT32_MAX):
        shown = repr(value)
        raise InputError(f"{where}: {what} must be {count} finite numbers, got "
                         f"{shown[:120] + '...' if len(shown) > 120 else shown}", path)
    return array


# =========================================================================== scene_gt.json


def load_scene_gt(path: Path) -> dict:
    """{im_id: [(obj_id, R (3,3) float64, t (3,) float64 mm), ...]} of a scene_gt.json,
    every entry checked; `InputError` naming the file and the image and instance."""
    path = Path(path)
    table = {}
    for im_id, entries in _id_table(path, "image").items():
        if not isinstance(entries, list):
            raise InputError(f"image {im_id}: expected a list of instances", path)
        table[im_id] = [gt_entry(entry, f"image {im_id}, instance {index}", path)
                        for index, entry in enumerate(entries)]
    return table


def gt_entry(entry, where: str, path: Path) -> tuple:
    """(obj_id, R (3,3), t (3,) mm) of a scene_gt.json entry, checked."""
    if not isinstance(entry, dict) or not {"cam_R_m2c", "cam_t_m2c", "obj_id"} <= set(entry):
        raise InputError(f"{where}: needs cam_R_m2c, cam_t_m2c and obj_id", path)
    obj_id = entry["obj_id"]
    if not isinstance(obj_id, int) or isinstance(obj_id, bool) or not 1 <= obj_id <= MAX_OBJECT_ID:
        raise InputError(f"{where}: obj_id must be an integer in 1..{MAX_OBJECT_ID}, got {obj_id!r}", path)
    R = _numbers(entry["cam_R_m2c"], 9, "cam_R_m2c", path, where).reshape(3, 3)
    off = float(np.abs(R @ R.T - np.eye(3)).max())
    if off > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise InputError(f"{where}: cam_R_m2c is not a rotation matrix (R R^T differs from I by {off:.3g}, "
                         f"det {np.linalg.det(R):.3g})", path)
    t = _numbers(entry["cam_t_m2c"], 3, "cam_t_m2c", path, where)
    return obj_id, R, t


def save_scene_gt(path: Path, scene_gt: dict):
    """Write {im_id: [(obj_id, pose (3,4) float32 metres), ...]} as a scene_gt.json
    (cam_R_m2c as float32 decimals, cam_t_m2c in mm)."""
    write_json(path, {str(im_id): [{"cam_R_m2c": [f32(v) for v in pose[:, :3].reshape(-1)],
                                    "cam_t_m2c": [float(v) * 1000.0 for v in pose[:, 3].astype(np.float64)],
                                    "obj_id": int(obj_id)} for obj_id, pose in instances]
                      for im_id, instances in scene_gt.items()})


# =========================================================================== scene_camera.json


def load_scene_camera(path: Path) -> dict:
    """{im_id: (K (3,3) float64, the entry as read)} of a scene_camera.json, cam_K checked
    (depth_scale is checked by `check_depth_scale` where an image has depth)."""
    path = Path(path)
    return {im_id: (camera_matrix(camera, im_id, path), camera)
            for im_id, camera in _id_table(path, "image").items()}


def camera_matrix(camera, im_id: int, path: Path) -> np.ndarray:
    """K (3,3) float64 of a scene_camera.json entry, checked."""
    if not isinstance(camera, dict) or "cam_K" not in camera:
        raise InputError(f"image {im_id}: no cam_K", path)
    K = _numbers(camera["cam_K"], 9, "cam_K", path, f"image {im_id}").reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and np.array_equal(K[2], [0, 0, 1])):
        raise InputError(f"image {im_id}: cam_K {K.reshape(-1).tolist()} is not a camera matrix "
                         f"[fx, 0, cx, 0, fy, cy, 0, 0, 1] with fx, fy > 0", path)
    return K


def check_depth_scale(camera: dict, im_id: int, path: Path) -> float:
    """The depth_scale (mm per depth image unit) of a scene_camera.json entry, checked."""
    if "depth_scale" not in camera:
        raise InputError(f"image {im_id}: no depth_scale (millimetres per depth image unit, which "
                         f"BOP gives for every image with depth)", path)
    scale = camera["depth_scale"]
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not 0 < scale < 1e6:
        raise InputError(f"image {im_id}: depth_scale must be a positive number (mm per unit), got {scale!r}",
                         path)
    return float(scale)


def save_scene_camera(path: Path, cameras: dict):
    """Write {im_id: K (3,3)} as a scene_camera.json with depth_scale 1.0 (depth in mm)."""
    write_json(path, {str(im_id): {"cam_K": [f32(v) for v in K.reshape(-1)], "depth_scale": 1.0}
                      for im_id, K in cameras.items()})


# =========================================================================== scene_gt_info.json


def load_scene_gt_info(path: Path) -> dict:
    """{im_id: entries as read} of a scene_gt_info.json; check each image's entries with
    `check_gt_info_entry` against its scene_gt.json."""
    return _id_table(Path(path), "image")


def check_gt_info_entry(entry, where: str, path: Path):
    """`InputError` unless ``entry`` has a bbox_visib box and a visib_fract in [0, 1]."""
    if not isinstance(entry, dict) or "visib_fract" not in entry or "bbox_visib" not in entry:
        raise InputError(f"{where}: needs visib_fract and bbox_visib", path)
    box = _numbers(entry["bbox_visib"], 4, "bbox_visib", path, where).round()
    if box.min() < -1 or box.max() >= 2 ** 31 - 1:
        raise InputError(f"{where}: bbox_visib {entry['bbox_visib']} is not a box [x, y, w, h] of pixels", path)
    visib = entry["visib_fract"]
    if not isinstance(visib, (int, float)) or isinstance(visib, bool) or not 0 <= visib <= 1:
        raise InputError(f"{where}: visib_fract must be a fraction in [0, 1], got {visib!r}", path)


def save_scene_gt_info(path: Path, scene_gt_info: dict):
    """Write {im_id: [{bbox_obj, bbox_visib, px_count_*, visib_fract}, ...]} as a scene_gt_info.json."""
    write_json(path, {str(im_id): entries for im_id, entries in scene_gt_info.items()})


# =========================================================================== models_info.json


def load_models_info(path: Path) -> dict:
    """{obj_id: info dict} of a models_info.json ({} when there is none; an entry that is no
    object reads as {})."""
    path = Path(path)
    if not path.is_file():
        return {}
    return {k: v if isinstance(v, dict) else {} for k, v in _id_table(path, "object").items()}


def save_models_info(path: Path, models_info: dict):
    """Write {obj_id: info dict} as a models_info.json."""
    write_json(path, {str(obj_id): info for obj_id, info in models_info.items()})


def is_symmetric(info: dict) -> bool:
    """Whether a models_info.json entry gives the object symmetries (or kpgen's own flag)."""
    return bool(info.get("symmetries_discrete") or info.get("symmetries_continuous")
                or info.get("kpgen_symmetric"))


# =========================================================================== camera.json


def load_camera(path: Path) -> dict:
    """{"K": (3,3) float64, "width", "height", "depth_scale"} of a dataset's camera.json."""
    doc = read_json(Path(path))
    try:
        K = np.array([[doc["fx"], 0.0, doc["cx"]], [0.0, doc["fy"], doc["cy"]], [0.0, 0.0, 1.0]])
        return {"K": K, "width": int(doc["width"]), "height": int(doc["height"]),
                "depth_scale": float(doc.get("depth_scale", 1.0))}
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(f"not a BOP camera file ({error!r})", path) from None


def save_camera(path: Path, K: np.ndarray, width: int, height: int):
    """Write a camera.json for images of ``width`` x ``height`` taken with ``K``, depth in mm."""
    write_json(path, {"cx": f32(K[0, 2]), "cy": f32(K[1, 2]), "depth_scale": 1.0, "fx": f32(K[0, 0]),
                      "fy": f32(K[1, 1]), "height": height, "width": width})


# =========================================================================== boxes, silhouettes


def bop_bbox(mask: np.ndarray) -> list:
    """[x, y, w, h] of a boolean (H,W) mask as the BOP toolkit writes it (w = x_max - x_min),
    or [-1, -1, -1, -1] when the mask is empty."""
    extent = mask_extent(mask)
    if extent is None:
        return [-1, -1, -1, -1]
    x0, y0, x1, y1 = extent
    return [x0, y0, x1 - x0, y1 - y0]


def shard_box(bop_box) -> list:
    """A BOP box (w = x_max - x_min) as shards hold it: w and h count pixels
    (x_max - x_min + 1, as `kpgen.datasets.synth.scene` writes them); [-1, -1, -1, -1] stays."""
    x, y, w, h = (int(v) for v in bop_box)
    return [x, y, w, h] if w < 0 or h < 0 else [x, y, w + 1, h + 1]
