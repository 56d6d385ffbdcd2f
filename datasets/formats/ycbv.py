"""The YCB-Video dataset in its own layout (PoseCNN's release): load/save pairs, one per file.

    ROOT/data/NNNN/XXXXXX-{color.png,depth.png,label.png,meta.mat}   real videos 0000..0091
    ROOT/data_syn/XXXXXX-{color.png,depth.png,label.png,meta.mat}    synthetic frames
    ROOT/image_sets/{train,val,keyframe,...}.txt                     lines NNNN/XXXXXX
    ROOT/classes.txt (or ROOT/image_sets/classes.txt)                 the 21 names, class id = line
    ROOT/models/NAME/{textured.obj,textured_simple.obj,points.xyz}    metres

``meta.mat`` holds ``poses`` (3,4,n) metres object to camera, ``cls_indexes`` (n,1) 1-based
class ids, ``intrinsic_matrix`` (3,3) (videos 0060 and later come from a second camera) and
``factor_depth`` (depth PNG / factor = metres; 10000), and in the release also ``center`` (n,2)
(the projected object origins, pixels), ``vertmap`` (H,W,3) float32 (object-frame coordinates
of the surface seen at each labelled pixel, 0 elsewhere) and ``rotation_translation_matrix``
(the camera's pose in the video's world frame). ``label.png`` holds the class id of each pixel
(one instance per class and frame). ``XXXXXX-box.txt`` holds one line ``NAME x1 y1 x2 y2`` per
object (the projected model's extent cut to the image, pixels, two decimals). Every loader
raises `InputError` naming the file on anything missing or malformed; the savers write whole
files (`kpgen.io.write_atomic`), in the release's types.
"""

from __future__ import annotations

import os
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kpgen.errors import InputError
from kpgen.io import write_atomic, write_image

__all__ = ["YCBV_CLASSES", "YCBV_SYMMETRIC", "DATA_SYN_SCENE", "FACTOR_DEPTH", "FRAME_FILES", "FrameId", "Meta",
           "load_meta", "save_meta", "load_classes", "save_classes", "load_image_set", "save_image_set", "load_box",
           "save_box", "save_label", "save_depth", "load_points", "save_points", "frame_file", "frame_paths",
           "model_file"]

# The 21 objects of YCB-Video in class order (class id = index + 1), as its classes.txt lists them.
YCBV_CLASSES = ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
                "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
                "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl", "025_mug",
                "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker", "051_large_clamp",
                "052_extra_large_clamp", "061_foam_brick")

# ADD-S objects of PoseCNN's and FFB6D's YCB-Video evaluation (FFB6D's class ids 13, 16, 19, 20, 21).
YCBV_SYMMETRIC = frozenset({"024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp",
                            "061_foam_brick"})
# The scene id of data_syn frames: real videos are four-digit folders (at most 9999).
DATA_SYN_SCENE = 10000
FACTOR_DEPTH = 10000  # depth PNG units per metre (0.1 mm), as every YCB-Video frame has it
FRAME_FILES = ("color.png", "depth.png", "label.png", "meta.mat")
MODEL_FILES = ("textured.obj", "textured_simple.obj", "points.xyz")
META_KEYS = ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth")
_MI_COMPRESSED = 15  # the MAT 5 data type of a zlib-compressed element
_LINE = re.compile(r"(?:data/)?(?P<video>\d{4})/(?P<frame>\d{6})|data_syn/(?P<syn>\d{6})")


@dataclass(frozen=True)
class FrameId:
    """One frame: ``video`` (None for data_syn) and ``frame`` numbers, as in ``0048/000001``."""

    video: int | None
    frame: int

    @property
    def name(self) -> tuple:
        """(scene id, image id) ints: (video, frame), data_syn frames under `DATA_SYN_SCENE`."""
        return (DATA_SYN_SCENE if self.video is None else self.video), self.frame

    def sort_key(self) -> tuple:
        return self.name

    def __str__(self) -> str:
        return f"data_syn/{self.frame:06d}" if self.video is None else f"{self.video:04d}/{self.frame:06d}"


