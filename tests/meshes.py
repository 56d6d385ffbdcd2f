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


def example_library(folder, renderer):
    """The built-in examples written to ``folder`` with their SIFT-FPS keypoint files (quick
    settings); the folder, usable as an object library."""
    from kpgen.examples import write_examples
    from kpgen.keypoints.job import JobSettings, run_and_write

    for mesh in write_examples(folder):
        outcome = run_and_write(mesh, JobSettings(views=16, holdout_views=4), None, folder, False, renderer=renderer)
        assert outcome.error is None, outcome.error
    return folder


def scene_dataset(out, library, count: int, seed: int, **settings):
    """A synthetic dataset of ``count`` scenes (shards of 4) in ``out``; the folder."""
    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.settings import settings_from_dict

    out.mkdir(parents=True, exist_ok=True)
    generate(Job(library=library, out=out, num_scenes=count, settings=settings_from_dict(settings), seed=seed,
                 shard_size=4))
    return out
