"""BOP datasets in and out: real (or other people's synthetic) frames as kpgen shards, and
kpgen shards as a BOP folder that the BOP toolkit reads.

The BOP layout (https://bop.felk.cvut.cz/datasets/, all lengths in millimetres on disk)::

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
as the synthetic scenes write ``bbox_visib``): `from_bop` adds 1 to w and h of BOP boxes. Visibility follows the toolkit's "bop19" rule: a pixel of an object's
rendered silhouette is visible where the sensor has no reading or where the rendered surface
lies at most a tolerance behind the reading (one-sided: a reading farther than the object
means nothing stands in front of it).
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kpgen.errors import InputError
from kpgen.io import encode_image, os_reason, read_image
from kpgen.signals import raise_pending_stop, signals_held
from kpgen.datasets.holefill import fill_depth
from kpgen.render.silhouette import mask_extent, silhouette
from kpgen.datasets.shards import (
    FORMAT, FORMAT_VERSION, MANIFEST, Dataset, Sample, depth_to_mm, mm_to_depth, read_manifest,
    ShardWriter, sha256_file, shard_name, write_manifest,
)

__all__ = ["from_bop", "scan_split", "read_frame", "frame_sample", "export_bop", "bop_bbox", "shard_box",
           "write_model_ply", "VISIB_TOLERANCE_MM"]

RGB_FOLDERS = ("rgb", "gray")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff")
VISIB_TOLERANCE_MM = 20.0  # a rendered pixel is visible unless a reading lies this much in front
MAX_INSTANCES = 255  # the instance map is uint8
UNCOLOURED_GREY = 178  # the renderer's colour (0.7) for meshes without appearance
SCENE_NAME = re.compile(r"[0-9]{6}")  # BOP scene folders: 000000 .. 999999
FLOAT32_MAX = float(np.finfo(np.float32).max)
ROTATION_TOLERANCE = 0.02  # most |R R^T - I| of a cam_R_m2c (BOP files round to about 1e-3)


def _stop_signals_first(function):
    """A stop signal (SIGINT, SIGTERM) that arrived during ``function`` is what it raises, also
    where the signal surfaced as another error: an extension module being imported turns it
    into an ImportError, a ctypes call (PyOpenGL's) into an ArgumentError."""

    @functools.wraps(function)
    def stopped_first(*args, **kwargs):
        try:
            return function(*args, **kwargs)
        except BaseException:
            raise_pending_stop()
            raise

    return stopped_first


# =========================================================================== import


@dataclass
class _Frame:
    scene: int
    image: int
    rgb: Path
    depth: Path
    camera: dict
    gt: list  # [(gt index, obj_id, R (3,3) float64, t (3,) float64 mm)]
    gt_info: list | None
    mask_visib: Path | None  # the scene's mask_visib folder, when it has one
    size: tuple | None = None  # (height, width), from the colour image's header


@dataclass
class SplitScan:
    """What `scan_split` found: the frames to convert (scene, then image order), the scene
    ids, the mask source per scene ("mask_visib" or "rendered"), the frames skipped
    ("SCENE/IMAGE"), the object ids with a model file (``present``: id -> PLY path) and
    without (``missing``), which of those present are symmetric (models_info.json's
    symmetries) and one note per skipped frame and per missing model."""

    scene_ids: list
    frames: list
    masks: dict
    skipped: list
    present: dict
    missing: list
    symmetric: dict
    notes: list


def scan_split(bop_dir, split: str, scenes=None) -> SplitScan:
    """Read and check everything of a BOP split that `from_bop` needs before it converts a
    frame: the scene folders, their JSON tables, models_info.json, which frames have colour
    and depth images (and the colour images' headers), which objects have models, and that
    every mask of a kept instance is there. Decodes no image. `InputError` naming the file or
    folder on anything missing or malformed, so that a conversion fails before it writes
    anything."""
    bop_dir = Path(bop_dir).absolute()
    if not bop_dir.is_dir():
        raise InputError("no such BOP dataset folder", bop_dir)
    split_dir = bop_dir / split
    if not split_dir.is_dir():
        found = sorted(p.name for p in bop_dir.iterdir() if p.is_dir() and p.name not in ("models",))
        raise InputError(f"no split {split!r} in this BOP folder (it has: {', '.join(found) or 'none'})",
                         split_dir)
    scene_ids = _scene_ids(split_dir, scenes)
    notes, skipped, frames, masks = [], [], [], {}
    for scene in scene_ids:
        scene_frames, scene_skipped, scene_masks = _scene_frames(split_dir / f"{scene:06d}", scene)
        frames += scene_frames
        masks[scene] = scene_masks
        for name, why in scene_skipped:
            skipped.append(name)
            notes.append(f"frame {name} skipped: {why}")
    if not frames:
        first = f"; frame {notes[0][6:]}" if notes else ""
        raise InputError(f"no frame of the split has both a colour and a depth image{first}", split_dir)

    models_dir = bop_dir / "models"
    info = _models_info(models_dir)
    present, missing = {}, []
    for frame in frames:
        for _, obj_id, _, _ in frame.gt:
            if obj_id in present or obj_id in missing:
                continue
            mesh = models_dir / f"obj_{obj_id:06d}.ply"
            if mesh.is_file():
                present[obj_id] = mesh
            else:
                missing.append(obj_id)
    missing.sort()
    if missing and not present:
        raise InputError(f"no object of the split's frames has a model here (none of "
                         f"{', '.join(f'obj_{i:06d}.ply' for i in missing[:5])}{', ...' if len(missing) > 5 else ''})",
                         models_dir)
    for obj_id in missing:
        notes.append(f"object {obj_id} has no model ({models_dir / f'obj_{obj_id:06d}.ply'}); "
                     f"its instances are dropped")
    for frame in frames:  # masks of the kept instances, so that none is found missing mid-way
        if frame.mask_visib is None:
            continue
        for index, obj_id, _, _ in frame.gt:
            path = frame.mask_visib / f"{frame.image:06d}_{index:06d}.png"
            if obj_id in present and not path.is_file():
                raise InputError(f"mask of image {frame.image} instance {index} is missing (the scene has a "
                                 f"mask_visib folder, so every instance needs its mask)", path)
    for frame in frames:
        frame.size = _image_size(frame.rgb)
    symmetric = {i: _is_symmetric(info.get(i, {})) for i in sorted(present)}
    return SplitScan(scene_ids, frames, masks, skipped, dict(sorted(present.items())), missing, symmetric, notes)


@_stop_signals_first
def from_bop(bop_dir, split: str, out_dir, scenes=None, shard_size: int = 500, n_keypoints: int = 8,
             renderer=None, progress=None, visib_tolerance_mm: float = VISIB_TOLERANCE_MM) -> dict:
    """Convert the BOP scenes of ``split`` into a kpgen dataset (shards + manifest) in ``out_dir``.

    Args:
        bop_dir: the BOP dataset folder (holding ``models/`` and ``SPLIT/``).
        split: the split folder name ("test", "train_pbr", "train_real", "test_primesense", ...).
        out_dir: the dataset folder to write; created when absent. A folder that already holds
            this very conversion (same source and settings) is resumed: its listed shards are
            kept, the rest written; any other non-empty folder is refused.
        scenes: scene ids (ints) to convert; all scene folders of the split when None.
        shard_size: most samples per shard (a shard also ends where the image size changes).
        n_keypoints: keypoints per object for the manifest's library (``kpgen select`` files
            next to the mesh are used when present, else SIFT-FPS runs, a few seconds an object).
        renderer: a `kpgen.render.Renderer` to use; one is made (and closed) when needed.
        progress: called as ``progress(done, total)`` after each frame (frames of this run).
        visib_tolerance_mm: the visibility tolerance of rendered instance masks.

    Per frame (sorted scene id, then image id): ``pose`` (M,3,4) float32 metres
    (``R = cam_R_m2c``, ``t = cam_t_m2c / 1000``), ``K`` float32, ``depth`` uint16 mm
    (``png * depth_scale``, rounded, clipped to 0..65535), ``depth_filled`` (IP-Basic
    `fill_depth` with its defaults), ``rgb`` (grey images replicated to three channels),
    ``obj_id``, ``visib_fract`` and ``bbox_visib`` from ``scene_gt_info.json`` when the scene has
    one (else computed from the instance map and the instance rendered alone, the whole
    silhouette counted as BOP does), ``seed`` -1. ``bbox_visib`` is converted to the shard
    convention (`shard_box`: w, h + 1).
    The instance map comes from ``mask_visib/`` when the scene has it; otherwise the
    instances with models are rendered together at their GT poses and a pixel stays with its
    instance only where the sensor depth is missing or the rendered surface lies at most
    ``visib_tolerance_mm`` behind the reading (so occluders without a model cut the masks).

    Instances whose ``models/obj_XXXXXX.ply`` is missing are dropped (one note per object
    id); frames without a depth (or colour) image are skipped with a note each.

    Returns a summary: out_dir, samples, shards, shards_written, shards_resumed, scenes,
    objects (ids in the library), frames_skipped ("SCENE/IMAGE"), instances_dropped (in the
    frames this run converted), masks
    ("mask_visib" or "rendered" per scene id) and notes.

    Raises `InputError` naming the file or folder on a missing folder, split, scene, table,
    depth_scale or mask, on malformed JSON, on undecodable images and on images that do not
    match their tables; everything but the images is checked (`scan_split`) before anything
    is written. A conversion that fails or is interrupted keeps only its complete, listed
    shards (none: the folder is left as it was found), and the same call again continues.
    """
    bop_dir = Path(bop_dir).absolute()
    out_dir = Path(out_dir).absolute()
    if shard_size < 1:
        raise InputError(f"shard_size must be at least 1, got {shard_size}")
    scan = scan_split(bop_dir, split, scenes)
    # Imported once the input is known to be sound (they take a second): meshes, SIFT-FPS, renderer;
    # not broken off by a stop signal (an interrupted import of open3d makes the process exit 1).
    with signals_held():
        from kpgen.datasets.library import LibraryObject, library_entries
        from kpgen.mesh import load_model
        from kpgen.render.renderer import shared_renderer

    frames, notes = scan.frames, list(scan.notes)
    library = [LibraryObject(i, f"obj_{i:06d}", mesh, units="mm", symmetric=scan.symmetric[i])
               for i, mesh in scan.present.items()]
    plan = _shard_plan(frames, shard_size, scan.present)

    base = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "seed": None,
        "source": {"bop_dir": str(bop_dir), "split": split, "scenes": scan.scene_ids},
        "settings": {"kind": "bop", "shard_size": shard_size, "n_keypoints": n_keypoints,
                     "visib_tolerance_mm": float(visib_tolerance_mm),
                     "depth_filled": "kpgen.datasets.holefill.fill_depth defaults"},
    }
    old = _previous_run(out_dir, base)  # before the (slow) library, so a wrong folder fails fast
    renderer = renderer or shared_renderer()
    base["objects"] = library_entries(library, n_keypoints, renderer) if library else []
    models = {o.id: load_model(o.mesh, units="mm", name=o.name) for o in library}
    done = _resumable_shards(out_dir, old, base["objects"], notes)
    shards, dropped = list(done), 0
    write_manifest(out_dir, dict(base, shards=done))
    try:
        finished = sum(len(chunk) for chunk, _, _ in plan[:len(done)])
        for chunk, max_instances, (height, width) in plan[len(done):]:
            writer = None
            try:
                writer = ShardWriter(out_dir / shard_name(len(shards)), len(chunk), height, width, max_instances)
                for position, frame in enumerate(chunk):
                    raise_pending_stop()  # a stop signal that landed in a finaliser was swallowed there
                    sample, lost = frame_sample(frame, models, renderer, visib_tolerance_mm)
                    if sample.rgb.shape[:2] != (height, width):
                        raise InputError(f"image is {sample.rgb.shape[1]}x{sample.rgb.shape[0]}, its header "
                                         f"said {width}x{height}", frame.rgb)
                    dropped += lost
                    writer.write(position, sample)
                    finished += 1
                    if progress is not None:
                        progress(finished, len(frames))
                raise_pending_stop()
            except BaseException:
                if writer is not None:
                    writer.abort()
                raise
            shards.append(writer.close())
            write_manifest(out_dir, dict(base, shards=shards))
    except BaseException:
        if old is None and not any(out_dir.glob("shard-*.h5")):  # no shard complete: leave the folder as found
            (out_dir / MANIFEST).unlink(missing_ok=True)
        raise
    if done:
        notes.append(f"resumed: {len(done)} shard(s) already listed in {out_dir / MANIFEST} were kept")
    return {
        "out_dir": str(out_dir), "samples": sum(s["samples"] for s in shards), "shards": len(shards),
        "shards_written": len(shards) - len(done), "shards_resumed": len(done), "scenes": scan.scene_ids,
        "objects": sorted(scan.present), "frames_skipped": scan.skipped, "instances_dropped": dropped,
        "masks": scan.masks, "notes": notes,
    }


