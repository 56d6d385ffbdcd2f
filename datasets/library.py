"""The object library: which meshes a dataset is made of, with their FFB6D keypoints.

A library is a TOML or JSON file of objects, or a folder of meshes (ids 1, 2, ... in name
order). In a file, mesh paths are relative to the file::

    [[object]]
    id = 1
    name = "ape"
    mesh = "models/obj_000001.ply"
    units = "mm"          # auto (default), m or mm
    symmetric = false     # ADD-S instead of ADD when evaluating (default: models_info.json's)
    keypoints = "kps_orb9_fps/ape_8_kps.txt"   # optional: FFB6D's own files, metres
    corners = "kps_orb9_fps/ape_corners.txt"   # optional

A BOP model (``obj_XXXXXX.ply`` beside a ``models_info.json``) is symmetric when that file
gives it symmetries (``symmetries_discrete`` or ``symmetries_continuous``), unless the entry
says ``symmetric`` itself.

Keypoints, centre and corners come from the `kpgen select` files next to the mesh
(``NAME_N_kps.txt`` whose JSON record matches the mesh's hash); when missing they are
computed on the fly. ``keypoints`` and ``corners`` name FFB6D point files to use as they
are (``kps_orb9_fps/``, ``ycb_kps/``: N lines ``x y z``, metres, object frame), checked
against the mesh: a keypoint off its surface, or a corner off its bounding box, by more than
`OFF_MESH_TOLERANCE` of the diameter is reported as a warning line.
"""

import json
import os
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kpgen.constants import MAX_OBJECT_ID
from kpgen.datasets.formats.bop import BOP_MODEL, is_symmetric, load_models_info
from kpgen.errors import InputError
from kpgen.keypoints.files import read_points
from kpgen.keypoints.job import JobSettings, run_job, write_result
from kpgen.mesh import find_meshes, load_model
from kpgen.objects import ObjectRecord
from kpgen.render.renderer import shared_renderer
from kpgen.signals import raise_pending_stop
from kpgen.workers import WorkerPool

OFF_MESH_TOLERANCE = 0.01  # a given keypoint (corner) farther than this x diameter from the surface (box) is reported


@dataclass(frozen=True)
class LibraryObject:
    """One object of the library; ``mesh`` is an absolute path, and so are ``keypoints`` and
    ``corners``: FFB6D point files (metres) to use instead of the `kpgen select` files."""

    id: int
    name: str
    mesh: Path
    units: str = "auto"
    symmetric: bool = False
    keypoints: Path | None = None
    corners: Path | None = None


def read_library(path) -> list:
    """The objects of a library file or mesh folder, checked: ids in 1..MAX_OBJECT_ID, names and ids unique."""
    path = Path(path)
    if path.is_dir():
        objects = [LibraryObject(i, p.name.split(".")[0], p.resolve(), symmetric=bop_symmetric(p))
                   for i, p in enumerate(find_meshes(path), 1)]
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


def bop_symmetric(mesh: Path) -> bool:
    """Whether ``mesh`` is a BOP model (``obj_XXXXXX.*``) that the ``models_info.json`` beside
    it gives symmetries; False for any other mesh."""
    match = BOP_MODEL.fullmatch(mesh.name.split(".")[0])
    if match is None:
        return False
    return is_symmetric(load_models_info(mesh.parent / "models_info.json").get(int(match[1]), {}))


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


_ENTRY_TYPES = {"id": int, "name": str, "mesh": str, "units": str, "symmetric": bool, "keypoints": str,
                "corners": str}
_REQUIRED = ("id", "name", "mesh")
_UNITS = ("auto", "m", "mm")


def _object(path: Path, entry) -> LibraryObject:
    where = f"library entry {entry.get('name', entry) if isinstance(entry, dict) else entry!r}"
    if not isinstance(entry, dict):
        raise InputError(f"{where} must be a table of id, name and mesh", path)
    unknown = sorted(set(entry) - set(_ENTRY_TYPES))
    if unknown:
        raise InputError(f"{where}: unknown key {', '.join(map(repr, unknown))}; known: "
                         f"{', '.join(_ENTRY_TYPES)}", path)
    missing = [key for key in _REQUIRED if key not in entry]
    if missing:
        raise InputError(f"{where} needs {', '.join(missing)}", path)
    for key, value in entry.items():
        kind = _ENTRY_TYPES[key]
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise InputError(f"{where}: {key} must be {kind.__name__}, got {type(value).__name__} "
                             f"{value!r}", path)
    given = {key: (path.parent / entry[key]).resolve() for key in ("keypoints", "corners") if key in entry}
    mesh = (path.parent / entry["mesh"]).resolve()
    symmetric = entry["symmetric"] if "symmetric" in entry else mesh.is_file() and bop_symmetric(
        path.parent / entry["mesh"])  # the models_info.json beside the mesh as named, links not followed
    obj = LibraryObject(id=entry["id"], name=entry["name"], mesh=mesh, units=entry.get("units", "auto"),
                        symmetric=symmetric, **given)
    if obj.units not in _UNITS:
        raise InputError(f"{where}: units must be one of {', '.join(_UNITS)}, got {obj.units!r}", path)
    if not 1 <= obj.id <= MAX_OBJECT_ID:
        raise InputError(f"object id {obj.id} is outside 1..{MAX_OBJECT_ID}", path)
    if not obj.mesh.is_file():
        raise InputError(f"mesh of object {obj.name!r} not found", obj.mesh)
    for key, file in given.items():
        if not file.is_file():
            raise InputError(f"{key} file of object {obj.name!r} not found", file)
    return obj


