"""The papers' evaluation protocols of ``kpgen eval --protocol`` and their published figures.

* ``ycbv``: YCB-Video as PoseCNN, PVN3D and FFB6D report it: the 2949 keyframes of
  ``image_sets/keyframe.txt`` only, per object ADD-S AUC and ADD(S) AUC (VOCap, 0 to 0.1 m;
  ADD-S for 024_bowl, 036_wood_block, 051_large_clamp, 052_extra_large_clamp and
  061_foam_brick), ALL (every instance pooled) and MEAN (mean of the object rows), as in
  FFB6D's Table 1. The exact area under each curve stands beside each VOCap figure.
* ``linemod`` / ``lmo``: ADD(-S)-0.1d accuracy per object (ADD-S for the objects the library
  marks symmetric: eggbox and glue) and the mean, on every frame of the dataset.

Frames are named by `kpgen.model.eval.evaluate.frame_ids`: the (scene_id, im_id) the importers
record (YCB-Video: video number, frame number).
"""

from pathlib import Path

import numpy as np

from kpgen.datasets.formats.ycbv import YCBV_SYMMETRIC, load_image_set
from kpgen.errors import InputError
from kpgen.model.eval import metrics

PROTOCOLS = ("ycbv", "linemod", "lmo")
TITLES = {"ycbv": "YCB-Video keyframes: ADD-S and ADD(S) AUC (VOCap, 0-10 cm; exact area in brackets)",
          "linemod": "LineMOD: ADD(-S)-0.1d accuracy", "lmo": "Occlusion LineMOD (LM-O): ADD(-S)-0.1d accuracy"}
