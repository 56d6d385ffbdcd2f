"""Models as BOP PLY files: binary little-endian, millimetres, vertex normals, and the model's
appearance as one texture or as vertex colours (textures baked where a model has several)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from kpgen.io import write_atomic, write_image
from kpgen.mesh import vertex_normals

__all__ = ["write_model_ply", "vertex_normals", "sample_texture"]

UNCOLOURED_GREY = 178  # the renderer's colour (0.7) for meshes without appearance
POSITION_FIELDS = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]


def write_model_ply(path, model) -> list:
    """Write ``model`` as a BOP model: binary little-endian PLY in millimetres with vertex
    normals (area weighted) and its appearance; the notes on what was done.

    Appearance: a model whose parts are all textured with one and the same image keeps it as
    BOP's textured models do (``comment TextureFile NAME.png`` plus ``texture_u``/``texture_v``
    per vertex, the PNG next to the PLY). Otherwise textures are baked into vertex colours
    (bilinear samples at the vertices' UVs, so detail between vertices is lost, said in a
    note), vertex colours are kept and parts without any appearance are grey (178).
    """
    path = Path(path)
    parts = model.parts
    vertices = np.concatenate([p.vertices for p in parts]) * 1000.0
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    header = ["ply", "format binary_little_endian 1.0", f"comment kpgen {model.name}, millimetres"]
    notes, extra = [], {}
    if _one_texture(parts):
        texture_name = path.stem + ".png"
        write_image(path.parent / texture_name, cv2.cvtColor(parts[0].texture, cv2.COLOR_RGB2BGR))
        header.append(f"comment TextureFile {texture_name}")
        uv = np.concatenate([p.uv for p in parts])
        extra = {"texture_u": ("<f4", uv[:, 0]), "texture_v": ("<f4", uv[:, 1])}
    elif model.textured or any(p.colors is not None for p in parts):
        colours = np.concatenate([part_colours(p) for p in parts])
        extra = {name: ("u1", colours[:, channel]) for channel, name in enumerate(("red", "green", "blue"))}
        if model.textured:
            notes.append(f"{model.name}: texture baked into vertex colours in {path.name} "
                         f"(detail between vertices is lost)")
    vertex_data = _vertex_table(vertices, vertex_normals(vertices, faces), extra)
    write_atomic(path, _ply_bytes(header, vertex_data, faces))
    return notes


def _one_texture(parts) -> bool:
    """Whether every part is textured with one and the same image."""
    first = parts[0].texture
    return all(p.textured for p in parts) and all(
        p.texture is first or np.array_equal(p.texture, first) for p in parts)


def part_colours(part) -> np.ndarray:
    """(V,3) uint8 vertex colours of one part: its texture sampled, its colours, or grey."""
    if part.textured:
        return sample_texture(part.texture, part.uv)
    if part.colors is not None:
        return part.colors
    return np.full((len(part.vertices), 3), UNCOLOURED_GREY, np.uint8)


def _vertex_table(vertices: np.ndarray, normals: np.ndarray, extra: dict) -> np.ndarray:
    """The PLY vertex records: positions and normals (V,3) as float32, then ``extra``
    (name -> (dtype, (V,) values)) in order."""
    fields = POSITION_FIELDS + [(name, dtype) for name, (dtype, _) in extra.items()]
    data = np.zeros(len(vertices), dtype=fields)
    for axis, name in enumerate("xyz"):
        data[name] = vertices[:, axis]
        data["n" + name] = normals[:, axis]
    for name, (_, values) in extra.items():
        data[name] = values
    return data


def _ply_bytes(header: list, vertex_data: np.ndarray, faces: np.ndarray) -> bytes:
    """The whole binary PLY: ``header`` lines (format, comments) completed by the elements."""
    header = header + [f"element vertex {len(vertex_data)}"]
    header += [f"property {'float' if vertex_data.dtype[n] == np.dtype('<f4') else 'uchar'} {n}"
               for n in vertex_data.dtype.names]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    face_data = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face_data["n"], face_data["i"] = 3, faces
    return ("\n".join(header) + "\n").encode("ascii", "replace") + vertex_data.tobytes() + face_data.tobytes()


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(V,3) uint8 colours of ``texture`` (H,W,3) at (V,2) UVs (v up, repeating), bilinear."""
    height, width = texture.shape[:2]
    x = (uv[:, 0] * width - 0.5).astype(np.float32).reshape(-1, 1)
    y = ((1.0 - uv[:, 1]) * height - 0.5).astype(np.float32).reshape(-1, 1)
    sampled = cv2.remap(texture, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return sampled.reshape(-1, 3).astype(np.uint8)
