"""Residual statistics of a depth sensor against exact depth, and a `SensorModel` fitted to them.

Given measured depth and the exact depth of the same geometry (the real frame's depth and the
depth rendered at its ground-truth poses, or `apply_sensor` output and its input), on the pixels
of modelled objects:

1. **Noise vs distance**: residuals ``measured - exact`` on interior pixels (farther than
   ``INTERIOR_PX`` from every rendered depth discontinuity), each instance's median removed
   (a ground-truth pose off by a millimetre along the ray is not sensor noise), binned by exact
   depth: std, the robust ``1.4826 * MAD`` and the std within 4 robust stds (the fitted figure).
2. **Missing readings vs distance to a depth edge**: for every object pixel its edge distance
   (`edge_distance`: the smallest square-window half-width at which `discontinuity_mask` holds,
   1 = next to a step), and the share of pixels without a reading at each distance.
3. **Holes**: areas of the 8-connected components of missing pixels in the object interior.

`fit_sensor` turns the statistics into the `SensorModel` parameters they determine: the
quadratic noise coefficient, the edge dropout width and probability, the hole fraction and size.
Depth follows the project convention: ``(H, W) float32`` metres, ``0`` = no reading.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import scipy.optimize

from kpgen.datasets.synth.sensor import SensorModel, discontinuity_mask, quantization_step

__all__ = [
    "DEPTH_BINS_M",
    "MAX_EDGE_PX",
    "SensorStats",
    "edge_distance",
    "instance_residuals",
    "hole_areas",
    "frame_stats",
    "noise_table",
    "edge_profile",
    "fit_sensor",
]

MAX_EDGE_PX = 8  # edge distances measured up to this; beyond is "interior"
INTERIOR_PX = 4  # noise is measured this far from the edges and more (past any edge band)
DEPTH_BINS_M = tuple(np.round(np.arange(0.4, 2.01, 0.1), 2))  # noise bins (m)
_MAD_TO_STD = 1.4826  # std of a Gaussian over its median absolute deviation
_MIN_BIN_PIXELS = 200  # noise bins with fewer residuals are left out of the fit
_CLIP_SIGMA = 4.0  # clipped std: residuals beyond this many robust stds are outliers
_NOISE_SPAN = 1.5  # depth ratio the noise bins must span to fit the quadratic growth too


def edge_distance(depth: np.ndarray, threshold_m: float, max_px: int = MAX_EDGE_PX) -> np.ndarray:
    """Distance of every reading from a depth discontinuity, in square-window half-widths.

    Args:
        depth: ``(H, W) float32`` metres, 0 = no reading (the exact depth of the modelled objects).
        threshold_m: depth jump that makes a discontinuity (as `discontinuity_mask`), metres.
        max_px: largest distance tested.

    Returns:
        ``(H, W) int16``: ``r`` (1..max_px), the smallest half-width whose window around the pixel
        holds a pixel without reading or ``threshold_m`` away in depth; ``max_px + 1`` when no
        window up to ``max_px`` does; 0 where ``depth`` has no reading. ``distance <= w`` is
        exactly the set a `SensorModel` with ``edge_width_px = w`` treats as edge pixels.
    """
    out = np.where(depth > 0, max_px + 1, 0).astype(np.int16)
    for r in range(max_px, 0, -1):
        out[discontinuity_mask(depth, threshold_m, r)] = r
    return out


def instance_residuals(measured, exact, labels, keep) -> tuple:
    """(exact depth (N,) m, residual (N,) m): ``measured - exact`` on the ``keep`` pixels with
    both readings, each label's median residual subtracted.

    Args:
        measured, exact: ``(H, W)`` float metres, 0 = no reading.
        labels: ``(H, W)`` int instance map (0 = none). keep: ``(H, W)`` bool pixels to use.
    """
    keep = keep & (measured > 0) & (exact > 0) & (labels > 0)
    z = exact[keep].astype(np.float64)
    residual = measured[keep].astype(np.float64) - z
    label = labels[keep]
    for value in np.unique(label):
        own = label == value
        residual[own] -= np.median(residual[own])
    return z, residual


def hole_areas(missing: np.ndarray) -> np.ndarray:
    """``(K,) int64`` pixel areas of the 8-connected components of the ``(H, W) bool`` mask."""
    count, _, stats, _ = cv2.connectedComponentsWithStats(missing.astype(np.uint8), connectivity=8)
    return stats[1:count, cv2.CC_STAT_AREA].astype(np.int64)


@dataclass
class SensorStats:
    """Statistics summed over frames.

    Attributes:
        z, residual: ``(N,) float64`` metres: exact depth and instance-centred residual of the
            interior readings (`instance_residuals`).
        edge_pixels, edge_missing: ``(MAX_EDGE_PX + 1,) int64``: object pixels at edge distance
            ``d + 1`` (the last entry: interior, beyond ``MAX_EDGE_PX``) and those without reading.
        holes: ``(K,) int64`` areas of the interior holes, pixels.
        pixel_scale: image pixels per sensor pixel of each frame (``K[0, 0] / focal_px``).
    """

    z: np.ndarray = field(default_factory=lambda: np.zeros(0))
    residual: np.ndarray = field(default_factory=lambda: np.zeros(0))
    edge_pixels: np.ndarray = field(default_factory=lambda: np.zeros(MAX_EDGE_PX + 1, np.int64))
    edge_missing: np.ndarray = field(default_factory=lambda: np.zeros(MAX_EDGE_PX + 1, np.int64))
    holes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    pixel_scale: list = field(default_factory=list)

    def __add__(self, other: SensorStats) -> SensorStats:
        return SensorStats(np.concatenate([self.z, other.z]), np.concatenate([self.residual, other.residual]),
                           self.edge_pixels + other.edge_pixels, self.edge_missing + other.edge_missing,
                           np.concatenate([self.holes, other.holes]), self.pixel_scale + other.pixel_scale)


def frame_stats(measured, exact, labels, threshold_m: float, pixel_scale: float = 1.0) -> SensorStats:
    """`SensorStats` of one frame.

    Args:
        measured: ``(H, W)`` float metres, 0 = no reading: the sensor's depth.
        exact: ``(H, W)`` float metres, 0 = nothing modelled: the exact depth of the modelled
            objects where they are visible (0 where an unmodelled occluder hides them, so its
            outline counts as a depth edge).
        labels: ``(H, W)`` int instance map of the same pixels.
        threshold_m: depth jump of a discontinuity, metres.
        pixel_scale: image pixels per sensor pixel, recorded for `fit_sensor`.
    """
    exact = np.where(labels > 0, exact, 0).astype(np.float32)
    distance = edge_distance(exact, threshold_m)
    on_object = distance > 0
    missing = on_object & (measured <= 0)
    d = distance[on_object] - 1
    edge_pixels = np.bincount(d, minlength=MAX_EDGE_PX + 1).astype(np.int64)
    edge_missing = np.bincount(distance[missing] - 1, minlength=MAX_EDGE_PX + 1).astype(np.int64)
    z, residual = instance_residuals(measured, exact, labels, distance > INTERIOR_PX)
    holes = hole_areas(missing & (distance > MAX_EDGE_PX))
    return SensorStats(z, residual, edge_pixels, edge_missing, holes, [float(pixel_scale)])


def noise_table(stats: SensorStats, bins_m=DEPTH_BINS_M) -> list:
    """Per depth bin with residuals: dict of z_low, z_high (m), pixels, z_mean (m), std_mm,
    mad_std_mm (1.4826 x the median absolute deviation) and clipped_std_mm (`_clipped_std`, the
    robust figure the fit uses)."""
    rows = []
    which = np.digitize(stats.z, bins_m) - 1
    for k in range(len(bins_m) - 1):
        r = stats.residual[which == k]
        if r.size == 0:
            continue
        mad = _MAD_TO_STD * np.median(np.abs(r - np.median(r)))
        rows.append({"z_low": float(bins_m[k]), "z_high": float(bins_m[k + 1]), "pixels": int(r.size),
                     "z_mean": float(stats.z[which == k].mean()), "std_mm": float(r.std() * 1e3),
                     "mad_std_mm": float(mad * 1e3), "clipped_std_mm": float(_clipped_std(r, mad) * 1e3)})
    return rows


def _clipped_std(residual: np.ndarray, mad_std: float) -> float:
    """Std of the residuals within ``_CLIP_SIGMA`` robust stds of their median (outliers of
    pose or mesh error left out; unlike the MAD, smooth in the data when readings are quantised)."""
    centred = residual - np.median(residual)
    inside = centred[np.abs(centred) <= _CLIP_SIGMA * mad_std] if mad_std > 0 else centred
    return float(inside.std())


def edge_profile(stats: SensorStats) -> np.ndarray:
    """``(MAX_EDGE_PX + 1,) float64``: share of object pixels without reading at edge distance
    1..MAX_EDGE_PX and (last) in the interior; NaN where there are no pixels."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return stats.edge_missing / stats.edge_pixels.astype(np.float64)