def ffb6d_point_files(name: str, folder, n_keypoints: int) -> dict:
    """{"keypoints": Path, "corners": Path or None} of object ``name`` in a folder of FFB6D
    point files (its ``kps_orb9_fps/``, ``ycb_kps/`` or `kpgen select` output):
    ``NAME_N_kps.txt`` and, when there, ``NAME_corners.txt``; the `LibraryObject` fields.
    `InputError` when the folder or the keypoint file is missing or a file does not hold
    its points (`read_point_file`), so that an import fails before it writes anything."""
    folder = Path(folder).absolute()
    if not folder.is_dir():
        raise InputError("no such keypoints folder", folder)
    keypoints, corners = folder / f"{name}_{n_keypoints}_kps.txt", folder / f"{name}_corners.txt"
    if not keypoints.is_file():
        raise InputError(f"no {keypoints.name} for object {name!r} in the keypoints folder", keypoints)
    read_point_file(keypoints, n_keypoints, "keypoints")
    if not corners.is_file():
        return {"keypoints": keypoints, "corners": None}
    read_point_file(corners, 8, "corners")
    return {"keypoints": keypoints, "corners": corners}


def imported_object(obj_id: int, name: str, mesh: Path, units: str, symmetric: bool, keypoints_dir,
                    n_keypoints: int) -> LibraryObject:
    """An importer's `LibraryObject`, with the FFB6D point files of ``name`` in ``keypoints_dir``
    (`ffb6d_point_files`) when it is given."""
    given = {} if keypoints_dir is None else ffb6d_point_files(name, keypoints_dir, n_keypoints)
    return LibraryObject(obj_id, name, mesh, units=units, symmetric=symmetric, **given)


