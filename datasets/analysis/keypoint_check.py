"""Keypoints checked on real photos: does a detector fire where they project? (`kpgen keypoints check`)

For every instance of one object in the real frames of a dataset (samples with seed -1, as
the importers write them), each keypoint set is projected with the ground-truth pose and K.
A keypoint counts as visible when its projection (rounded to the nearest pixel) lies inside
the image and on the instance's visible mask, and its projected depth agrees within a
tolerance with the sensor's depth there or, where the sensor has a hole, with the model's
own depth at the GT pose (exact ray casting, which also rejects self-occluded points). A
visible keypoint is a hit when a detection lies within ``radius_px`` of its projection.
A part thinner along the ray than the tolerance cannot be told from its far side, and a
surface point where the sensor reads the background just past a silhouette (mixed pixels)
counts as hidden.

Detections are those of `kpgen.keypoints.detect` (the detector `kpgen select` uses, with its settings)
on the real RGB, restricted to the pixels at most ``radius_px`` from the instance's visible
mask (`detection_region`), so a keypoint at the silhouette can be hit by a feature just across it.
The chance level of an instance is the fraction of its visible-mask pixels within
``radius_px`` of a detection: what a random visible surface point scores.
"""

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kpgen.constants import VISIB_TOLERANCE_MM
from kpgen.datasets.store.shards import Dataset, frame_ids, mm_to_depth
from kpgen.errors import InputError
from kpgen.geometry import project, to_homogeneous
from kpgen.io import encode_image
from kpgen.keypoints.contact_sheet import DETECTION_COLOR, grid
from kpgen.keypoints.detect import detect, make_detector
from kpgen.keypoints.files import read_points
from kpgen.keypoints.lift import SurfaceCaster
from kpgen.keypoints.select import RealFrame, SelectSettings, hits, plain_fps_keypoints, visible_keypoints

FORMAT = "kpgen-keypoint-check"
FORMAT_VERSION = 1
PLAIN_FPS = "plain FPS"  # the label of the baseline set
HIT_COLOR = (40, 220, 40)  # RGB
MISS_COLOR = (230, 60, 60)
HIDDEN_COLOR = (150, 150, 150)


# --------------------------------------------------------------------------- pure scoring


def detection_region(mask: np.ndarray, radius_px: float) -> np.ndarray:
    """(H,W) bool: the pixels at most ``radius_px`` from a pixel of the (H,W) bool visible
    ``mask`` (the mask dilated by the exact disc of that radius)."""
    r = int(math.floor(radius_px))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    disc = (dx * dx + dy * dy <= radius_px * radius_px).astype(np.uint8)
    return cv2.dilate(mask.astype(np.uint8), disc).astype(bool)


def chance_level(mask: np.ndarray, detections: np.ndarray, radius_px: float) -> float:
    """The fraction of the (H,W) bool ``mask``'s pixels (centres at integers) that lie at most
    ``radius_px`` from one of (D,2) detections; 0 for an empty mask."""
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return 0.0
    return float(hits(np.column_stack([cols, rows]).astype(np.float64), detections, radius_px).mean())


# --------------------------------------------------------------------------- inputs


def read_keypoint_file(path) -> np.ndarray:
    """(N,3) float64 metres of an FFB6D keypoint file; `InputError` naming it unless it holds
    at least one row of three finite numbers."""
    if Path(path).is_file() and not Path(path).read_bytes().split():
        raise InputError("holds no keypoints (expected N lines of x y z in metres)", path)
    points = read_points(path)
    if not np.isfinite(points).all():
        raise InputError("holds a keypoint that is not a finite number", path)
    return points