@dataclass(frozen=True)
class Meta:
    """A frame's meta.mat: poses (n,3,4) float64 metres object to camera, class_ids (n,) int
    (1-based), K (3,3) float64, factor_depth (depth PNG units per metre)."""

    poses: np.ndarray
    class_ids: np.ndarray
    K: np.ndarray
    factor_depth: float


def frame_file(root: Path, frame: FrameId, suffix: str) -> Path:
    """ROOT/data/NNNN/XXXXXX-SUFFIX, or ROOT/data_syn/XXXXXX-SUFFIX for a data_syn frame."""
    folder = root / "data_syn" if frame.video is None else root / "data" / f"{frame.video:04d}"
    return folder / f"{frame.frame:06d}-{suffix}"


def frame_paths(root: Path, frame: FrameId) -> dict:
    """{"color.png": path, ...} of the frame's four files (`FRAME_FILES`)."""
    return {suffix: frame_file(root, frame, suffix) for suffix in FRAME_FILES}


def load_meta(path) -> Meta:
    """The checked content of one meta.mat (see `Meta`); a one-object file whose ``poses`` MATLAB
    saved as (3,4) is read as (3,4,1)."""
    import io

    import scipy.io

    path = Path(path)
    try:
        raw = scipy.io.loadmat(io.BytesIO(_variables_only(path, META_KEYS)))
    except FileNotFoundError:
        raise InputError("no such meta.mat file", path) from None
    except Exception as error:  # scipy raises ValueError, TypeError, MatReadError, OSError, zlib.error
        raise InputError(f"cannot read meta.mat ({type(error).__name__}: {error})", path) from None
    missing = [key for key in META_KEYS if key not in raw]
    if missing:
        raise InputError(f"meta.mat lacks {', '.join(missing)} (it needs {', '.join(META_KEYS)})", path)
    poses = _numeric(raw["poses"], "poses", path)
    if poses.shape == (3, 4):
        poses = poses[..., None]
    if poses.ndim != 3 or poses.shape[:2] != (3, 4):
        raise InputError(f"meta.mat poses must be (3,4,n), is {poses.shape}", path)
    ids = _numeric(raw["cls_indexes"], "cls_indexes", path)
    if ids.size != poses.shape[2] or ids.size != max(ids.shape, default=0):
        raise InputError(f"meta.mat cls_indexes must be ({poses.shape[2]},1) like poses, is {ids.shape}", path)
    if np.any(ids != np.round(ids)):
        raise InputError("meta.mat cls_indexes must be whole numbers", path)
    K = _numeric(raw["intrinsic_matrix"], "intrinsic_matrix", path)
    if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"meta.mat intrinsic_matrix must be (3,3) with positive focal lengths, is {K.shape}", path)
    factor = _numeric(raw["factor_depth"], "factor_depth", path)
    if factor.size != 1 or not factor.ravel()[0] > 0:
        raise InputError(f"meta.mat factor_depth must be one positive number, is {factor.ravel()[:3].tolist()}",
                         path)
    return Meta(np.ascontiguousarray(poses.transpose(2, 0, 1)), ids.ravel().astype(np.int64), K,
                float(factor.ravel()[0]))


def _variables_only(path: Path, names) -> bytes:
    """The MAT 5 file ``path`` cut to its header and its top-level variables ``names``, for
    scipy to read: the others are passed over after a look at their first bytes (the release's
    meta.mat keeps a 3.7 MB ``vertmap`` before ``poses``, whose header scipy would inflate
    128 kB of). The whole file when it is no MAT 5 file (scipy then says what it is)."""
    wanted = set(names)
    with open(path, "rb") as handle:
        header = handle.read(128)
        if len(header) < 128 or header[124:126] not in (b"\x00\x01", b"\x01\x00"):
            return header + handle.read()
        endian = "<" if header[126:128] == b"IM" else ">"
        kept, end = [header], os.fstat(handle.fileno()).st_size
        while wanted:
            tag = handle.read(8)
            if len(tag) < 8:
                break
            mdtype, length = struct.unpack(endian + "II", tag)
            start = handle.tell()
            if start + length > end:
                raise ValueError("Mat file appears to be truncated")
            name = _variable_name(_matrix_head(handle, length, mdtype == _MI_COMPRESSED), endian)
            if name in wanted:
                wanted.discard(name)
                handle.seek(start)
                kept.append(tag + handle.read(length))
            handle.seek(start + length)
    return b"".join(kept)