def read_point_file(path, rows: int, what: str) -> np.ndarray:
    """(rows,3) float64 metres of an FFB6D point file; `InputError` naming it unless it holds
    exactly ``rows`` lines of 3 finite numbers (the count is the dataset's: n_keypoints
    keypoints, 8 corners)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} file not found", path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # numpy's "input contained no data": said below
        points = read_points(path) if path.stat().st_size else np.empty((0, 3))
    if len(points) != rows or not np.isfinite(points).all():
        problem = "non-finite numbers" if len(points) == rows else f"{len(points)} lines"
        raise InputError(f"{what} file must hold {rows} lines of 3 finite numbers x y z (metres); it has "
                         f"{problem}", path)
    return points


def off_mesh_warnings(obj: LibraryObject, model, keypoints: np.ndarray, corners: np.ndarray) -> list:
    """Warning lines for the given point files of ``obj``: keypoints (K,3) m farther than
    `OFF_MESH_TOLERANCE` x diameter from ``model``'s surface, corners (8,3) m from its
    bounding-box corners."""
    checks = []
    if obj.keypoints is not None:
        checks.append(("keypoints", obj.keypoints, surface_distances(model, keypoints), "surface"))
    if obj.corners is not None:
        checks.append(("corners", obj.corners, np.linalg.norm(corners - model.corners, axis=1), "bounding box"))
    lines = []
    for what, path, distance, where in checks:
        off = np.flatnonzero(distance > OFF_MESH_TOLERANCE * model.diameter)
        if off.size:
            worst = distance.max()
            lines.append(f"warning: {obj.name}: {what} {', '.join(str(k) for k in off)} of {path} lie up to "
                         f"{worst * 1000:.1f} mm ({worst / model.diameter:.1%} of the diameter) off the mesh's "
                         f"{where}; made for another mesh, frame or unit?")
    return lines


def surface_distances(model, points: np.ndarray) -> np.ndarray:
    """(N,) float64 metres from each of ``points`` (N,3) m, object frame, to ``model``'s surface."""
    import open3d as o3d  # heavy (about a second): only where a distance is asked for

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(model.vertices.astype(np.float32)),
                        o3d.core.Tensor(model.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(np.float64)


def existing_keypoints(obj: LibraryObject, model, n: int, folders=()) -> tuple:
    """(points, source) for ``kpgen select`` files next to the mesh (or in ``folders``), named
    by the library's name or by the mesh's own stem: points (n,3) float64 and the path they
    came from; or (None, why there are none). The library's own ``keypoints`` file, when it
    names one, is used and must hold ``n`` points."""
    if obj.keypoints is not None:
        return read_point_file(obj.keypoints, n, "keypoints"), obj.keypoints
    stems = list(dict.fromkeys([obj.name, obj.mesh.name.split(".")[0]]))
    stale = None
    for folder in [obj.mesh.parent, *map(Path, folders)]:
        for stem in stems:
            points, record = folder / f"{stem}_{n}_kps.txt", folder / f"{stem}_keypoints.json"
            if not (points.is_file() and record.is_file()):
                continue
            try:
                sha = json.loads(record.read_text())["mesh"]["sha256"]
            except (OSError, ValueError, KeyError, TypeError):
                stale = f"{record} is unreadable"
                continue
            if sha == model.mesh_hash:
                return read_points(points), points
            stale = f"{record} was made from another version of the mesh"
    if stale:
        return None, stale
    names = " or ".join(f"{stem}_{n}_kps.txt" for stem in stems)
    places = ", ".join(str(f) for f in [obj.mesh.parent, *map(Path, folders)])
    return None, f"no {names} with its _keypoints.json in {places}"


def select_object(obj: LibraryObject, n_keypoints: int, renderer, cache_dir=None) -> tuple:
    """(keypoints (n,3) float64 m, warning lines) of SIFT-FPS on the mesh of ``obj`` with
    ``renderer`` (`kpgen select --appearance auto`); with ``cache_dir`` its `kpgen select`
    files are written there. The unit of work that `kpgen scenes generate` hands to a worker."""
    result = run_job(obj.mesh, JobSettings(n=n_keypoints, units=obj.units), renderer, name=obj.name)
    if cache_dir is not None:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        write_result(result, cache_dir)
    return result.selection.keypoints, list(result.selection.warnings)


def select_objects(objects: list, n_keypoints: int, gl: str, cache_dir=None, workers: int = 1,
                   renderer=None) -> list:
    """The `select_object` results of ``objects``, in order: one after another in this process
    (on ``renderer``, else the process's renderer for ``gl``) with one worker, else one object
    per task in a pool of up to ``workers`` processes, each with a GL context of its own."""
    if workers <= 1:
        renderer = renderer or shared_renderer(gl)
        return [select_object(obj, n_keypoints, renderer, cache_dir) for obj in objects]
    with WorkerPool(min(workers, len(objects)), _start_selector, (gl,)) as pool:
        futures = [pool.submit(_select_in_worker, obj, n_keypoints, gl, cache_dir) for obj in objects]
        results = []
        for future in futures:
            results.append(future.result())
            raise_pending_stop()
        return results


def _start_selector(gl: str):
    """Set up a keypoint-selection worker: one software-rasteriser thread (the workers share
    the cores) and the process's renderer, loaded before its first object."""
    os.environ["LP_NUM_THREADS"] = "1"
    shared_renderer(gl)


def _select_in_worker(obj, n_keypoints: int, gl: str, cache_dir) -> tuple:
    return select_object(obj, n_keypoints, shared_renderer(gl), cache_dir)


def library_records(objects, n_keypoints: int, renderer=None, cache_dir=None, notify=None,
                    select_all=None) -> list:
    """The `ObjectRecord` of each of ``objects`` (the manifest stores their JSON); missing
    keypoints are computed with SIFT-FPS (`select_object`) and, with ``cache_dir``, written
    there and read back, so the record holds exactly what the files hold; a mesh without
    appearance (no texture, no vertex colours) is selected on its shading under fixed lights
    (`kpgen select --appearance auto`). An object's own ``keypoints`` and ``corners`` files are
    used as they are. ``select_all(objects)`` gives the `select_object` results of the objects
    that need selecting, in order (default: one after another on ``renderer``, which is not
    needed when none does). ``notify(line)`` hears which keypoint files each object uses, or
    why it selects anew and on what (all before any selection starts), and then the
    selection's and the `off_mesh_warnings`."""
    notify = notify or (lambda line: None)
    folders = [cache_dir] if cache_dir else []
    found = []
    for obj in objects:
        model = load_model(obj.mesh, units=obj.units, name=obj.name)
        keypoints, source = existing_keypoints(obj, model, n_keypoints, folders)
        if keypoints is None:
            seen = "its texture" if model.has_appearance else "its shading (the mesh has no texture or colours)"
            notify(f"{obj.name}: {source}; selecting {n_keypoints} SIFT-FPS keypoints on {seen}")
        else:
            notify(f"{obj.name}: keypoints from {source}")
        found.append((obj, model, keypoints))
    missing = [obj for obj, _, keypoints in found if keypoints is None]
    select_all = select_all or (lambda todo: [select_object(o, n_keypoints, renderer, cache_dir) for o in todo])
    selections = iter(select_all(missing) if missing else [])
    records = []
    for obj, model, keypoints in found:
        if keypoints is None:
            keypoints, warnings = next(selections)
            for warning in warnings:
                notify(f"{obj.name}: {warning}")
            if cache_dir is not None:
                keypoints, _ = existing_keypoints(obj, model, n_keypoints, folders)
        keypoints = np.asarray(keypoints, dtype=np.float64)
        corners = model.corners if obj.corners is None else read_point_file(obj.corners, 8, "corners")
        for line in off_mesh_warnings(obj, model, keypoints, corners):
            notify(line)
        records.append(ObjectRecord(obj.id, obj.name, str(obj.mesh), model.mesh_hash, model.units, model.diameter,
                                    obj.symmetric, keypoints, model.center, corners))
    return records