def _previous_run(out_dir: Path, base: dict) -> dict | None:
    """The manifest of an earlier run of this conversion in ``out_dir``, None for a new or
    empty folder (created); `InputError` for a folder holding anything else."""
    if (out_dir / MANIFEST).is_file():
        old = read_manifest(out_dir)
        if old.get("source") != base["source"] or old.get("settings") != base["settings"]:
            raise InputError("folder holds another dataset (different source or settings); "
                             "choose an empty or new folder", out_dir)
        return old
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError("output path exists and is not a folder", out_dir)
        leftovers = [p for p in out_dir.iterdir() if not p.name.endswith(".tmp") and p.name != "manifest.lock"]
        if leftovers:
            raise InputError("output folder is not empty and holds no kpgen dataset", out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"cannot create output folder ({error.strerror or error})", out_dir) from None
    return None


def _resumable_shards(out_dir: Path, old: dict | None, objects: list, notes: list) -> list:
    """The shard entries of the earlier run that can be kept: the first ones listed, in
    order, whose files are there with the listed checksum (from the first missing or
    damaged one on, the shards are written again, said in ``notes``)."""
    if old is None:
        return []
    if [(o.get("id"), o.get("mesh_sha256")) for o in old.get("objects", [])] != [
            (o["id"], o["mesh_sha256"]) for o in objects]:
        raise InputError("folder holds a conversion with other object models; choose an empty or new folder",
                         out_dir)
    done = []
    for k, entry in enumerate(old.get("shards", [])):
        path = out_dir / entry["file"]
        if entry["file"] != shard_name(k) or not path.is_file():
            break
        if sha256_file(path) != entry["sha256"]:
            notes.append(f"{path} was damaged since it was written: it and the shards after it are written again")
            break
        done.append(entry)
    return done


