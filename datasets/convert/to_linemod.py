"""The LineMOD export job: a kpgen dataset of shards as the preprocessed LineMOD layout
(`kpgen.datasets.formats.linemod`) that the LineMOD loaders of DenseFusion, PVN3D and FFB6D
read, and that `kpgen.datasets.convert.from_linemod` reads back.

Folder NN holds every sample that shows object NN exactly once, as frame number = the
sample's index in the dataset (so one sample keeps one number in every folder it goes into).
Its gt.yml lists object NN first and then the sample's other instances, since the loaders
take the first entry of a frame (folder 02: the first with obj_id 2). The layout, the split
rule and the notes are in docs/datasets.md, "Export to LineMOD".
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from kpgen.datasets.convert.export import load_models, object_entries, staged_export, write_keypoint_record
from kpgen.datasets.formats.linemod import (frame_file, save_gt, save_info, save_model_ply, save_models_info,
                                            save_split)
from kpgen.datasets.store.shards import MANIFEST, Dataset, read_sample
from kpgen.datasets.synth.settings import INTRINSICS
from kpgen.errors import InputError
from kpgen.io import encode_image, write_atomic
from kpgen.signals import raise_pending_stop, signals_held, stop_signals_first

__all__ = ["export_linemod", "SPLITS", "KEYPOINTS_DIR"]

SPLITS = ("train", "test")
KEYPOINTS_DIR = "kps_orb9_fps"  # FFB6D's folder of LineMOD keypoint files (datasets/linemod/kps_orb9_fps/)
MAX_FOLDER_ID = 99  # folders and models are named by two digits
FFB6D_MODEL_POINTS = 2000  # FFB6D's get_pointxyz keeps 2000 of a model's vertices (and fails on fewer)
LINEMOD_SIZE = (480, 640)  # (height, width) that the loaders' pixel grids are made for


@stop_signals_first
def export_linemod(dataset_dir, out_dir, split: str = "train") -> dict:
    """Write the kpgen dataset ``dataset_dir`` in LineMOD's preprocessed layout in ``out_dir``
    (refused when it exists and is not empty); written to a temporary sibling folder and
    renamed at the end, so that an export is there whole or not at all.

    ``out_dir/data/NN/``: ``rgb/XXXX.png``, ``depth/XXXX.png`` (the sensor depth, uint16 mm),
    ``mask/XXXX.png`` (object NN's visible pixels, 255 in all three channels), ``gt.yml``
    (per frame object NN first, then the sample's other instances: cam_R_m2c row-major,
    cam_t_m2c mm, obj_bb the visible box [x, y, w, h] with w, h counting pixels, [0, 0, 0, 0]
    for an instance of which no pixel shows), ``info.yml`` (cam_K, depth_scale 1.0), and
    ``SPLIT.txt`` listing every frame of the folder (the other of train.txt / test.txt is
    written empty). Folder NN takes the samples that show object NN once; a sample showing it
    twice or more is left out of that folder (its one mask holds one instance), said in a note.
    XXXX is the sample's index in the dataset.

    ``out_dir/models/``: ``obj_NN.ply`` (ASCII, mm, see `save_model_ply`), ``models_info.yml``
    (diameter, min_*, size_* in mm, of the written vertices; ``kpgen_symmetric: true`` for
    symmetric objects), and ``obj_NN_K_kps.txt`` + ``obj_NN_keypoints.json``, which
    `from_linemod` reuses without ``keypoints_dir``. ``out_dir/kps_orb9_fps/``:
    ``NAME_K_kps.txt`` and ``NAME_corners.txt`` (metres) as FFB6D names its LineMOD keypoint
    files, NAME the library's object name.

    Meshes load from the manifest objects' "mesh" paths and "units". Returns a summary:
    out_dir, split, frames (samples written), folders ({"NN": frames}), objects, left_out
    ({"NN": samples that show object NN more than once}), notes. `InputError` before anything
    is written for a non-empty ``out_dir``, an object id outside 1..99, an object without a
    name (or with one that cannot name a file, or that another object has too), a sample with
    an object that the library lacks, and a mesh that does not load.
    """
    if split not in SPLITS:
        raise InputError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    dataset = Dataset(dataset_dir)
    out_dir = Path(out_dir).absolute()
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise InputError("LineMOD output folder exists and is not empty; choose a new folder", out_dir)
    manifest_path = Path(dataset_dir) / MANIFEST
    entries = _checked_entries(dataset, manifest_path)
    records = {record.id: record for record in dataset.records()}
    folders, left_out = _folder_frames(dataset, entries, manifest_path)
    models, notes = load_models(entries, manifest_path)
    with staged_export(out_dir) as tmp:
        notes += _export_models(tmp, out_dir, models, entries, records, dataset_dir)
        notes += _export_frames(tmp / "data", dataset, folders, split)
    for obj_id, count in left_out.items():
        which = "1 sample that shows it more than once is" if count == 1 else \
            f"{count} samples that show it more than once are"
        notes.append(f"object {obj_id} ({entries[obj_id]['name']}): {which} left out of data/{obj_id:02d} (a LineMOD "
                     f"frame holds one instance of its folder's object)")
    empty = [f"{obj_id} ({entries[obj_id]['name']})" for obj_id, frames in folders.items() if not frames]
    if empty:
        notes.append(f"no sample shows object {', '.join(empty)} once: it has a model but no data folder")
    written = sorted({index for frames in folders.values() for index in frames})
    return {"out_dir": str(out_dir), "split": split, "frames": len(written),
            "folders": {f"{obj_id:02d}": len(frames) for obj_id, frames in folders.items() if frames},
            "objects": sorted(models), "left_out": {f"{obj_id:02d}": n for obj_id, n in left_out.items()},
            "notes": notes}


# =========================================================================== checks


def _checked_entries(dataset: Dataset, manifest_path: Path) -> dict:
    """{obj_id: manifest entry} in id order, each with an id of 1..99 and a name that names a
    file and no other object; `InputError` naming the manifest and the object otherwise."""
    entries = dict(sorted(object_entries(dataset, manifest_path).items()))
    names = {}
    for obj_id, entry in entries.items():
        if not 1 <= obj_id <= MAX_FOLDER_ID:
            raise InputError(f"object {obj_id}: LineMOD names its folders and models by two-digit object ids, "
                             f"so ids must be 1..{MAX_FOLDER_ID}", manifest_path)
        name = entry.get("name")
        if not isinstance(name, str) or not name.strip():
            raise InputError(f"object {obj_id} has no name; its keypoint files ({KEYPOINTS_DIR}/NAME_8_kps.txt) "
                             f"are named by it", manifest_path)
        if name in (".", "..") or "/" in name or "\\" in name or not name.isprintable():
            raise InputError(f"object {obj_id}: name {name!r} cannot name a keypoint file", manifest_path)
        if name in names:
            raise InputError(f"objects {names[name]} and {obj_id} are both named {name!r}; their keypoint files "
                             f"need a name each", manifest_path)
        names[name] = obj_id
    return entries


def _folder_frames(dataset: Dataset, entries: dict, manifest_path: Path) -> tuple:
    """({obj_id: [sample index, ...] of the samples showing it once}, {obj_id: samples showing
    it more than once}), from the shards' obj_id columns (no image is decoded); `InputError`
    for a sample with an object that the manifest lacks."""
    folders, left_out = {obj_id: [] for obj_id in entries}, {}
    index = 0
    for shard in dataset.shards:
        for row in shard.column("obj_id"):
            ids = [int(i) for i in row if i >= 0]
            for obj_id in sorted(set(ids)):
                if obj_id not in entries:
                    raise InputError(f"sample {index}: object {obj_id} is not in the manifest's objects",
                                     manifest_path)
                if ids.count(obj_id) == 1:
                    folders[obj_id].append(index)
                else:
                    left_out[obj_id] = left_out.get(obj_id, 0) + 1
            index += 1
    return folders, left_out


# =========================================================================== models and keypoints


def _export_models(tmp: Path, out_dir: Path, models: dict, entries: dict, records: dict, dataset_dir) -> list:
    """``models/`` and ``kps_orb9_fps/`` written under ``tmp`` (to be renamed ``out_dir``); notes."""
    with signals_held():
        from kpgen.keypoints.files import points_text
        from kpgen.mesh import exact_diameter

    models_dir, keypoints_dir = tmp / "models", tmp / KEYPOINTS_DIR
    models_dir.mkdir()
    keypoints_dir.mkdir()
    info, notes = {}, []
    for obj_id, model in models.items():
        ply = models_dir / f"obj_{obj_id:02d}.ply"
        vertices, ply_notes = save_model_ply(ply, model)
        notes += ply_notes
        info[obj_id] = {"diameter": exact_diameter(vertices),
                        **{f"min_{a}": float(v) for a, v in zip("xyz", vertices.min(axis=0))},
                        **{f"size_{a}": float(v) for a, v in zip("xyz", np.ptp(vertices, axis=0))}}
        if entries[obj_id].get("symmetric"):
            info[obj_id]["kpgen_symmetric"] = True
        if len(vertices) < FFB6D_MODEL_POINTS:
            notes.append(f"object {obj_id} ({model.name}): {ply.name} has {len(vertices)} vertices; FFB6D's "
                         f"get_pointxyz samples {FFB6D_MODEL_POINTS} of them and fails on fewer")
        record, name = records[obj_id], entries[obj_id]["name"]
        write_atomic(keypoints_dir / f"{name}_{len(record.keypoints)}_kps.txt", points_text(record.keypoints).encode())
        write_atomic(keypoints_dir / f"{name}_corners.txt", points_text(record.corners).encode())
        write_keypoint_record(models_dir, ply.stem, ply, out_dir / "models" / ply.name, model, entries[obj_id],
                         dataset_dir)
    save_models_info(models_dir / "models_info.yml", info)
    return notes


# =========================================================================== frames


def _export_frames(data_dir: Path, dataset: Dataset, folders: dict, split: str) -> list:
    """``data/NN/`` of every object with frames; notes on intrinsics and image sizes that the
    loaders do not expect."""
    members = {}  # sample index -> the objects whose folders take it
    for obj_id, frames in folders.items():
        for index in frames:
            members.setdefault(index, set()).add(obj_id)
        if frames:
            for kind in ("rgb", "depth", "mask"):
                (data_dir / f"{obj_id:02d}" / kind).mkdir(parents=True)
    gt = {obj_id: {} for obj_id in folders}
    cameras = {obj_id: {} for obj_id in folders}
    other_k = other_size = 0
    linemod_K = np.array(INTRINSICS["linemod"][:4])
    for index in sorted(members):
        raise_pending_stop()  # a stop signal that landed in a finaliser was swallowed there
        sample = read_sample(dataset, index, skip=("depth_filled",))
        K = np.asarray(sample.K, dtype=np.float64)
        other_k += not np.allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], linemod_K, atol=1e-3)
        other_size += sample.depth.shape != LINEMOD_SIZE
        rgb = encode_image(".png", cv2.cvtColor(sample.rgb, cv2.COLOR_RGB2BGR))
        depth = encode_image(".png", sample.depth.astype(np.uint16))
        masks = [sample.instance == k + 1 for k in range(len(sample.obj_id))]
        instances = [(int(obj_id), pose[:, :3], pose[:, 3].astype(np.float64) * 1000.0, _visible_box(mask))
                     for obj_id, pose, mask in zip(sample.obj_id, sample.pose, masks)]
        for k, (obj_id, *_) in enumerate(instances):
            if obj_id not in members[index]:
                continue
            folder = data_dir / f"{obj_id:02d}"
            write_atomic(frame_file(folder, "rgb", index), rgb, "image")
            write_atomic(frame_file(folder, "depth", index), depth, "image")
            mask = np.repeat(masks[k][..., None], 3, axis=2).astype(np.uint8) * 255
            write_atomic(frame_file(folder, "mask", index), encode_image(".png", mask), "image")
            gt[obj_id][index] = [instances[k]] + instances[:k] + instances[k + 1:]
            cameras[obj_id][index] = K
    for obj_id, frames in folders.items():
        if not frames:
            continue
        folder = data_dir / f"{obj_id:02d}"
        save_gt(folder / "gt.yml", gt[obj_id])
        save_info(folder / "info.yml", cameras[obj_id])
        for name in SPLITS:
            save_split(folder / f"{name}.txt", frames if name == split else [])
    notes = []
    if other_k:
        notes.append(f"{other_k} of {len(members)} frames have other intrinsics than LineMOD's Kinect "
                     f"({', '.join(f'{v:g}' for v in linemod_K)}): info.yml holds them, but the LineMOD loaders of "
                     f"FFB6D, PVN3D and DenseFusion use that fixed K")
    if other_size:
        notes.append(f"{other_size} of {len(members)} frames are not 640x480, the size the LineMOD loaders of FFB6D, "
                     f"PVN3D and DenseFusion are made for")
    return notes


def _visible_box(mask: np.ndarray) -> list:
    """[x, y, w, h] of ``mask``'s pixels, w and h counting pixels (DenseFusion crops
    ``img[y:y + h, x:x + w]``); [0, 0, 0, 0] when it has none."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if not rows.size:
        return [0, 0, 0, 0]
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]