def _matrix_head(handle, length: int, compressed: bool, size: int = 256) -> bytes:
    """The first ``size`` bytes of a top-level miMATRIX element after its tag, inflated when
    ``compressed`` (that element then holds a compressed miMATRIX, tag and all)."""
    if not compressed:
        return handle.read(min(length, size))
    inflate, head = zlib.decompressobj(), b""
    while len(head) < size + 8 and length > 0:
        chunk = handle.read(min(length, size))
        if not chunk:
            break
        length -= len(chunk)
        head += inflate.decompress(chunk, size + 8 - len(head))
    return head[8:]


def _variable_name(head: bytes, endian: str) -> str:
    """The name in the first bytes of a miMATRIX: array flags, dimensions, then the name."""
    position = 0
    for _ in range(2):
        position = _subelement(head, position, endian)[2]
    start, length, _ = _subelement(head, position, endian)
    return head[start:start + length].decode("latin-1")


def _subelement(head: bytes, position: int, endian: str) -> tuple:
    """(data start, data length, next position) of the MAT 5 data element at ``position``: a
    small one (length and type in one word, data in the next four bytes) or a padded one."""
    word = struct.unpack_from(endian + "I", head, position)[0]
    if word >> 16:
        return position + 4, word >> 16, position + 8
    length = struct.unpack_from(endian + "I", head, position + 4)[0]
    return position + 8, length, position + 8 + (length + 7) // 8 * 8