def _listing(names: list, most: int = 5) -> str:
    names = sorted(names)
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def _scene_ids(split_dir: Path, scenes) -> list:
    if scenes is None:
        entries = sorted(split_dir.iterdir())
        ids = sorted(int(p.name) for p in entries if p.is_dir() and SCENE_NAME.fullmatch(p.name))
        if not ids:
            numbered = [p.name for p in entries if p.is_dir() and p.name.isascii() and p.name.isdigit()]
            found = (f"its numbered folders {_listing(numbered)} do not have six digits" if numbered else
                     f"it holds {_listing([p.name + ('/' if p.is_dir() else '') for p in entries])}" if entries
                     else "it is empty")
            raise InputError(f"split holds no BOP scene folders (six-digit names such as 000001); {found}",
                             split_dir)
        return ids
    ids = []
    for scene in scenes:
        try:
            scene = int(scene)
        except (TypeError, ValueError):
            raise InputError(f"scene id {scene!r} is not a number", split_dir) from None
        if not 0 <= scene <= 999999:
            raise InputError(f"scene id {scene} is not a BOP scene id (0..999999)", split_dir)
        if not (split_dir / f"{scene:06d}").is_dir():
            raise InputError(f"no scene {scene} in split {split_dir.name!r}", split_dir / f"{scene:06d}")
        ids.append(scene)
    return sorted(set(ids))


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, ValueError, RecursionError) as error:  # UnicodeDecodeError is a ValueError
        reason = error.strerror if isinstance(error, OSError) and error.strerror else str(error)[:200]
        raise InputError(f"cannot read JSON ({reason})", path) from None