def fit_sensor(stats: SensorStats, base: SensorModel | None = None) -> SensorModel:
    """The ``base`` model (default: the structured-light preset) with the parameters the
    statistics determine replaced and ``kind = "custom"``; pixel sizes are converted to sensor pixels with the frames'
    mean ``pixel_scale``.

    - ``sigma_base_m`` and ``sigma_quadratic``: non-negative least squares of ``sigma(z)`` on
      ``1, z**2`` over the noise bins (clipped std, quantisation variance ``step**2 / 12``
      removed, weighted by pixels) when the bins span a depth ratio of at least
      ``_NOISE_SPAN``; over a narrower range only ``sigma_base_m``, the base's growth kept.
    - ``hole_fraction``: the interior missing share.
    - ``edge_width_px``, ``edge_dropout``: the step ``p [d <= w]`` that fits the excess missing
      share ``(m_d - h) / (1 - h)`` at edge distances ``d`` best (pixel-weighted least squares).
    - ``hole_size_px``: the diameter ``sqrt(4 mean(A) / pi)`` of a disc of the interior holes
      mean area (as `SensorModel.hole_size_px` is defined; unchanged when there are none).
    """
    base = base or SensorModel.structured_light()
    scale = float(np.mean(stats.pixel_scale)) if stats.pixel_scale else 1.0
    rows = [row for row in noise_table(stats) if row["pixels"] >= _MIN_BIN_PIXELS]
    values = {}
    if rows:
        z = np.array([row["z_mean"] for row in rows])
        sigma = np.array([row["clipped_std_mm"] for row in rows]) * 1e-3
        noise = np.sqrt(np.maximum(sigma**2 - quantization_step(z, base) ** 2 / 12, 0.0))
        values.update(_noise_fit(z, noise, np.array([row["pixels"] for row in rows], np.float64), base))
    rates = edge_profile(stats)
    hole = float(rates[-1]) if stats.edge_pixels[-1] else base.hole_fraction
    values["hole_fraction"] = hole
    width, dropout = _edge_step(rates[:-1], stats.edge_pixels[:-1], hole)
    values["edge_width_px"] = int(round(width / scale))
    values["edge_dropout"] = dropout if values["edge_width_px"] > 0 else 0.0
    if stats.holes.size:
        values["hole_size_px"] = math.sqrt(4 * float(np.mean(stats.holes)) / math.pi) / scale
    return dataclasses.replace(base, kind="custom", **values)


