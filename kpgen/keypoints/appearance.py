"""What the detector looks at: the object's texture, its shading under fixed lights, or both.

A texture-less mesh (a CAD part, a scan without colour) shows nothing to a detector when
rendered unlit. Shaded under fixed lights, its geometry appears: creases become edges,
corners and holes become blobs, as they do in a photo. The shading here is Lambertian,
from smooth vertex normals that stay sharp across creases (edges where neighbouring faces
turn by more than `CREASE_DEG`), under `SHADING_LIGHTS`, three white directional lights
fixed in the camera frame (OpenCV axes) plus `SHADING_AMBIENT`:

    key   along ( 0.4,  0.6, 0.7)  intensity 0.55   (from the upper left, behind the camera)
    fill  along (-0.8,  0.1, 0.6)  intensity 0.30   (from the right)
    rim   along ( 0.1, -0.8, 0.6)  intensity 0.15   (from below)
    ambient 0.15

so that surfaces facing different ways get different grey levels. The normals reach the
image through the renderer: a copy of the model whose vertex colours encode object-frame
normals (`normal_model`) is rendered unlit and decoded per pixel (`shading_image`).
"""

import dataclasses

import numpy as np

from kpgen.mesh import MeshPart

APPEARANCES = ("texture", "shading", "texture+shading", "photographic")
CREASE_DEG = 30.0
SHADING_LIGHTS = (((0.4, 0.6, 0.7), 0.55), ((-0.8, 0.1, 0.6), 0.30), ((0.1, -0.8, 0.6), 0.15))
SHADING_AMBIENT = 0.15


def crease_normals(vertices: np.ndarray, faces: np.ndarray, crease_deg: float = CREASE_DEG) -> np.ndarray:
    """(F,3,3) float64 unit normals at each face's three corners: the area-weighted mean of the
    normals of the faces around that vertex which turn less than ``crease_deg`` from this face
    (either side up: the winding of faces may be inconsistent).

    vertices (V,3) float64; faces (F,3) int. Smooth surfaces shade smoothly, creases stay sharp.
    """
    corners = vertices[faces]
    face_normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # length 2 x area
    unit = face_normal / np.maximum(np.linalg.norm(face_normal, axis=1, keepdims=True), 1e-300)
    vertex, face = faces.ravel(), np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(vertex, kind="stable")
    vertex, face = vertex[order], face[order]
    start = np.searchsorted(vertex, vertex, side="left")
    count = np.searchsorted(vertex, vertex, side="right") - start
    # Every pair (corner i, corner j) of one vertex: j runs over i's vertex group.
    i = np.repeat(np.arange(len(vertex)), count)
    j = start[i] + (np.arange(len(i)) - np.repeat(np.cumsum(count) - count, count))
    # Faces wound the other way round (scans often mix windings) count with their normal flipped.
    turn = np.einsum("ij,ij->i", unit[face[i]], unit[face[j]])
    close = np.abs(turn) >= np.cos(np.radians(crease_deg))
    summed = np.zeros((len(vertex), 3))
    np.add.at(summed, i[close], np.sign(turn[close])[:, None] * face_normal[face[j[close]]])
    summed /= np.maximum(np.linalg.norm(summed, axis=1, keepdims=True), 1e-300)
    normals = np.empty((len(faces) * 3, 3))
    normals[order] = summed
    return normals.reshape(-1, 3, 3)


def normal_model(model, crease_deg: float = CREASE_DEG):
    """A copy of ``model`` (an `ObjectModel`) with every face's corners unshared and coloured by
    their `crease_normals` in the object frame, (n + 1) / 2 x 255 as uint8 RGB."""
    vertices = np.concatenate([p.vertices[p.faces].reshape(-1, 3) for p in model.parts])
    normals = np.concatenate([crease_normals(p.vertices, p.faces, crease_deg).reshape(-1, 3) for p in model.parts])
    colors = np.clip(np.rint((normals + 1.0) * 127.5), 0, 255).astype(np.uint8)
    part = MeshPart(vertices, np.arange(len(vertices)).reshape(-1, 3), colors)
    return dataclasses.replace(model, name=f"{model.name} (normals)", parts=(part,))


def lambert(normals: np.ndarray, lights=SHADING_LIGHTS, ambient: float = SHADING_AMBIENT) -> np.ndarray:
    """(...,) float32 brightness ``ambient + sum intensity x max(0, -n . d)`` of unit normals
    (...,3) in the camera frame under directional lights ``((direction (3,), intensity), ...)``."""
    brightness = np.full(normals.shape[:-1], ambient, dtype=np.float32)
    for direction, intensity in lights:
        towards = -np.asarray(direction, dtype=np.float32) / np.linalg.norm(direction)
        brightness += np.float32(intensity) * np.maximum(normals @ towards, 0.0)
    return brightness


def shading_image(normal_rgb: np.ndarray, mask: np.ndarray, rotation: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H,W) float32 `lambert` brightness (0 off the ``mask``) of a rendered `normal_model`.

    normal_rgb (H,W,3) uint8, the unlit render; mask (H,W) bool, the object's pixels;
    rotation (3,3) object to camera, the view's; K (3,3). A normal pointing away from the
    camera (a face wound the other way) is turned round: what a camera sees faces it.
    """
    normals = normal_rgb.astype(np.float32) / np.float32(127.5) - 1.0
    normals = normals @ rotation.astype(np.float32).T
    h, w = mask.shape
    rays_x = (np.arange(w, dtype=np.float32) - np.float32(K[0, 2])) / np.float32(K[0, 0])
    rays_y = (np.arange(h, dtype=np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1])
    away = normals[..., 0] * rays_x[None, :] + normals[..., 1] * rays_y[:, None] + normals[..., 2] > 0
    normals[away] *= -1.0
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-6)
    return np.where(mask, lambert(normals), np.float32(0.0))


def compose(appearance: str, albedo: np.ndarray | None, shading: np.ndarray | None) -> np.ndarray:
    """(H,W,3) uint8 image the detector sees: the unlit ``albedo`` (H,W,3) uint8 ("texture"),
    the grey ``shading`` (H,W) float32 ("shading"), or the albedo lit by it ("texture+shading").
    "photographic" is the renderer's own picture (a `kpgen.datasets.synth.photo.PhotographicViews`
    makes it: lights, shadows, materials, camera), passed as ``albedo``."""
    if appearance in ("texture", "photographic"):
        return albedo
    if appearance == "shading":
        grey = np.clip(np.rint(shading * 255.0), 0, 255).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=-1)
    if appearance == "texture+shading":
        return np.clip(np.rint(albedo * shading[..., None]), 0, 255).astype(np.uint8)
    raise ValueError(f"unknown appearance {appearance!r}; use one of {', '.join(APPEARANCES)}")
