"""Load object meshes (PLY, OBJ + MTL, glTF/GLB, STL, OFF) into an `ObjectModel` in metres.

Appearance is kept as it is in the file (vertex colours, or UV coordinates plus a texture
image); per-face colours become vertex colours, a vertex being split where the faces that
share it differ, so that each face shows exactly its colour. A material without a texture
(or whose texture file is missing: noted) shows its diffuse colour (MTL ``Kd``, glTF
``baseColorFactor``), and no colour when it states none. Transparency (`d`, `Tr` in MTL
files) is ignored on purpose: objects always render opaque, showing their texture
unchanged. How a part reflects is kept where the file says it (`MeshPart.material`): glTF's
metallic and roughness factors; an MTL's Phong exponent ``Ns`` (when above 0, as converters
write 0 for "unknown") and specular colour ``Ks``. STL and OFF carry no colour.
"""

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import cdist

from kpgen.constants import MAX_DIAMETER_M, MIN_DIAMETER_M
from kpgen.errors import InputError

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")
UNITS = ("auto", "m", "mm")
# Plausible object diameters (m). Outside them, stated units are taken to be wrong.


@dataclass(frozen=True, eq=False)
class MeshPart:
    """One piece of geometry with one kind of appearance, in metres, object frame.

    vertices (V,3) float64 m; faces (F,3) int64; colors (V,3) uint8 RGB or None;
    uv (V,2) float64 (OBJ convention, v up) or None; texture (H,W,3) uint8 RGB or None;
    material (roughness, metalness, specular), each in [0,1], as the file states it, or None
    (specular scales the 4 % reflectance of plastics: 0.5 is 4 %).
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    material: tuple | None = None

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

    # The box figures are read on every render (near and far planes, silhouette windows):
    # computed once, read-only.
    @cached_property
    def bbox_min(self) -> np.ndarray:
        return _read_only(self.vertices.min(axis=0))

    @cached_property
    def bbox_max(self) -> np.ndarray:
        return _read_only(self.vertices.max(axis=0))

    @cached_property
    def center(self) -> np.ndarray:
        """Bounding-box centre (3,), metres."""
        return _read_only((self.bbox_min + self.bbox_max) / 2.0)

    @cached_property
    def radius(self) -> float:
        """Half the bounding-box diagonal, metres."""
        return float(np.linalg.norm(self.bbox_max - self.bbox_min) / 2.0)

    @cached_property
    def corners(self) -> np.ndarray:
        """The 8 bounding-box corners (8,3) in FFB6D order: x slowest, z fastest (000, 001, ...)."""
        lo, hi = self.bbox_min, self.bbox_max
        bits = (np.arange(8)[:, None] >> np.array([2, 1, 0])) & 1
        return _read_only(np.where(bits == 1, hi, lo))

    @property
    def textured(self) -> bool:
        return any(p.textured for p in self.parts)

    @property
    def material(self):
        """(roughness, metalness, specular) of the largest part whose file states one, or None."""
        stated = [p for p in self.parts if p.material is not None]
        if not stated:
            return None
        return max(stated, key=lambda p: triangle_areas(p.vertices, p.faces).sum()).material

    @cached_property
    def has_appearance(self) -> bool:
        """Whether the surface shows something for SIFT: a texture that is not one flat
        colour, or more than one colour over the coloured parts. One uniform colour (an OBJ
        whose texture is missing and only its grey ``Kd`` remains) is no appearance, and
        neither is none at all (STL, OFF, PLY without colours)."""
        flat = set()
        for part in self.parts:
            pixels = part.texture.reshape(-1, 3) if part.textured else part.colors
            if pixels is None:
                continue
            if np.ptp(pixels, axis=0).any():
                return True
            flat.add(tuple(pixels[0]))
        return len(flat) > 1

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
    parts, notes = _read_parts(path)
    return _build_model(parts, path, units, name or path.name.split(".")[0], hash_mesh_files(path), notes)


def model_from_trimesh(mesh: trimesh.Trimesh, name: str) -> ObjectModel:
    """An `ObjectModel` of an in-memory trimesh in metres (distractors, tables); its hash
    covers the geometry and appearance arrays."""
    part = _part_from_trimesh(mesh)
    digest = hashlib.sha256()
    for array in (part.vertices, part.faces, part.colors, part.uv, part.texture):
        if array is not None:
            digest.update(np.ascontiguousarray(array).tobytes())
    return _build_model([part], Path(f"<{name}>"), "m", name, digest.hexdigest())


def _build_model(raw_parts, path: Path, units: str, name: str, mesh_hash: str, load_notes=()) -> ObjectModel:
    """Check the parts, settle the units and make the model (``load_notes`` first in its notes)."""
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
    parts = tuple(dataclasses.replace(p, vertices=p.vertices * scale) for p in raw_parts)
    return ObjectModel(name=name, path=path, units=units, scale=scale, parts=parts,
                       mesh_hash=mesh_hash, diameter=raw_diameter * scale, notes=(*load_notes, *notes))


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


def _read_parts(path: Path):
    """The file's geometry as `MeshPart`s in file units, scene transforms applied, and the
    warnings on what it names but cannot show (missing MTL files and textures)."""
    suffix = path.suffix.lower()
    if suffix == ".off":
        return [MeshPart(*_read_off(path))], []
    if suffix == ".stl":
        _check_stl_size(path)
        return [MeshPart(*_merge_repeated_vertices(*_placed_geometry(mesh, transform)))
                for mesh, transform in _scene_meshes(path)], []
    libraries, materials = _obj_materials(path) if suffix == ".obj" else ([], {})
    notes = [f"warning: material library {library.name} is missing; its materials show no colour"
             for library in libraries if not library.is_file()]
    parts = []
    for mesh, transform in _scene_meshes(path):
        material = materials.get(getattr(getattr(mesh.visual, "material", None), "name", None))
        part = (_part_from_trimesh(mesh, transform) if material is None else
                _part_from_trimesh(mesh, transform, material.diffuse, _texture_trimesh_missed(mesh, material, path),
                                   material.surface()))
        if material is not None and material.colour_map and not part.textured:
            notes.append(_unshown_texture_note(path.parent / material.colour_map, material))
        parts.append(part)
    return parts, list(dict.fromkeys(notes))


def _scene_meshes(path: Path) -> list:
    """The triangle meshes of a file as ``(trimesh.Trimesh, (4,4) scene transform)`` pairs,
    their face indices checked."""
    try:
        scene = trimesh.load(str(path), force="scene", process=False)
        placed = [scene.graph[node] for node in scene.graph.nodes_geometry]
        meshes = [(scene.geometry[name], transform) for transform, name in placed
                  if isinstance(scene.geometry[name], trimesh.Trimesh)]
    except Exception as error:  # trimesh raises many types on malformed files
        raise InputError(f"cannot read mesh ({type(error).__name__}: {error})", path) from None
    if not meshes:
        raise InputError("file holds no triangle mesh", path)
    for mesh, _ in meshes:
        _check_face_indices(np.asarray(mesh.faces), len(mesh.vertices), path)
    return meshes


def _check_face_indices(faces: np.ndarray, vertex_count: int, path: Path):
    """Refuse faces (F,3) that refer to vertices the file does not have."""
    if faces.size and (faces.min() < 0 or faces.max() >= vertex_count):
        bad = faces.max() if faces.max() >= vertex_count else faces.min()
        raise InputError(f"a face refers to vertex {bad}, but the mesh has {vertex_count} vertices", path)


def _placed_geometry(mesh: trimesh.Trimesh, transform=None):
    """``mesh``'s vertices (V,3) float64 with ``transform`` (4,4) applied, and its faces (F,3) int64."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    if transform is not None:
        vertices = trimesh.transform_points(vertices, transform)
        if np.linalg.det(transform[:3, :3]) < 0:  # a mirror turns the faces inside out
            faces = faces[:, ::-1]
    return vertices, faces


