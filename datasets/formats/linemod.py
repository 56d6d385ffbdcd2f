"""LineMOD in its preprocessed layout (DenseFusion's, PVN3D's and FFB6D's ``Linemod_preprocessed``):
one ``load_*`` (and ``save_*``) function per file, the checks they make, and the object names.

The layout (lengths in millimetres on disk; NN = object id, two digits; XXXX = frame, four)::

    ROOT/data/NN/rgb/XXXX.png, depth/XXXX.png (uint16, mm x depth_scale), mask/XXXX.png
    ROOT/data/NN/gt.yml      {frame: [{cam_R_m2c (9, row-major), cam_t_m2c (mm), obj_bb [x, y, w, h], obj_id}]}
    ROOT/data/NN/info.yml    {frame: {cam_K (9, row-major), depth_scale}}
    ROOT/data/NN/train.txt, test.txt   frame numbers, one per line
    ROOT/models/obj_NN.ply, models_info.yml  {obj_id: {diameter, min_x.., size_x..}} (mm)

The models are ASCII PLY files whose fourth line is ``element vertex N``: the loaders' own
``ply_vtx`` (FFB6D, PVN3D, DenseFusion) reads the count there and then ``x y z`` from the
first three numbers of each vertex line; `save_model_ply` writes them so.

Folder NN holds the frames of object NN's sequence; its ``mask/`` images are the mask of
object NN only (white on black; FFB6D reads them as ``value > 0``). Its gt.yml lists object
NN per frame, except folder 02 (benchvise), whose frames are LineMOD-Occluded's and list
every annotated object.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from kpgen.datasets.formats.bop import camera_matrix, check_depth_scale, gt_entry
from kpgen.datasets.formats.ply import part_colours, vertex_normals
from kpgen.errors import InputError
from kpgen.io import write_atomic

__all__ = ["OBJECT_NAMES", "SYMMETRIC_IDS", "object_ids", "frame_file", "load_gt", "save_gt", "load_info",
           "save_info", "load_models_info", "save_models_info", "load_split", "save_split", "save_model_ply"]

# LineMOD's 15 objects by id, named as FFB6D names them (its lm_obj_dict and keypoint files:
# "cam", not "camera"); bowl (3) and cup (7) are in the raw set only, not in the 13 evaluated.
OBJECT_NAMES = {1: "ape", 2: "benchvise", 3: "bowl", 4: "cam", 5: "can", 6: "cat", 7: "cup", 8: "driller",
                9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron", 14: "lamp", 15: "phone"}
SYMMETRIC_IDS = frozenset({10, 11})  # eggbox and glue: ADD-S (FFB6D's lm_sym_cls_ids)

_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # the C loader reads gt.yml (megabytes) ~10x faster
_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def object_ids(names) -> list:
    """The ids of LineMOD object ``names`` (sorted, unique); `InputError` naming an unknown one."""
    by_name = {name: obj_id for obj_id, name in OBJECT_NAMES.items()}
    unknown = [name for name in names if name not in by_name]
    if unknown:
        raise InputError(f"unknown LineMOD object {unknown[0]!r}; the objects are {', '.join(OBJECT_NAMES.values())}")
    return sorted({by_name[name] for name in names})


def frame_file(folder: Path, kind: str, frame: int) -> Path:
    """``folder/kind/XXXX.png`` of ``frame`` (kind: rgb, depth or mask)."""
    return Path(folder) / kind / f"{frame:04d}.png"


# =========================================================================== YAML files


def _read_yaml(path: Path):
    """The YAML document in ``path``; `InputError` naming it when missing or malformed."""
    try:
        with open(path, "rb") as handle:
            return yaml.load(handle, Loader=_Loader)
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except OSError as error:
        raise InputError(f"cannot read YAML ({error.strerror or error})", path) from None
    except (yaml.YAMLError, ValueError, RecursionError) as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        reason = getattr(error, "problem", None) or str(error)[:200]
        raise InputError(f"cannot read YAML{where} ({reason})", path) from None


def _id_table(path: Path, what: str) -> dict:
    """A YAML mapping keyed by ``what`` number (``0:`` or ``"0":``) with int keys."""
    doc = _read_yaml(path)
    if not isinstance(doc, dict):
        raise InputError(f"expected a mapping keyed by {what} number", path)
    table = {}
    for key, value in doc.items():
        if isinstance(key, str) and key.isascii() and key.isdigit():
            key = int(key)
        if not isinstance(key, int) or isinstance(key, bool) or key < 0:
            raise InputError(f"key {key!r} is not a {what} number", path)
        table[key] = value
    return table


def _write_yaml(path: Path, content):
    write_atomic(path, yaml.dump(content, Dumper=_Dumper, default_flow_style=None, sort_keys=True).encode())


# =========================================================================== gt.yml


def load_gt(path) -> dict:
    """{frame: [(obj_id, R (3,3) float64, t (3,) float64 mm), ...]} of a gt.yml, every entry
    checked (cam_R_m2c a rotation, cam_t_m2c 3 numbers, obj_id in range); `InputError`
    naming the file, the frame and the entry."""
    path = Path(path)
    table = {}
    for frame, entries in _id_table(path, "frame").items():
        if not isinstance(entries, list):
            raise InputError(f"frame {frame}: expected a list of objects", path)
        table[frame] = [gt_entry(entry, f"frame {frame}, entry {index}", path) for index, entry in enumerate(entries)]
    return table


def save_gt(path, gt: dict):
    """Write {frame: [(obj_id, R (3,3), t (3,) mm, obj_bb [x, y, w, h]), ...]} as a gt.yml
    (numbers written so that `load_gt` reads back the same float64)."""
    _write_yaml(Path(path), {frame: [{"cam_R_m2c": [float(v) for v in np.ravel(R)], "cam_t_m2c": [float(v) for v in t],
                                      "obj_bb": [int(v) for v in box], "obj_id": int(obj_id)}
                                     for obj_id, R, t, box in entries] for frame, entries in gt.items()})


# =========================================================================== info.yml


def load_info(path) -> dict:
    """{frame: (K (3,3) float64, depth_scale (mm per depth unit))} of an info.yml, checked."""
    path = Path(path)
    table = {}
    for frame, entry in _id_table(path, "frame").items():
        K = camera_matrix(entry, frame, path)
        table[frame] = K, check_depth_scale(entry, frame, path)
    return table


def save_info(path, cameras: dict):
    """Write {frame: K (3,3)} as an info.yml with depth_scale 1.0 (depth in mm)."""
    _write_yaml(Path(path), {frame: {"cam_K": [float(v) for v in np.ravel(K)], "depth_scale": 1.0}
                             for frame, K in cameras.items()})


# =========================================================================== models_info.yml


def load_models_info(path) -> dict:
    """{obj_id: info dict (diameter, min_*, size_* in mm)} of a models_info.yml; {} when there
    is none. `InputError` naming it when malformed or an entry is not a mapping."""
    path = Path(path)
    if not path.is_file():
        return {}
    table = _id_table(path, "object")
    for obj_id, info in table.items():
        if not isinstance(info, dict):
            raise InputError(f"object {obj_id}: expected a mapping of diameter, min_x, ...", path)
    return table


def save_models_info(path, models_info: dict):
    """Write {obj_id: info dict} as a models_info.yml."""
    _write_yaml(Path(path), {int(obj_id): info for obj_id, info in models_info.items()})


# =========================================================================== train.txt, test.txt


def load_split(path) -> list:
    """The frame numbers of a train.txt or test.txt (one per line, e.g. ``0004``; blank lines
    skipped), in file order; `InputError` naming the file and line of anything else."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, ValueError) as error:
        raise InputError(f"cannot read frame list ({getattr(error, 'strerror', None) or error})", path) from None
    frames = []
    for number, line in enumerate(lines, 1):
        text = line.strip()
        if not text:
            continue
        if not (text.isascii() and text.isdigit()):
            raise InputError(f"line {number}: {text[:40]!r} is not a frame number", path)
        frames.append(int(text))
    return frames


