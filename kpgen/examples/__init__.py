"""Procedurally textured example objects: a labelled can and a printed box (GLB).

They give the SIFT keypoint pipeline something real to work on on a fresh machine with no
downloaded data. Textures are drawn with numpy and OpenCV only (smooth noise, blobs,
polygons, irregular stripes, text, small print, barcodes, matrix codes), laid out in distinct
panels so that keypoints are rich and distinctive rather than repetitive.

All lengths are metres, objects are centred at the origin, faces are wound counter-clockwise
seen from outside. UVs follow trimesh's convention: ``(u, v)`` in ``[0, 1]``, ``v = 0`` at the
bottom row of the image. Every function that draws takes ``seed`` (an int or a
``numpy.random.Generator``); the same seed gives the same texture and the same GLB bytes.

Meshes carry UV seams (duplicated vertices), so ``Trimesh.is_watertight`` on them is False;
merged by position (``trimesh.Trimesh(mesh.vertices, mesh.faces)``) they are closed.
"""

import pathlib

import numpy as np
import PIL.Image
import trimesh

from kpgen.examples.artwork import box_face, can_label, can_lid, colour, noise_fill, paste

__all__ = [
    "BOX_SIZE",
    "CAN_DIAMETER",
    "CAN_HEIGHT",
    "EXAMPLES",
    "TEXTURE_SIZE",
    "make_box",
    "make_can",
    "write_examples",
]

CAN_DIAMETER = 0.066  #: can diameter, m (extent along x and y)
CAN_HEIGHT = 0.122  #: can height, m (extent along z)
BOX_SIZE = (0.150, 0.050, 0.100)  #: box extents (x width, y depth, z height), m
TEXTURE_SIZE = 1024  #: atlas side, px (RGB uint8, square)

_CAN_SEGMENTS = 128  # multiple of 4: the polygon touches the +-x and +-y extremes


def _textured_mesh(vertices, faces, uv, normals, atlas, name) -> trimesh.Trimesh:
    """A trimesh with a PBR base-colour texture; arrays are kept exactly as given."""
    material = trimesh.visual.material.PBRMaterial(
        name=name,
        baseColorTexture=PIL.Image.fromarray(atlas),
        metallicFactor=0.0,
        roughnessFactor=0.8,
    )
    visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return trimesh.Trimesh(vertices=vertices, faces=faces, vertex_normals=normals,
                           visual=visual, process=False)


def _px_to_uv(x, y, size: int = TEXTURE_SIZE) -> np.ndarray:
    """Atlas pixel coordinates (x right, y down, edges at integers) to trimesh UVs, (N, 2)."""
    return np.stack([np.asarray(x, float) / size, 1.0 - np.asarray(y, float) / size], axis=-1)


def make_can(seed: int | np.random.Generator = 0) -> trimesh.Trimesh:
    """A labelled food can: closed cylinder, 66 mm across, 122 mm tall, axis z, centred at 0.

    Returns a ``trimesh.Trimesh`` in metres with 4 n + 4 vertices and 4 n faces (n = 128
    segments): the side (seam vertices duplicated at u = 0 and u = 1) and two lids (centre fan).
    Texture: RGB uint8 (1024, 1024, 3) atlas; rows 0..602 hold the wrap-around label (u runs
    with the angle about +z, readable from outside), below it the top lid (left) and the bottom
    lid (right), each seen from outside.
    """
    rng = np.random.default_rng(seed)
    n, r, hh, size = _CAN_SEGMENTS, CAN_DIAMETER / 2, CAN_HEIGHT / 2, TEXTURE_SIZE
    label_h = round(size * CAN_HEIGHT / (np.pi * CAN_DIAMETER))  # undistorted label aspect
    lid_size, lid_y = 404, label_h + (size - label_h - 404) // 2
    lid_x = (56, size - 56 - lid_size)

    atlas = noise_fill(rng, size, size, (160, 160, 165), 0.2)
    paste(atlas, can_label(rng, size, label_h), 0, 0)
    paste(atlas, can_lid(rng, lid_size, top=True), lid_x[0], lid_y)
    paste(atlas, can_lid(rng, lid_size, top=False), lid_x[1], lid_y)

    theta = 2 * np.pi * np.arange(n) / n
    ring = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
    ring_seam = np.vstack([ring, ring[:1]])  # n + 1 columns, the last repeats the first
    z = np.full((n + 1, 1), hh)
    side = np.vstack([np.hstack([ring_seam, -z]), np.hstack([ring_seam, z])])
    u = np.arange(n + 1) * size / n
    side_uv = np.vstack([_px_to_uv(u, np.full(n + 1, label_h)), _px_to_uv(u, np.zeros(n + 1))])
    radial = np.hstack([ring_seam / r, np.zeros((n + 1, 1))])
    side_normals = np.vstack([radial, radial])
    i = np.arange(n)
    b0, b1, t0, t1 = i, i + 1, n + 1 + i, n + 2 + i
    side_faces = np.vstack([np.stack([b0, b1, t1], 1), np.stack([b0, t1, t0], 1)])

    verts, uvs, normals, faces = [side], [side_uv], [side_normals], [side_faces]
    start = len(side)
    lid_r = lid_size / 2 - 2
    for sign, x0 in ((1.0, lid_x[0]), (-1.0, lid_x[1])):
        c = start  # centre vertex index, ring follows
        verts.append(np.vstack([[0.0, 0.0, sign * hh], np.hstack([ring, np.full((n, 1), sign * hh)])]))
        cx, cy = x0 + lid_size / 2, lid_y + lid_size / 2
        # top seen from above: x right, y up; bottom seen from below: x right, y down
        px = np.concatenate([[cx], cx + lid_r * np.cos(theta)])
        py = np.concatenate([[cy], cy - sign * lid_r * np.sin(theta)])
        uvs.append(_px_to_uv(px, py))
        normals.append(np.tile([0.0, 0.0, sign], (n + 1, 1)))
        a, b = c + 1 + i, c + 1 + (i + 1) % n
        faces.append(np.stack([np.full(n, c), a, b] if sign > 0 else [np.full(n, c), b, a], 1))
        start += n + 1

    return _textured_mesh(np.vstack(verts), np.vstack(faces), np.vstack(uvs),
                          np.vstack(normals), atlas, "can")