def _noise_fit(z, noise, weight, base: SensorModel) -> dict:
    """{sigma_base_m, sigma_quadratic} (or only sigma_base_m over a narrow depth range) fitted
    to the noise std ``noise`` (m) at depths ``z`` (m), pixel weights ``weight``."""
    w = np.sqrt(weight)
    if z.max() / z.min() >= _NOISE_SPAN:
        coef, _ = scipy.optimize.nnls(np.stack([w, w * z**2], axis=1), w * noise)
        return {"sigma_base_m": float(coef[0]), "sigma_quadratic": float(coef[1])}
    rest = noise - base.sigma_quadratic * z**2
    return {"sigma_base_m": max(float(np.sum(weight * rest) / np.sum(weight)), 0.0)}


def _edge_step(rates: np.ndarray, pixels: np.ndarray, hole: float) -> tuple:
    """(width w in image pixels, probability p): the step ``p [d <= w]`` closest to the excess
    missing share at edge distances ``d = 1..len(rates)`` in pixel-weighted least squares."""
    weight = pixels.astype(np.float64)
    excess = np.where(weight > 0, (np.nan_to_num(rates) - hole) / max(1.0 - hole, 1e-9), 0.0)
    best = (np.sum(weight * excess**2), 0, 0.0)
    for w in range(1, len(rates) + 1):
        inside = weight[:w].sum()
        if inside == 0:
            continue
        p = float(np.clip(np.sum(weight[:w] * excess[:w]) / inside, 0.0, 1.0))
        error = np.sum(weight[:w] * (excess[:w] - p) ** 2) + np.sum(weight[w:] * excess[w:] ** 2)
        if error < best[0]:
            best = (error, w, p)
    return best[1], best[2]