def _part_from_trimesh(mesh: trimesh.Trimesh, transform=None, diffuse=None, texture=None,
                       material=None) -> MeshPart:
    """``mesh`` as a `MeshPart` (``transform`` (4,4) applied). ``texture`` (H,W,3) uint8 stands
    in for a material image trimesh did not load; a part whose material shows no texture takes
    the colour ``diffuse`` (3,) uint8, else its glTF base colour, if any. ``material`` is the
    part's stated (roughness, metalness, specular), else its glTF material's, if any."""
    vertices, faces = _placed_geometry(mesh, transform)
    visual = mesh.visual
    material = material or _pbr_surface(getattr(visual, "material", None))
    if visual.kind == "texture":
        image = _material_image(visual.material)
        image = texture if image is None else image
        if image is not None and visual.uv is not None and len(visual.uv) == len(vertices):
            return MeshPart(vertices, faces, uv=np.asarray(visual.uv, dtype=np.float64), texture=image,
                            material=material)
    if visual.kind == "vertex":
        return MeshPart(vertices, faces, colors=np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8),
                        material=material)
    if visual.kind == "face":
        part = _face_coloured_part(vertices, faces, np.asarray(visual.face_colors)[:, :3].astype(np.uint8))
        return dataclasses.replace(part, material=material)
    if diffuse is None:
        diffuse = _base_colour(getattr(visual, "material", None))
    colors = None if diffuse is None else np.tile(np.asarray(diffuse, dtype=np.uint8), (len(vertices), 1))
    return MeshPart(vertices, faces, colors=colors, material=material)


