"""`ObjectRecord`: one object of a library, as the manifest, importers, trainer and evaluator see it.

A record is what a dataset says of an object (docs/design.md, "Shards": id, name, mesh hash,
diameter, keypoints, centre, corners) plus the path it was made from. Its JSON form is the
manifest's object entry; a checkpoint stores the records with their model points, so that
evaluation and prediction need no mesh file. Two libraries are the same when their records
have the same identities, (id, mesh SHA-256), in the same order.
"""

from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from kpgen.errors import InputError
from kpgen.mesh import ObjectModel, load_model


@dataclass(frozen=True, eq=False)
class ObjectRecord:
    """One object; lengths in metres, arrays in the object frame (float64).

    keypoints (K,3); center (3,) bounding-box centre; corners (8,3) in FFB6D's order;
    points (P,3) model points, None until `with_points` (a mesh-less record always has them).
    """

    id: int
    name: str
    mesh: str
    mesh_sha256: str
    units: str
    diameter: float
    symmetric: bool
    keypoints: np.ndarray
    center: np.ndarray
    corners: np.ndarray
    points: np.ndarray | None = None

    @property
    def identity(self) -> tuple:
        return self.id, self.mesh_sha256

    def to_json(self) -> dict:
        """The manifest's entry (and, with points, a checkpoint's): plain lists and numbers."""
        entry = {"id": self.id, "name": self.name, "mesh": self.mesh, "mesh_sha256": self.mesh_sha256,
                 "units": self.units, "diameter": self.diameter, "symmetric": self.symmetric,
                 "keypoints": self.keypoints.tolist(), "center": self.center.tolist(),
                 "corners": self.corners.tolist()}
        if self.points is not None:
            entry["points"] = self.points.tolist()
        return entry

    @classmethod
    def from_json(cls, entry, source=None) -> "ObjectRecord":
        """The record of a manifest or checkpoint entry; `InputError` naming ``source`` when malformed."""
        try:
            points = entry.get("points")
            record = cls(int(entry["id"]), str(entry["name"]), str(entry["mesh"]), str(entry["mesh_sha256"]),
                         str(entry["units"]), float(entry["diameter"]), bool(entry["symmetric"]),
                         _points(entry["keypoints"], None), _points(entry["center"], 1).reshape(3),
                         _points(entry["corners"], 8), None if points is None else _points(points, None))
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise InputError(f"malformed object entry ({type(error).__name__}: {error})", source) from None
        return record

    def model(self) -> ObjectModel:
        """The mesh, loaded once per process; `InputError` when it is gone or has changed."""
        return _load(self.mesh, self.units, self.name, self.mesh_sha256)

    def model_points(self) -> np.ndarray:
        """(P,3) model points: those carried, else every vertex of the mesh (ADD and ADD-S average
        over the model's vertices, as bop_toolkit's do)."""
        if self.points is not None:
            return self.points
        return self.model().vertices.astype(np.float64)

    def with_points(self) -> "ObjectRecord":
        """The record carrying its model points, so that it serves without the mesh file."""
        return replace(self, points=self.model_points())


def records_from_json(entries, source=None) -> list:
    return [ObjectRecord.from_json(entry, source) for entry in entries]


def check_same_library(expected: list, found: list, what: str, path):
    """`InputError` naming ``path`` unless ``found`` holds the objects of ``expected``, in order."""
    if [r.identity for r in found] != [r.identity for r in expected]:
        raise InputError(f"{what} has another object library ({_names(found)}) than expected "
                         f"({_names(expected)}), or other versions of the meshes", path)


def check_sub_library(subset: list, library: list, what: str, path):
    """`InputError` naming ``path`` (the ``what`` that holds ``library``) unless every object of
    ``subset`` is one of ``library`` with the same id, mesh and keypoints: a test set of some of
    a checkpoint's objects, as each YCB-Video test video is; the message names the object that
    differs."""
    known = {r.id: r for r in library}
    for record in subset:
        other = known.get(record.id)
        if other is None:
            problem = f"is not in the {what}'s library ({_names(library)})"
        elif other.mesh_sha256 != record.mesh_sha256:
            problem = f"has another mesh in the {what} (SHA-256 differs)"
        elif other.keypoints.shape != record.keypoints.shape or not np.array_equal(other.keypoints, record.keypoints):
            problem = f"has other keypoints in the {what}"
        else:
            continue
        raise InputError(f"object {record.id}:{record.name} of the dataset {problem}", path)


def _names(records) -> str:
    return ", ".join(f"{r.id}:{r.name}" for r in records)


def _points(value, rows) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64).reshape(-1, 3)
    if rows is not None and len(array) != rows or not np.isfinite(array).all():
        raise ValueError(f"expected {rows or 'some'} finite x y z rows, got shape {array.shape}")
    return array


@lru_cache(maxsize=64)
def _load(mesh: str, units: str, name: str, sha256: str) -> ObjectModel:
    if not Path(mesh).is_file():
        raise InputError(f"mesh of object {name!r} is gone (the dataset was made from it)", mesh)
    model = load_model(mesh, units=units, name=name)
    if model.mesh_hash != sha256:
        raise InputError(f"mesh of object {name!r} has changed since the dataset was made from it", mesh)
    return model
