"""Load object meshes (PLY, OBJ + MTL, glTF/GLB) into an `ObjectModel` in metres.

Appearance is kept as it is in the file (vertex colours, or UV coordinates plus a texture
image); material factors and transparency (`d`, `Tr` in MTL files) are ignored on purpose:
objects always render opaque, showing their texture unchanged.
"""

import hashlib
import json
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import cdist

from kpgen.constants import MAX_DIAMETER_M, MIN_DIAMETER_M
from kpgen.errors import InputError

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf")
UNITS = ("auto", "m", "mm")
# Plausible object diameters (m). Outside them, stated units are taken to be wrong.


@dataclass(frozen=True, eq=False)
class MeshPart:
    """One piece of geometry with one kind of appearance, in metres, object frame.

    vertices (V,3) float64 m; faces (F,3) int64; colors (V,3) uint8 RGB or None;
    uv (V,2) float64 (OBJ convention, v up) or None; texture (H,W,3) uint8 RGB or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None

    @property
    def textured(self) -> bool:
        return self.texture is not None and self.uv is not None


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """A loaded object: its parts in metres plus the quantities FFB6D and BOP need.

    ``scale`` is what the file's coordinates were multiplied by to get metres; ``diameter``
    is the largest distance between two vertices, metres (exact, as BOP defines it).
    """

    name: str
    path: Path
    units: str
    scale: float
    parts: tuple
    mesh_hash: str
    diameter: float
    notes: tuple = field(default=())

    @cached_property
    def vertices(self) -> np.ndarray:
        """All vertices (V,3), metres."""
        return np.concatenate([p.vertices for p in self.parts])

    @cached_property
    def faces(self) -> np.ndarray:
        """All faces (F,3) indexing `vertices`."""
        offsets = np.cumsum([0] + [len(p.vertices) for p in self.parts[:-1]])
        return np.concatenate([p.faces + o for p, o in zip(self.parts, offsets)])

    @property
    def bbox_min(self) -> np.ndarray:
        return self.vertices.min(axis=0)

    @property
    def bbox_max(self) -> np.ndarray:
        return self.vertices.max(axis=0)

    @property
    def center(self) -> np.ndarray:
        """Bounding-box centre (3,), metres."""
        return (self.bbox_min + self.bbox_max) / 2.0

    @property
    def radius(self) -> float:
        """Half the bounding-box diagonal, metres."""
        return float(np.linalg.norm(self.bbox_max - self.bbox_min) / 2.0)

    @property
    def corners(self) -> np.ndarray:
        """The 8 bounding-box corners (8,3) in FFB6D order: x slowest, z fastest (000, 001, ...)."""
        lo, hi = self.bbox_min, self.bbox_max
        bits = (np.arange(8)[:, None] >> np.array([2, 1, 0])) & 1
        return np.where(bits == 1, hi, lo)

    @property
    def textured(self) -> bool:
        return any(p.textured for p in self.parts)

    @property
    def has_appearance(self) -> bool:
        return all(p.textured or p.colors is not None for p in self.parts)

    @property
    def surface_area(self) -> float:
        """Total triangle area, square metres."""
        return float(triangle_areas(self.vertices, self.faces).sum())

    def bop_info(self) -> dict:
        """This model's BOP `models_info.json` entry, millimetres."""
        lo, size = self.bbox_min * 1000.0, (self.bbox_max - self.bbox_min) * 1000.0
        info = {"diameter": self.diameter * 1000.0}
        info.update({f"min_{a}": float(v) for a, v in zip("xyz", lo)})
        info.update({f"size_{a}": float(v) for a, v in zip("xyz", size)})
        return info


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area of each triangle (F,), in the square of the vertices' unit."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V,3) of ``vertices`` (V,3) and ``faces`` (F,3);
    zero for unused vertices."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def exact_diameter(points: np.ndarray, chunk: int = 2048) -> float:
    """Largest pairwise distance of (N,3) points. The farthest pair lies on the convex hull."""
    try:
        candidates = points[ConvexHull(points).vertices]
    except (QhullError, ValueError):  # flat or tiny point sets: use them all
        candidates = points
    best = 0.0
    for start in range(0, len(candidates), chunk):
        best = max(best, float(cdist(candidates[start:start + chunk], candidates).max()))
    return best


def load_model(path, units: str = "auto", name: str | None = None) -> ObjectModel:
    """Load a mesh file into an `ObjectModel` in metres.

    ``units``: "m" or "mm" to state the file's units, "auto" to guess from the size (the
    guess is recorded in ``notes``). Raises `InputError` naming the file on anything wrong.
    """
    path = Path(path)
    if units not in UNITS:
        raise InputError(f"unknown units {units!r}; use one of {', '.join(UNITS)}", path)
    if not path.is_file():
        raise InputError("no such file", path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"unknown mesh format {path.suffix!r}; use one of {', '.join(MESH_SUFFIXES)}", path)
    return _build_model(_read_parts(path), path, units, name or path.name.split(".")[0],
                        hash_mesh_files(path))


def model_from_trimesh(mesh: trimesh.Trimesh, name: str) -> ObjectModel:
    """An `ObjectModel` of an in-memory trimesh in metres (distractors, tables); its hash
    covers the geometry and appearance arrays."""
    part = _part_from_trimesh(mesh)
    digest = hashlib.sha256()
    for array in (part.vertices, part.faces, part.colors, part.uv, part.texture):
        if array is not None:
            digest.update(np.ascontiguousarray(array).tobytes())
    return _build_model([part], Path(f"<{name}>"), "m", name, digest.hexdigest())