def _pbr_surface(material):
    """A glTF material's (roughness, metalness, 0.5) when it states either factor (the other
    then takes glTF's default, 1), else None."""
    metal, rough = getattr(material, "metallicFactor", None), getattr(material, "roughnessFactor", None)
    if metal is None and rough is None:
        return None
    return (float(np.clip(1.0 if rough is None else rough, 0, 1)), float(np.clip(1.0 if metal is None else metal, 0, 1)),
            0.5)


def _face_coloured_part(vertices: np.ndarray, faces: np.ndarray, face_colours: np.ndarray) -> MeshPart:
    """A part showing (F,3) uint8 face colours exactly, as vertex colours: one vertex per
    (vertex, colour) pair the faces use, so a vertex is split only where its faces differ."""
    colour_codes = face_colours.astype(np.int64) @ np.array([1 << 16, 1 << 8, 1])
    keys = (faces << 24) + colour_codes[:, None]
    _, first, inverse = np.unique(keys.ravel(), return_index=True, return_inverse=True)
    corner_colours = np.repeat(face_colours, 3, axis=0)
    return MeshPart(vertices[faces.ravel()[first]], inverse.reshape(-1, 3), colors=corner_colours[first])


def _merge_repeated_vertices(vertices: np.ndarray, faces: np.ndarray):
    """(vertices, faces) with exactly equal vertices made one (an STL's triangle soup made a mesh)."""
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    return unique, inverse.reshape(-1)[faces]


def _material_image(material):
    """A material's colour texture as (H,W,3) uint8 RGB, or None."""
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if image is None:
        return None
    return np.asarray(image.convert("RGB"), dtype=np.uint8)


def _texture_trimesh_missed(mesh: trimesh.Trimesh, material, obj_path: Path):
    """The ``map_Kd`` image (H,W,3) uint8 of an OBJ part that trimesh did not load (it takes
    options such as ``-s 1 1 1`` for part of the file name); None when there is none to read."""
    if material.colour_map is None or getattr(mesh.visual.material, "image", None) is not None:
        return None
    try:
        with Image.open(obj_path.parent / material.colour_map) as image:
            return np.asarray(image.convert("RGB"), dtype=np.uint8)
    except (OSError, ValueError):  # missing or unreadable: the caller warns
        return None


def _base_colour(material):
    """A glTF material's base colour factor as (3,) uint8 RGB, or None."""
    factor = getattr(material, "baseColorFactor", None)
    return None if factor is None else np.asarray(factor)[:3].astype(np.uint8)