def real_samples_with(dataset: Dataset, obj_id: int) -> list:
    """Indices of the real samples (seed -1) that hold an instance of ``obj_id``; `InputError`
    naming the dataset when there are none."""
    seeds = np.concatenate([s.column("seed") for s in dataset.shards]) if dataset.shards else np.zeros(0)
    ids = [row for s in dataset.shards for row in s.column("obj_id")]
    having = [i for i, row in enumerate(ids) if obj_id in row]
    real = [i for i in having if seeds[i] == -1]
    if not real:
        raise InputError(f"no real frames of object {obj_id}: {len(having)} of its {len(seeds)} samples hold it, "
                         f"none of them real (seed -1, as the importers from-bop, from-ycbv and from-linemod "
                         f"write them)", dataset.folder)
    return real


# --------------------------------------------------------------------------- the check


@dataclass
class InstanceCheck:
    """One instance of the object in one real frame. detections (D,2) pixels; per keypoint set
    (in the order given): uv (N,2) pixels, visible and hit (N,) bool. crop: the RGB around the
    instance (h,w,3) uint8 and its top-left pixel (left, top), for the picture."""

    sample: int
    frame: tuple
    instance: int
    mask_px: int
    detections: np.ndarray
    chance: float
    uv: list
    visible: list
    hit: list
    crop: np.ndarray
    corner: tuple


def check_instance(sample, k: int, caster: SurfaceCaster, detector, sets: list, radius_px: float,
                   tolerance_m: float):
    """(detections (D,2), chance, [(uv, visible, hit) per set]) of instance ``k`` of ``sample``;
    ``sets`` is a list of (N,3) keypoint arrays."""
    pose = to_homogeneous(sample.pose[k][:, :3].astype(np.float64), sample.pose[k][:, 3].astype(np.float64))
    K = sample.K.astype(np.float64)
    mask = sample.instance == k + 1
    depth = mm_to_depth(sample.depth)
    detections = detect(detector, sample.rgb, detection_region(mask, radius_px)).uv
    scored = []
    for points in sets:
        uv, z = project(K, pose, points)
        model_depth = np.full(len(points), np.inf)
        finite = np.all(np.isfinite(uv), axis=1)
        if finite.any():
            model_depth[finite] = caster.depth_at(K, pose, uv[finite])
        visible = visible_keypoints(uv, z, mask, depth, model_depth, tolerance_m)
        hit = np.zeros(len(points), dtype=bool)
        hit[visible] = hits(uv[visible], detections, radius_px)
        scored.append((uv, visible, hit))
    return detections, chance_level(mask, detections, radius_px), scored


def check_keypoints(dataset_dir, obj_id: int, keypoint_sets: dict, radius_px: float = 3.0,
                    detector_name: str = "sift", depth_tolerance_mm: float = VISIB_TOLERANCE_MM, seed: int = 0):
    """Score ``keypoint_sets`` (label -> (N,3) metres, object frame) and the plain-FPS
    baseline of each count on the real frames of object ``obj_id`` in a kpgen dataset.

    Returns ``(report, checks)``: the JSON-ready report (`summarise`) and the
    `InstanceCheck` of every instance. `InputError` naming the file on bad input.
    """
    dataset = Dataset(dataset_dir)
    record = dataset.record(obj_id)
    samples = real_samples_with(dataset, obj_id)
    model = record.model()
    baselines = {f"{PLAIN_FPS} {n}": plain_fps_keypoints(model, SelectSettings(n=n, seed=seed))
                 for n in sorted({len(p) for p in keypoint_sets.values()})}
    labels, sets = [*keypoint_sets, *baselines], [*keypoint_sets.values(), *baselines.values()]
    caster, detector, frames = SurfaceCaster(model), make_detector(detector_name), frame_ids(dataset)
    checks = []
    for index in samples:
        sample = dataset[index]
        for k in np.nonzero(sample.obj_id == obj_id)[0]:
            detections, chance, scored = check_instance(sample, int(k), caster, detector, sets, radius_px,
                                                        depth_tolerance_mm / 1000.0)
            crop, corner = _crop(sample.rgb, sample.instance == k + 1)
            checks.append(InstanceCheck(index, tuple(frames[index]), int(k), int((sample.instance == k + 1).sum()),
                                        detections, chance, *map(list, zip(*scored)), crop, corner))
    settings = {"radius_px": radius_px, "detector": detector_name, "depth_tolerance_mm": depth_tolerance_mm,
                "baseline_seed": seed,
                "detection_region": f"pixels at most {radius_px:g} px from the instance's visible mask",
                "visible": "nearest pixel in the image and on the visible mask; projected depth within the "
                           "tolerance of the real depth, or of the model's depth at the GT pose where the real "
                           "depth has a hole",
                "frames": "real samples (seed -1)"}
    source = {"dataset": str(dataset.folder), "object": {"id": record.id, "name": record.name,
                                                         "diameter_m": record.diameter}}
    return summarise(labels, sets, checks, settings, source), checks