def _image_table(path: Path) -> dict:
    """A BOP per-image table ({"im_id": value}) with int keys; InputError when malformed."""
    doc = _read_json(path)
    if not isinstance(doc, dict):
        raise InputError("expected an object keyed by image id", path)
    table = {}
    for key, value in doc.items():
        if not re.fullmatch(r"[0-9]{1,9}", key):
            raise InputError(f"key {key!r} is not an image id", path)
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


def _find_file(folder: Path, stem: str, suffixes) -> Path | None:
    for suffix in suffixes:
        path = folder / (stem + suffix)
        if path.is_file():
            return path
    return None


def _camera(camera, im_id: int, path: Path) -> np.ndarray:
    """K (3,3) float64 of a scene_camera.json entry, checked."""
    if not isinstance(camera, dict) or "cam_K" not in camera:
        raise InputError(f"image {im_id}: no cam_K", path)
    K = _numbers(camera["cam_K"], 9, "cam_K", path, f"image {im_id}").reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and np.array_equal(K[2], [0, 0, 1])):
        raise InputError(f"image {im_id}: cam_K {K.reshape(-1).tolist()} is not a camera matrix "
                         f"[fx, 0, cx, 0, fy, cy, 0, 0, 1] with fx, fy > 0", path)
    return K


def _depth_scale(camera: dict, im_id: int, path: Path) -> float:
    if "depth_scale" not in camera:
        raise InputError(f"image {im_id}: no depth_scale (millimetres per depth image unit, which "
                         f"BOP gives for every image with depth)", path)
    scale = camera["depth_scale"]
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not 0 < scale < 1e6:
        raise InputError(f"image {im_id}: depth_scale must be a positive number (mm per unit), got {scale!r}",
                         path)
    return float(scale)


def _instance(entry, where: str, path: Path) -> tuple:
    """(obj_id, R (3,3), t (3,) mm) of a scene_gt.json entry, checked."""
    if not isinstance(entry, dict) or not {"cam_R_m2c", "cam_t_m2c", "obj_id"} <= set(entry):
        raise InputError(f"{where}: needs cam_R_m2c, cam_t_m2c and obj_id", path)
    obj_id = entry["obj_id"]
    if not isinstance(obj_id, int) or isinstance(obj_id, bool) or not 1 <= obj_id <= 255:
        raise InputError(f"{where}: obj_id must be an integer in 1..255, got {obj_id!r}", path)
    R = _numbers(entry["cam_R_m2c"], 9, "cam_R_m2c", path, where).reshape(3, 3)
    off = float(np.abs(R @ R.T - np.eye(3)).max())
    if off > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise InputError(f"{where}: cam_R_m2c is not a rotation matrix (R R^T differs from I by {off:.3g}, "
                         f"det {np.linalg.det(R):.3g})", path)
    t = _numbers(entry["cam_t_m2c"], 3, "cam_t_m2c", path, where)
    return obj_id, R, t


def _instance_info(entry, where: str, path: Path):
    if not isinstance(entry, dict) or "visib_fract" not in entry or "bbox_visib" not in entry:
        raise InputError(f"{where}: needs visib_fract and bbox_visib", path)
    box = _numbers(entry["bbox_visib"], 4, "bbox_visib", path, where).round()
    if box.min() < -1 or box.max() >= 2 ** 31 - 1:
        raise InputError(f"{where}: bbox_visib {entry['bbox_visib']} is not a box [x, y, w, h] of pixels", path)
    visib = entry["visib_fract"]
    if not isinstance(visib, (int, float)) or isinstance(visib, bool) or not 0 <= visib <= 1:
        raise InputError(f"{where}: visib_fract must be a fraction in [0, 1], got {visib!r}", path)


def _scene_frames(scene_dir: Path, scene: int):
    """(frames, skipped [(name, why)], mask source) of one scene folder, tables checked."""
    gt_path, camera_path = scene_dir / "scene_gt.json", scene_dir / "scene_camera.json"
    info_path = scene_dir / "scene_gt_info.json"
    gt_table, cameras = _image_table(gt_path), _image_table(camera_path)
    info_table = _image_table(info_path) if info_path.is_file() else None
    rgb_dir = next((scene_dir / n for n in RGB_FOLDERS if (scene_dir / n).is_dir()), None)
    if rgb_dir is None:
        raise InputError(f"scene has no {' or '.join(RGB_FOLDERS)} folder", scene_dir)
    depth_dir = scene_dir / "depth"
    mask_dir = scene_dir / "mask_visib"
    mask_dir = mask_dir if mask_dir.is_dir() else None
    for im_id in gt_table:
        if im_id not in cameras:
            raise InputError(f"image {im_id} of {gt_path.name} has no camera", camera_path)
    frames, skipped = [], []
    for im_id in sorted(cameras):
        name = f"{scene:06d}/{im_id:06d}"
        camera = cameras[im_id]
        K = _camera(camera, im_id, camera_path)
        entries = gt_table.get(im_id, [])
        if not isinstance(entries, list):
            raise InputError(f"image {im_id}: expected a list of instances", gt_path)
        gt = [(index, *_instance(entry, f"image {im_id}, instance {index}", gt_path))
              for index, entry in enumerate(entries)]
        gt_info = None
        if info_table is not None:
            gt_info = info_table.get(im_id)
            if not isinstance(gt_info, list) or len(gt_info) != len(gt):
                raise InputError(f"image {im_id}: expected {len(gt)} entries like {gt_path.name}", info_path)
            for index, entry in enumerate(gt_info):
                _instance_info(entry, f"image {im_id}, instance {index}", info_path)
        rgb = _find_file(rgb_dir, f"{im_id:06d}", IMAGE_SUFFIXES)
        depth = _find_file(depth_dir, f"{im_id:06d}", DEPTH_SUFFIXES) if depth_dir.is_dir() else None
        if rgb is None:
            skipped.append((name, f"no colour image ({rgb_dir / f'{im_id:06d}'}.*)"))
            continue
        if depth is None:
            skipped.append((name, f"no depth image ({depth_dir / f'{im_id:06d}.png'})"))
            continue
        scale = _depth_scale(camera, im_id, camera_path)
        frames.append(_Frame(scene, im_id, rgb, depth, {"K": K, "depth_scale": scale}, gt, gt_info, mask_dir))
    return frames, skipped, "mask_visib" if mask_dir is not None else "rendered"


