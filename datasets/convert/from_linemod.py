"""The LineMOD import job: the preprocessed layout (`kpgen.datasets.formats.linemod`) as kpgen shards.

`scan_linemod` reads and checks the object folders' tables, split lists, image headers and
models before anything is written, `frame_sample` turns one frame into a shard `Sample`,
`from_linemod` hands both to the shared import job (`kpgen.datasets.convert.frames`), which
streams the frames into shards and a manifest and resumes an interrupted conversion.

A frame of folder NN takes object NN's mask from ``mask/XXXX.png``; the other objects its
gt.yml lists (folder 02: LineMOD-Occluded's) are rendered together at their poses and cut
where the sensor reads more than a tolerance in front of them, as `from_bop` does without
``mask_visib``; where the stored mask says object NN, object NN is what the pixel shows.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from kpgen.constants import VISIB_TOLERANCE_MM
from kpgen.datasets.convert.frames import ImportPlan, assemble_sample, import_settings, rendered_instances, run_import
from kpgen.datasets.formats.bop import is_symmetric, load_rgbd
from kpgen.datasets.formats.linemod import (OBJECT_NAMES, SYMMETRIC_IDS, frame_file, load_gt, load_info,
                                            load_models_info, load_split, object_ids)
from kpgen.datasets.store.batch import check_share
from kpgen.datasets.synth.holefill import DEFAULT_METHOD
from kpgen.errors import InputError
from kpgen.geometry import to_homogeneous
from kpgen.io import image_size, read_image
from kpgen.signals import signals_held, stop_signals_first
from kpgen.timing import StageTimer

__all__ = ["from_linemod", "scan_linemod", "LinemodScan", "frame_sample", "SPLITS"]

SPLITS = ("train", "test", "all")
_FOLDER_NAME = re.compile(r"[0-9]{2}")


@dataclass
class _Frame:
    folder: int  # the object folder NN: its mask is object NN's
    index: int
    folder_dir: Path
    camera: dict  # {"K": (3,3) float64, "depth_scale": mm per depth unit}
    gt: list  # [(obj_id, R (3,3) float64, t (3,) float64 mm)]
    size: tuple | None = None  # (height, width), from the colour image's header

    @property
    def name(self) -> tuple:
        return self.folder, self.index

    @property
    def obj_ids(self) -> list:
        return [obj_id for obj_id, _, _ in self.gt]

    @property
    def source(self) -> Path:
        """The file that lists the frame's ground truth."""
        return self.folder_dir / "gt.yml"

    @property
    def rgb(self) -> Path:
        return frame_file(self.folder_dir, "rgb", self.index)

    @property
    def depth(self) -> Path:
        return frame_file(self.folder_dir, "depth", self.index)

    @property
    def mask(self) -> Path:
        return frame_file(self.folder_dir, "mask", self.index)


@dataclass
class LinemodScan:
    """What `scan_linemod` found: the object folders (ids) and their frames (folder, then
    frame order), the model of every object the frames list (id -> PLY path), which of those
    are symmetric, and notes for the user."""

    folders: list
    frames: list
    models: dict
    symmetric: dict
    notes: list


# =========================================================================== the scan


def scan_linemod(root, objects=None, split: str = "test") -> LinemodScan:
    """Read and check everything `from_linemod` needs before it converts a frame: the object
    folders of ``objects`` (names; every folder under ROOT/data when None), their gt.yml,
    info.yml and split list (``split``: train, test, or all of gt.yml's frames), that every
    frame has its rgb, depth and mask images with matching headers, and that every object
    the frames list has a model with points. Decodes no image. `InputError` naming the file
    or folder on anything missing or malformed, so that a conversion fails before it writes."""
    root = Path(root).absolute()
    if split not in SPLITS:
        raise InputError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    folders = _folder_ids(root / "data", objects)
    frames = [frame for folder in folders for frame in _folder_frames(root / "data" / f"{folder:02d}", folder, split)]
    if not frames:
        raise InputError(f"the {split} split of object folders {', '.join(f'{f:02d}' for f in folders)} lists no "
                         f"frames", root / "data")
    models_dir = root / "models"
    info = load_models_info(models_dir / "models_info.yml")
    models = _find_models(frames, models_dir)
    for frame in frames:
        frame.size = _checked_size(frame)
    symmetric = {obj_id: obj_id in SYMMETRIC_IDS or is_symmetric(info.get(obj_id, {})) for obj_id in models}
    others = [OBJECT_NAMES.get(i, str(i)) for i in models if i not in folders]
    notes = [f"the frames also show {', '.join(others)}: their masks are rendered at their poses and cut by the "
             f"depth"] if others else []
    return LinemodScan(folders, frames, models, symmetric, notes)


