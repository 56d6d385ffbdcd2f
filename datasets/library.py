"""The object library: which meshes a dataset is made of, with their FFB6D keypoints.

A library is a TOML or JSON file of objects, or a folder of meshes (ids 1, 2, ... in name
order). In a file, mesh paths are relative to the file::

    [[object]]
    id = 1
    name = "ape"
    mesh = "models/obj_000001.ply"
    units = "mm"          # auto (default), m or mm
    symmetric = false     # ADD-S instead of ADD when evaluating

Keypoints, centre and corners come from the `kpgen select` files next to the mesh
(``NAME_N_kps.txt`` whose JSON record matches the mesh's hash); when missing they are
computed on the fly.
"""

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kpgen.errors import InputError
from kpgen.keypoint_io import read_points
from kpgen.mesh import find_meshes, load_model


@dataclass(frozen=True)
class LibraryObject:
    """One object of the library; ``mesh`` is an absolute path."""

    id: int
    name: str
    mesh: Path
    units: str = "auto"
    symmetric: bool = False


def read_library(path) -> list:
    """The objects of a library file or mesh folder, checked: ids in 1..255, names and ids unique."""
    path = Path(path)
    if path.is_dir():
        objects = [LibraryObject(i, p.name.split(".")[0], p.resolve()) for i, p in enumerate(find_meshes(path), 1)]
    elif path.is_file():
        objects = [_object(path, entry) for entry in _entries(path)]
    else:
        raise InputError("no such library file or folder", path)
    if not objects:
        raise InputError("library lists no objects", path)
    for key in ("id", "name"):
        values = [getattr(o, key) for o in objects]
        if len(set(values)) != len(values):
            raise InputError(f"library has duplicate object {key}s", path)
    return objects


def _entries(path: Path) -> list:
    try:
        if path.suffix.lower() == ".toml":
            doc = tomllib.loads(path.read_text())
        elif path.suffix.lower() == ".json":
            doc = json.loads(path.read_text())
        else:
            raise InputError("library must be a .toml or .json file, or a folder of meshes", path)
    except (tomllib.TOMLDecodeError, ValueError) as error:
        raise InputError(f"cannot parse library ({error})", path) from None
    entries = doc.get("object", doc.get("objects")) if isinstance(doc, dict) else doc
    if not isinstance(entries, list):
        raise InputError("library needs a list of objects ([[object]] in TOML, \"objects\" in JSON)", path)
    return entries


def _object(path: Path, entry) -> LibraryObject:
    try:
        obj = LibraryObject(id=int(entry["id"]), name=str(entry["name"]),
                            mesh=(path.parent / entry["mesh"]).resolve(),
                            units=str(entry.get("units", "auto")), symmetric=bool(entry.get("symmetric", False)))
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(f"library entry {entry!r} needs id, name and mesh ({error})", path) from None
    if not 1 <= obj.id <= 255:
        raise InputError(f"object id {obj.id} is outside 1..255", path)
    if not obj.mesh.is_file():
        raise InputError(f"mesh of object {obj.name!r} not found", obj.mesh)
    return obj


def existing_keypoints(obj: LibraryObject, model, n: int, folders=()):
    """(n,3) keypoints from ``kpgen select`` files next to the mesh (or in ``folders``), or
    None when absent or made from another version of the mesh."""
    stems = dict.fromkeys([obj.name, model.name])
    for folder in [obj.mesh.parent, *map(Path, folders)]:
        for stem in stems:
            points, record = folder / f"{stem}_{n}_kps.txt", folder / f"{stem}_keypoints.json"
            if not (points.is_file() and record.is_file()):
                continue
            try:
                sha = json.loads(record.read_text())["mesh"]["sha256"]
            except (ValueError, KeyError):
                continue
            if sha == model.mesh_hash:
                return read_points(points)
    return None


def library_entries(objects, n_keypoints: int = 8, renderer=None, cache_dir=None) -> list:
    """Manifest entries (id, name, mesh, mesh_sha256, units, diameter, keypoints, center,
    corners, symmetric) for ``objects``; missing keypoints are computed with SIFT-FPS
    (written to ``cache_dir`` when given)."""
    from kpgen.render.sift_fps import JobSettings, run_job, write_result

    entries = []
    for obj in objects:
        model = load_model(obj.mesh, units=obj.units, name=obj.name)
        keypoints = existing_keypoints(obj, model, n_keypoints, [cache_dir] if cache_dir else [])
        if keypoints is None:
            if renderer is None:
                from kpgen.render.renderer import shared_renderer

                renderer = shared_renderer()
            result = run_job(obj.mesh, JobSettings(n=n_keypoints, units=obj.units), renderer, name=obj.name)
            keypoints = result.selection.keypoints
            if cache_dir is not None:
                Path(cache_dir).mkdir(parents=True, exist_ok=True)
                write_result(result, cache_dir)
        entries.append({
            "id": obj.id, "name": obj.name, "mesh": str(obj.mesh), "mesh_sha256": model.mesh_hash,
            "units": model.units, "diameter": model.diameter, "symmetric": obj.symmetric,
            "keypoints": np.asarray(keypoints).tolist(), "center": model.center.tolist(),
            "corners": model.corners.tolist(),
        })
    return entries
