"""Scene settings that imitate a real dataset (`kpgen scenes fit-config`).

From a dataset of shards (an imported real one, say) it measures targets and turns each into
`SceneSettings` keys, written as a TOML file for `kpgen scenes generate --config`, each key
under a comment giving the target it came from:

- ``intrinsics``: the most common camera of the frames, K and image size, as
  [fx, fy, cx, cy, width, height].
- ``camera_distance``: the generator puts its camera at ``camera_distance`` from a point of the
  table near the middle of the pile (`kpgen.datasets.synth.scene`), not from each object. So the
  target is the distance of each frame's scene centre, |mean t| over its instances (a few
  centimetres nearer than the table point under it), and the range is its DISTANCE_QUANTILES.
- ``objects_per_scene``: the COUNT_QUANTILES of the instances per frame (integer values);
  ``repeats``: whether any frame holds one object twice.
- ``elevation_deg``: the ELEVATION_QUANTILES of the camera's elevation over the support plane,
  estimated per frame from the depth of the pixels of no instance
  (`kpgen.datasets.analysis.stats.plane_elevation_deg`); frames without a clear plane are left out and
  counted; with none, the generator's default range is kept and the comment says so.
- the placement and the occlusion keys (``occlusion``, ``occluders``, ``distractors``): a
  `Ladder` of levels, ordered from least to most occluded, and the level whose shares of
  instances below 0.9 and 0.5 visible come closest to the target's (the sum of the two
  differences). Two ladders hide objects in two ways: `PILES`, poured by physics, hide some
  objects deeply; `STAGED` table scenes (tall objects behind short ones) hide many in part and
  few wholly. A target with few deeply hidden instances for its partly hidden ones (see
  `ladder_for`) gets `STAGED`. With an object library, `calibrate` measures the levels on a
  few small batches of scenes of the fitted settings (a bisection on the share below 0.9);
  without one, each level's nominal shares stand in for the measurement.
"""

import tempfile
from collections import Counter
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from kpgen.constants import MAX_INSTANCES
from kpgen.datasets.analysis.stats import sample_plane_elevation
from kpgen.datasets.store.shards import Dataset, IMAGE_FIELDS
from kpgen.datasets.synth.settings import SceneSettings
from kpgen.errors import InputError
from kpgen.io import toml_value, write_atomic

DISTANCE_QUANTILES = (0.05, 0.95)
COUNT_QUANTILES = (0.05, 0.95)
ELEVATION_QUANTILES = (0.05, 0.95)
VISIBLE_BELOW = (0.9, 0.5)
NOMINAL_SOURCE = "12 scenes of the LM-O ape, can and duck (4-6 objects, 0.8-1.1 m, 25-55 degrees)"


@dataclass(frozen=True)
class Ladder:
    """Occlusion levels, least occluded first: ``base`` keys shared by all, ``levels`` the keys
    of each, ``nominal`` the shares below VISIBLE_BELOW each gave on NOMINAL_SOURCE (seed 0,
    LineMOD camera), ``placement`` the comment on how the objects are placed."""

    name: str
    base: dict
    levels: tuple
    nominal: tuple
    placement: str


PILES = Ladder("piles", {"placement": "physics"}, (
    {"occlusion": 0.0, "distractors": [0, 1], "occluders": [0, 0]},
    {"occlusion": 0.3, "distractors": [0, 2], "occluders": [0, 1]},
    {"occlusion": 0.5, "distractors": [1, 2], "occluders": [1, 2]},
    {"occlusion": 0.75, "distractors": [1, 3], "occluders": [2, 4]},
    {"occlusion": 1.0, "distractors": [1, 3], "occluders": [4, 6]},
), ((0.11, 0.00), (0.14, 0.03), (0.18, 0.03), (0.34, 0.08), (0.42, 0.15)),
    "objects settle on and against each other")
STAGED = Ladder("staged", {"placement": "table", "arrangement": "staged"}, (
    {"occlusion": 0.0, "distractors": [0, 1]},
    {"occlusion": 0.25, "distractors": [0, 2]},
    {"occlusion": 0.5, "distractors": [0, 2]},
    {"occlusion": 0.75, "distractors": [1, 2]},
    {"occlusion": 1.0, "distractors": [1, 3]},
), ((0.11, 0.03), (0.12, 0.00), (0.14, 0.00), (0.22, 0.02), (0.25, 0.00)),
    "objects set out on the table, the tall ones behind the short ones")