def _folder_ids(data_dir: Path, objects) -> list:
    """The object folder ids to convert: those of ``objects`` (names) checked to be there,
    or every two-digit folder of ``data_dir``."""
    if not data_dir.is_dir():
        raise InputError("no data folder (a LineMOD preprocessed root holds data/NN/ and models/)", data_dir)
    if objects is None:
        ids = sorted(int(p.name) for p in data_dir.iterdir() if p.is_dir() and _FOLDER_NAME.fullmatch(p.name))
        if not ids:
            raise InputError("data folder holds no object folders (two-digit names such as 01)", data_dir)
        return ids
    ids = object_ids(objects)
    for obj_id in ids:
        if not (data_dir / f"{obj_id:02d}").is_dir():
            raise InputError(f"no folder of object {OBJECT_NAMES[obj_id]!r}", data_dir / f"{obj_id:02d}")
    return ids


def _folder_frames(folder_dir: Path, folder: int, split: str) -> list:
    """The frames of ``split`` in one object folder, tables checked and image files there."""
    gt_path, info_path = folder_dir / "gt.yml", folder_dir / "info.yml"
    gt, cameras = load_gt(gt_path), load_info(info_path)
    if split == "all":
        indices = sorted(gt)
    else:
        list_path = folder_dir / f"{split}.txt"
        indices = load_split(list_path)
        unknown = [i for i in indices if i not in gt]
        if unknown:
            raise InputError(f"frame {unknown[0]} is not in {gt_path.name}", list_path)
    frames = []
    for index in indices:
        if index not in cameras:
            raise InputError(f"frame {index} of {gt_path.name} has no camera", info_path)
        K, scale = cameras[index]
        frame = _Frame(folder, index, folder_dir, {"K": K, "depth_scale": scale}, gt[index])
        if sum(obj_id == folder for obj_id in frame.obj_ids) > 1:
            raise InputError(f"frame {index} lists object {folder} more than once; its one mask fits one instance",
                             gt_path)
        for path in (frame.rgb, frame.depth, frame.mask):
            if not path.is_file():
                raise InputError(f"frame {index}: its {path.parent.name} image is missing", path)
        frames.append(frame)
    return frames


def _find_models(frames: list, models_dir: Path) -> dict:
    """{obj_id: obj_NN.ply} of every object the frames list, sorted; `InputError` naming the
    PLY of an object without a model, or without points."""
    models = {}
    for frame in frames:
        for obj_id in frame.obj_ids:
            if obj_id in models:
                continue
            mesh = models_dir / f"obj_{obj_id:02d}.ply"
            if not mesh.is_file():
                raise InputError(f"object {obj_id} of frame {frame.index} ({frame.source}) has no model", mesh)
            if _ply_vertex_count(mesh) == 0:
                raise InputError(f"model of object {obj_id} has no points (its header says element vertex 0)", mesh)
            models[obj_id] = mesh
    return dict(sorted(models.items()))


def _ply_vertex_count(path: Path) -> int | None:
    """The vertex count a PLY header gives, None where it gives none (the mesh loader judges those)."""
    with open(path, "rb") as handle:
        header = handle.read(4096).split(b"end_header")[0]
    found = re.search(rb"^element vertex ([0-9]+)\s*$", header, re.MULTILINE)
    return int(found.group(1)) if found else None


def _checked_size(frame: _Frame) -> tuple:
    """(height, width) of the frame's colour image; `InputError` naming its depth or mask
    image when that one's header gives another size."""
    size = image_size(frame.rgb)
    for path in (frame.depth, frame.mask):
        other = image_size(path)
        if other != size:
            raise InputError(f"{path.parent.name} image is {other[1]}x{other[0]}, colour image {size[1]}x{size[0]}",
                             path)
    return size


# =========================================================================== one frame


def frame_sample(frame: _Frame, models: dict, renderer, holefill: str = DEFAULT_METHOD, timer=None,
                 tolerance_mm: float = VISIB_TOLERANCE_MM):
    """(Sample, 0 instances dropped) of one frame of `scan_linemod`; ``models``: object id ->
    `ObjectModel`. `InputError` naming the image that cannot be decoded or does not fit."""
    timer = timer or StageTimer()
    with timer("read"):
        rgb, depth = load_rgbd(frame.rgb, frame.depth, frame.camera["depth_scale"])
        own = next((k for k, obj_id in enumerate(frame.obj_ids) if obj_id == frame.folder), None)
        mask = None if own is None else _read_mask(frame.mask, depth.shape)
    gt = [(obj_id, np.hstack([R, t[:, None] / 1000.0])) for obj_id, R, t in frame.gt]
    instance = None
    if mask is not None:
        with timer("masks"):
            instance = _instance_map(gt, own, mask, models, renderer, frame.camera["K"], depth, tolerance_mm)
    sample = assemble_sample(rgb, depth, frame.camera["K"], gt, models, renderer, holefill, instance,
                             timer=timer, tolerance_mm=tolerance_mm)
    return sample, 0


def _read_mask(path: Path, shape: tuple) -> np.ndarray:
    """(H,W) bool of a mask image (any channel count: nonzero is the object)."""
    mask = read_image(path, cv2.IMREAD_GRAYSCALE, "mask")
    if mask.shape != shape:
        raise InputError(f"mask is {mask.shape[1]}x{mask.shape[0]}, image {shape[1]}x{shape[0]}", path)
    return mask > 0