def sensor_summary(stats: SensorStats) -> dict:
    """JSON-ready figures of ``stats``: noise bins (`noise_table`), missing share per edge
    distance (1..MAX_EDGE_PX) and in the interior, interior holes (count, mean and median area in
    pixels)."""
    rates = edge_profile(stats)
    return {"noise": noise_table(stats),
            "missing_by_edge_px": [None if math.isnan(r) else round(float(r), 4) for r in rates[:-1]],
            "missing_interior": None if math.isnan(rates[-1]) else round(float(rates[-1]), 4),
            "interior_pixels": int(stats.edge_pixels[-1]),
            "holes": int(stats.holes.size),
            "hole_mean_px": float(stats.holes.mean()) if stats.holes.size else None,
            "hole_median_px": float(np.median(stats.holes)) if stats.holes.size else None}


def comparison_table(columns: dict) -> str:
    """Text table of named `SensorStats` side by side ({"real": stats, "simulated": stats})."""
    names, parts = list(columns), [sensor_summary(s) for s in columns.values()]
    width = max(12, *(len(n) + 2 for n in names))
    head = lambda label: f"{label:<26}" + "".join(f"{n:>{width}}" for n in names)  # noqa: E731
    cell = lambda v, fmt: f"{'-':>{width}}" if v is None else f"{v:>{width}{fmt}}"  # noqa: E731
    lines = [head("noise (clipped std, mm)")]
    bins = sorted({(r["z_low"], r["z_high"]) for p in parts for r in p["noise"]})
    for low, high in bins:
        rows = [{(r["z_low"], r["z_high"]): r for r in p["noise"]}.get((low, high)) for p in parts]
        if all(r is None or r["pixels"] < _MIN_BIN_PIXELS for r in rows):
            continue
        lines.append(f"  z {low:.1f}-{high:.1f} m            " + "".join(
            cell(None if r is None else r["clipped_std_mm"], ".2f") for r in rows))
    lines.append(head("missing share"))
    for d in range(MAX_EDGE_PX):
        lines.append(f"  {d + 1} px from an edge        " + "".join(cell(p["missing_by_edge_px"][d], ".3f")
                                                                    for p in parts))
    lines.append("  interior                " + "".join(cell(p["missing_interior"], ".4f") for p in parts))
    lines.append(head("interior holes"))
    lines.append("  count                   " + "".join(cell(p["holes"], "d") for p in parts))
    lines.append("  mean area (px)          " + "".join(cell(p["hole_mean_px"], ".1f") for p in parts))
    lines.append("  median area (px)        " + "".join(cell(p["hole_median_px"], ".1f") for p in parts))
    return "\n".join(lines)


# --------------------------------------------------------------------------- real datasets