def _share(hit: int, visible: int):
    return hit / visible if visible else None


def summarise(labels: list, sets: list, checks: list, settings: dict, source: dict) -> dict:
    """The JSON-ready report: per keypoint set its pooled share of visible keypoints hit, per
    keypoint and per instance counts; per instance the chance level; their mean."""
    report = {"format": FORMAT, "format_version": FORMAT_VERSION, **source, "settings": settings,
              "frames": len({c.sample for c in checks}), "instances": len(checks),
              "chance": {"mean": float(np.mean([c.chance for c in checks])),
                         "pooled": float(sum(c.chance * c.mask_px for c in checks) / sum(c.mask_px for c in checks))},
              "per_instance": [{"sample": c.sample, "frame": list(c.frame), "instance": c.instance,
                                "mask_px": c.mask_px, "detections": len(c.detections), "chance": c.chance}
                               for c in checks],
              "keypoint_sets": []}
    for j, (label, points) in enumerate(zip(labels, sets)):
        visible = np.sum([c.visible[j] for c in checks], axis=0)
        hit = np.sum([c.hit[j] for c in checks], axis=0)
        report["keypoint_sets"].append({
            "keypoints": label, "baseline": label.startswith(PLAIN_FPS), "n": len(points),
            "visible": int(visible.sum()), "hits": int(hit.sum()), "share": _share(int(hit.sum()), int(visible.sum())),
            "per_keypoint": [{"xyz": p.tolist(), "visible": int(v), "hits": int(h), "share": _share(int(h), int(v))}
                             for p, v, h in zip(points, visible, hit)],
            "per_instance": [{"sample": c.sample, "instance": c.instance, "visible": int(c.visible[j].sum()),
                              "hits": int(c.hit[j].sum())} for c in checks]})
    return report


def _short(label: str, width: int) -> str:
    """A keypoint set's label for a narrow column: a file's name rather than its path."""
    return (label if label.startswith(PLAIN_FPS) else Path(label).name)[-width:]