def _models_info(models_dir: Path) -> dict:
    if not models_dir.is_dir():
        raise InputError("BOP folder has no models folder", models_dir)
    path = models_dir / "models_info.json"
    if not path.is_file():
        return {}
    doc = _read_json(path)
    if not isinstance(doc, dict):
        raise InputError("expected an object keyed by object id", path)
    for key in doc:
        if not re.fullmatch(r"[0-9]{1,9}", key):
            raise InputError(f"key {key!r} is not an object id", path)
    return {int(k): v if isinstance(v, dict) else {} for k, v in doc.items()}


def _is_symmetric(info: dict) -> bool:
    return bool(info.get("symmetries_discrete") or info.get("symmetries_continuous")
                or info.get("kpgen_symmetric"))


def _read_rgb(path: Path) -> np.ndarray:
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


def _read_depth_mm(path: Path, scale: float) -> np.ndarray:
    """(H,W) uint16 mm: the image times depth_scale, rounded and clipped."""
    raw = read_image(path, cv2.IMREAD_UNCHANGED, "depth image")
    if raw.ndim != 2:
        raise InputError(f"depth image must have one channel, has shape {raw.shape}", path)
    if scale == 1.0 and raw.dtype == np.uint16:
        return raw
    with np.errstate(over="ignore", invalid="ignore"):
        mm = np.nan_to_num(raw.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0) * scale
        return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)


def read_frame(frame: _Frame) -> tuple:
    """(rgb (H,W,3) uint8, depth (H,W) uint16 mm) of a frame of `scan_split`; `InputError`
    naming the image that cannot be decoded or whose size differs from the other's."""
    rgb = _read_rgb(frame.rgb)
    depth = _read_depth_mm(frame.depth, frame.camera["depth_scale"])
    if depth.shape != rgb.shape[:2]:
        raise InputError(f"depth image is {depth.shape[1]}x{depth.shape[0]}, colour image "
                         f"{rgb.shape[1]}x{rgb.shape[0]}", frame.depth)
    return rgb, depth


