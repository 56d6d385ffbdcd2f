"""The YCB-Video import job: frames of the dataset's own layout (`kpgen.datasets.formats.ycbv`) as shards.

`scan_ycbv` finds and checks every frame to convert before anything is written (the four
files there, meta.mat's keys and shapes, class ids within the class list, the three images of
one size from their headers, the models), `frame_sample` turns one frame into a shard `Sample`,
`from_ycbv` hands both to the shared import job (`kpgen.datasets.convert.frames`).

Per instance: the pose and K of meta.mat as they are, the mask ``label == class id`` (one
instance per class), the visible fraction as the BOP toolkit counts it (mask pixels over the
model's whole silhouette rendered alone at the pose, the part outside the image included) and
the visible box from the mask. Frames are named (video, frame); data_syn frames
(`DATA_SYN_SCENE`, frame). Objects with only ``points.xyz`` (no mesh) are left out with a note:
the visible fraction and the verification re-render need a surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from kpgen.datasets.convert.frames import ImportPlan, assemble_sample, import_settings, run_import
from kpgen.datasets.formats.ycbv import (FRAME_FILES, FrameId, Meta, YCBV_SYMMETRIC, frame_paths, load_classes,
                                         load_image_set, load_meta, model_file)
from kpgen.datasets.store.batch import check_share
from kpgen.datasets.synth.holefill import DEFAULT_METHOD
from kpgen.errors import InputError
from kpgen.io import image_size, read_image
from kpgen.signals import signals_held, stop_signals_first
from kpgen.timing import StageTimer

__all__ = ["from_ycbv", "scan_ycbv", "YcbvScan", "frame_sample"]

NAMED_SPLITS = ("all", "data_syn")  # the others are image set names or files


@dataclass
class _Frame:
    id: FrameId
    paths: dict  # FRAME_FILES suffix -> path
    meta: Meta
    size: tuple = None  # (height, width), from the image headers

    @property
    def name(self) -> tuple:
        return self.id.name

    @property
    def obj_ids(self) -> list:
        return [int(c) for c in self.meta.class_ids]

    @property
    def source(self) -> Path:
        """The file that lists the frame's ground truth."""
        return self.paths["meta.mat"]


@dataclass
class YcbvScan:
    """What `scan_ycbv` found: the frames (scene, then frame order), the class names, the
    object ids with a mesh (``meshes``: id -> path), the videos converted, and notes."""

    frames: list
    classes: list
    meshes: dict
    videos: list
    notes: list


# =========================================================================== the scan


def scan_ycbv(root, split: str = "all", videos=None) -> YcbvScan:
    """Read and check all that `from_ycbv` needs of ``root`` before it converts a frame (see
    the module docstring); decodes no image. `InputError` naming the file or folder."""
    root = Path(root).absolute()
    if not root.is_dir():
        raise InputError("no such YCB-Video folder", root)
    classes = load_classes(root)
    ids = _select_videos(_frame_ids(root, split), videos, root, split)
    frames = [_checked_frame(root, frame_id, len(classes)) for frame_id in ids]
    meshes, notes = _find_models(root, classes, {c for f in frames for c in f.obj_ids})
    return YcbvScan(frames, classes, meshes, sorted({f.id.video for f in frames if f.id.video is not None}), notes)


def _frame_ids(root: Path, split: str) -> list:
    """The sorted `FrameId` of ``split``: every frame found ("all"), data_syn's, or an image set
    (ROOT/image_sets/SPLIT.txt or a file)."""
    if split == "all":
        found = _found_frames(root / "data", True) + _found_frames(root / "data_syn", False)
    elif split == "data_syn":
        found = _found_frames(root / "data_syn", False)
    else:
        listed = root / "image_sets" / f"{split}.txt"
        if not listed.is_file() and not Path(split).is_file():
            sets = sorted(p.stem for p in (root / "image_sets").glob("*.txt")) if (root / "image_sets").is_dir() else []
            raise InputError(f"split {split!r} is neither all, data_syn, an image set here (image_sets has: "
                             f"{', '.join(sets) or 'none'}) nor a file", listed)
        return load_image_set(listed if listed.is_file() else Path(split))
    if not found:
        raise InputError(f"no frames (XXXXXX-color.png, -depth.png, -label.png, -meta.mat) for split {split!r}",
                         root / ("data_syn" if split == "data_syn" else "data"))
    return sorted(found, key=FrameId.sort_key)


