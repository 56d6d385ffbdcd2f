"""The BOP import job: real (or other people's synthetic) BOP frames as kpgen shards.

`scan_split` reads and checks a split's tables before anything is written, `frame_sample`
turns one frame into a shard `Sample`, `from_bop` hands both to the shared import job
(`kpgen.datasets.convert.frames`), which streams the frames into shards and a manifest and
resumes an interrupted conversion. Visibility of rendered masks follows the BOP
toolkit's "bop19" rule: a pixel of an object's rendered silhouette is visible where the
sensor has no reading or where the rendered surface lies at most a tolerance behind the
reading (one-sided: a reading farther than the object means nothing stands in front of it).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from kpgen.constants import VISIB_TOLERANCE_MM
from kpgen.datasets.convert.frames import ImportPlan, assemble_sample, import_settings, run_import
from kpgen.datasets.formats.bop import (DEPTH_SUFFIXES, RGB_FOLDERS, SCENE_NAME, check_depth_scale,
                                        check_gt_info_entry, is_symmetric, load_models_info, load_rgbd,
                                        load_scene_camera, load_scene_gt, load_scene_gt_info)
from kpgen.datasets.store.batch import check_share
from kpgen.datasets.synth.holefill import DEFAULT_METHOD
from kpgen.errors import InputError
from kpgen.io import IMAGE_SUFFIXES, image_size, read_image
from kpgen.signals import signals_held, stop_signals_first
from kpgen.timing import StageTimer

__all__ = ["from_bop", "scan_split", "SplitScan", "frame_sample"]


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

    @property
    def name(self) -> tuple:
        return self.scene, self.image

    @property
    def obj_ids(self) -> list:
        return [obj_id for _, obj_id, _, _ in self.gt]

    @property
    def source(self) -> Path:
        """The file that lists the frame's ground truth."""
        return self.rgb.parent.parent / "scene_gt.json"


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


# =========================================================================== the scan


def scan_split(bop_dir, split: str, scenes=None) -> SplitScan:
    """Read and check everything of a BOP split that `from_bop` needs before it converts a
    frame: the scene folders, their JSON tables, models_info.json, which frames have colour
    and depth images (and the colour images' headers), which objects have models, and that
    every mask of a kept instance is there. Decodes no image. `InputError` naming the file or
    folder on anything missing or malformed, so that a conversion fails before it writes
    anything."""
    bop_dir = Path(bop_dir).absolute()
    split_dir = _split_dir(bop_dir, split)
    scene_ids = _scene_ids(split_dir, scenes)
    notes, skipped, frames, masks = [], [], [], {}
    for scene in scene_ids:
        scene_frames, scene_skipped, masks[scene] = _scene_frames(split_dir / f"{scene:06d}", scene)
        frames += scene_frames
        for name, why in scene_skipped:
            skipped.append(name)
            notes.append(f"frame {name} skipped: {why}")
    if not frames:
        first = f"; frame {notes[0][6:]}" if notes else ""
        raise InputError(f"no frame of the split has both a colour and a depth image{first}", split_dir)
    models_dir = bop_dir / "models"
    if not models_dir.is_dir():
        raise InputError("BOP folder has no models folder", models_dir)
    info = load_models_info(models_dir / "models_info.json")
    present, missing = _find_models(frames, models_dir)
    for obj_id in missing:
        notes.append(f"object {obj_id} has no model ({models_dir / f'obj_{obj_id:06d}.ply'}); "
                     f"its instances are dropped")
    _check_masks(frames, present)
    for frame in frames:
        frame.size = image_size(frame.rgb)
    symmetric = {i: is_symmetric(info.get(i, {})) for i in sorted(present)}
    return SplitScan(scene_ids, frames, masks, skipped, dict(sorted(present.items())), missing, symmetric, notes)


def _split_dir(bop_dir: Path, split: str) -> Path:
    """The split's folder, checked to be there (`InputError` listing the splits there are)."""
    if not bop_dir.is_dir():
        raise InputError("no such BOP dataset folder", bop_dir)
    split_dir = bop_dir / split
    if not split_dir.is_dir():
        found = sorted(p.name for p in bop_dir.iterdir() if p.is_dir() and p.name not in ("models",))
        raise InputError(f"no split {split!r} in this BOP folder (it has: {', '.join(found) or 'none'})",
                         split_dir)
    return split_dir


def _find_models(frames: list, models_dir: Path) -> tuple:
    """({obj_id: PLY path} of the frames' objects with a model, sorted [obj_id] of those
    without); `InputError` when no object has one."""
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
    return present, missing


