"""Looking at datasets of shards: summary figures, integrity checks and pictures."""

from pathlib import Path

import cv2
import numpy as np

from kpgen.datasets.store.shards import Dataset, ShardReader, mm_to_depth, read_manifest, sha256_file
from kpgen.errors import InputError
from kpgen.geometry import project, to_homogeneous

BOX_EDGES = [(0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


def info(folder) -> dict:
    """Samples, shards, bytes, objects and instances per object, and a visibility histogram.
    `InputError` naming the manifest or the shard that cannot be read."""
    dataset = Dataset(folder)
    counts, visibility = {}, []
    for shard in dataset.shards:
        obj_id, visib = shard.column("obj_id"), shard.column("visib_fract")
        if obj_id.ndim != 2 or visib.shape != obj_id.shape:
            raise InputError(f"obj_id {obj_id.shape} and visib_fract {visib.shape} do not match; the shard "
                             f"is damaged", shard.path)
        valid = obj_id >= 0
        for i, c in zip(*np.unique(obj_id[valid], return_counts=True)):
            counts[int(i)] = counts.get(int(i), 0) + int(c)
        visibility.append(visib[valid])
    visibility = np.concatenate(visibility) if visibility else np.zeros(0)
    histogram, edges = np.histogram(visibility[np.isfinite(visibility)], bins=10, range=(0.0, 1.0))
    names = {o["id"]: o.get("name", "?") for o in dataset.objects}
    return {
        "dataset": str(dataset.folder),
        "samples": len(dataset),
        "shards": len(dataset.shards),
        "bytes": sum(s.path.stat().st_size for s in dataset.shards),
        "objects": [{"id": i, "name": names.get(i, "?"), "instances": counts.get(i, 0)} for i in sorted(names)],
        "instances": int(len(visibility)),
        "visib_fract_histogram": {f"{a:.1f}-{b:.1f}": int(h) for a, b, h in zip(edges[:-1], edges[1:], histogram)},
    }


def verify(folder, spot_checks: int = 3, renderer=None) -> list:
    """Problems found (empty when the dataset is sound): manifest, shard files, checksums,
    format versions, sample counts, and a ground-truth spot check of ``spot_checks``
    samples (stored masks and visible fractions against instances re-rendered alone) with
    ``renderer``, a `kpgen.render.renderer.Renderer` its owner makes (needed when ``spot_checks`` > 0)."""
    if spot_checks > 0 and renderer is None:
        raise ValueError("verify with spot checks needs a renderer")
    folder = Path(folder)
    manifest = read_manifest(folder)
    problems = []
    for entry in manifest["shards"]:
        path = folder / entry["file"]
        if not path.is_file():
            problems.append(f"{path}: listed in the manifest but missing")
            continue
        try:
            digest = sha256_file(path)
        except OSError as error:
            problems.append(f"{path}: unreadable ({error.strerror or error})")
            continue
        if digest != entry["sha256"]:
            problems.append(f"{path}: checksum differs from the manifest (damaged or changed)")
            continue
        reader = ShardReader(path, samples=entry["samples"])
        try:
            len(reader)  # opens it: format, version and sample count
        except InputError as error:
            problems.append(str(error))
        finally:
            reader.close()
    if not problems and spot_checks > 0:
        problems += _spot_check(folder, manifest, spot_checks, renderer)
    return problems


def _spot_check(folder, manifest, count, renderer) -> list:
    from kpgen.mesh import load_model  # imported when used: trimesh takes a while
    from kpgen.render.silhouette import rendered_silhouette

    dataset = Dataset(folder)
    models = {}
    for o in dataset.objects:
        if isinstance(o.get("mesh"), str) and Path(o["mesh"]).is_file():
            models[o["id"]] = load_model(o["mesh"], units=o.get("units", "auto"), name=o.get("name"))
    if not models or len(dataset) == 0:
        return []
    problems = []
    picks = np.unique(np.linspace(0, len(dataset) - 1, count).round().astype(int))
    for index in picks:
        try:
            sample = dataset[int(index)]
        except InputError as error:
            problems.append(str(error))
            continue
        height, width = sample.instance.shape
        for k, (obj, pose, visib) in enumerate(zip(sample.obj_id, sample.pose, sample.visib_fract), start=1):
            if int(obj) not in models:
                continue
            # As the BOP toolkit: the whole silhouette, the part outside the image included.
            alone, whole, _ = rendered_silhouette(renderer, models[int(obj)], to_homogeneous(pose[:, :3], pose[:, 3]),
                                                  sample.K.astype(float), width, height)
            stored = sample.instance == k
            outside = np.count_nonzero(stored & ~alone)
            if stored.any() and outside > 0.02 * stored.sum() + 2:
                problems.append(f"sample {index} instance {k - 1}: {outside} mask pixels lie outside the object "
                                f"rendered at its stored pose")
            if whole and abs(stored.sum() / whole - visib) > 0.02:
                problems.append(f"sample {index} instance {k - 1}: visib_fract {visib:.3f} but the masks give "
                                f"{stored.sum() / whole:.3f}")
    return problems


def _colorize_depth(depth_m: np.ndarray, far: float) -> np.ndarray:
    scaled = np.clip(depth_m / max(far, 1e-6) * 255, 0, 255).astype(np.uint8)
    image = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    image[depth_m <= 0] = 0
    return image


def _palette(n: int) -> np.ndarray:
    hues = (np.arange(n) * 47) % 180
    hsv = np.stack([hues, np.full(n, 220), np.full(n, 255)], axis=1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


def _points(entry: dict, key: str, count=None):
    """(N,3) float array of an object entry's ``key`` ("corners", "keypoints"), or None when
    it is absent or not N finite 3D points (nothing is drawn then)."""
    try:
        points = np.asarray(entry.get(key), dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if points.ndim != 2 or points.shape[1:] != (3,) or not len(points) or not np.isfinite(points).all():
        return None
    return points if count is None or len(points) == count else None


def _pixel(uv) -> tuple:
    """A projected point as integer pixel coordinates cv2 accepts (far points clamped)."""
    return tuple(int(v) for v in np.clip(np.nan_to_num(np.round(uv), nan=-1e5), -1e5, 1e5))


def show(folder, index: int) -> np.ndarray:
    """(H*2+header, W*2, 3) uint8 RGB panel of sample ``index``: RGB with each instance's
    projected keypoints and 3D box, sensor depth, filled depth, instance masks.
    `InputError` naming the manifest, or the shard and the sample, that cannot be read."""
    dataset = Dataset(folder)
    if len(dataset) == 0:
        raise InputError("dataset holds no samples", dataset.folder / "manifest.json")
    if not 0 <= index < len(dataset):
        raise InputError(f"sample {index} is outside 0..{len(dataset) - 1}", folder)
    sample = dataset[index]
    objects = {o["id"]: o for o in dataset.objects}
    colors = _palette(max(1, len(sample.obj_id)))
    rgb = np.ascontiguousarray(sample.rgb)
    K = sample.K.astype(np.float64)
    drawable = np.isfinite(K).all() and abs(np.linalg.det(K)) > 1e-12
    for k, (obj, pose) in enumerate(zip(sample.obj_id, sample.pose)):
        entry = objects.get(int(obj))
        if entry is None or not drawable or not np.isfinite(pose).all():
            continue
        T = to_homogeneous(pose[:, :3], pose[:, 3])
        color = tuple(int(c) for c in colors[k])
        corners = _points(entry, "corners", 8)
        with np.errstate(all="ignore"):  # points behind the camera project anywhere
            if corners is not None:
                corners, _ = project(K, T, corners)
                for a, b in BOX_EDGES:
                    cv2.line(rgb, _pixel(corners[a]), _pixel(corners[b]), color, 1, cv2.LINE_AA)
                top = _pixel(np.nan_to_num(corners, nan=1e5).min(axis=0))
                cv2.putText(rgb, str(entry.get("name", obj)), (top[0], max(10, top[1] - 4)),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1, cv2.LINE_AA)
            keypoints = _points(entry, "keypoints")
            if keypoints is not None:
                for uv in project(K, T, keypoints)[0]:
                    cv2.circle(rgb, _pixel(uv), 3, color, -1, cv2.LINE_AA)
    depth, filled = mm_to_depth(sample.depth), mm_to_depth(sample.depth_filled)
    far = float(np.percentile(filled[filled > 0], 99)) if (filled > 0).any() else 1.0
    masks = np.zeros_like(rgb)
    for k in range(len(sample.obj_id)):
        masks[sample.instance == k + 1] = colors[k]
    top_row = np.hstack([rgb, _colorize_depth(depth, far)])
    bottom_row = np.hstack([_colorize_depth(filled, far), masks])
    panel = np.vstack([top_row, bottom_row])
    header = np.full((24, panel.shape[1], 3), 255, np.uint8)
    text = (f"sample {index}: {len(sample.obj_id)} instances, seed {sample.seed} | RGB + keypoints + boxes | "
            f"depth | filled depth | instances")
    cv2.putText(header, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([header, panel])