# Staged scenes of the ycbv preset had 3 % of their instances below 0.5 visible for 45 % below
# 0.9, physics piles 14-20 % for 40-48 %: a target at most this ratio apart is staged.
STAGED_DEEP_RATIO = 0.2


@dataclass
class Target:
    """What a dataset shows. camera: (fx, fy, cx, cy, width, height) of most frames, held by
    ``camera_frames`` of ``frames``; per frame (F,): scene_distance_m (|mean t|, m), counts
    (instances), elevation_deg (NaN where no clear plane); per instance (I,): distance_m (|t|,
    m), visib_fract; repeats: a frame holds one object twice."""

    folder: Path
    frames: int
    camera: tuple
    camera_frames: int
    scene_distance_m: np.ndarray
    counts: np.ndarray
    elevation_deg: np.ndarray
    distance_m: np.ndarray
    visib_fract: np.ndarray
    repeats: bool

    def shares(self) -> tuple:
        return visible_shares(self.visib_fract)


def visible_shares(visib_fract: np.ndarray) -> tuple:
    """(I,) visible fractions -> the shares below each of VISIBLE_BELOW."""
    return tuple(float(np.mean(np.asarray(visib_fract) < v)) for v in VISIBLE_BELOW)


def float32_value(value) -> float:
    """The shortest decimal that reads back as the same float32 (1066.778, not 1066.7779541)."""
    return float(str(np.float32(value)))


def measure(folder) -> Target:
    """The `Target` of the dataset ``folder``; `InputError` naming it when it is not a dataset
    or has no frames, no object instances or no depth readings."""
    folder = Path(folder)
    dataset = Dataset(folder)
    if len(dataset) == 0:
        raise InputError("the dataset holds no frames", folder)
    cameras, centres, counts, distances, visib, planes, repeats, readings = [], [], [], [], [], [], False, 0
    skip = tuple(name for name in IMAGE_FIELDS if name not in ("depth", "instance"))
    index = 0
    for shard in dataset.shards:
        obj_id, pose, visible, K = (shard.column(name) for name in ("obj_id", "pose", "visib_fract", "K"))
        for k in range(len(obj_id)):
            sample = dataset.read(index, skip)
            valid = obj_id[k] >= 0
            height, width = sample.depth.shape
            cameras.append((*(float32_value(K[k][i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2))), width, height))
            t = pose[k][valid][:, :, 3].astype(np.float64)
            counts.append(int(valid.sum()))
            centres.append(float(np.linalg.norm(t.mean(axis=0))) if len(t) else np.nan)
            distances.append(np.linalg.norm(t, axis=1))
            visib.append(visible[k][valid])
            repeats |= len(set(obj_id[k][valid].tolist())) < int(valid.sum())
            readings += int(np.count_nonzero(sample.depth))
            plane = sample_plane_elevation(sample, seed=index)
            planes.append(np.nan if plane is None else plane)
            index += 1
    if not sum(counts):
        raise InputError("no object instances in any frame: there is nothing to imitate", folder)
    if not readings:
        raise InputError("no depth readings (depth is 0 in every frame): the support plane cannot be estimated",
                         folder)
    camera, camera_frames = Counter(cameras).most_common(1)[0]
    return Target(folder, len(cameras), camera, camera_frames, np.array(centres), np.array(counts),
                  np.array(planes), np.concatenate(distances), np.concatenate(visib).astype(np.float64), repeats)


@dataclass
class Fitted:
    """settings: TOML key -> value, in writing order; comments: key -> the line above it;
    rows: (quantity, target, fitted) strings for the table."""

    settings: dict
    comments: dict
    rows: list


def _quantile_names(quantiles: tuple) -> str:
    return "-".join(f"q{round(q * 100):02d}" for q in quantiles)


def _range(values: np.ndarray, quantiles: tuple, method="linear") -> tuple:
    return tuple(float(np.quantile(values, q, method=method)) for q in quantiles)