def _image_size(path: Path) -> tuple:
    """(height, width) of an image, from its header only."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # only the header is read
            with Image.open(path) as image:
                return image.size[1], image.size[0]
    except (OSError, SyntaxError, ValueError, EOFError, struct.error, Image.DecompressionBombError) as error:
        # Pillow's words for damaged headers: SyntaxError "broken PNG file", ...
        raise InputError(f"cannot read the image's header, it is damaged or not an image ({error})", path) from None


def _shard_plan(frames: list, shard_size: int, models) -> list:
    """(frames, most instances, (height, width)) of each shard: runs of at most
    ``shard_size`` consecutive frames of one image size, so that every shard is streamed to
    disk frame by frame. ``models``: the object ids with a model."""
    plan, chunk, size = [], [], None
    for frame in frames:
        frame_size = frame.size
        if chunk and (len(chunk) == shard_size or frame_size != size):
            plan.append((chunk, size))
            chunk = []
        chunk.append(frame)
        size = frame_size
    if chunk:
        plan.append((chunk, size))
    return [(c, max(sum(g[1] in models for g in f.gt) for f in c), s) for c, s in plan]


def frame_sample(frame: _Frame, models: dict, renderer, tolerance_mm: float = VISIB_TOLERANCE_MM):
    """(Sample, number of instances dropped for want of a model) of one frame of `scan_split`;
    ``models``: object id -> `ObjectModel` (mm meshes loaded with units="mm"). `InputError`
    naming the image or mask that cannot be decoded or does not fit."""
    rgb, depth = read_frame(frame)
    height, width = depth.shape
    K = frame.camera["K"]
    kept = [g for g in frame.gt if g[1] in models]
    if len(kept) > MAX_INSTANCES:
        raise InputError(f"image {frame.image} has {len(kept)} instances, more than {MAX_INSTANCES}",
                         frame.rgb.parent.parent / "scene_gt.json")
    poses = np.zeros((len(kept), 3, 4))
    for k, (_, _, R, t) in enumerate(kept):
        poses[k, :, :3], poses[k, :, 3] = R, t / 1000.0
    pose4 = [_homogeneous(p) for p in poses]

    instance = np.zeros((height, width), np.uint8)
    if frame.mask_visib is not None:
        for k, (index, _, _, _) in enumerate(kept, 1):
            path = frame.mask_visib / f"{frame.image:06d}_{index:06d}.png"
            mask = read_image(path, cv2.IMREAD_GRAYSCALE, "mask")
            if mask.shape != (height, width):
                raise InputError(f"mask is {mask.shape[1]}x{mask.shape[0]}, image {width}x{height}", path)
            instance[(mask > 0) & (instance == 0)] = k
    elif kept:
        instance, rendered = renderer.render_masks([(models[g[1]], p) for g, p in zip(kept, pose4)],
                                                   K, width, height)
        instance = instance.copy()
        rendered_mm = rendered.astype(np.float64) * 1000.0
        visible = (depth == 0) | (rendered_mm - depth <= tolerance_mm)
        instance[~visible] = 0

    visib = np.zeros(len(kept), np.float32)
    bbox = np.full((len(kept), 4), -1, np.int32)
    for k, (index, obj_id, _, _) in enumerate(kept):
        if frame.gt_info is not None:
            visib[k] = float(frame.gt_info[index]["visib_fract"])
            bbox[k] = shard_box(np.asarray(frame.gt_info[index]["bbox_visib"], dtype=np.float64).round())
        else:
            mask = instance == k + 1
            px_all = _silhouette(renderer, models[obj_id], pose4[k], K, width, height)[1]
            visib[k] = mask.sum() / px_all if px_all else 0.0
            bbox[k] = shard_box(bop_bbox(mask))

    filled = depth_to_mm(fill_depth(mm_to_depth(depth)))
    sample = Sample(rgb=rgb, depth=depth, depth_filled=filled, instance=instance,
                    K=K.astype(np.float32), obj_id=np.array([g[1] for g in kept], np.int16),
                    pose=poses.astype(np.float32), visib_fract=visib, bbox_visib=bbox, seed=-1)
    return sample, len(frame.gt) - len(kept)


def _homogeneous(pose34: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3] = pose34
    return pose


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
    (x_max - x_min + 1, as `kpgen.datasets.synth` writes them); [-1, -1, -1, -1] stays."""
    x, y, w, h = (int(v) for v in bop_box)
    return [x, y, w, h] if w < 0 or h < 0 else [x, y, w + 1, h + 1]


def _silhouette(renderer, model, pose: np.ndarray, K: np.ndarray, width: int, height: int):
    """(in-image mask (H,W) bool, px_count_all, bbox_obj) of ``model`` rendered alone; as the
    BOP toolkit, px_count_all and bbox_obj include the part outside the image."""
    shape = silhouette(renderer, model, pose, np.asarray(K, dtype=np.float64), width, height)
    box = shape.box()
    bbox_obj = [-1, -1, -1, -1] if box is None else [box[0], box[1], box[2] - box[0], box[3] - box[1]]
    return shape.in_image(width, height), shape.count, bbox_obj


# =========================================================================== export


