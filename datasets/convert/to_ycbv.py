"""The YCB-Video export job: a kpgen dataset of shards in YCB-Video's own layout, as the loaders
of PoseCNN, DenseFusion, PVN3D and FFB6D (their ``ycb_dataset.py``) read it.

    OUT/data/NNNN/XXXXXX-{color.png,depth.png,label.png,meta.mat,box.txt}   (--as data, the default)
    OUT/data_syn/XXXXXX-{color.png,depth.png,label.png,meta.mat,box.txt}    (--as data_syn)
    OUT/image_sets/train.txt      every exported frame, one NNNN/XXXXXX (or data_syn/XXXXXX) line
    OUT/classes.txt, OUT/image_sets/classes.txt     the class names, class id = line
    OUT/models/NAME/points.xyz, textured_simple.obj (+ .mtl, texture_map.png)   metres
    OUT/ycb_kps/NAME_N_kps.txt, NAME_corners.txt    the library keypoints and corners, FFB6D's names

Per frame: ``color.png`` the RGB (PNG, BGR on disk as OpenCV writes it), ``depth.png`` the
sensor depth (not the filled one) in 0.1 mm (``factor_depth`` 10000: mm x 10, clipped at
6.5535 m), ``label.png`` the instance map with each instance's pixels set to its class id,
``meta.mat`` (`save_meta`: poses, cls_indexes, intrinsic_matrix, factor_depth, center = the
projected object origin, and with ``vertmap`` the object-frame coordinates of each labelled
pixel, from the instance rendered alone at its pose; the release's
``rotation_translation_matrix``, the camera's pose in a world frame kpgen does not have, is
left out), ``box.txt`` (per instance ``NAME x1 y1 x2 y2``: the extent of the mesh's projected
vertices cut to the image, as the release's boxes are).

Class ids (`class_table`): a library of YCB-Video's own objects (every id in 1..21 named as
YCB-Video names that class) keeps its ids, and classes.txt lists all 21 names; any other
library gets class ids 1..n in object id order (so ids 1..n are kept), classes.txt its names.

Frame names (`frame_names`), from the frames of `frame_ids` (an importer's recorded ids, else
shard index and position in the shard): with ``data``, video = the frame's scene id (the
YCB-Video video, the BOP scene, the shard index) and frame = its image id, plus one for every
frame when some image id is 0 (YCB-Video numbers frames from 1); ``video`` puts all frames in
that video, numbered 1, 2, ... in sample order. With ``data_syn``, the frame numbers of the
data rule when all samples share one scene, else 1, 2, ... in sample order.

One instance per class and frame: label.png and meta.mat cannot hold two instances of one
class. Such a frame is refused, naming it and the class, unless ``split_instances``: then it
is written as several frames of the same images, the first holding the first instance of each
class, the next the second ones, and so on; the extra frames take the numbers after the last
frame of their video (the other instances' pixels are background in each label.png). Frames
without any instance are left out with a note (meta.mat needs at least one object).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kpgen.datasets.convert.export import load_models, object_entries, staged_export
from kpgen.datasets.formats.ycbv import (DATA_SYN_SCENE, FrameId, YCBV_CLASSES, frame_file, save_box, save_classes,
                                         save_depth, save_image_set, save_label, save_meta, save_model, save_points)
from kpgen.datasets.store.shards import Dataset, MANIFEST, frame_ids, read_sample
from kpgen.errors import InputError
from kpgen.geometry import backproject_pixels, project, to_homogeneous
from kpgen.io import write_atomic, write_image
from kpgen.signals import raise_pending_stop, stop_signals_first

__all__ = ["export_ycbv", "class_table", "frame_names", "LAYOUTS", "MAX_CLASSES"]

LAYOUTS = ("data", "data_syn")
MAX_CLASSES = 255  # label.png is uint8, 0 the background
POINTS_XYZ = 10000  # most mesh vertices written to models/NAME/points.xyz
MAX_VIDEO, MAX_FRAME = 9999, 999999  # NNNN, XXXXXX


@dataclass
class _Frame:
    """One frame to write: the sample, its YCB-Video name, the instances (positions in the
    sample) it holds."""

    index: int
    name: FrameId
    instances: list


@stop_signals_first
def export_ycbv(dataset_dir, out_dir, renderer=None, layout: str = "data", video: int | None = None,
                vertmap: bool = False, split_instances: bool = False) -> dict:
    """Write the kpgen dataset ``dataset_dir`` in YCB-Video's layout into ``out_dir`` (see the
    module docstring), refused when it exists and is not empty; written to a temporary sibling
    folder and renamed at the end, so a failed export leaves nothing.

    Args:
        layout: "data" (``data/NNNN/XXXXXX-*``) or "data_syn" (``data_syn/XXXXXX-*``).
        video: the video number (0..9999) of every frame, numbered 1, 2, ... in sample order;
            None names them by `frame_names`' rule. Only with "data".
        vertmap: add ``vertmap`` to each meta.mat (needs ``renderer``, a
            `kpgen.render.renderer.Renderer`, whose owner makes and closes it).
        split_instances: write a frame with two instances of one class as several frames
            instead of refusing it.

    Meshes load from the manifest objects' "mesh" paths and "units". Returns a summary:
    out_dir, layout, frames, videos, instances, classes, notes. `InputError` (one line) on
    bad input, checked before anything is written: an output folder that is not empty,
    objects without a name usable as a class name, more than 255 classes, a frame with two
    instances of one class, frames that have no YCB-Video name.
    """
    if layout not in LAYOUTS:
        raise InputError(f"layout {layout!r} is neither of {', '.join(LAYOUTS)}")
    if vertmap and renderer is None:
        raise ValueError("vertmap needs a renderer")
    dataset = Dataset(dataset_dir)
    out_dir = Path(out_dir).absolute()
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise InputError("YCB-Video output folder exists and is not empty; choose a new folder", out_dir)
    manifest_path = Path(dataset_dir) / MANIFEST
    entries = dict(sorted(object_entries(dataset, manifest_path).items()))
    classes, class_of = class_table(entries, manifest_path)
    frames, notes = _plan(dataset, frame_names(frame_ids(dataset), layout, video, manifest_path), class_of,
                          classes, split_instances, manifest_path)
    models, model_notes = load_models(entries, manifest_path)
    notes += model_notes
    with staged_export(out_dir) as tmp:
        notes += _write_objects(tmp, entries, models, class_of, classes)
        clipped = instances = 0
        for frame in frames:
            raise_pending_stop()  # a stop signal that landed in a finaliser was swallowed there
            clipped += _write_frame(tmp, dataset, frame, models, class_of, classes, renderer if vertmap else None)
            instances += len(frame.instances)
        if clipped:
            notes.append(f"{clipped} depth pixels beyond 6.5535 m were clipped to 65535 (depth.png holds 0.1 mm)")
        save_image_set(tmp / "image_sets" / "train.txt", sorted((f.name for f in frames), key=FrameId.sort_key))
    return {"out_dir": str(out_dir), "layout": layout, "frames": len(frames),
            "videos": sorted({f.name.video for f in frames if f.name.video is not None}), "instances": instances,
            "classes": {class_of[obj_id]: entries[obj_id]["name"] for obj_id in sorted(entries)}, "notes": notes}


# =========================================================================== checks and names


def _usable_name(name) -> bool:
    """A class name: a folder name under models/, one word of box.txt, one line of classes.txt."""
    return (isinstance(name, str) and name not in ("", ".", "..") and name.isprintable()
            and not any(c.isspace() or c in "/\\" for c in name))


def class_table(entries: dict, manifest_path) -> tuple:
    """(class names in class order, {obj_id: class id}) of the library ``entries`` ({obj_id:
    manifest entry}): YCB-Video's ids and its 21 names for a library of YCB-Video objects (each
    id in 1..21 named as YCB-Video names it), else 1..n in object id order. `InputError`
    naming the manifest for a name that cannot be a class name, a name used twice, more than
    255 classes."""
    for obj_id, entry in entries.items():
        if not _usable_name(entry.get("name")):
            raise InputError(f"object {obj_id} has no name usable as a YCB-Video class name ({entry.get('name')!r}: "
                             f"it names models/NAME/ and is one word of box.txt: no spaces, no slashes)",
                             manifest_path)
    names = [entry["name"] for entry in entries.values()]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InputError(f"two objects are named {twice[0]!r}; YCB-Video classes need distinct names", manifest_path)
    if len(entries) > MAX_CLASSES:
        raise InputError(f"the library has {len(entries)} objects; label.png (uint8) holds at most {MAX_CLASSES} "
                         f"classes", manifest_path)
    if entries and all(1 <= i <= len(YCBV_CLASSES) and e["name"] == YCBV_CLASSES[i - 1] for i, e in entries.items()):
        return list(YCBV_CLASSES), {obj_id: obj_id for obj_id in entries}
    return names, {obj_id: k + 1 for k, obj_id in enumerate(entries)}


def frame_names(ids: list, layout: str, video: int | None, manifest_path) -> list:
    """The `FrameId` of each sample of ``ids`` ((scene, image) pairs, `frame_ids`), by the rule
    of the module docstring; `InputError` for a name outside NNNN (0..9999) / XXXXXX (1..999999)."""
    if layout == "data_syn" and video is not None:
        raise InputError("--video names a folder of data/; data_syn frames have none (leave out --video or "
                         "use --as data)")
    if video is not None and not 0 <= video <= MAX_VIDEO:
        raise InputError(f"--video {video} is no YCB-Video video number (0..{MAX_VIDEO})")
    offset = 1 if any(im_id == 0 for _, im_id in ids) else 0
    if video is not None:
        names = [FrameId(video, k + 1) for k in range(len(ids))]
    elif layout == "data":
        names = [FrameId(scene, im_id + offset) for scene, im_id in ids]
    elif len({scene for scene, _ in ids}) <= 1:
        names = [FrameId(None, im_id + offset) for _, im_id in ids]
    else:
        names = [FrameId(None, k + 1) for k in range(len(ids))]
    for index, (name, frame) in enumerate(zip(names, ids)):
        if name.video is not None and not 0 <= name.video <= MAX_VIDEO:
            where = "a data_syn frame" if name.video == DATA_SYN_SCENE else f"scene {name.video}"
            raise InputError(f"frame {list(frame)} of sample {index} is {where}, no video of data/ "
                             f"(0..{MAX_VIDEO}); use --as data_syn or --video N", manifest_path)
        if not 1 <= name.frame <= MAX_FRAME:
            raise InputError(f"frame {list(frame)} of sample {index} has no YCB-Video frame number "
                             f"(1..{MAX_FRAME}); use --video N to number the frames 1, 2, ...", manifest_path)
    return names


def _plan(dataset: Dataset, names: list, class_of: dict, classes: list, split_instances: bool,
          manifest_path: Path) -> tuple:
    """([_Frame] to write, notes), from the shards' obj_id columns (no image is read)."""
    obj_ids = [row[row >= 0] for shard in dataset.shards for row in shard.column("obj_id")]
    frames, notes, extra = [], [], []
    for index, (name, ids) in enumerate(zip(names, obj_ids)):
        unknown = [int(i) for i in ids if int(i) not in class_of]
        if unknown:
            raise InputError(f"sample {index}: object {unknown[0]} is not in the manifest's objects", manifest_path)
        if not len(ids):
            notes.append(f"frame {name} (sample {index}) has no instance: left out (meta.mat needs an object)")
            continue
        seen, parts = {}, []
        for k, obj_id in enumerate(ids.tolist()):
            part = seen.get(obj_id, 0)
            seen[obj_id] = part + 1
            if part == len(parts):
                parts.append([])
            parts[part].append(k)
        if len(parts) > 1 and not split_instances:
            twice = next(i for i, n in seen.items() if n > 1)
            raise InputError(f"frame {name} (sample {index}) holds {seen[twice]} instances of class "
                             f"{class_of[twice]} ({classes[class_of[twice] - 1]}); label.png and meta.mat hold one "
                             f"per class: use --split-instances to write it as several frames", manifest_path)
        frames.append(_Frame(index, name, parts[0]))
        extra += [(index, name, part) for part in parts[1:]]
    last = {}
    for frame in frames:
        last[frame.name.video] = max(last.get(frame.name.video, 0), frame.name.frame)
    for index, name, part in extra:
        last[name.video] += 1
        if last[name.video] > MAX_FRAME:
            raise InputError(f"splitting frame {name} needs frame numbers beyond {MAX_FRAME}", manifest_path)
        frames.append(_Frame(index, FrameId(name.video, last[name.video]), part))
    if extra:
        notes.append(f"{len(extra)} frames added for instances of a class seen twice in one frame (--split-instances)")
    return frames, notes