def _check_masks(frames: list, present: dict):
    """`InputError` for a kept instance whose mask_visib file is missing, so that none is
    found missing mid-way."""
    for frame in frames:
        if frame.mask_visib is None:
            continue
        for index, obj_id, _, _ in frame.gt:
            path = frame.mask_visib / f"{frame.image:06d}_{index:06d}.png"
            if obj_id in present and not path.is_file():
                raise InputError(f"mask of image {frame.image} instance {index} is missing (the scene has a "
                                 f"mask_visib folder, so every instance needs its mask)", path)


def _listing(names: list, most: int = 5) -> str:
    names = sorted(names)
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def _scene_ids(split_dir: Path, scenes) -> list:
    """The sorted scene ids to convert: ``scenes`` checked, or every scene folder of the split."""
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


def _find_file(folder: Path, stem: str, suffixes) -> Path | None:
    for suffix in suffixes:
        path = folder / (stem + suffix)
        if path.is_file():
            return path
    return None


def _scene_frames(scene_dir: Path, scene: int):
    """(frames, skipped [(name, why)], mask source) of one scene folder, tables checked."""
    gt_path, camera_path = scene_dir / "scene_gt.json", scene_dir / "scene_camera.json"
    info_path = scene_dir / "scene_gt_info.json"
    gt_table, cameras = load_scene_gt(gt_path), load_scene_camera(camera_path)
    info_table = load_scene_gt_info(info_path) if info_path.is_file() else None
    rgb_dir = next((scene_dir / n for n in RGB_FOLDERS if (scene_dir / n).is_dir()), None)
    if rgb_dir is None:
        raise InputError(f"scene has no {' or '.join(RGB_FOLDERS)} folder", scene_dir)
    depth_dir = scene_dir / "depth"
    mask_dir = scene_dir / "mask_visib" if (scene_dir / "mask_visib").is_dir() else None
    for im_id in gt_table:
        if im_id not in cameras:
            raise InputError(f"image {im_id} of {gt_path.name} has no camera", camera_path)
    frames, skipped = [], []
    for im_id in sorted(cameras):
        name = f"{scene:06d}/{im_id:06d}"
        K, camera = cameras[im_id]
        gt = [(index, *entry) for index, entry in enumerate(gt_table.get(im_id, []))]
        gt_info = None if info_table is None else _gt_info(info_table.get(im_id), im_id, len(gt), info_path)
        rgb = _find_file(rgb_dir, f"{im_id:06d}", IMAGE_SUFFIXES)
        depth = _find_file(depth_dir, f"{im_id:06d}", DEPTH_SUFFIXES) if depth_dir.is_dir() else None
        if rgb is None:
            skipped.append((name, f"no colour image ({rgb_dir / f'{im_id:06d}'}.*)"))
            continue
        if depth is None:
            skipped.append((name, f"no depth image ({depth_dir / f'{im_id:06d}.png'})"))
            continue
        scale = check_depth_scale(camera, im_id, camera_path)
        frames.append(_Frame(scene, im_id, rgb, depth, {"K": K, "depth_scale": scale}, gt, gt_info, mask_dir))
    return frames, skipped, "mask_visib" if mask_dir is not None else "rendered"


def _gt_info(entries, im_id: int, count: int, path: Path) -> list:
    """One image's scene_gt_info.json entries, checked to be ``count`` (its scene_gt.json's)."""
    if not isinstance(entries, list) or len(entries) != count:
        raise InputError(f"image {im_id}: expected {count} entries like scene_gt.json", path)
    for index, entry in enumerate(entries):
        check_gt_info_entry(entry, f"image {im_id}, instance {index}", path)
    return entries


# =========================================================================== one frame


def frame_sample(frame: _Frame, models: dict, renderer, holefill: str = DEFAULT_METHOD, timer=None,
                 tolerance_mm: float = VISIB_TOLERANCE_MM):
    """(Sample, number of instances dropped for want of a model) of one frame of `scan_split`;
    ``models``: object id -> `ObjectModel` (mm meshes loaded with units="mm"). `InputError`
    naming the image or mask that cannot be decoded or does not fit."""
    timer = timer or StageTimer()
    with timer("read"):
        rgb, depth = load_rgbd(frame.rgb, frame.depth, frame.camera["depth_scale"])
        kept = [g for g in frame.gt if g[1] in models]
        instance = None if frame.mask_visib is None else _stored_instances(frame, kept, depth.shape)
    gt = [(obj_id, np.hstack([R, t[:, None] / 1000.0])) for _, obj_id, R, t in kept]
    gt_info = None if frame.gt_info is None else [frame.gt_info[index] for index, _, _, _ in kept]
    sample = assemble_sample(rgb, depth, frame.camera["K"], gt, models, renderer, holefill, instance, gt_info,
                           timer, tolerance_mm)
    return sample, len(frame.gt) - len(kept)


