"""Colour-camera figures of real frames, and a `CameraModel` fitted to them.

Every figure is measured on ``(H, W, 3) uint8`` sRGB frames, in linear light (sRGB decoded):

1. **Noise vs intensity** (`noise_samples`, `noise_curve`): each channel in the 8x8 blocks
   without clipped pixels (level 0 or 255); per block its mean, the variance left after a
   least-squares plane, and its flatness (the mean gradient of the channel smoothed by a
   Gaussian of ``_FLAT_SIGMA_PX``). Blocks are binned by mean (``BIN_WIDTH``); in each bin the
   flattest ``FLAT_SHARE`` give the bin's median variance; the line ``var = a I + b`` (``a, b
   >= 0``) is fitted to the bins by least squares on relative errors, outlying (textured) bins
   dropped.
2. **Edge width** (`edge_widths`): the distance between the 25 % and 75 % points of the rise
   of the green channel across Canny edges whose sides are flat (a step blurred by a Gaussian
   of std ``s`` gives ``1.35 s``); its lower quartile over the edges, since the sharpest real
   edges are the closest to steps.
3. **JPEG quality** (`jpeg_quality`): the quantiser steps of eight low DCT frequencies of the
   luminance in the 8x8 grid, matched to the libjpeg luminance table scaled for each quality;
   0 when the coefficients show none (no JPEG, or a quality above about 88, whose steps of
   1 to 3 the rounding to 8 bits hides).
4. **Exposure**: the luminance auto-exposure meters (`metered_luminance`), per frame.

Demosaicing, blur and JPEG change what 1 and 2 measure, so `fit_camera` does not read model
parameters off them: it simulates the model on synthetic scenes (`calibration_scene`: flat
rectangles with sharp edges) and sets ``noise_a``, ``noise_b`` and the defocus radii so that
the simulation's figures equal the real frames'.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.optimize

from kpgen.datasets.synth.camera import CameraModel, apply_camera, metered_luminance
from kpgen.render.environment import srgb_decode, srgb_encode

__all__ = [
    "BIN_WIDTH",
    "DEFOCUS_SPREAD",
    "EDGE_QUANTILE",
    "FLAT_SHARE",
    "NOISE_TOLERANCE",
    "CameraStats",
    "NoiseCurve",
    "calibration_scene",
    "camera_stats",
    "camera_table",
    "edge_widths",
    "fit_camera",
    "fit_camera_dataset",
    "jpeg_quality",
    "noise_curve",
    "noise_samples",
    "quantiser_step",
    "real_colour_frames",
]

BLOCK = 8  # noise blocks and the JPEG grid, pixels
BIN_WIDTH = 0.05  # noise bins, linear intensity
FLAT_SHARE = 0.2  # share of each bin's blocks, the flattest, that measures its noise
MIN_BIN_BLOCKS = 20  # bins with fewer flattest blocks are left out
_FLAT_SIGMA_PX = 1.5
_OUTLIER_SIGMA = 3.0  # bins this many robust stds of relative residual off the line are dropped
_MIN_OUTLIER_SPREAD = 0.1  # floor of that robust std (relative residuals of 10 % are never outliers)
EDGE_WINDOW_PX = 5  # the edge profile spans +-this along the normal
EDGE_QUANTILE = 25.0  # percent: the edge width statistic
_EDGE_POINTS = 8000  # edge pixels sampled per frame at most (evenly, deterministic)
_CANNY = (40, 120)  # thresholds on the 8-bit green channel
_MIN_RISE = 0.05  # linear intensity across an edge
_FLAT_SIDE = 0.15  # share of the rise the two outer samples of a side may differ by
_MONOTONE = 1.3  # total variation of a profile over its rise, at most
# ITU-T T.81 Annex K, table K.1 (luminance), at (vertical, horizontal) frequency.
_JPEG_LUMA = {(0, 0): 16, (0, 1): 11, (1, 0): 12, (1, 1): 12, (0, 2): 10, (2, 0): 14, (1, 2): 13, (2, 1): 14}
_MIN_COEFFICIENTS = 50  # off-zero DCT coefficients needed to test a quantiser step
NOISE_TOLERANCE = 0.02  # relative: the fitted noise level matches the real one this well
DEFOCUS_SPREAD = 0.25  # the fitted defocus range is the fitted radius -+ this share (chosen)
_RADII_PX = tuple(np.round(np.arange(0.0, 3.01, 0.25), 2))  # defocus radii of the blur calibration
_MAX_FRAMES = 64


# --------------------------------------------------------------------------- noise


@functools.lru_cache(maxsize=1)
def _plane_residual() -> np.ndarray:
    """``(64, 64) float64`` projector onto what a least-squares plane over an 8x8 block leaves
    (trace 61: the degrees of freedom of the block variance)."""
    y, x = np.mgrid[:BLOCK, :BLOCK].astype(np.float64) - (BLOCK - 1) / 2
    design = np.stack([np.ones(BLOCK * BLOCK), x.ravel(), y.ravel()], axis=1)
    return np.eye(BLOCK * BLOCK) - design @ np.linalg.pinv(design)


def _blocks(image: np.ndarray) -> np.ndarray:
    """``(N, 64)``: the whole 8x8 blocks of an ``(H, W)`` array, row by row."""
    h, w = image.shape[0] // BLOCK * BLOCK, image.shape[1] // BLOCK * BLOCK
    return image[:h, :w].reshape(h // BLOCK, BLOCK, w // BLOCK, BLOCK).swapaxes(1, 2).reshape(-1, BLOCK * BLOCK)


def _linear(rgb: np.ndarray) -> np.ndarray:
    """``float32`` linear light of an 8-bit sRGB array (any shape)."""
    return srgb_decode(np.arange(256) / 255.0).astype(np.float32)[rgb]


def noise_samples(rgb: np.ndarray) -> np.ndarray:
    """Noise figures of the blocks of one frame.

    Args:
        rgb: ``(H, W, 3) uint8`` sRGB frame.

    Returns:
        ``(N, 3) float64`` rows ``(mean, variance, flatness)``, one per channel and 8x8 block
        without a clipped pixel: linear mean, variance left after a least-squares plane
        (linear units squared), mean gradient magnitude of the channel smoothed by a Gaussian
        of ``_FLAT_SIGMA_PX`` (linear units per pixel).
    """
    light = _linear(rgb)
    keep = ~_blocks(((rgb == 0) | (rgb == 255)).any(axis=2)).any(axis=1)
    dof = BLOCK * BLOCK - 3
    rows = []
    for c in range(3):
        channel = light[..., c]
        values = _blocks(channel)[keep].astype(np.float64)
        variance = ((values @ _plane_residual()) ** 2).sum(axis=1) / dof
        smooth = cv2.GaussianBlur(channel, (0, 0), _FLAT_SIGMA_PX)
        gradient = np.hypot(cv2.Sobel(smooth, -1, 1, 0), cv2.Sobel(smooth, -1, 0, 1)) / 8
        rows.append(np.stack([values.mean(axis=1), variance, _blocks(gradient)[keep].mean(axis=1)], axis=1))
    return np.concatenate(rows)


@dataclass(frozen=True)
class NoiseCurve:
    """Noise variance vs linear intensity: ``variance = a * I + b``.

    Attributes:
        a, b: the fitted line (linear units, squared), NaN when fewer than two bins.
        bins: ``((intensity, variance, blocks, used), ...)`` per bin with enough blocks: the
            flattest blocks' mean intensity and median variance, their number, and whether the
            fit kept the bin.
    """

    a: float
    b: float
    bins: tuple

    @property
    def valid(self) -> bool:
        return math.isfinite(self.a)

    def variance(self, intensity) -> np.ndarray:
        """``float64`` variance of the line at linear ``intensity`` (any shape)."""
        return self.a * np.asarray(intensity, np.float64) + self.b


def noise_curve(samples: np.ndarray) -> NoiseCurve:
    """The `NoiseCurve` of `noise_samples` rows (of one frame or many, concatenated)."""
    edges = np.arange(0.0, 1.0 + BIN_WIDTH / 2, BIN_WIDTH)
    which = np.digitize(samples[:, 0], edges) - 1
    rows = []
    for k in range(len(edges) - 1):
        inside = samples[which == k]
        n = int(len(inside) * FLAT_SHARE)
        if n < MIN_BIN_BLOCKS:
            continue
        flat = inside[np.argsort(inside[:, 2], kind="stable")[:n]]
        rows.append((float(flat[:, 0].mean()), float(np.median(flat[:, 1])), n))
    if len(rows) < 2:
        return NoiseCurve(math.nan, math.nan, tuple((*r, False) for r in rows))
    intensity, variance, count = (np.array(column, np.float64) for column in zip(*rows))
    used = np.ones(len(rows), bool)
    for _ in range(2):
        a, b = _line_fit(intensity[used], variance[used], count[used])
        relative = variance / np.maximum(a * intensity + b, 1e-12) - 1
        spread = 1.4826 * np.median(np.abs(relative[used] - np.median(relative[used])))
        used = np.abs(relative) <= _OUTLIER_SIGMA * max(spread, _MIN_OUTLIER_SPREAD)
        if used.sum() < 2:
            used[:] = True
    a, b = _line_fit(intensity[used], variance[used], count[used])
    return NoiseCurve(a, b, tuple((*r, bool(u)) for r, u in zip(rows, used)))


def _line_fit(intensity, variance, count) -> tuple:
    """(a, b) >= 0 of ``variance = a * intensity + b``: non-negative least squares, each bin
    weighted by ``sqrt(count) / variance`` (relative error of a variance estimate)."""
    weight = np.sqrt(count) / np.maximum(variance, 1e-12)
    design = np.stack([intensity, np.ones_like(intensity)], axis=1) * weight[:, None]
    coef, _ = scipy.optimize.nnls(design, variance * weight)
    return float(coef[0]), float(coef[1])


# --------------------------------------------------------------------------- edges


def edge_widths(rgb: np.ndarray) -> np.ndarray:
    """25-75 % rise distances of the edges of one frame.

    The green channel (linear) is sampled bilinearly at whole-pixel steps along the gradient
    direction, ``+-EDGE_WINDOW_PX`` around Canny edge pixels; profiles that rise by at least
    ``_MIN_RISE``, monotonically (total variation at most ``_MONOTONE`` times the rise) between
    flat sides are kept.

    Args:
        rgb: ``(H, W, 3) uint8`` sRGB frame.

    Returns:
        ``(M,) float64`` pixels, one per kept edge.
    """
    green = np.ascontiguousarray(rgb[..., 1])
    light = _linear(green)
    edges = cv2.Canny(green, *_CANNY) > 0
    margin = EDGE_WINDOW_PX + 2
    edges[:margin], edges[-margin:], edges[:, :margin], edges[:, -margin:] = False, False, False, False
    ys, xs = np.nonzero(edges)
    if ys.size > _EDGE_POINTS:
        pick = np.linspace(0, ys.size - 1, _EDGE_POINTS).astype(int)
        ys, xs = ys[pick], xs[pick]
    gx, gy = cv2.Sobel(light, -1, 1, 0)[ys, xs], cv2.Sobel(light, -1, 0, 1)[ys, xs]
    norm = np.hypot(gx, gy)
    ys, xs, nx, ny = ys[norm > 0], xs[norm > 0], gx[norm > 0] / norm[norm > 0], gy[norm > 0] / norm[norm > 0]
    if ys.size == 0:
        return np.zeros(0)
    t = np.arange(-EDGE_WINDOW_PX, EDGE_WINDOW_PX + 1, dtype=np.float32)
    map_x = (xs[:, None] + nx[:, None] * t).astype(np.float32)
    map_y = (ys[:, None] + ny[:, None] * t).astype(np.float32)
    profile = cv2.remap(light, map_x, map_y, cv2.INTER_LINEAR).astype(np.float64)
    low, high = profile[:, :2].mean(axis=1), profile[:, -2:].mean(axis=1)
    rise = high - low
    keep = ((rise > _MIN_RISE) & (np.abs(profile[:, 0] - profile[:, 1]) < _FLAT_SIDE * rise)
            & (np.abs(profile[:, -1] - profile[:, -2]) < _FLAT_SIDE * rise)
            & (np.abs(np.diff(profile, axis=1)).sum(axis=1) < _MONOTONE * rise))
    share = (profile[keep] - low[keep, None]) / rise[keep, None]
    return _crossing(share, t, 0.75) - _crossing(share, t, 0.25)


def _crossing(share: np.ndarray, t: np.ndarray, level: float) -> np.ndarray:
    """``(M,)`` position along ``t`` where each row of ``share`` first reaches ``level``
    (linear interpolation between samples)."""
    k = np.clip(np.argmax(share >= level, axis=1), 1, len(t) - 1)
    rows = np.arange(len(k))
    before, after = share[rows, k - 1], share[rows, k]
    return t[k - 1] + (level - before) / np.maximum(after - before, 1e-12)


# --------------------------------------------------------------------------- JPEG


def _dct_blocks(rgb: np.ndarray) -> np.ndarray:
    """``(N, 8, 8) float64``: orthonormal 2-D DCT (as JPEG's) of the JPEG luminance ``0.299 R +
    0.587 G + 0.114 B - 128`` of the 8x8 blocks of the grid without clipped pixels."""
    luma = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114]) - 128
    keep = ~_blocks(((rgb == 0) | (rgb == 255)).any(axis=2)).any(axis=1)
    blocks = _blocks(luma)[keep].reshape(-1, BLOCK, BLOCK)
    n = np.arange(BLOCK)
    basis = np.sqrt(2 / BLOCK) * np.cos(np.pi * (2 * n[None, :] + 1) * n[:, None] / (2 * BLOCK))
    basis[0] /= math.sqrt(2)
    return basis @ blocks @ basis.T


def quantiser_step(coefficients: np.ndarray) -> int:
    """The largest step ``q`` in 2..255 whose multiples the DCT ``coefficients`` (one
    frequency, ``(N,)``) sit on: of those with ``|c| > q / 2`` (at least ``_MIN_COEFFICIENTS``),
    the RMS distance to the nearest multiple is at most ``min(1, q / sqrt(48))`` (half that of
    unquantised values); 1 when no step passes."""
    best = 1
    for q in range(2, 256):
        off_zero = coefficients[np.abs(coefficients) > q / 2]
        if off_zero.size < _MIN_COEFFICIENTS:
            break
        distance = off_zero - q * np.round(off_zero / q)
        if np.mean(distance**2) <= min(1.0, q * q / 48):
            best = q
    return best


def _table_steps(quality: int) -> dict:
    """libjpeg's luminance steps at ``quality`` (1..100) for the frequencies of ``_JPEG_LUMA``."""
    scale = 5000 // quality if quality < 50 else 200 - 2 * quality
    return {key: min(max((base * scale + 50) // 100, 1), 255) for key, base in _JPEG_LUMA.items()}


def jpeg_quality(images) -> int:
    """The libjpeg quality (1..100) the ``(H, W, 3) uint8`` frames were compressed at, or 0
    when their DCT coefficients show no quantisation (no JPEG, a quality above about 88, or a
    grid moved by cropping or resizing).

    The quality minimises the squared log ratio of the found to the table steps over the
    frequencies with a step above 1 (at least half of them must have one)."""
    coefficients = np.concatenate([_dct_blocks(rgb) for rgb in images])
    steps = {key: quantiser_step(coefficients[:, key[0], key[1]]) for key in _JPEG_LUMA}
    found = {key: step for key, step in steps.items() if step > 1}
    if len(found) < len(steps) / 2:
        return 0
    error = np.array([sum(math.log(step / _table_steps(q)[key]) ** 2 for key, step in found.items())
                      for q in range(1, 101)])
    best = np.flatnonzero(error <= error.min() + 1e-9) + 1
    return int(best[len(best) // 2])


# --------------------------------------------------------------------------- statistics


@dataclass(frozen=True)
class CameraStats:
    """The figures of a set of frames.

    Attributes:
        frames: how many.
        noise: `NoiseCurve` of all their blocks (linear units).
        edge_width_px: ``EDGE_QUANTILE`` percentile of all their edge widths, pixels (NaN
            without edges).
        jpeg_quality: `jpeg_quality` of the frames (0 = none found).
        luminance: per frame, the `metered_luminance` (linear) of the model it was measured
            for.
    """

    frames: int
    noise: NoiseCurve
    edge_width_px: float
    jpeg_quality: int
    luminance: tuple


def camera_stats(images, model: CameraModel) -> CameraStats:
    """`CameraStats` of ``(H, W, 3) uint8`` sRGB frames (a sequence); ``model`` chooses the
    metered luminance (its ``exposure`` and ``ae_percentile``)."""
    widths = [edge_widths(rgb) for rgb in images]
    pooled = np.concatenate(widths) if widths else np.zeros(0)
    return CameraStats(
        frames=len(images),
        noise=noise_curve(np.concatenate([noise_samples(rgb) for rgb in images])),
        edge_width_px=float(np.percentile(pooled, EDGE_QUANTILE)) if pooled.size else math.nan,
        jpeg_quality=jpeg_quality(images),
        luminance=tuple(metered_luminance(_linear(rgb), model) for rgb in images),
    )


# --------------------------------------------------------------------------- the fit


def calibration_scene(rng, shape=(480, 640), rectangles: int = 40) -> np.ndarray:
    """A synthetic ``(H, W, 3) uint8`` sRGB scene of flat colours with sharp edges: a
    background and ``rectangles`` rotated rectangles (sides 30 to 150 px), each of a colour
    drawn uniformly in linear ``[0.02, 0.9]`` per channel, drawn at 4x and area-averaged
    (antialiased edges, as a renderer's).

    Args:
        rng: ``numpy.random.Generator`` or seed.
        shape: ``(H, W)`` pixels.
    """
    gen = np.random.default_rng(rng)
    up, (h, w) = 4, shape
    big = np.empty((h * up, w * up, 3), np.float32)
    big[:] = gen.uniform(0.02, 0.9, 3)
    for _ in range(rectangles):
        colour = gen.uniform(0.02, 0.9, 3)
        centre, size = gen.uniform((0, 0), (w * up, h * up)), gen.uniform(30, 150, 2) * up
        corners = cv2.boxPoints((tuple(centre), tuple(size), float(gen.uniform(0, 180))))
        cv2.fillPoly(big, [np.rint(corners).astype(np.int32)], colour.tolist())
    light = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    return np.rint(srgb_encode(np.clip(light, 0, 1)) * 255).astype(np.uint8)


def fit_camera(images, base: CameraModel | None = None, seed: int = 0, scenes: int = 3) -> tuple:
    """A `CameraModel` fitted to real frames.

    The ``base`` model (default :meth:`CameraModel.kinect`) with ``kind = "custom"`` and:

    - ``jpeg_quality``: ``(q, q)`` for the `jpeg_quality` ``q`` of the frames, ``(0, 0)`` when 0.
    - ``ae_target``: the median metered luminance of the frames (auto-exposure bases only).
    - ``noise_a``, ``noise_b``: the real `NoiseCurve` times the factor with which the model's
      output on ``scenes`` `calibration_scene` images reads the real noise level (the mean
      variance at the real bins' intensities, to ``NOISE_TOLERANCE``).
    - ``defocus_radius_px``: ``r * (1 -+ DEFOCUS_SPREAD)``, where the edge widths of the
      model's output on the scenes for ``r`` from 0 to 3 px (``_RADII_PX``) give, by
      interpolation, the ``r`` of the real edge width.

    Figures the frames do not give (no noise bins, no edges) keep the base's values.

    Args:
        images: sequence of ``(H, W, 3) uint8`` sRGB frames of one size.
        seed: seeds the scenes and the simulations.

    Returns:
        ``(model, real CameraStats, CameraStats of the model simulated on the scenes)``.
    """
    if not len(images):
        raise ValueError("fit_camera needs at least one frame")
    base = base or CameraModel.kinect()
    real = camera_stats(images, base)
    q = real.jpeg_quality
    model = dataclasses.replace(base, kind="custom", jpeg_quality=(q, q))
    if base.exposure != "fixed":
        model = dataclasses.replace(model, ae_target=float(np.clip(np.median(real.luminance), 1e-3, 1.0)))
    shape = images[0].shape[:2]
    gen = np.random.default_rng(seed)
    clean = [calibration_scene(gen, shape) for _ in range(scenes)]
    if real.noise.valid:
        model = _fit_noise(model, real.noise, clean, seed)
    if math.isfinite(real.edge_width_px):
        model = _fit_defocus(model, real, clean, seed)
    simulated = camera_stats(_simulate(clean, model, seed), model)
    return model, real, simulated


def _simulate(clean, model: CameraModel, seed: int) -> list:
    """``model`` applied to each scene, scene ``i`` seeded ``seed + i`` (same draws each call)."""
    return [apply_camera(scene, model, np.random.default_rng(seed + i)) for i, scene in enumerate(clean)]


def _fit_noise(model: CameraModel, real: NoiseCurve, clean, seed: int) -> CameraModel:
    """``model`` with ``(noise_a, noise_b) = s * (real.a, real.b)``, ``s`` such that the noise
    level its simulation reads (the mean variance of its curve at the real bins' intensities)
    is the real one."""
    intensity = np.array([row[0] for row in real.bins if row[3]])
    target = float(np.mean(real.variance(intensity)))

    def scaled(scale):
        return dataclasses.replace(model, noise_a=real.a * scale, noise_b=real.b * scale)

    def level(scale):
        seen = noise_curve(np.concatenate([noise_samples(rgb) for rgb in _simulate(clean, scaled(scale), seed)]))
        return float(np.mean(seen.variance(intensity))) if seen.valid else 0.0

    return scaled(_solve_scale(level, target)) if target > 0 else scaled(0.0)


def _solve_scale(f, target: float, tolerance: float = NOISE_TOLERANCE, limit: int = 12) -> float:
    """The ``s > 0`` with ``f(s) = target`` for an increasing ``f``: bracketed from ``s = 1`` in
    steps of 4x (up to 1e4x either way), then the Illinois (regula falsi) method in ``log s``,
    to a relative error of ``tolerance`` in ``f`` (JPEG makes ``f`` far from proportional)."""
    def g(x):
        return f(math.exp(x)) / target - 1

    a, ga = 0.0, g(0.0)
    if abs(ga) <= tolerance:
        return 1.0
    step = math.log(4.0) if ga < 0 else -math.log(4.0)
    b, gb = step, g(step)
    while ga * gb > 0 and abs(b) < math.log(1e4):
        a, ga = b, gb
        b, gb = b + step, g(b + step)
    for _ in range(limit):
        if ga * gb > 0 or abs(gb) <= tolerance:
            break
        c = b - gb * (b - a) / (gb - ga)
        gc = g(c)
        if gc * gb < 0:
            a, ga = b, gb
        else:
            ga /= 2
        b, gb = c, gc
    return math.exp(b)


def _fit_defocus(model: CameraModel, real: CameraStats, clean, seed: int) -> CameraModel:
    """``model`` with the defocus range ``radius * (1 -+ DEFOCUS_SPREAD)`` whose simulated edge
    width is the real one."""
    def spread(radius):
        return round(radius * (1 - DEFOCUS_SPREAD), 3), round(radius * (1 + DEFOCUS_SPREAD), 3)

    widths = []
    for radius in _RADII_PX:
        trial = dataclasses.replace(model, defocus_radius_px=spread(radius))
        seen = np.concatenate([edge_widths(rgb) for rgb in _simulate(clean, trial, seed)])
        widths.append(np.percentile(seen, EDGE_QUANTILE) if seen.size else 0.0)
    radius = float(np.interp(real.edge_width_px, np.maximum.accumulate(widths), _RADII_PX))
    return dataclasses.replace(model, defocus_radius_px=spread(radius))


# --------------------------------------------------------------------------- real datasets


def real_colour_frames(dataset_dir, max_frames: int = _MAX_FRAMES) -> list:
    """The ``(H, W, 3) uint8`` RGB of the real samples (seed -1) of a kpgen dataset, at most
    ``max_frames`` of them spread evenly over it; `InputError` naming the dataset when it has
    none."""
    from kpgen.datasets.store.shards import Dataset
    from kpgen.errors import InputError

    dataset = Dataset(dataset_dir)
    skip = ("depth", "depth_filled", "instance")
    real = [i for i in range(len(dataset)) if dataset.read(i, skip=skip + ("rgb",)).seed == -1]
    if not real:
        raise InputError("holds no real frames (seed -1, as from-bop, from-ycbv and from-linemod write them)",
                         dataset_dir)
    pick = sorted({real[int(k)] for k in np.linspace(0, len(real) - 1, min(max_frames, len(real)))})
    return [dataset.read(i, skip=skip).rgb for i in pick]


def fit_camera_dataset(dataset_dir, seed: int = 0) -> tuple:
    """`fit_camera` of the real colour frames of a kpgen dataset (`real_colour_frames`)."""
    return fit_camera(real_colour_frames(dataset_dir), seed=seed)


def camera_table(real: CameraStats, simulated: CameraStats, model: CameraModel) -> str:
    """Text table of the real and the fitted model's figures, and the fitted parameters."""
    def noise_std(stats, level):  # apparent noise std in 8-bit levels of the sRGB output
        if not stats.noise.valid:
            return None
        var = max(float(stats.noise.variance(level)), 0.0)
        slope = (srgb_encode(level + 1e-4) - srgb_encode(level - 1e-4)) / 2e-4
        return float(math.sqrt(var) * slope * 255)

    def cell(value, fmt):
        missing = value is None or (isinstance(value, float) and math.isnan(value))
        return f"{'-':>12}" if missing else f"{value:>12{fmt}}"

    lines = [f"{'colour camera':<30}{'real':>12}{'fitted':>12}"]
    for level in (0.05, 0.2, 0.5, 0.8):
        lines.append(f"  noise std at {level:<4} (levels) " + cell(noise_std(real, level), ".2f")
                     + cell(noise_std(simulated, level), ".2f"))
    lines.append(f"  edge width q{EDGE_QUANTILE:.0f} (px)       " + cell(real.edge_width_px, ".3f")
                 + cell(simulated.edge_width_px, ".3f"))
    lines.append("  JPEG quality (0 = none)     " + cell(real.jpeg_quality, "d") + cell(simulated.jpeg_quality, "d"))
    lines.append("  metered luminance (median)  " + cell(float(np.median(real.luminance)), ".3f")
                 + cell(model.ae_target if model.exposure != "fixed" else None, ".3f"))
    lines.append(f"  fitted: noise_a {model.noise_a:.3g}, noise_b {model.noise_b:.3g}, defocus_radius_px "
                 f"{list(model.defocus_radius_px)}, jpeg_quality {list(model.jpeg_quality)}, ae_target "
                 f"{model.ae_target:.3f}")
    return "\n".join(lines)