def _instance_map(gt: list, own: int, mask: np.ndarray, models: dict, renderer, K, depth, tolerance_mm) -> np.ndarray:
    """(H,W) uint8 instance map: instance ``own`` (index into ``gt``) where ``mask`` says so,
    the others rendered together (``own`` among them, so that it hides what lies behind it)
    and cut by the sensor ``depth``."""
    if len(gt) == 1:
        instance = np.zeros(mask.shape, np.uint8)
    else:
        pose4 = [to_homogeneous(pose[:, :3], pose[:, 3]) for _, pose in gt]
        instance = rendered_instances(gt, pose4, models, renderer, K, depth, tolerance_mm)
        instance[instance == own + 1] = 0
    instance[mask] = own + 1
    return instance


# =========================================================================== the conversion


@stop_signals_first
def from_linemod(root, out_dir, renderer, objects=None, split: str = "test", shard_size: int = 500,
                 n_keypoints: int = 8, holefill: str = DEFAULT_METHOD, keypoints_dir=None, progress=None,
                 visib_tolerance_mm: float = VISIB_TOLERANCE_MM, workers: int = 1, shard_index: int = 0,
                 num_shards: int = 1) -> dict:
    """Convert LineMOD frames of the preprocessed layout into a kpgen dataset in ``out_dir``.

    Args:
        root: the ``Linemod_preprocessed`` folder (holding ``data/NN/`` and ``models/``).
        out_dir: the dataset folder to write; created when absent. A folder that already holds
            this very conversion is resumed; any other non-empty folder is refused.
        renderer: the `kpgen.render.renderer.Renderer` to use (its owner makes and closes it).
        objects: object names (``ape``, ``cam``, ... as FFB6D names them) whose folders to
            convert; every folder under ``data/`` when None.
        split: "train" or "test" (the folders' train.txt / test.txt), or "all" (every frame
            of their gt.yml).
        shard_size: most samples per shard (a shard also ends where the image size changes).
        n_keypoints: keypoints per object for the manifest's library.
        holefill: the `kpgen.datasets.synth.holefill.fill_depth` method of ``depth_filled``.
        keypoints_dir: a folder of FFB6D point files (``NAME_N_kps.txt``, ``NAME_corners.txt``;
            FFB6D's ``kps_orb9_fps/``) used as the library's keypoints and corners; without it,
            ``kpgen select`` files next to the meshes are used, or SIFT-FPS runs.
        progress: called as ``progress(done, total)`` after each shard (frames of this run).
        visib_tolerance_mm: the depth tolerance of the rendered masks of the other objects.
        workers, shard_index, num_shards: processes making the shards, and this job's share
            of them (`run_import`); the bytes are those of one worker and one job.

    Per frame (folder, then frame order; named [NN, frame] in the manifest): every object
    gt.yml lists, ``pose`` (``R = cam_R_m2c``, ``t = cam_t_m2c / 1000``), ``K`` from info.yml,
    ``depth`` (``png * depth_scale``, mm), ``depth_filled``, ``rgb``; the instance map takes
    object NN from ``mask/`` and renders the others; ``visib_fract`` and ``bbox_visib`` are
    computed from it, over each whole silhouette rendered alone (as BOP counts), ``seed`` -1.
    Library: object id NN, the FFB6D name, ``models/obj_NN.ply`` in mm, eggbox and glue
    symmetric (and objects models_info.yml gives symmetries).

    Returns a summary: out_dir, samples, shards, shards_written, shards_resumed,
    shards_made_elsewhere (`run_import`), folders, objects, instances_dropped (0), seconds (per
    stage) and notes. Raises `InputError` naming the file before anything is written on a
    missing file or malformed table, an object without a model or a model without points,
    images whose sizes differ, and keypoint files that do not hold ``n_keypoints`` (corners: 8)
    finite points.
    """
    check_share(workers, shard_index, num_shards)  # before the scan (minutes for a whole dataset)
    root = Path(root).absolute()
    scan = scan_linemod(root, objects, split)
    with signals_held():  # whole, see run_import
        from kpgen.datasets.library import imported_object

    library = [imported_object(obj_id, OBJECT_NAMES.get(obj_id, f"obj_{obj_id:02d}"), mesh, "mm",
                               scan.symmetric[obj_id], keypoints_dir, n_keypoints)
               for obj_id, mesh in scan.models.items()]
    source = {"kind": "linemod", "root": str(root), "split": split, "folders": scan.folders}
    settings = import_settings("linemod", shard_size, n_keypoints, holefill, keypoints_dir,
                               visib_tolerance_mm=float(visib_tolerance_mm))
    make_sample = partial(frame_sample, holefill=holefill, tolerance_mm=visib_tolerance_mm)
    plan = ImportPlan(source, settings, library, scan.frames, make_sample, scan.notes)
    summary = run_import(plan, out_dir, renderer, progress, workers, shard_index, num_shards)
    return dict(summary, folders=scan.folders)