def _check_stl_size(path: Path):
    """Refuse a file that is neither ASCII STL nor a binary STL as long as its triangle count says."""
    size = path.stat().st_size
    with path.open("rb") as file:
        head = file.read(84)
    count = int.from_bytes(head[80:84], "little") if len(head) == 84 else None
    if (count is not None and size == 84 + 50 * count) or head.lstrip().lower().startswith(b"solid"):
        return
    if count is None:
        raise InputError(f"not an STL file: {size} bytes is shorter than a binary STL header", path)
    raise InputError(f"binary STL of {count} triangles must be {84 + 50 * count} bytes, but the file "
                     f"has {size} (truncated?)", path)


_OFF_KEYWORD = re.compile(r"(ST)?C?N?OFF")


def _read_off(path: Path):
    """(vertices (V,3) float64, faces (F,3) int64) of an OFF file, polygons fanned into
    triangles; colours and other numbers after the ones used are ignored."""
    rows = [line.split("#", 1)[0].split() for line in path.read_text(errors="replace").splitlines()]
    rows = [row for row in rows if row]
    if not rows or not _OFF_KEYWORD.fullmatch(rows[0][0]):
        raise InputError("not an OFF file: the first line must be OFF (or COFF, NOFF, STOFF)", path)
    counts, body = (rows[0][1:], rows[1:]) if len(rows[0]) > 1 else ((rows[1:2] or [[]])[0], rows[2:])
    try:
        vertex_count, face_count = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        raise InputError("OFF header lacks the vertex and face counts", path) from None
    if vertex_count < 0 or face_count < 0 or len(body) != vertex_count + face_count:
        raise InputError(f"OFF header counts {vertex_count} vertices and {face_count} faces, "
                         f"but {len(body)} lines follow it", path)
    try:
        if any(len(row) < 3 for row in body[:vertex_count]):
            raise ValueError("a vertex line has fewer than 3 coordinates")
        vertices = np.array([row[:3] for row in body[:vertex_count]], dtype=np.float64).reshape(-1, 3)
        triangles = []
        for row in body[vertex_count:]:
            corners = [int(index) for index in row[1:1 + int(row[0])]]
            if len(corners) < 3 or len(corners) != int(row[0]):
                raise ValueError(f"a face line {' '.join(row)!r} does not hold its corner count")
            triangles += [(corners[0], a, b) for a, b in zip(corners[1:-1], corners[2:])]
    except ValueError as error:
        raise InputError(f"bad OFF data: {error}", path) from None
    faces = np.array(triangles, dtype=np.int64).reshape(-1, 3)
    _check_face_indices(faces, vertex_count, path)
    return vertices, faces


@dataclass
class _MtlMaterial:
    """One ``newmtl`` of an MTL file: its diffuse colour ``Kd`` (3,) uint8 or None, its
    colour texture (``map_Kd``) and every texture it names (file names as written)."""

    name: str
    library: str
    diffuse: np.ndarray | None = None
    colour_map: str | None = None
    maps: list = field(default_factory=list)
    shininess: float | None = None
    specular: np.ndarray | None = None

    def surface(self):
        """(roughness, 0, specular) from the Phong exponent ``Ns`` and colour ``Ks`` (GGX
        alpha = sqrt(2 / (Ns + 2)), roughness = sqrt(alpha); specular = 2 x mean Ks, so Ks
        0.25 gives plastic's 4 %), or None when ``Ns`` is absent or 0 (converters' "unknown")."""
        if not self.shininess:
            return None
        roughness = (2.0 / (self.shininess + 2.0)) ** 0.25
        ks = 0.0 if self.specular is None else float(np.mean(self.specular)) / 255.0
        return (float(roughness), 0.0, float(min(1.0, 2.0 * ks)))


_MAP_KEYS = ("bump", "disp", "decal", "refl")
_MAP_OPTION_WORDS = {"on", "off", "r", "g", "b", "m", "l", "z"}