def geometry(target: Target) -> Fitted:
    """Every key but the occlusion ones, from ``target``."""
    fx, fy, cx, cy, width, height = target.camera
    fit = Fitted({}, {}, [])

    def put(key, value, comment, quantity, measured):
        fit.settings[key], fit.comments[key] = value, comment
        fit.rows.append((quantity, measured, toml_value(value)))

    camera = f"K fx {fx:g} fy {fy:g} cx {cx:g} cy {cy:g}, {width}x{height}"
    put("intrinsics", [fx, fy, cx, cy, width, height],
        f"the camera of {target.camera_frames} of {target.frames} frames: {camera}", "camera", camera)
    centre = target.scene_distance_m[np.isfinite(target.scene_distance_m)]
    low, high = (round(v, 3) for v in _range(centre, DISTANCE_QUANTILES))
    measured = f"{low:.3f}-{high:.3f} m ({_quantile_names(DISTANCE_QUANTILES)} of {centre.size} frames)"
    objects = np.quantile(target.distance_m, [0.05, 0.5, 0.95])
    put("camera_distance", [low, high],
        f"scene centre |mean t| per frame {measured}; objects |t| {objects[0]:.2f}-{objects[2]:.2f} m, "
        f"median {objects[1]:.3f} m (camera_distance is to the scene centre)", "scene distance", measured)
    low, high = (int(v) for v in _range(target.counts, COUNT_QUANTILES, method="inverted_cdf"))
    low, high = max(1, low), min(MAX_INSTANCES, max(1, high))
    measured = f"{low}-{high} (mean {target.counts.mean():.2f})"
    put("objects_per_scene", [low, high], f"instances per frame {measured}", "instances per frame", measured)
    measured = "yes" if target.repeats else "no"
    put("repeats", target.repeats, f"a frame holds one object twice: {measured}", "object twice in a frame",
        measured)
    planes = target.elevation_deg[np.isfinite(target.elevation_deg)]
    left_out = f"{target.frames - planes.size} of {target.frames} frames without a clear plane left out"
    if planes.size:
        low, high = (round(float(np.clip(v, 0.0, 89.0)), 1) for v in _range(planes, ELEVATION_QUANTILES))
        measured = f"{low:.1f}-{high:.1f} deg ({_quantile_names(ELEVATION_QUANTILES)}, {left_out})"
        comment = f"camera over the support plane estimated from the depth {measured}"
    else:
        low, high = next(f.default for f in fields(SceneSettings) if f.name == "elevation_deg")
        measured = f"unknown ({left_out})"
        comment = f"camera elevation {measured}: the generator's default range"
    put("elevation_deg", [low, high], comment, "elevation", measured)
    return fit


def _shares_text(shares: tuple) -> str:
    return " / ".join(f"{100 * s:.0f}%" for s in shares)


def _error(shares: tuple, target: tuple) -> float:
    return sum(abs(a - b) for a, b in zip(shares, target))


def ladder_for(target: tuple) -> Ladder:
    """`STAGED` when the ``target`` shares (below 0.9, below 0.5) have at most
    `STAGED_DEEP_RATIO` deeply hidden instances for each partly hidden one, else `PILES`."""
    return STAGED if target[1] <= STAGED_DEEP_RATIO * target[0] else PILES


def add_occlusion(fit: Fitted, target: tuple, ladder: Ladder, level: int, shares: tuple, how: str):
    """Put the keys of ``ladder`` at ``level`` (which gave or is taken to give ``shares``) into
    ``fit`` for the target ``shares``."""
    below = " and ".join(f"{v}" for v in VISIBLE_BELOW)
    name = f"level {level} of the {ladder.name} occlusion ladder"
    for key, value in ladder.base.items():
        fit.settings[key], fit.comments[key] = value, f"{ladder.placement} ({ladder.name})"
    for key, value in ladder.levels[level].items():
        fit.settings[key], fit.comments[key] = value, f"with occlusion: {name}"
    fit.comments["occlusion"] = (f"target {_shares_text(target)} of the instances below {below} visible; "
                                 f"{name} (0-{len(ladder.levels) - 1}): {_shares_text(shares)} ({how})")
    fit.rows.append((f"visible below {below}", _shares_text(target),
                     f"{_shares_text(shares)} ({ladder.name}, level {level})"))


def nominal_level(ladder: Ladder, target: tuple) -> int:
    """The level of ``ladder`` whose nominal shares are closest to the ``target`` shares."""
    return min(range(len(ladder.levels)), key=lambda k: _error(ladder.nominal[k], target))