def _numeric(value, key: str, path: Path) -> np.ndarray:
    """``value`` as finite float64; `InputError` naming ``key`` otherwise."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"meta.mat {key} is not numeric", path) from None
    if not np.all(np.isfinite(array)):
        raise InputError(f"meta.mat {key} holds non-finite values", path)
    return array


def save_meta(path, poses: np.ndarray, class_ids, K: np.ndarray, center: np.ndarray, vertmap=None,
              factor_depth: int = FACTOR_DEPTH):
    """Write a meta.mat as the release's are: ``poses`` (3,4,n) float64 (``poses`` (n,3,4)
    metres object to camera, transposed), ``cls_indexes`` (n,1) uint8 (1-based ``class_ids``),
    ``intrinsic_matrix`` (3,3) float64, ``factor_depth`` [[factor]] uint16, ``center`` (n,2)
    float64 pixels and, when given, ``vertmap`` (H,W,3) float32 metres. Compressed, as the
    release's files; the header names kpgen instead of a date, so equal content gives equal
    bytes. `load_meta` reads it back."""
    import io

    import scipy.io

    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3, 4)
    ids = np.asarray(class_ids).reshape(-1)
    if len(ids) != len(poses) or np.any(ids < 1) or np.any(ids > 255):
        raise ValueError(f"class ids {ids.tolist()} must be {len(poses)} values in 1..255")
    content = {"poses": np.ascontiguousarray(poses.transpose(1, 2, 0)),
               "cls_indexes": ids.astype(np.uint8).reshape(-1, 1),
               "intrinsic_matrix": np.asarray(K, dtype=np.float64).reshape(3, 3),
               "factor_depth": np.array([[factor_depth]], dtype=np.uint16),
               "center": np.asarray(center, dtype=np.float64).reshape(-1, 2)}
    if vertmap is not None:
        content["vertmap"] = np.asarray(vertmap, dtype=np.float32)
    buffer = io.BytesIO()
    scipy.io.savemat(buffer, content, do_compression=True, oned_as="column")
    data = bytearray(buffer.getvalue())
    data[:116] = b"MATLAB 5.0 MAT-file, written by kpgen".ljust(116, b" ")  # scipy puts the time here
    write_atomic(path, bytes(data), "meta.mat")


def load_classes(root) -> list:
    """The object names in class order (class id = index + 1): ROOT/classes.txt, else
    ROOT/image_sets/classes.txt, else the folder names under ROOT/models sorted."""
    root = Path(root)
    for path in (root / "classes.txt", root / "image_sets" / "classes.txt"):
        if path.is_file():
            try:
                names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
            except (OSError, UnicodeDecodeError) as error:
                raise InputError(f"cannot read the class list ({error})", path) from None
            break
    else:
        path = root / "models"
        if not path.is_dir():
            raise InputError("no classes.txt, image_sets/classes.txt or models folder to name the classes", root)
        names = sorted(p.name for p in path.iterdir() if p.is_dir())
    if not names:
        raise InputError("names no classes", path)
    if len(set(names)) != len(names):
        raise InputError("names a class twice", path)
    return names


def save_classes(path, names):
    """Write a classes.txt: one name per line, class id = line number."""
    write_atomic(path, "".join(f"{name}\n" for name in names).encode(), "class list")


def load_image_set(path) -> list:
    """The sorted, distinct `FrameId` of an image set: lines ``0048/000001``,
    ``data/0048/000001`` or ``data_syn/000001`` (blank lines skipped)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError("no such image set file", path) from None
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"cannot read the image set ({error})", path) from None
    frames = set()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        match = _LINE.fullmatch(line.strip())
        if match is None:
            raise InputError(f"line {number}: expected VIDEO/FRAME such as 0048/000001 (or data/0048/000001, "
                             f"data_syn/000001), got {line.strip()!r}", path)
        if match["syn"] is not None:
            frames.add(FrameId(None, int(match["syn"])))
        else:
            frames.add(FrameId(int(match["video"]), int(match["frame"])))
    if not frames:
        raise InputError("the image set lists no frame", path)
    return sorted(frames, key=FrameId.sort_key)


def save_image_set(path, frames):
    """Write an image set: one line per `FrameId` (``0048/000001``, ``data_syn/000001``), in
    the order given."""
    write_atomic(path, "".join(f"{frame}\n" for frame in frames).encode(), "image set")


def load_box(path) -> list:
    """A box.txt as [(class name, (x1, y1, x2, y2) floats)], one per line."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError("no such box file", path) from None
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"cannot read the box file ({error})", path) from None
    boxes = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        words = line.split()
        try:
            if len(words) != 5:
                raise ValueError
            boxes.append((words[0], tuple(float(w) for w in words[1:])))
        except ValueError:
            raise InputError(f"line {number}: expected NAME x1 y1 x2 y2, got {line.strip()!r}", path) from None
    return boxes


def save_box(path, names, boxes):
    """Write a box.txt: per object ``NAME x1 y1 x2 y2`` ((n,4) pixels), two decimals."""
    lines = [f"{name} {' '.join(f'{v:.2f}' for v in box)}\n" for name, box in zip(names, np.asarray(boxes).reshape(-1, 4))]
    write_atomic(path, "".join(lines).encode(), "box file")


def save_label(path, label: np.ndarray):
    """Write a label.png: (H,W) uint8 class ids, 0 = background."""
    if label.dtype != np.uint8 or label.ndim != 2:
        raise ValueError(f"a label image is (H,W) uint8, not {label.dtype} {label.shape}")
    write_image(path, label, "label image")


def save_depth(path, depth_mm: np.ndarray, factor_depth: int = FACTOR_DEPTH) -> int:
    """Write a depth.png of (H,W) millimetres in units of 1/``factor_depth`` m (uint16, 0 = no
    reading), clipped, never wrapped, at 65535 (6.5535 m for 10000); the number of pixels
    clipped."""
    units = np.rint(np.asarray(depth_mm, dtype=np.float64) * (factor_depth / 1000.0))
    clipped = int(np.count_nonzero(units > 65535))
    write_image(path, np.clip(units, 0, 65535).astype(np.uint16), "depth image")
    return clipped


def load_points(path) -> np.ndarray:
    """A points.xyz as (P,3) float64 metres."""
    path = Path(path)
    try:
        points = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except FileNotFoundError:
        raise InputError("no such points file", path) from None
    except (OSError, ValueError) as error:
        raise InputError(f"cannot read the points ({' '.join(str(error).split())[:160]})", path) from None
    if points.shape[1:] != (3,) or not np.all(np.isfinite(points)):
        raise InputError(f"expected lines of x y z, got shape {points.shape}", path)
    return points


def save_points(path, points: np.ndarray):
    """Write a points.xyz: one ``x y z`` line per point, metres, six decimals as the release's."""
    lines = [f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in np.asarray(points, dtype=np.float64).reshape(-1, 3)]
    write_atomic(path, "".join(lines).encode(), "points file")