def _obj_materials(path: Path):
    """The MTL files an OBJ names (Paths, present or not) and the materials of those present, by name."""
    names = re.findall(r"^\s*mtllib\s+(.+?)\s*$", path.read_text(errors="replace"), flags=re.M)
    libraries = [path.parent / name for name in dict.fromkeys(names)]
    materials = {}
    for library in libraries:
        if library.is_file():
            materials.update(_read_mtl(library))
    return libraries, materials


def _read_mtl(path: Path) -> dict:
    """The materials of an MTL file by name (`_MtlMaterial`)."""
    materials, current = {}, None
    for line in path.read_text(errors="replace").splitlines():
        words = line.split(None, 1)
        if len(words) < 2:
            continue
        key, rest = words[0].lower(), words[1].strip()
        if key == "newmtl":
            current = materials.setdefault(rest, _MtlMaterial(rest, path.name))
        elif current is None:
            continue
        elif key == "kd":
            current.diffuse = _mtl_colour(rest)
        elif key == "ks":
            current.specular = _mtl_colour(rest)
        elif key == "ns" and _is_number(rest.split()[0]):
            current.shininess = max(0.0, float(rest.split()[0]))
        elif key.startswith("map_") or key in _MAP_KEYS:
            current.maps.append(_map_file_name(rest))
            if key == "map_kd":
                current.colour_map = current.maps[-1]
    return materials


def _mtl_colour(text: str):
    """An MTL ``Kd`` value ("r g b" or one grey, 0-1) as (3,) uint8, or None when not numbers."""
    try:
        values = [float(v) for v in text.split()[:3]]
    except ValueError:  # "Kd spectral file.rfl", "Kd xyz ...": not a plain colour
        return None
    return np.rint(np.clip(np.resize(values, 3), 0.0, 1.0) * 255).astype(np.uint8)


def _map_file_name(arguments: str) -> str:
    """The file name in an MTL texture statement's arguments, its ``-option values`` skipped."""
    tokens = arguments.split()
    start = 0
    while start < len(tokens) - 1 and tokens[start].startswith("-"):
        start += 2 if tokens[start] == "-type" else 1
        while start < len(tokens) - 1 and (_is_number(tokens[start]) or tokens[start] in _MAP_OPTION_WORDS):
            start += 1
    return " ".join(tokens[start:])


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _unshown_texture_note(texture: Path, material: _MtlMaterial) -> str:
    """The warning for a material whose colour texture is not shown, naming the file."""
    problem = "is missing" if not texture.is_file() else "cannot be shown (unreadable, or no UV coordinates)"
    shown = ("plain grey (it states no Kd)" if material.diffuse is None
             else f"its diffuse colour Kd {tuple(int(c) for c in material.diffuse)}")
    return (f"warning: texture {material.colour_map} of material {material.name!r} ({material.library}) "
            f"{problem}; showing {shown}")


def hash_mesh_files(path: Path) -> str:
    """SHA-256 over the mesh file and the files it names (MTL, every texture, glTF buffers);
    a named file that is missing enters as its name marked missing, not as an error."""
    digest = hashlib.sha256()
    for file in [path, *_companion_files(path)]:
        digest.update(file.name.encode())
        digest.update(file.read_bytes() if file.is_file() else b"\0missing")
    return digest.hexdigest()


def _companion_files(path: Path) -> list:
    """The files a mesh file names (Paths, present or not): an OBJ's MTL files and every
    texture they name, a glTF's buffers and images."""
    suffix = path.suffix.lower()
    files = []
    if suffix == ".obj":
        libraries, materials = _obj_materials(path)
        files = libraries + [path.parent / name for material in materials.values() for name in material.maps]
    elif suffix == ".gltf":
        doc = json.loads(path.read_text())
        for item in doc.get("buffers", []) + doc.get("images", []):
            uri = item.get("uri", "")
            if uri and not uri.startswith("data:"):
                files.append(path.parent / uri)
    return list(dict.fromkeys(files))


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


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array
