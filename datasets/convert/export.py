"""What the exports (`to_bop`, `to_ycbv`, `to_linemod`) share: the library entries and meshes of
the dataset, the keypoint record next to an exported model, and the temporary folder an export
is written in and renamed from (`staged_export`)."""

import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from kpgen.datasets.store.shards import Dataset
from kpgen.errors import InputError
from kpgen.io import os_reason, write_atomic
from kpgen.signals import raise_pending_stop, signals_held


@contextmanager
def staged_export(out_dir: Path):
    """The temporary sibling folder of ``out_dir`` (absolute; empty or absent) to write an export
    in: renamed ``out_dir`` when the block ends, removed when it fails (`abandon`)."""
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        tmp.mkdir(parents=True)
        yield tmp
        raise_pending_stop()
        if out_dir.exists():
            out_dir.rmdir()
        os.replace(tmp, out_dir)
    except BaseException as error:
        abandon(error, tmp, out_dir)
        raise


def abandon(error: BaseException, tmp: Path, out_dir: Path):
    """Remove an export's temporary folder ``tmp`` after ``error``; raise it as an `InputError`
    naming the final path (under ``out_dir``) where it is a file or folder of the export not
    written; else return (the caller re-raises ``error``)."""
    shutil.rmtree(tmp, ignore_errors=True)
    raise_pending_stop()  # a stop signal that surfaced as another error: not the one to report
    if isinstance(error, OSError):  # a folder not made, the rename refused
        where = Path(error.filename) if error.filename else out_dir
        raise InputError(f"cannot write ({os_reason(error)}); nothing was exported",
                         final_path(where, tmp, out_dir)) from None
    if isinstance(error, InputError) and error.path and Path(error.path).is_relative_to(tmp):
        # a file of the export not written
        raise InputError(f"{error.problem}; nothing was exported", final_path(Path(error.path), tmp, out_dir)) \
            from None


def final_path(path: Path, tmp: Path, out_dir: Path) -> Path:
    """Where ``path``, a file of the export's temporary folder, was to end up."""
    return out_dir / path.relative_to(tmp) if path.is_relative_to(tmp) else path


def object_entries(dataset: Dataset, manifest_path: Path) -> dict:
    """{obj_id: manifest object entry}; `InputError` for an entry without an id."""
    entries = {}
    for entry in dataset.objects:
        try:
            entries[int(entry["id"])] = entry
        except (KeyError, TypeError, ValueError):
            raise InputError(f"object entry {entry!r} has no id", manifest_path) from None
    return entries


def load_models(entries: dict, manifest_path: Path, bop_names: bool = False) -> tuple:
    """({obj_id: ObjectModel} in id order, named as the library names them or, with
    ``bop_names``, obj_XXXXXX; notes on meshes changed since the dataset was made)."""
    with signals_held():  # imported when used (meshes), whole (see from_bop)
        from kpgen.mesh import load_model

    models, notes = {}, []
    for obj_id, entry in sorted(entries.items()):
        if "mesh" not in entry:
            raise InputError(f"object {obj_id} has no mesh path", manifest_path)
        name = f"obj_{obj_id:06d}" if bop_names else entry["name"]
        model = load_model(entry["mesh"], units=entry.get("units", "auto"), name=name)
        if entry.get("mesh_sha256") not in (None, model.mesh_hash):
            notes.append(f"object {obj_id}: mesh {entry['mesh']} changed since the dataset was made")
        models[obj_id] = model
    return models, notes


def write_keypoint_record(folder: Path, name: str, ply: Path, final_ply: Path, model, entry: dict, dataset_dir):
    """The library's keypoints next to the exported model ``ply`` (to be renamed ``final_ply``),
    recognised by `existing_keypoints`."""
    from kpgen.keypoints.files import FORMAT as KP_FORMAT, FORMAT_VERSION as KP_VERSION, points_text
    from kpgen.mesh import hash_mesh_files

    keypoints = np.asarray(entry["keypoints"], dtype=np.float64)
    record = {
        "format": KP_FORMAT, "format_version": KP_VERSION, "name": name,
        "mesh": {"path": str(final_ply), "sha256": hash_mesh_files(ply), "units": "mm", "scale_to_m": 0.001,
                 "diameter_m": model.diameter},
        "method": "copied", "source": {"dataset": str(Path(dataset_dir).absolute()), "object": entry.get("name"),
                                       "mesh": entry.get("mesh"), "mesh_sha256": entry.get("mesh_sha256")},
        "keypoints": [{"xyz": p.tolist()} for p in keypoints],
        "center": model.center.tolist(), "radius": model.radius, "corners": model.corners.tolist(),
    }
    write_atomic(folder / f"{name}_{len(keypoints)}_kps.txt", points_text(keypoints).encode())
    write_atomic(folder / f"{name}_keypoints.json", (json.dumps(record, indent=1) + "\n").encode())