def _found_frames(folder: Path, videos: bool) -> list:
    """`FrameId` of every frame that has any of its files in ``folder`` (its video folders
    when ``videos``); [] when the folder is absent."""
    if not folder.is_dir():
        return []
    found = set()
    places = sorted(p for p in folder.iterdir() if p.is_dir() and p.name.isdigit()) if videos else [folder]
    for place in places:
        for path in place.iterdir():
            stem, _, suffix = path.name.partition("-")
            if suffix in FRAME_FILES and stem.isdigit():
                found.add(FrameId(int(place.name) if videos else None, int(stem)))
    return list(found)


def _select_videos(ids: list, videos, root: Path, split: str) -> list:
    """The frames of ``ids`` in ``videos`` (ints; all when None); `InputError` for a video that
    has no frame in the split."""
    if videos is None:
        return ids
    wanted = set(videos)
    present = {f.video for f in ids}
    absent = sorted(wanted - present)
    if absent:
        raise InputError(f"video {absent[0]:04d} has no frame in split {split!r}", root / "data" / f"{absent[0]:04d}")
    return [f for f in ids if f.video in wanted]


def _checked_frame(root: Path, frame_id: FrameId, class_count: int) -> _Frame:
    """The frame with its meta.mat read and checked, its files there and of one size."""
    paths = frame_paths(root, frame_id)
    for path in paths.values():
        if not path.is_file():
            raise InputError(f"frame {frame_id} lacks its {path.name.partition('-')[2]}", path)
    meta = load_meta(paths["meta.mat"])
    outside = [int(c) for c in meta.class_ids if not 1 <= c <= class_count]
    if outside:
        raise InputError(f"class id {outside[0]} is outside the {class_count} classes of the class list",
                         paths["meta.mat"])
    if len(set(meta.class_ids.tolist())) != len(meta.class_ids):
        raise InputError("cls_indexes names a class twice (label.png holds one instance per class)",
                         paths["meta.mat"])
    size = image_size(paths["color.png"])
    for suffix in ("depth.png", "label.png"):
        other = image_size(paths[suffix])
        if other != size:
            raise InputError(f"{suffix.split('.')[0]} image is {other[1]}x{other[0]}, colour image "
                             f"{size[1]}x{size[0]}", paths[suffix])
    return _Frame(frame_id, paths, meta, size)


def _find_models(root: Path, classes: list, used: set) -> tuple:
    """({class id: mesh path} of the used classes with a mesh, notes on those without);
    `InputError` when none has one."""
    models_dir = root / "models"
    meshes, notes = {}, []
    for class_id in sorted(used):
        name = classes[class_id - 1]
        path = model_file(models_dir, name)
        if path is None:
            notes.append(f"object {class_id} ({name}) has no model in {models_dir / name}; its instances are dropped")
        elif path.suffix == ".xyz":
            notes.append(f"object {class_id} ({name}) has only {path.name}, no mesh (textured.obj or "
                         f"textured_simple.obj) to render its silhouette; its instances are dropped")
        else:
            meshes[class_id] = path
    if not meshes:
        raise InputError("no object of the frames has a mesh (models/NAME/textured.obj or textured_simple.obj)",
                         models_dir)
    return meshes, notes


# =========================================================================== one frame


def _read_frame(frame: _Frame) -> tuple:
    """(rgb (H,W,3) uint8, depth (H,W) uint16 mm, label (H,W) uint8 class ids) of a scanned
    frame; `InputError` naming the image that cannot be decoded or does not fit."""
    paths = frame.paths
    rgb = np.ascontiguousarray(cv2.cvtColor(read_image(paths["color.png"], cv2.IMREAD_COLOR, "colour image"),
                                            cv2.COLOR_BGR2RGB))
    raw = read_image(paths["depth.png"], cv2.IMREAD_UNCHANGED, "depth image")
    label = read_image(paths["label.png"], cv2.IMREAD_UNCHANGED, "label image")
    for image, path in ((raw, paths["depth.png"]), (label, paths["label.png"])):
        if image.ndim != 2 or image.shape != rgb.shape[:2]:
            raise InputError(f"image must have one channel and the colour image's size {rgb.shape[1]}x"
                             f"{rgb.shape[0]}, has shape {image.shape}", path)
    mm = np.rint(raw.astype(np.float64) * (1000.0 / frame.meta.factor_depth))
    return rgb, np.clip(mm, 0, 65535).astype(np.uint16), label