def _stored_instances(frame: _Frame, kept: list, shape: tuple) -> np.ndarray:
    """(H,W) uint8 instance map from the frame's mask_visib files (the earlier instance wins)."""
    height, width = shape
    instance = np.zeros((height, width), np.uint8)
    for k, (index, _, _, _) in enumerate(kept, 1):
        path = frame.mask_visib / f"{frame.image:06d}_{index:06d}.png"
        mask = read_image(path, cv2.IMREAD_GRAYSCALE, "mask")
        if mask.shape != (height, width):
            raise InputError(f"mask is {mask.shape[1]}x{mask.shape[0]}, image {width}x{height}", path)
        instance[(mask > 0) & (instance == 0)] = k
    return instance


# =========================================================================== the conversion


@stop_signals_first
def from_bop(bop_dir, split: str, out_dir, renderer, scenes=None, shard_size: int = 500, n_keypoints: int = 8,
             progress=None, visib_tolerance_mm: float = VISIB_TOLERANCE_MM, holefill: str = DEFAULT_METHOD,
             keypoints_dir=None, workers: int = 1, shard_index: int = 0, num_shards: int = 1) -> dict:
    """Convert the BOP scenes of ``split`` into a kpgen dataset (shards + manifest) in ``out_dir``.

    Args:
        bop_dir: the BOP dataset folder (holding ``models/`` and ``SPLIT/``).
        split: the split folder name ("test", "train_pbr", "train_real", "test_primesense", ...).
        out_dir: the dataset folder to write; created when absent. A folder that already holds
            this very conversion (same source and settings) is resumed: its listed shards are
            kept, the rest written; any other non-empty folder is refused.
        renderer: the `kpgen.render.renderer.Renderer` to use (its owner makes and closes it).
        scenes: scene ids (ints) to convert; all scene folders of the split when None.
        shard_size: most samples per shard (a shard also ends where the image size changes).
        n_keypoints: keypoints per object for the manifest's library (``kpgen select`` files
            next to the mesh are used when present, else SIFT-FPS runs, a few seconds an object).
        progress: called as ``progress(done, total)`` after each shard (frames of this run).
        visib_tolerance_mm: the visibility tolerance of rendered instance masks.
        holefill: the `kpgen.datasets.synth.holefill.fill_depth` method of ``depth_filled``.
        keypoints_dir: a folder of point files ``obj_XXXXXX_N_kps.txt`` (and, where there,
            ``obj_XXXXXX_corners.txt``) used as they are, as `kpgen select --mesh-dir` writes them.
        workers, shard_index, num_shards: processes making the shards, and this job's share
            of them (`run_import`); the bytes are those of one worker and one job.

    Per frame (sorted scene id, then image id): ``pose`` (M,3,4) float32 metres
    (``R = cam_R_m2c``, ``t = cam_t_m2c / 1000``), ``K`` float32, ``depth`` uint16 mm
    (``png * depth_scale``, rounded, clipped to 0..65535), ``depth_filled`` (``holefill``), ``rgb`` (grey images replicated to three channels),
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

    Returns a summary: out_dir, samples, shards, shards_written, shards_resumed,
    shards_made_elsewhere (`run_import`), scenes, objects (ids in the library), frames_skipped
    ("SCENE/IMAGE"), instances_dropped (in the frames this run converted), masks ("mask_visib"
    or "rendered" per scene id), seconds (per stage) and notes. Each shard's manifest entry
    lists its frames as [scene, image].

    Raises `InputError` naming the file or folder on a missing folder, split, scene, table,
    depth_scale or mask, on malformed JSON, on undecodable images and on images that do not
    match their tables; everything but the images is checked (`scan_split`) before anything
    is written. A conversion that fails or is interrupted keeps only its complete, listed
    shards (none: the folder is left as it was found), and the same call again continues.
    """
    check_share(workers, shard_index, num_shards)  # before the scan (minutes for a whole dataset)
    bop_dir = Path(bop_dir).absolute()
    scan = scan_split(bop_dir, split, scenes)
    with signals_held():  # whole, see run_import
        from kpgen.datasets.library import imported_object

    library = [imported_object(i, f"obj_{i:06d}", mesh, "mm", scan.symmetric[i], keypoints_dir, n_keypoints)
               for i, mesh in scan.present.items()]
    source = {"kind": "bop", "bop_dir": str(bop_dir), "split": split, "scenes": scan.scene_ids}
    settings = import_settings("bop", shard_size, n_keypoints, holefill, keypoints_dir,
                               visib_tolerance_mm=float(visib_tolerance_mm))
    make_sample = partial(frame_sample, holefill=holefill, tolerance_mm=visib_tolerance_mm)
    plan = ImportPlan(source, settings, library, scan.frames, make_sample, scan.notes)
    summary = run_import(plan, out_dir, renderer, progress, workers, shard_index, num_shards)
    return dict(summary, scenes=scan.scene_ids, frames_skipped=scan.skipped, masks=scan.masks)