# face name -> (outward normal, right, up) unit axes; right x up = normal (CCW from outside)
_BOX_FACES = {
    "front": ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    "back": ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    "right": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "left": ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
    "top": ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    "bottom": ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
}
# face name -> atlas slot (x, y, w, h) px and whether the face lies rotated 90 deg CCW there;
# 250 x 250 mm of faces at 4.096 px/mm
_BOX_SLOTS = {
    "front": ((0, 0, 614, 410), False),
    "back": ((0, 410, 614, 410), False),
    "bottom": ((0, 820, 614, 204), False),
    "left": ((614, 0, 205, 410), False),
    "right": ((614, 410, 205, 410), False),
    "top": ((819, 0, 205, 614), True),
}


def make_box(seed: int | np.random.Generator = 0) -> trimesh.Trimesh:
    """A printed tea box, 150 x 50 x 100 mm (x width, y depth, z height), centred at 0.

    Returns a ``trimesh.Trimesh`` in metres with 24 vertices and 12 faces: each face has its own
    4 vertices and its own design (front at -y with the brand, back at +y with nutrition table
    and barcode, side panels, top with an opening flap, bottom with codes). Texture: RGB uint8
    (1024, 1024, 3) atlas, faces at about 4.1 px/mm.
    """
    rng = np.random.default_rng(seed)
    size = TEXTURE_SIZE
    style = (colour(rng, val=(0.15, 0.4)), colour(rng, sat=(0.2, 0.6), val=(0.8, 1.0)),
             colour(rng, val=(0.5, 0.8)))
    atlas = noise_fill(rng, size, size, style[1], 0.3)
    half = np.asarray(BOX_SIZE) / 2
    verts, uvs, normals, faces = [], [], [], []
    for k, (name, (normal, right, up)) in enumerate(_BOX_FACES.items()):
        (x, y, w, h), rotated = _BOX_SLOTS[name]
        nw, nh = (h, w) if rotated else (w, h)  # natural (unrotated) size
        img = box_face(rng, name, nw, nh, style)
        paste(atlas, np.ascontiguousarray(np.rot90(img)) if rotated else img, x, y)
        n_, r_, u_ = (np.asarray(a, float) for a in (normal, right, up))
        centre = n_ * half
        ext_r, ext_u = np.abs(r_) @ half, np.abs(u_) @ half
        ab = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)  # BL, BR, TR, TL; a right, b down
        corners = centre + np.outer(2 * ab[:, 0] - 1, r_ * ext_r) + np.outer(1 - 2 * ab[:, 1], u_ * ext_u)
        if rotated:  # np.rot90 (CCW): natural (a, b) -> atlas (x + b w, y + (1 - a) h)
            px, py = x + ab[:, 1] * w, y + (1 - ab[:, 0]) * h
        else:
            px, py = x + ab[:, 0] * w, y + ab[:, 1] * h
        verts.append(corners)
        uvs.append(_px_to_uv(px, py))
        normals.append(np.tile(n_, (4, 1)))
        faces.append(4 * k + np.array([[0, 1, 2], [0, 2, 3]]))
    return _textured_mesh(np.vstack(verts), np.vstack(faces), np.vstack(uvs),
                          np.vstack(normals), atlas, "box")


EXAMPLES = {"can": make_can, "box": make_box}


def write_examples(out_dir, seed: int = 0) -> list[pathlib.Path]:
    """Write ``can.glb`` and ``box.glb`` (texture embedded as PNG) to `out_dir`; return the paths."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, make in EXAMPLES.items():
        path = out / f"{name}.glb"
        path.write_bytes(make(seed).export(file_type="glb"))
        paths.append(path)
    return paths