YCBV_CLASSES = (
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle",
    "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box", "010_potted_meat_can", "011_banana",
    "019_pitcher_base", "021_bleach_cleanser", "024_bowl", "025_mug", "035_power_drill", "036_wood_block",
    "037_scissors", "040_large_marker", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick")
YCBV_KEYFRAMES = 2949
KEYFRAME_FILE = Path("image_sets") / "keyframe.txt"

# Published figures, percent. He et al., "FFB6D: A Full Flow Bidirectional Fusion Network for
# 6D Pose Estimation", CVPR 2021: Table 1 (YCB-Video, no iterative refinement), row ALL; the
# LineMOD and the Occlusion LineMOD ADD(-S)-0.1d tables, their average. Only these totals:
# the per-object figures could not be checked against the paper's text here.
REFERENCES = {"ffb6d": {"ycbv": {"ALL": {"adds_auc": 96.6, "add_s_auc": 92.7}},
                        "linemod": {"MEAN": {"add_01d": 99.7}},
                        "lmo": {"MEAN": {"add_01d": 66.2}}}}

_COLUMNS = {"ycbv": (("adds_auc", "ADD-S"), ("add_s_auc", "ADD(S)")), "linemod": (("add_01d", "ADD(-S)-0.1d"),),
            "lmo": (("add_01d", "ADD(-S)-0.1d"),)}


def read_keyframes(path) -> set:
    """The (video, frame) int pairs of a YCB-Video keyframe list (`load_image_set`: lines like
    ``0048/000001``); `InputError` naming the file and line otherwise."""
    return {tuple(frame.name) for frame in load_image_set(path)}


def keyframe_file(manifest: dict, folder, explicit=None) -> Path:
    """``explicit``, else ROOT/image_sets/keyframe.txt of the manifest's source root when it
    exists; `InputError` saying what the ycbv protocol needs otherwise."""
    if explicit is not None:
        return Path(explicit)
    root = (manifest.get("source") or {}).get("root")
    if root and (Path(root) / KEYFRAME_FILE).is_file():
        return Path(root) / KEYFRAME_FILE
    where = f"its source {root}/{KEYFRAME_FILE} does not exist" if root else "its manifest names no source root"
    raise InputError(f"--protocol ycbv needs the YCB-Video keyframe list: give --keyframes FILE "
                     f"(image_sets/keyframe.txt of YCB-Video); {where}", Path(folder) / "manifest.json")


def keyframe_selection(frames: list, keyframes: set, path) -> tuple:
    """(the (index, frame) of ``frames`` in ``keyframes``, warnings); `InputError` when none is."""
    kept = [(i, f) for i, f in enumerate(frames) if tuple(f) in keyframes]
    if not kept:
        raise InputError(f"none of the dataset's {len(frames)} frames is in the keyframe list (first frame: "
                         f"{frames[0] if frames else None}, first keyframe: {min(keyframes)})", path)
    warnings = []
    if len(kept) < len(keyframes):
        warnings.append(f"{len(kept)} of the {len(keyframes)} keyframes of {path} are in the dataset: the "
                        f"figures cover those only")
    return kept, warnings


def symmetric(record, protocol: str) -> bool:
    """Whether ADD(S) takes ADD-S for the object (an `ObjectRecord`) under ``protocol``: the
    paper's five for a YCB-Video object name under ycbv, else the library's flag."""
    if protocol == "ycbv" and record.name in YCBV_CLASSES:
        return record.name in YCBV_SYMMETRIC
    return bool(record.symmetric)


def few_instance_warnings(rows: dict) -> list:
    """One line per row (name -> table row with n) holding fewer than `AUC_MIN_INSTANCES`."""
    return [f"{name}: {row['n']} instance{'s' * (row['n'] != 1)}, fewer than {metrics.AUC_MIN_INSTANCES}: its "
            f"AUC says little (VOCap gives 100 to one instance under 10 cm; see the exact area)"
            for name, row in rows.items() if row["n"] < metrics.AUC_MIN_INSTANCES]


def protocol_table(records: list, objects: dict, protocol: str, reference: str | None = None,
                   warnings=()) -> dict:
    """The paper's table of scored instances (`kpgen.model.eval.evaluate.score_frame` records;
    ``objects``: id -> `ObjectRecord`): protocol, columns, objects {name: row} in library id
    order, all, mean (rows of `metrics.per_object_table`, percent), reference (the published
    figures by row name, {} when none), frames, warnings (``warnings`` first)."""
    table = metrics.per_object_table([dict(r, symmetric=symmetric(objects[r["obj_id"]], protocol))
                                      for r in records])
    rows = {objects[o].name: table["objects"][o] for o in sorted(table["objects"])}
    keys = [k for k, _ in _COLUMNS[protocol]]
    keys += [f"{k}_exact" for k in keys if k.endswith("_auc")]
    few = few_instance_warnings(rows) if protocol == "ycbv" else []
    return {"protocol": protocol, "title": TITLES[protocol], "columns": keys,
            "objects": {name: _pick(row, keys) for name, row in rows.items()},
            "symmetric": [objects[o].name for o in sorted(table["objects"]) if symmetric(objects[o], protocol)],
            "all": _pick(table["all"], keys), "mean": _pick(table["mean"], keys),
            "reference": REFERENCES[reference][protocol] if reference else {}, "reference_name": reference,
            "frames": len({(r["scene_id"], r["im_id"]) for r in records}), "warnings": [*warnings, *few]}


def _pick(row: dict, keys: list) -> dict:
    return {"n": row["n"], **{k: row[k] for k in keys}}


def _cell(row: dict, key: str) -> str:
    value = row.get(key)
    if value is None or not np.isfinite(value):
        return "-"
    exact = row.get(f"{key}_exact")
    return f"{value:.1f}" + (f" ({exact:.1f})" if exact is not None else "")


def protocol_text(table: dict) -> str:
    """`protocol_table` as text: one line per object, then ALL (ycbv) and MEAN; the reference
    figures in columns of their own when asked for; the warnings last."""
    protocol, columns = table["protocol"], _COLUMNS[table["protocol"]]
    ref = table["reference_name"]
    names = list(table["objects"]) + (["ALL"] if protocol == "ycbv" else []) + ["MEAN"]
    width = max(len(n) for n in names) + 2
    header = f"{'object':<{width}}{'n':>6}" + "".join(f"{label:>16}" for _, label in columns)
    if ref:
        header += "".join(f"{ref.upper() + ' ' + label:>20}" for _, label in columns)
    lines = [f"{table['title']}; {table['frames']} frame{'s' * (table['frames'] != 1)}", header]
    for name in names:
        row = table["objects"].get(name) or table[name.lower()]
        marker = " *" if name in table["symmetric"] else ""
        line = f"{name + marker:<{width}}{row['n']:>6}" + "".join(f"{_cell(row, k):>16}" for k, _ in columns)
        if ref:
            published = table["reference"].get(name, {})
            line += "".join(f"{_cell(published, k) if k in published else '-':>20}" for k, _ in columns)
        lines.append(line)
    if table["symmetric"]:
        lines.append("* symmetric: ADD-S in " + ("ADD(S)" if protocol == "ycbv" else "ADD(-S)-0.1d"))
    if ref:
        lines.append(f"{ref.upper()}: the paper's figures where the table gives them (see kpgen.model.eval.protocols)")
    lines += [f"kpgen: warning: {w}" for w in table["warnings"]]
    return "\n".join(lines) + "\n"