def save_split(path, frames):
    """Write frame numbers as a train.txt / test.txt (four digits, one per line)."""
    write_atomic(Path(path), "".join(f"{frame:04d}\n" for frame in frames).encode())


# =========================================================================== models/obj_NN.ply


def save_model_ply(path, model) -> tuple:
    """Write ``model`` (an `ObjectModel`, metres) as LineMOD's models are: ASCII PLY in
    millimetres, one comment on the third line and ``element vertex N`` on the fourth (where
    the loaders' ``ply_vtx`` reads the count), then per vertex ``x y z nx ny nz red green blue``
    (area-weighted normals; vertex colours, a texture baked into them, grey 178 without
    appearance) and the triangles.

    Returns (vertices (V,3) float64 mm exactly as written, since each coordinate is the float32
    that its decimal reads back as; notes on what was done)."""
    path = Path(path)
    parts = model.parts
    vertices = (np.concatenate([p.vertices for p in parts]) * 1000.0).astype(np.float32)
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    normals = vertex_normals(vertices.astype(np.float64), faces).astype(np.float32)
    colours = np.concatenate([part_colours(p) for p in parts])
    notes = [f"{model.name}: texture baked into vertex colours in {path.name} (detail between vertices is lost)"] \
        if model.textured else []
    name = "".join(c if c.isascii() and c.isprintable() else "_" for c in model.name)
    header = ["ply", "format ascii 1.0", f"comment kpgen {name}, millimetres", f"element vertex {len(vertices)}",
              *(f"property float {n}" for n in ("x", "y", "z", "nx", "ny", "nz")),
              *(f"property uchar {n}" for n in ("red", "green", "blue")),
              f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    # nine significant digits read back as the same float32, whatever the reader
    rows = [f"{x:.9g} {y:.9g} {z:.9g} {a:.9g} {b:.9g} {c:.9g} {r} {g} {bl}"
            for (x, y, z), (a, b, c), (r, g, bl) in zip(vertices.tolist(), normals.tolist(), colours.tolist())]
    rows += [f"3 {i} {j} {k}" for i, j, k in faces.tolist()]
    write_atomic(path, ("\n".join(header + rows) + "\n").encode("ascii"))
    return vertices.astype(np.float64), notes
