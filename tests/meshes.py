"""Small meshes made in tests, written to files so they go through the real loader."""

import numpy as np
import trimesh

from kpgen.mesh import load_model


SIDE_COLORS = {(0, 0, -1): (10, 200, 30), (0, 0, 1): (200, 10, 30), (-1, 0, 0): (30, 30, 200),
               (1, 0, 0): (200, 200, 30), (0, -1, 0): (30, 200, 200), (0, 1, 0): (200, 30, 200)}


def write_box(folder, extents=(0.2, 0.2, 0.2), colored=True, name="box.ply"):
    """A box centred at the origin, metres, each side one colour of `SIDE_COLORS` (or no
    colour at all); returns its path."""
    box = trimesh.creation.box(extents=extents)
    if colored:
        sides = [tuple(int(c) for c in np.rint(n)) for n in box.face_normals]
        box.visual.face_colors = [(*SIDE_COLORS[s], 255) for s in sides]
    path = folder / name
    box.export(path)
    return path


def box_model(folder, extents=(0.2, 0.2, 0.2)):
    return load_model(write_box(folder, extents), units="m")