def _build_model(raw_parts, path: Path, units: str, name: str, mesh_hash: str) -> ObjectModel:
    """Check the parts, settle the units and make the model."""
    raw_vertices = np.concatenate([p.vertices for p in raw_parts])
    if not np.all(np.isfinite(raw_vertices)):
        raise InputError("mesh has non-finite vertex coordinates", path)
    if sum(len(p.faces) for p in raw_parts) == 0:
        raise InputError("mesh has no faces", path)
    extent = np.ptp(raw_vertices, axis=0)
    area = sum(triangle_areas(p.vertices, p.faces).sum() for p in raw_parts)
    if area <= 1e-6 * float(extent @ extent):  # float32 rounding gives collinear faces tiny areas
        raise InputError("degenerate mesh: its faces have no area (collinear or repeated vertices)", path)
    raw_diameter = exact_diameter(raw_vertices)
    scale, units, notes = _choose_scale(path, raw_diameter, units)
    parts = tuple(MeshPart(p.vertices * scale, p.faces, p.colors, p.uv, p.texture) for p in raw_parts)
    return ObjectModel(name=name, path=path, units=units, scale=scale, parts=parts,
                       mesh_hash=mesh_hash, diameter=raw_diameter * scale, notes=tuple(notes))


def _choose_scale(path: Path, raw_diameter: float, units: str):
    """Scale to metres for the stated or guessed units, with a note when guessed."""
    if units == "auto":
        if raw_diameter >= 10.0:
            units = "mm"
        elif raw_diameter <= 3.0:
            units = "m"
        else:
            raise InputError(
                f"cannot tell the units of a mesh {raw_diameter:.3g} units across; pass --units m or mm",
                path,
            )
        notes = [f"units: guessed {units} from the size ({raw_diameter:.4g} file units across)"]
    else:
        notes = []
    scale = 0.001 if units == "mm" else 1.0
    diameter = raw_diameter * scale
    if not MIN_DIAMETER_M <= diameter <= MAX_DIAMETER_M:
        other = "m" if units == "mm" else "mm"
        raise InputError(
            f"size {diameter:.4g} m does not fit units {units} "
            f"(objects are {MIN_DIAMETER_M}-{MAX_DIAMETER_M} m across); did you mean --units {other}?",
            path,
        )
    return scale, units, notes


def _read_parts(path: Path) -> list:
    """The file's geometry as `MeshPart`s in file units, scene transforms applied."""
    try:
        scene = trimesh.load(str(path), force="scene", process=False)
        meshes = [g for g in scene.dump() if isinstance(g, trimesh.Trimesh)]
    except InputError:
        raise
    except Exception as error:  # trimesh raises many types on malformed files
        raise InputError(f"cannot read mesh ({type(error).__name__}: {error})", path) from None
    if not meshes:
        raise InputError("file holds no triangle mesh", path)
    return [_part_from_trimesh(m) for m in meshes]


def _part_from_trimesh(mesh: trimesh.Trimesh) -> MeshPart:
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    visual = mesh.visual
    if visual.kind == "texture":
        image = _material_image(visual.material)
        if image is not None and visual.uv is not None and len(visual.uv) == len(vertices):
            return MeshPart(vertices, faces, uv=np.asarray(visual.uv, dtype=np.float64), texture=image)
    if visual.kind == "vertex":
        return MeshPart(vertices, faces, colors=np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8))
    if visual.kind == "face":
        # Give every face its own three vertices so that a face colour becomes a vertex colour.
        colors = np.repeat(np.asarray(visual.face_colors)[:, :3].astype(np.uint8), 3, axis=0)
        return MeshPart(vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3), colors=colors)
    return MeshPart(vertices, faces)


def _material_image(material):
    """A material's colour texture as (H,W,3) uint8 RGB, or None."""
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if image is None:
        return None
    return np.asarray(image.convert("RGB"), dtype=np.uint8)


def hash_mesh_files(path: Path) -> str:
    """SHA-256 over the mesh file and the files it refers to (MTL, textures, glTF buffers)."""
    digest = hashlib.sha256()
    for file in [path, *_companion_files(path)]:
        digest.update(file.name.encode())
        digest.update(file.read_bytes())
    return digest.hexdigest()


def _companion_files(path: Path) -> list:
    suffix = path.suffix.lower()
    names = []
    if suffix == ".obj":
        mtls = re.findall(r"^\s*mtllib\s+(.+?)\s*$", path.read_text(errors="replace"), flags=re.M)
        for mtl in mtls:
            mtl_path = path.parent / mtl
            names.append(mtl)
            if mtl_path.is_file():
                maps = re.findall(r"^\s*map_\w+\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$",
                                  mtl_path.read_text(errors="replace"), flags=re.M)
                names.extend(maps)
    elif suffix == ".gltf":
        doc = json.loads(path.read_text())
        for item in doc.get("buffers", []) + doc.get("images", []):
            uri = item.get("uri", "")
            if uri and not uri.startswith("data:"):
                names.append(uri)
    files = [path.parent / n for n in dict.fromkeys(names)]
    return [f for f in files if f.is_file()]


def find_meshes(folder) -> list:
    """Mesh files directly in ``folder``, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("no such folder", folder)
    found = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    if not found:
        raise InputError(f"no mesh files ({', '.join(MESH_SUFFIXES)}) in folder", folder)
    return found


def sample_surface(model: ObjectModel, count: int, rng) -> np.ndarray:
    """(count,3) points drawn uniformly by area on the model's surface, metres.

    ``rng`` is a seed or a `numpy.random.Generator`.
    """
    rng = np.random.default_rng(rng)
    vertices, faces = model.vertices, model.faces
    areas = triangle_areas(vertices, faces)
    chosen = rng.choice(len(faces), size=count, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    a, b, c = (vertices[faces[chosen, i]] for i in range(3))
    return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c