def real_depth_frames(dataset_dir, renderer):
    """Yield (measured, exact, labels, K) of every real sample (seed -1) of a kpgen dataset:
    its sensor depth and the depth rendered at its ground-truth poses, ``(H, W) float32``
    metres, its instance map ``(H, W) uint8`` and ``K (3, 3) float64``. `InputError` naming
    the dataset when it holds no real frame with depth readings."""
    from kpgen.datasets.store.shards import Dataset, mm_to_depth
    from kpgen.errors import InputError
    from kpgen.geometry import to_homogeneous

    dataset = Dataset(dataset_dir)
    models, found = {}, 0
    for i in range(len(dataset)):
        sample = dataset.read(i, skip=("rgb", "depth_filled"))
        if sample.seed != -1 or not (sample.depth > 0).any():
            continue
        kept = [k for k, obj_id in enumerate(sample.obj_id) if obj_id >= 0]
        for k in kept:
            obj_id = int(sample.obj_id[k])
            if obj_id not in models:
                models[obj_id] = dataset.record(obj_id).model()
        instances = [(models[int(sample.obj_id[k])],
                      to_homogeneous(sample.pose[k][:, :3].astype(float), sample.pose[k][:, 3].astype(float)))
                     for k in kept]
        K = sample.K.astype(np.float64)
        height, width = sample.depth.shape
        _, exact = renderer.render_masks(instances, K, width, height)
        found += 1
        yield mm_to_depth(sample.depth), exact, sample.instance, K
    if not found:
        raise InputError("holds no real frames with depth (seed -1, as from-bop, from-ycbv and from-linemod "
                         "write them)", dataset_dir)


def sensor_stats(dataset_dir, renderer, simulate: SensorModel | None = None, seed: int = 0) -> tuple:
    """(real `SensorStats`, simulated `SensorStats` or None) of a dataset's real frames; the
    simulated ones apply ``simulate`` (seeded by ``seed``, one draw stream) to the exact
    depth of the same frames. Edge threshold and pixel scale are those of ``simulate`` (or the
    structured-light preset)."""
    from kpgen.datasets.synth.sensor import apply_sensor

    model = simulate or SensorModel.structured_light()
    rng = np.random.default_rng(seed)
    real, sim = SensorStats(), SensorStats() if simulate is not None else None
    for measured, exact, labels, K in real_depth_frames(dataset_dir, renderer):
        scale = K[0, 0] / model.focal_px
        real = real + frame_stats(measured, exact, labels, model.edge_threshold_m, scale)
        if simulate is not None:
            scene = np.where(labels > 0, exact, 0).astype(np.float32)
            sim = sim + frame_stats(apply_sensor(scene, simulate, rng, K), exact, labels, model.edge_threshold_m,
                                    scale)
    return real, sim


_CALIBRATED = ("sigma_base_m", "edge_dropout", "hole_fraction", "hole_size_px")
_LIMITS = {"edge_dropout": 1.0, "hole_fraction": 1.0}


def fit_dataset(dataset_dir, renderer, rounds: int = 2, seed: int = 0) -> tuple:
    """(fitted `SensorModel`, real `SensorStats`, `SensorStats` of the fitted model simulated
    on the same frames): `fit_sensor` of the real frames, then ``rounds`` corrections by
    simulation: each calibrated parameter is scaled by (its estimate from the real frames) /
    (its estimate from the current model simulated on their exact depth), which removes the
    estimators' biases (holes cut by small object regions, quantisation)."""
    real, _ = sensor_stats(dataset_dir, renderer)
    target = fit_sensor(real)
    model = target
    for _ in range(rounds + 1):
        _, simulated = sensor_stats(dataset_dir, renderer, simulate=model, seed=seed)
        if _ == rounds:
            break
        estimate = fit_sensor(simulated, model)
        values = {}
        for name in _CALIBRATED:
            have, want, got = getattr(model, name), getattr(target, name), getattr(estimate, name)
            value = have * want / got if got > 0 else want
            values[name] = float(min(value, _LIMITS.get(name, math.inf)))
        if model.edge_width_px == 0:
            values["edge_dropout"] = 0.0
        model = dataclasses.replace(model, **values)
    return model, real, simulated