# =========================================================================== writing


def _write_objects(root: Path, entries: dict, models: dict, class_of: dict, classes: list) -> list:
    """classes.txt (twice), models/NAME/ and ycb_kps/; notes."""
    from kpgen.keypoints.files import points_text

    for folder in (root / "image_sets", root / "models", root / "ycb_kps"):
        folder.mkdir()
    save_classes(root / "classes.txt", classes)
    save_classes(root / "image_sets" / "classes.txt", classes)
    notes = []
    for obj_id, entry in entries.items():
        name, model = entry["name"], models[obj_id]
        folder = root / "models" / name
        folder.mkdir()
        vertices = model.vertices
        save_points(folder / "points.xyz", vertices[:: max(1, len(vertices) // POINTS_XYZ)])
        if not save_model(folder, model):
            source = Path(entry["mesh"])
            shutil.copyfile(source, folder / source.name)
            notes.append(f"object {obj_id} ({name}): its mesh cannot be written as textured_simple.obj; copied as "
                         f"it is ({source.name}, without the files it names), which from-ycbv does not read")
        keypoints = np.asarray(entry.get("keypoints") or [], dtype=np.float64).reshape(-1, 3)
        if len(keypoints):
            write_atomic(root / "ycb_kps" / f"{name}_{len(keypoints)}_kps.txt", points_text(keypoints).encode())
        else:
            notes.append(f"object {obj_id} ({name}) has no keypoints in the manifest: no ycb_kps/{name}_N_kps.txt")
        if entry.get("corners") is not None:
            corners = np.asarray(entry["corners"], dtype=np.float64).reshape(-1, 3)
            write_atomic(root / "ycb_kps" / f"{name}_corners.txt", points_text(corners).encode())
    return notes


def _write_frame(root: Path, dataset: Dataset, frame: _Frame, models: dict, class_of: dict, classes: list,
                 renderer) -> int:
    """One frame's five files (see the module docstring); the depth pixels clipped."""
    sample = read_sample(dataset, frame.index, skip=("depth_filled",))
    height, width = sample.instance.shape
    K = np.asarray(sample.K, dtype=np.float64)
    label = np.zeros((height, width), np.uint8)
    poses, centers, boxes, ids = [], [], [], []
    vertmap = None if renderer is None else np.zeros((height, width, 3), np.float32)
    for k in frame.instances:
        obj_id = int(sample.obj_id[k])
        pose = sample.pose[k].astype(np.float64)
        pose4 = to_homogeneous(pose[:, :3], pose[:, 3])
        mask = sample.instance == k + 1
        label[mask] = class_of[obj_id]
        ids.append(class_of[obj_id])
        poses.append(pose)
        centers.append(project(K, pose4, np.zeros((1, 3)))[0][0])
        boxes.append(_box(models[obj_id], pose4, K, width, height))
        if vertmap is not None:
            _, depth = renderer.render_masks([(models[obj_id], pose4)], K, width, height)
            rows, cols = np.nonzero(mask & (depth > 0))
            points = backproject_pixels(depth, K, rows, cols)
            vertmap[rows, cols] = (points - pose[:, 3]) @ pose[:, :3]  # R^T (X - t)
    path = lambda suffix: frame_file(root, frame.name, suffix)  # noqa: E731
    path("meta.mat").parent.mkdir(parents=True, exist_ok=True)
    write_image(path("color.png"), cv2.cvtColor(sample.rgb, cv2.COLOR_RGB2BGR), "colour image")
    clipped = save_depth(path("depth.png"), sample.depth)
    save_label(path("label.png"), label)
    save_meta(path("meta.mat"), np.stack(poses), ids, K, np.stack(centers), vertmap)
    save_box(path("box.txt"), [classes[c - 1] for c in ids], boxes)
    return clipped


def _box(model, pose4: np.ndarray, K: np.ndarray, width: int, height: int) -> list:
    """x1, y1, x2, y2: the extent of the mesh's projected vertices (those in front of the
    camera), cut to the image [0, W] x [0, H]."""
    uv, z = project(K, pose4, model.vertices)
    uv = uv[z > 1e-6]
    if not len(uv):
        return [0.0, 0.0, 0.0, 0.0]
    low, high = uv.min(axis=0), uv.max(axis=0)
    return [float(np.clip(low[0], 0, width)), float(np.clip(low[1], 0, height)),
            float(np.clip(high[0], 0, width)), float(np.clip(high[1], 0, height))]