@_stop_signals_first
def export_bop(dataset_dir, bop_dir, split: str = "test", renderer=None, keypoint_files: bool = True) -> dict:
    """Write the kpgen dataset ``dataset_dir`` as a BOP folder ``bop_dir`` (refused when it
    exists and is not empty). Written to a temporary sibling folder and renamed at the end.

    One scene per shard (scene id = shard index), image ids 0, 1, ... in shard order:
    ``rgb/IMAGE.png``, ``depth/IMAGE.png`` (the sensor depth, uint16 mm, depth_scale 1.0),
    ``mask/IMAGE_GT.png`` (the instance rendered alone, exact), ``mask_visib/IMAGE_GT.png``
    (from the instance map), ``scene_gt.json``, ``scene_camera.json``, ``scene_gt_info.json``
    (bbox_obj, bbox_visib, px_count_all, px_count_valid, px_count_visib, visib_fract, computed
    from these masks as the BOP toolkit does), ``camera.json`` (from the first sample), and
    ``models/obj_XXXXXX.ply`` (mm, see `write_model_ply`) with ``models/models_info.json``
    (`ObjectModel.bop_info`; symmetric objects get ``"kpgen_symmetric": true``, as kpgen knows
    no symmetry transforms to write). With ``keypoint_files``, each model also gets its
    library keypoints as ``obj_XXXXXX_N_kps.txt`` + ``obj_XXXXXX_keypoints.json`` (hash of the
    written PLY), so `from_bop` on the export reuses them instead of running SIFT-FPS; BOP
    tools ignore these files.

    Meshes load from the manifest objects' "mesh" paths and "units". Returns a summary:
    bop_dir, split, scenes, images, instances, objects, notes.
    """
    with signals_held():  # imported when used (meshes, renderer), whole (see from_bop)
        from kpgen.mesh import load_model
        from kpgen.render.renderer import shared_renderer

    dataset = Dataset(dataset_dir)
    bop_dir = Path(bop_dir).absolute()
    if bop_dir.exists() and (not bop_dir.is_dir() or any(bop_dir.iterdir())):
        raise InputError("BOP output folder exists and is not empty; choose a new folder", bop_dir)
    manifest_path = Path(dataset_dir) / MANIFEST
    notes = []
    entries = {}
    for entry in dataset.objects:
        try:
            entries[int(entry["id"])] = entry
        except (KeyError, TypeError, ValueError):
            raise InputError(f"object entry {entry!r} has no id", manifest_path) from None
    models = {}
    for obj_id, entry in sorted(entries.items()):
        if "mesh" not in entry:
            raise InputError(f"object {obj_id} has no mesh path", manifest_path)
        model = load_model(entry["mesh"], units=entry.get("units", "auto"), name=f"obj_{obj_id:06d}")
        if entry.get("mesh_sha256") not in (None, model.mesh_hash):
            notes.append(f"object {obj_id}: mesh {entry['mesh']} changed since the dataset was made")
        models[obj_id] = model

    tmp = bop_dir.parent / f".{bop_dir.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    renderer = renderer or shared_renderer()
    try:
        tmp.mkdir(parents=True)
        models_dir = tmp / "models"
        models_dir.mkdir()
        info = {}
        for obj_id, model in models.items():
            ply = models_dir / f"obj_{obj_id:06d}.ply"
            notes += write_model_ply(ply, model)
            info[str(obj_id)] = model.bop_info()
            if entries[obj_id].get("symmetric"):
                info[str(obj_id)]["kpgen_symmetric"] = True
            if keypoint_files and entries[obj_id].get("keypoints"):
                _write_keypoints(models_dir, f"obj_{obj_id:06d}", ply, model, entries[obj_id], dataset_dir)
        _write_json(models_dir / "models_info.json", info)

        images = instances = 0
        camera = None
        for scene, reader in enumerate(dataset.shards):
            scene_dir = tmp / split / f"{scene:06d}"
            for sub in ("rgb", "depth", "mask", "mask_visib"):
                (scene_dir / sub).mkdir(parents=True)
            scene_gt, scene_camera, scene_info = {}, {}, {}
            for im_id in range(len(reader)):
                raise_pending_stop()  # a stop signal that landed in a finaliser was swallowed there
                sample = reader[im_id]
                height, width = sample.depth.shape
                K = np.asarray(sample.K, dtype=np.float64)
                if camera is None:
                    camera = {"cx": _f32(sample.K[0, 2]), "cy": _f32(sample.K[1, 2]), "depth_scale": 1.0,
                              "fx": _f32(sample.K[0, 0]), "fy": _f32(sample.K[1, 1]),
                              "height": height, "width": width}
                stem = f"{im_id:06d}"
                _imwrite(scene_dir / "rgb" / f"{stem}.png", cv2.cvtColor(sample.rgb, cv2.COLOR_RGB2BGR))
                _imwrite(scene_dir / "depth" / f"{stem}.png", sample.depth.astype(np.uint16))
                scene_camera[str(im_id)] = {"cam_K": [_f32(v) for v in sample.K.reshape(-1)], "depth_scale": 1.0}
                gts, infos = [], []
                for k, (obj_id, pose) in enumerate(zip(sample.obj_id, sample.pose)):
                    obj_id = int(obj_id)
                    if obj_id not in models:
                        raise InputError(f"shard {reader.path.name} sample {im_id}: object {obj_id} is not "
                                         f"in the manifest's objects", manifest_path)
                    gts.append({"cam_R_m2c": [_f32(v) for v in pose[:, :3].reshape(-1)],
                                "cam_t_m2c": [float(v) * 1000.0 for v in pose[:, 3].astype(np.float64)],
                                "obj_id": obj_id})
                    mask, px_all, bbox_obj = _silhouette(renderer, models[obj_id],
                                                         _homogeneous(pose.astype(np.float64)), K, width, height)
                    visib = sample.instance == k + 1
                    _imwrite(scene_dir / "mask" / f"{stem}_{k:06d}.png", mask.astype(np.uint8) * 255)
                    _imwrite(scene_dir / "mask_visib" / f"{stem}_{k:06d}.png", visib.astype(np.uint8) * 255)
                    px_visib = int(visib.sum())
                    infos.append({"bbox_obj": bbox_obj, "bbox_visib": bop_bbox(visib),
                                  "px_count_all": px_all,
                                  "px_count_valid": int((mask & (sample.depth > 0)).sum()),
                                  "px_count_visib": px_visib,
                                  "visib_fract": px_visib / px_all if px_all else 0.0})
                scene_gt[str(im_id)] = gts
                scene_info[str(im_id)] = infos
                images += 1
                instances += len(gts)
            _write_json(scene_dir / "scene_gt.json", scene_gt)
            _write_json(scene_dir / "scene_camera.json", scene_camera)
            _write_json(scene_dir / "scene_gt_info.json", scene_info)
        if camera is not None:
            _write_json(tmp / "camera.json", camera)
        raise_pending_stop()
        if bop_dir.exists():
            bop_dir.rmdir()
        os.replace(tmp, bop_dir)
    except BaseException as error:
        shutil.rmtree(tmp, ignore_errors=True)
        raise_pending_stop()  # a stop signal that surfaced as another error: not the one to report
        if isinstance(error, OSError):  # a folder not made, the rename refused
            where = Path(error.filename) if error.filename else bop_dir
            raise InputError(f"cannot write ({os_reason(error)}); nothing was exported",
                             _final(where, tmp, bop_dir)) from None
        if isinstance(error, InputError) and error.path and Path(error.path).is_relative_to(tmp):
            # a file of the export not written
            raise InputError(f"{error.problem}; nothing was exported", _final(Path(error.path), tmp, bop_dir)) \
                from None
        raise
    return {"bop_dir": str(bop_dir), "split": split, "scenes": len(dataset.shards), "images": images,
            "instances": instances, "objects": sorted(models), "notes": notes}