def calibrate(settings: dict, ladder: Ladder, target: tuple, library, scenes: int, trials: int, seed: int = 0,
              workers: int = 1, notify=None) -> tuple:
    """(level, its measured shares, [(level, shares) of every trial]): bisection over
    ``ladder`` on the share below 0.9 visible, ``trials`` batches of ``scenes`` scenes of
    ``settings`` (keys of `SceneSettings`) plus the ladder's keys at a level, generated with
    ``seed`` in a temporary folder (their keypoints selected once); the level closest to
    ``target`` wins."""
    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.settings import settings_from_dict

    notify = notify or (lambda line: None)
    tried = []
    low, high = 0, len(ladder.levels) - 1
    with tempfile.TemporaryDirectory(prefix="kpgen-fit-config-") as work:
        keypoints = Path(work) / "keypoints"
        keypoints.mkdir()
        while low <= high and len(tried) < trials:
            level = (low + high) // 2
            out = Path(work) / f"level-{level}"
            out.mkdir()
            (out / "keypoints").symlink_to(keypoints)
            scene_settings = settings_from_dict({**settings, **ladder.base, **ladder.levels[level]},
                                                "fitted settings")
            generate(Job(library=Path(library), out=out, num_scenes=scenes, settings=scene_settings, seed=seed,
                         shard_size=scenes, workers=workers))
            dataset = Dataset(out)
            visib = np.concatenate([s.column("visib_fract")[s.column("obj_id") >= 0] for s in dataset.shards])
            shares = visible_shares(visib)
            tried.append((level, shares))
            notify(f"calibration: level {level} gave {_shares_text(shares)} below 0.9 / 0.5 visible "
                   f"on {scenes} scenes")
            low, high = (level + 1, high) if shares[0] < target[0] else (low, level - 1)
    level, shares = min(tried, key=lambda trial: _error(trial[1], target))
    return level, shares, tried


def fit_config(folder, library=None, calibrate_scenes: int = 12, calibrate_trials: int = 3, seed: int = 0,
               workers: int = 1, notify=None) -> Fitted:
    """The `Fitted` settings imitating the dataset ``folder``; the occlusion ladder chosen by
    `ladder_for`, its level calibrated on the object ``library`` when given (`calibrate`), else
    chosen by its nominal shares."""
    target = measure(folder)
    fit = geometry(target)
    shares = target.shares()
    ladder = ladder_for(shares)
    if library is None:
        level = nominal_level(ladder, shares)
        add_occlusion(fit, shares, ladder, level, ladder.nominal[level],
                      f"nominal, without --objects: measured on {NOMINAL_SOURCE}")
    else:
        level, measured, tried = calibrate(fit.settings, ladder, shares, library, calibrate_scenes, calibrate_trials,
                                           seed, workers, notify)
        trials_text = ", ".join(f"{k}: {_shares_text(s)}" for k, s in tried)
        add_occlusion(fit, shares, ladder, level, measured,
                      f"calibrated on {calibrate_scenes} scenes of {library}; tried {trials_text}")
    return fit


def toml_text(fit: Fitted, source) -> str:
    """The TOML file: a header naming ``source``, then per key its comment line and value."""
    lines = [f"# Scene settings imitating {source} (kpgen scenes fit-config); "
             f"use: kpgen scenes generate --config THIS_FILE"]
    for key, value in fit.settings.items():
        lines += ["", f"# {fit.comments[key]}", f"{key} = {toml_value(value)}"]
    return "\n".join(lines) + "\n"


def fit_table_text(fit: Fitted) -> str:
    """The rows as a plain table: quantity, target, fitted."""
    rows = [("quantity", "target", "fitted"), *fit.rows]
    widths = [max(len(r[i]) for r in rows) for i in range(2)]
    return "\n".join(f"{a:<{widths[0]}}  {b:<{widths[1]}}  {c}" for a, b, c in rows)


def write_config(fit: Fitted, out, source):
    """Write the TOML of ``fit`` to ``out`` whole or not at all."""
    out = Path(out)
    if not out.parent.is_dir():
        raise InputError("the folder to write the scene config in does not exist", out.parent)
    write_atomic(out, toml_text(fit, source).encode(), "scene config")