def frame_sample(frame: _Frame, models: dict, renderer, holefill: str = DEFAULT_METHOD, timer=None) -> tuple:
    """(Sample, instances dropped for want of a mesh) of one scanned frame; ``models``: class
    id -> `ObjectModel`."""
    timer = timer or StageTimer()
    with timer("read"):
        rgb, depth, label = _read_frame(frame)
    kept = [k for k, c in enumerate(frame.meta.class_ids) if int(c) in models]
    with timer("masks"):
        instance = np.zeros(label.shape, np.uint8)
        for position, k in enumerate(kept, 1):
            instance[label == frame.meta.class_ids[k]] = position
    gt = [(int(frame.meta.class_ids[k]), frame.meta.poses[k]) for k in kept]
    sample = assemble_sample(rgb, depth, frame.meta.K, gt, models, renderer, holefill, instance, timer=timer)
    return sample, len(frame.meta.class_ids) - len(kept)


# =========================================================================== the conversion


def _library(scan: YcbvScan, keypoints_dir, n_keypoints: int) -> list:
    """The `LibraryObject` of each object with a mesh: class id, name, metres, the paper's
    symmetric five, and with ``keypoints_dir`` its FFB6D point files (`imported_object`)."""
    with signals_held():  # whole, see run_import
        from kpgen.datasets.library import imported_object
    return [imported_object(class_id, scan.classes[class_id - 1], mesh, "m",
                            scan.classes[class_id - 1] in YCBV_SYMMETRIC, keypoints_dir, n_keypoints)
            for class_id, mesh in scan.meshes.items()]


@stop_signals_first
def from_ycbv(root, out_dir, renderer, split: str = "all", videos=None, shard_size: int = 500, n_keypoints: int = 8,
              holefill: str = DEFAULT_METHOD, keypoints_dir=None, progress=None, workers: int = 1,
              shard_index: int = 0, num_shards: int = 1) -> dict:
    """Convert YCB-Video frames in the dataset's own layout into a kpgen dataset in ``out_dir``.

    Args:
        root: the YCB-Video folder (data/, data_syn/, image_sets/, models/, classes.txt).
        out_dir: the dataset folder; created when absent; a folder holding this very
            conversion is resumed, any other non-empty folder refused.
        renderer: the `kpgen.render.renderer.Renderer` (its owner makes and closes it).
        split: "all" (every frame found under data/ and data_syn/), "data_syn", the name of an
            image set in ROOT/image_sets (train, val, keyframe, ...) or an image set file.
        videos: video numbers (ints) to keep; None keeps all (data_syn frames have none).
        shard_size: most samples per shard. n_keypoints: keypoints per object.
        holefill: the `kpgen.datasets.synth.holefill.fill_depth` method of ``depth_filled``.
        keypoints_dir: a folder of FFB6D point files (its ``ycb_kps/``): ``NAME_N_kps.txt`` for
            every object converted and, where there, ``NAME_corners.txt``, used as they are.
        progress: ``progress(done, total)`` after each shard (frames of this run).
        workers, shard_index, num_shards: processes making the shards, and this job's share
            of them (`run_import`); the bytes are those of one worker and one job.

    Keypoints come from ``keypoints_dir``, else from ``kpgen select`` files next to the mesh;
    without either, a mesh without texture or vertex colours (as when its MTL names an absent
    texture_map.png) gets plain FPS on its surface, said in a note, and a textured one SIFT-FPS.

    Returns the `run_import` summary (its notes hold the scan's) plus ``videos``; `InputError`
    naming the file on bad input, everything but the image data and the meshes checked before
    anything is written (a failed conversion leaves the folder as it was found).
    """
    check_share(workers, shard_index, num_shards)  # before the scan (minutes for a whole dataset)
    root = Path(root).absolute()
    scan = scan_ycbv(root, split, videos)
    library = _library(scan, keypoints_dir, n_keypoints)
    source = {"kind": "ycbv", "root": str(root), "split": split,
              "videos": None if videos is None else sorted(set(videos))}
    settings = import_settings("ycbv", shard_size, n_keypoints, holefill, keypoints_dir)
    plan = ImportPlan(source, settings, library, scan.frames, partial(frame_sample, holefill=holefill), scan.notes)
    summary = run_import(plan, out_dir, renderer, progress, workers, shard_index, num_shards)
    return dict(summary, videos=scan.videos)