def _f32(value) -> float:
    """A float32 as the shortest decimal that reads back as the same float32."""
    return float(str(np.float32(value)))


def _final(path: Path, tmp: Path, bop_dir: Path) -> Path:
    """Where ``path``, a file of the export's temporary folder, was to end up."""
    return bop_dir / path.relative_to(tmp) if path.is_relative_to(tmp) else path


def _write_bytes(path: Path, data: bytes):
    """Write ``data`` to ``path``; `InputError` naming it when that fails (a full disk)."""
    try:
        with open(path, "wb") as handle:
            handle.write(data)
    except OSError as error:
        raise InputError(f"cannot write file ({os_reason(error)})", path) from None


def _imwrite(path: Path, image: np.ndarray):
    _write_bytes(path, encode_image(path, image))


def _write_json(path: Path, content):
    _write_bytes(path, (json.dumps(content, indent=1, sort_keys=True) + "\n").encode())


def _write_keypoints(folder: Path, name: str, ply: Path, model, entry: dict, dataset_dir):
    """The library's keypoints next to the exported model, recognised by `existing_keypoints`."""
    from kpgen.keypoint_io import FORMAT as KP_FORMAT, FORMAT_VERSION as KP_VERSION, points_text
    from kpgen.mesh import hash_mesh_files

    keypoints = np.asarray(entry["keypoints"], dtype=np.float64)
    record = {
        "format": KP_FORMAT, "format_version": KP_VERSION, "name": name,
        "mesh": {"path": str(ply), "sha256": hash_mesh_files(ply), "units": "mm", "scale_to_m": 0.001,
                 "diameter_m": model.diameter},
        "method": "copied", "source": {"dataset": str(Path(dataset_dir).absolute()), "object": entry.get("name"),
                                       "mesh": entry.get("mesh"), "mesh_sha256": entry.get("mesh_sha256")},
        "keypoints": [{"xyz": p.tolist()} for p in keypoints],
        "center": model.center.tolist(), "radius": model.radius, "corners": model.corners.tolist(),
    }
    _write_bytes(folder / f"{name}_{len(keypoints)}_kps.txt", points_text(keypoints).encode())
    _write_bytes(folder / f"{name}_keypoints.json", (json.dumps(record, indent=1) + "\n").encode())


def write_model_ply(path, model) -> list:
    """Write ``model`` as a BOP model: binary little-endian PLY in millimetres with vertex
    normals (area weighted) and its appearance; the notes on what was done.

    Appearance: a model whose parts are all textured with one and the same image keeps it as
    BOP's textured models do (``comment TextureFile NAME.png`` plus ``texture_u``/``texture_v``
    per vertex, the PNG next to the PLY). Otherwise textures are baked into vertex colours
    (bilinear samples at the vertices' UVs, so detail between vertices is lost, said in a
    note), vertex colours are kept and parts without any appearance are grey (178).
    """
    path = Path(path)
    parts = model.parts
    vertices = np.concatenate([p.vertices for p in parts]) * 1000.0
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    normals = _vertex_normals(vertices, faces)
    notes = []
    first = parts[0].texture
    one_texture = all(p.textured for p in parts) and all(
        p.texture is first or np.array_equal(p.texture, first) for p in parts)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", f"comment kpgen {model.name}, millimetres"]
    if one_texture:
        texture_name = path.stem + ".png"
        _imwrite(path.parent / texture_name, cv2.cvtColor(first, cv2.COLOR_RGB2BGR))
        header.append(f"comment TextureFile {texture_name}")
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
        uv = np.concatenate([p.uv for p in parts])
    elif model.textured or any(p.colors is not None for p in parts):
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        colours = []
        for p in parts:
            if p.textured:
                colours.append(_sample_texture(p.texture, p.uv))
            elif p.colors is not None:
                colours.append(p.colors)
            else:
                colours.append(np.full((len(p.vertices), 3), UNCOLOURED_GREY, np.uint8))
        colours = np.concatenate(colours)
        if model.textured:
            notes.append(f"{model.name}: texture baked into vertex colours in {path.name} "
                         f"(detail between vertices is lost)")
    data = np.zeros(len(vertices), dtype=fields)
    for axis, name in enumerate("xyz"):
        data[name] = vertices[:, axis]
        data["n" + name] = normals[:, axis]
    if one_texture:
        data["texture_u"], data["texture_v"] = uv[:, 0], uv[:, 1]
    elif "red" in data.dtype.names:
        for channel, name in enumerate(("red", "green", "blue")):
            data[name] = colours[:, channel]
    header.append(f"element vertex {len(vertices)}")
    header += [f"property {'float' if t == '<f4' else 'uchar'} {n}" for n, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    face_data = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face_data["n"], face_data["i"] = 3, faces
    _write_bytes(path, ("\n".join(header) + "\n").encode("ascii", "replace") + data.tobytes() + face_data.tobytes())
    return notes


def _sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(V,3) uint8 colours of ``texture`` (H,W,3) at (V,2) UVs (v up, repeating), bilinear."""
    height, width = texture.shape[:2]
    x = (uv[:, 0] * width - 0.5).astype(np.float32).reshape(-1, 1)
    y = ((1.0 - uv[:, 1]) * height - 0.5).astype(np.float32).reshape(-1, 1)
    sampled = cv2.remap(texture, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return sampled.reshape(-1, 3).astype(np.uint8)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V,3); zero for unused vertices."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
