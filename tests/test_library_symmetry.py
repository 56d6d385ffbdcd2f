"""The library's `symmetric` follows BOP models_info.json symmetries, and eval uses ADD-S for it."""

import json
import shutil

import numpy as np

from conftest import LMO, asset
from kpgen.datasets.library import read_library
from kpgen.model.eval import metrics


def bop_models(tmp_path, symmetric_ids=()):
    """The LM-O slice's models folder, with LM-O's real eggbox entry (discrete symmetries)
    given to ``symmetric_ids`` in its models_info.json."""
    source = asset(LMO) / "models"
    folder = tmp_path / "models"
    folder.mkdir()
    for mesh in source.glob("obj_*.ply"):
        (folder / mesh.name).symlink_to(mesh)
    info = json.loads((source / "models_info.json").read_text())
    assert info["10"]["symmetries_discrete"] and not info["5"].get("symmetries_discrete")
    for obj_id in symmetric_ids:
        info[str(obj_id)]["symmetries_discrete"] = info["10"]["symmetries_discrete"]
    (folder / "models_info.json").write_text(json.dumps(info))
    return folder


def test_a_bop_models_folder_takes_its_symmetries(tmp_path):
    objects = read_library(bop_models(tmp_path, symmetric_ids=[5]))
    assert [(o.name, o.symmetric) for o in objects] == [("obj_000001", False), ("obj_000005", True),
                                                         ("obj_000009", False)]


def test_a_library_file_takes_them_unless_it_says_symmetric_itself(tmp_path):
    folder = bop_models(tmp_path, symmetric_ids=[5, 9])
    library = tmp_path / "objects.toml"
    library.write_text('[[object]]\nid = 1\nname = "can"\nmesh = "models/obj_000005.ply"\nunits = "mm"\n'
                       '[[object]]\nid = 2\nname = "duck"\nmesh = "models/obj_000009.ply"\nsymmetric = false\n'
                       '[[object]]\nid = 3\nname = "ape"\nmesh = "models/obj_000001.ply"\n')
    assert [o.symmetric for o in read_library(library)] == [True, False, False]
    shutil.copy(folder / "obj_000005.ply", tmp_path / "can.ply")  # no BOP name: no models_info entry
    library.write_text('[[object]]\nid = 1\nname = "can"\nmesh = "can.ply"\n')
    assert [o.symmetric for o in read_library(library)] == [False]


def test_add_s_forgives_a_symmetry_that_add_counts():
    """Eval scores a symmetric object with ADD-S: a box turned by 180 degrees about its axis
    of symmetry is 0 off in ADD-S and far off in ADD."""
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (400, 3)) * [0.05, 0.03, 0.02]
    points = np.vstack([points, points * [-1, -1, 1]])  # symmetric under a turn about z
    turn = np.diag([-1.0, -1.0, 1.0])
    t = np.array([0.0, 0.0, 1.0])
    assert metrics.add_or_adds(turn, t, np.eye(3), t, points, symmetric=True) < 1e-12
    assert metrics.add_or_adds(turn, t, np.eye(3), t, points, symmetric=False) > 0.02