def model_file(models_dir: Path, name: str) -> Path | None:
    """The object's model: textured.obj, else textured_simple.obj, else points.xyz; None when
    it has none of them."""
    for file in MODEL_FILES:
        path = models_dir / name / file
        if path.is_file():
            return path
    return None


def save_model(folder, model) -> bool:
    """Write ``model`` (`kpgen.mesh.ObjectModel`) as ``folder/textured_simple.obj`` in metres,
    as the release names its meshes: with ``textured_simple.obj.mtl`` and ``texture_map.png``
    (``texture_map_K.png`` for part K of several) for textured parts, vertex colours for
    coloured ones. The file is read back with `kpgen.mesh.load_model`; when it does not give
    the model's geometry and appearance again (trimesh's OBJ writer cannot mix textured and
    coloured parts), nothing is left in ``folder`` and the result is False."""
    import PIL.Image
    import trimesh

    from kpgen.mesh import load_model

    folder = Path(folder)
    parts = model.parts
    meshes = []
    for k, part in enumerate(parts):
        visual = None
        if part.textured:
            name = "texture_map" if len(parts) == 1 else f"texture_map_{k}"
            material = trimesh.visual.material.SimpleMaterial(image=PIL.Image.fromarray(part.texture), name=name)
            visual = trimesh.visual.TextureVisuals(uv=part.uv, material=material)
        elif part.colors is not None:
            visual = trimesh.visual.ColorVisuals(vertex_colors=part.colors)
        meshes.append(trimesh.Trimesh(part.vertices, part.faces, visual=visual, process=False))
    text, files = trimesh.exchange.obj.export_obj(trimesh.Scene(meshes) if len(meshes) > 1 else meshes[0],
                                                  include_normals=False, include_texture=True, return_texture=True,
                                                  mtl_name="textured_simple.obj.mtl", digits=9)
    files = {"textured_simple.obj": text.encode(), **files}
    for name, data in files.items():
        write_atomic(folder / name, data, "mesh file")
    try:
        again = load_model(folder / "textured_simple.obj", units="m")
        same = _same_parts(parts, again.parts)
    except InputError:
        same = False
    if not same:
        for name in files:
            (folder / name).unlink(missing_ok=True)
    return same


def _same_parts(parts, others) -> bool:
    """Whether the `MeshPart`s ``others`` show the geometry (to 1e-8 m) and appearance of ``parts``."""
    if len(parts) != len(others):
        return False
    for a, b in zip(parts, others):
        if (a.vertices.shape != b.vertices.shape or not np.array_equal(a.faces, b.faces)
                or np.abs(a.vertices - b.vertices).max() > 1e-8 or a.textured != b.textured
                or (a.colors is None) != (b.colors is None)):
            return False
        if a.textured and not (np.array_equal(a.texture, b.texture) and np.abs(a.uv - b.uv).max() <= 1e-8):
            return False
        if a.colors is not None and not np.array_equal(a.colors, b.colors):
            return False
    return True