def table(report: dict) -> str:
    """A few lines for the terminal: each set's visible keypoints, hits and share, then chance."""
    s = report["settings"]
    lines = [f"object {report['object']['id']} ({report['object']['name']}): {report['frames']} real frame"
             f"{'s' * (report['frames'] != 1)}, {report['instances']} instance{'s' * (report['instances'] != 1)}, "
             f"{s['detector']}, radius {s['radius_px']:g} px",
             f"{'keypoints':<40} {'visible':>7} {'hits':>5} {'share':>6}"]
    for entry in report["keypoint_sets"]:
        share = "-" if entry["share"] is None else f"{entry['share']:.3f}"
        lines.append(f"{_short(entry['keypoints'], 40):<40} {entry['visible']:>7} {entry['hits']:>5} {share:>6}")
    lines.append(f"{'chance (mean over instances)':<40} {'':>7} {'':>5} {report['chance']['mean']:>6.3f}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- the picture


def _crop(rgb: np.ndarray, mask: np.ndarray, margin: float = 0.25):
    """The RGB around the mask's box grown by ``margin`` of its size (square), and its top-left (left, top)."""
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return rgb, (0, 0)
    side = int(max(np.ptp(rows), np.ptp(cols)) * (1 + 2 * margin)) + 8
    cu, cv = (cols.min() + cols.max()) // 2, (rows.min() + rows.max()) // 2
    left, top = max(cu - side // 2, 0), max(cv - side // 2, 0)
    return rgb[top:top + side, left:left + side].copy(), (int(left), int(top))


def draw_instance(check: InstanceCheck, j: int, label: str, tile: int) -> np.ndarray:
    """The crop of ``check`` scaled to fit ``tile`` pixels with its detections (dots) and keypoint
    set ``j`` (filled green: hit, filled red: missed, grey ring: not visible), captioned."""
    scale = tile / max(check.crop.shape[:2])
    image = cv2.resize(check.crop, (round(check.crop.shape[1] * scale), round(check.crop.shape[0] * scale)),
                       interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    image = np.ascontiguousarray(image)
    offset = np.asarray(check.corner, dtype=np.float64)
    for u, v in (check.detections - offset) * scale:
        cv2.circle(image, (round(u), round(v)), 1, DETECTION_COLOR, -1, cv2.LINE_AA)
    for (u, v), seen, hit in zip((check.uv[j] - offset) * scale, check.visible[j], check.hit[j]):
        if np.isfinite(u) and np.isfinite(v) and abs(u) < 4 * tile and abs(v) < 4 * tile:
            color = (HIT_COLOR if hit else MISS_COLOR) if seen else HIDDEN_COLOR
            cv2.circle(image, (round(u), round(v)), 4, color, -1 if seen else 1, cv2.LINE_AA)
    caption = f"{_short(label, 18)} {int(check.hit[j].sum())}/{int(check.visible[j].sum())} {list(check.frame)}"
    cv2.putText(image, caption, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def check_sheet(report: dict, checks: list, tile: int = 192, max_instances: int = 6) -> np.ndarray:
    """(H,W,3) uint8 RGB: one row per keypoint set, one column per instance (the first
    ``max_instances``), each a real frame cropped around the object with the set drawn."""
    shown = checks[:max_instances]
    columns = max(len(shown), 4)
    labels = [entry["keypoints"] for entry in report["keypoint_sets"]]
    blanks = [np.zeros((0, 0, 3), np.uint8)] * (columns - len(shown))
    tiles = [image for j, label in enumerate(labels) for image in [draw_instance(c, j, label, tile) for c in shown] + blanks]
    title = (f"object {report['object']['id']} ({report['object']['name']}) on {len(shown)} of "
             f"{report['instances']} real instances, radius {report['settings']['radius_px']:g} px")
    legend = [("hit", HIT_COLOR), ("missed", MISS_COLOR), ("not visible", HIDDEN_COLOR),
              ("detections", DETECTION_COLOR)]
    return grid(tiles, title, legend, columns, tile)


def check_files(report: dict, checks: list) -> dict:
    """File name -> bytes of a check: NAME_check.json (the report) and NAME_check.png (`check_sheet`)."""
    name = report["object"]["name"]
    picture = encode_image(f"{name}_check.png", check_sheet(report, checks)[..., ::-1])
    return {f"{name}_check.json": (json.dumps(report, indent=1) + "\n").encode(), f"{name}_check.png": picture}


def real_frames(folder, object_id: int, detector_name: str, radius_px: float) -> tuple:
    """A `kpgen.keypoints.select.RealFrame` per instance of ``object_id`` in the real samples of the kpgen
    dataset ``folder``, its detections found as `kpgen keypoints check` finds them."""
    dataset, detector, frames = Dataset(folder), make_detector(detector_name), []
    for index in real_samples_with(dataset, object_id):
        sample = dataset[index]
        depth = mm_to_depth(sample.depth)
        for k in np.nonzero(sample.obj_id == object_id)[0]:
            mask = sample.instance == k + 1
            pose = to_homogeneous(sample.pose[k][:, :3].astype(np.float64), sample.pose[k][:, 3].astype(np.float64))
            found = detect(detector, sample.rgb, detection_region(mask, radius_px)).uv
            frames.append(RealFrame(sample.K.astype(np.float64), pose, found, mask, depth))
    return tuple(frames)
