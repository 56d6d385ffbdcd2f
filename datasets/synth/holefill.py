"""Depth completion with classical image processing (IP-Basic, Ku et al., CRV 2018), as
published and as adapted: :func:`fill_depth` with one of `METHODS`.

``"ffb6d"`` (the default) is the YCB-Video variant that FFB6D's loaders run, ``"multiscale"``
and ``"fast"`` the KITTI originals, all with the published code's quirks; the ``-scaled``
methods are kpgen's earlier adaptation. The pipelines, their constants and the quirks kept:
docs/datasets.md, "Hole filling". Depth is ``float32 (H, W)`` metres, ``0`` = no reading.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from kpgen.errors import InputError

__all__ = ["fill_depth", "METHODS", "DEFAULT_METHOD", "BLURS", "IPBasicConstants", "KITTI", "YCB"]

DEFAULT_METHOD = "ffb6d"  # what the jobs store as depth_filled unless told otherwise
BLURS = ("bilateral", "gaussian")


@dataclass(frozen=True)
class IPBasicConstants:
    """The depth constants of one published variant of IP-Basic, metres.

    ``threshold``: values ``<= threshold`` (input or inverted) count as empty (the published
    code also calls values ``< threshold`` empty when filling, so exactly ``threshold`` is
    neither); ``near_max`` / ``medium_max``: near readings are ``<= near_max``, medium ones
    ``<= medium_max``, far ones beyond.
    """

    threshold: float
    near_max: float
    medium_max: float


KITTI = IPBasicConstants(threshold=0.1, near_max=15.0, medium_max=30.0)  # depth_map_utils.py
YCB = IPBasicConstants(threshold=0.01, near_max=1.0, medium_max=2.0)  # depth_map_utils_ycb.py

# Kernels (uint8 structuring elements), as in the paper.
FULL_5 = np.ones((5, 5), np.uint8)
FULL_7 = np.ones((7, 7), np.uint8)
FULL_9 = np.ones((9, 9), np.uint8)
FULL_31 = np.ones((31, 31), np.uint8)


def _cross(size: int) -> np.ndarray:
    """``(size, size) uint8`` cross-shaped structuring element."""
    return cv2.getStructuringElement(cv2.MORPH_CROSS, (size, size))


def _diamond(size: int) -> np.ndarray:
    """``(size, size) uint8`` diamond (L1 ball) structuring element."""
    r = size // 2
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return (np.abs(x) + np.abs(y) <= r).astype(np.uint8)


CROSS_3, CROSS_5, CROSS_7 = _cross(3), _cross(5), _cross(7)
DIAMOND_5 = _diamond(5)

BLUR_SIZE = 5  # pixels; median, Gaussian and bilateral windows of every method
SIGMA_SPACE = 2.0  # pixels, bilateral
SIGMA_COLOR_MULTISCALE = 0.5  # inverted metres, the multi-scale pipeline's bilateral blur
SIGMA_COLOR_FAST = 1.5  # inverted metres, the fast pipeline's bilateral blur
LARGE_FILL_STEPS = 6  # masked 5x5 dilations of the multi-scale pipeline

# Scaled methods: the paper's constants are metres at its 100 m inversion; scaled by max_depth/100.
_PAPER_MAX_DEPTH = 100.0
_PAPER_BUFFER = 20.0  # paper: 80 m of data inverted at 100 m


# --------------------------------------------------------------------------- public API


def fill_depth(
    depth: np.ndarray,
    method: str = DEFAULT_METHOD,
    max_depth: float = 3.0,
    extrapolate: bool = False,
    blur: str = "bilateral",
) -> np.ndarray:
    """Fill the holes of a depth image with IP-Basic.

    Args:
        depth: ``(H, W)`` floating array, metres, ``0`` = no reading. Every value must be finite
            and ``>= 0``. The input is not modified.
        method: one of `METHODS` (docs/datasets.md, "Hole filling"); default ``"ffb6d"``, what FFB6D
            computes on YCB-Video.
        max_depth: metres, ``> 0``: the inversion depth (FFB6D's 3.0 by default, also for the
            KITTI methods, whose published default is 100). Literal methods treat readings
            ``>= max_depth - threshold`` as the published code does (docs/datasets.md, "Hole filling"); scaled
            methods keep readings ``> max_depth`` exactly and fill from nearer ones only.
        extrapolate: extend the topmost value of each column up to the top of the image.
            Without it the multi-scale methods leave the pixels above it empty.
        blur: ``"bilateral"`` (default, edge preserving) or ``"gaussian"`` for the final blur.

    Returns:
        ``(H, W) float32`` metres, ``0`` where no value could be filled; never negative, never
        NaN. Valid readings move slightly (median, bilateral or Gaussian smoothing and the
        dilations that grow foreground over background at edges).

    Raises:
        ValueError: on a non 2-D, empty, non floating, non finite or negative ``depth``, a
            non positive ``max_depth``, or an unknown ``method`` / ``blur``.
    """
    depth = validated_depth(depth)
    _check_options(method, max_depth, blur)
    pipeline, constants = _METHOD_TABLE[method]
    return pipeline(depth, constants, float(max_depth), bool(extrapolate), blur)


def fill_depth_png(raw: np.ndarray, depth_scale: float = 1.0, method: str = DEFAULT_METHOD, blur: str = "bilateral",
                   max_depth: float = 3.0, extrapolate: bool = False, source=None) -> tuple:
    """`fill_depth` of a uint16 depth image ``raw`` (H,W) of ``depth_scale`` millimetres per unit
    (BOP's depth_scale): (the filled image, uint16 of the same scale; the number of readings
    beyond ``max_depth``). `InputError` naming ``source`` when ``raw`` is no such image."""
    if raw.ndim != 2 or raw.dtype != np.uint16:
        channels = 1 if raw.ndim == 2 else raw.shape[2]
        raise InputError(f"not a depth image: expected one channel of uint16 (a 16-bit grey PNG), got "
                         f"{channels} channel{'s' if channels > 1 else ''} of {raw.dtype} ({raw.shape[1]}x"
                         f"{raw.shape[0]})", source)
    depth_m = raw.astype(np.float32) * depth_scale / 1000.0
    far = int(np.count_nonzero(depth_m > max_depth))
    filled = fill_depth(depth_m, method=method, max_depth=max_depth, extrapolate=extrapolate, blur=blur)
    return np.clip(np.rint(filled * 1000.0 / depth_scale), 0, 65535).astype(np.uint16), far


# --------------------------------------------------------------------------- validation


def validated_depth(depth: np.ndarray) -> np.ndarray:
    """Check ``depth`` and return it as a C-contiguous ``(H, W) float32`` array (metres);
    ValueError naming the problem otherwise."""
    arr = np.asarray(depth)
    if arr.ndim != 2:
        raise ValueError(f"depth must be a 2-D (H, W) array, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"depth must not be empty, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(
            f"depth must be a floating array in metres, got dtype {arr.dtype} "
            "(convert uint16 millimetres with depth.astype(np.float32) / 1000)"
        )
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        raise ValueError("depth must be finite (0 marks a hole, not NaN or inf)")
    if (arr < 0).any():
        raise ValueError("depth must be >= 0 (0 marks a hole)")
    return arr


def _check_options(method: str, max_depth: float, blur: str) -> None:
    """Raise ValueError on an unknown method or blur, or a non positive max_depth."""
    if method not in _METHOD_TABLE:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if blur not in BLURS:
        raise ValueError(f"blur must be one of {BLURS}, got {blur!r}")
    is_number = isinstance(max_depth, numbers.Real) and not isinstance(max_depth, bool)
    if not (is_number and np.isfinite(max_depth) and max_depth > 0):
        raise ValueError(f"max_depth must be a positive finite number of metres, got {max_depth!r}")


# --------------------------------------------------------------------------- shared helpers


def _top_rows(filled: np.ndarray, empty_column_row: int) -> np.ndarray:
    """``(W,) int``: row of each column's topmost True of ``filled (H, W) bool``;
    ``empty_column_row`` for columns without any."""
    top = np.argmax(filled, axis=0)
    top[~filled.any(axis=0)] = empty_column_row
    return top


def _at_or_below(top: np.ndarray, height: int) -> np.ndarray:
    """``(H, W) bool``: True at rows ``>= top[column]``."""
    return np.arange(height)[:, None] >= top[None, :]


def _extend_top(image: np.ndarray, top: np.ndarray) -> np.ndarray:
    """Copy of ``image (H, W)`` with ``image[top[c], c]`` copied into the rows above ``top[c]``
    of each column ``c`` (``top[c] = 0``: nothing to copy)."""
    height, width = image.shape
    top_value = image[np.minimum(top, height - 1), np.arange(width)]
    return np.where(_at_or_below(top, height), image, top_value[None, :])


# --------------------------------------------------------------------------- literal methods
# On inverted depth as the published code leaves it: float32 (H, W), values <= threshold empty
# (0, small remainders, negative numbers from readings beyond max_depth).


def _published_invert(depth: np.ndarray, max_depth: float, threshold: float) -> np.ndarray:
    """``max_depth - v`` where ``v > threshold``, ``v`` elsewhere (both ways of the inversion)."""
    return np.where(depth > threshold, np.float32(max_depth) - depth, depth)


def _published_output(inverted: np.ndarray, max_depth: float, threshold: float) -> np.ndarray:
    """Depth in metres from the last inverted image; negative numbers (readings beyond
    ``max_depth`` that nothing overwrote) become 0."""
    return np.maximum(_published_invert(inverted, max_depth, threshold), 0).astype(np.float32)


def _fill_where(image: np.ndarray, where: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """``image`` with the pixels of ``where`` replaced by its dilation with ``kernel``."""
    return np.where(where, cv2.dilate(image, kernel), image)


def _dilate_by_range(inverted: np.ndarray, depth: np.ndarray, k: IPBasicConstants) -> np.ndarray:
    """Far, medium and near readings (binned on the input ``depth``) dilated with 3x3, 5x5 and
    7x7 crosses; each dilation holding a value (``> threshold``) overwrites the farther ones,
    pixels that none reaches keep their inverted value."""
    t = k.threshold
    near = (depth > t) & (depth <= k.near_max)
    medium = (depth > k.near_max) & (depth <= k.medium_max)
    far = depth > k.medium_max
    out = inverted.copy()
    for mask, kernel in ((far, CROSS_3), (medium, CROSS_5), (near, CROSS_7)):
        dilated = cv2.dilate(inverted * mask, kernel)
        np.copyto(out, dilated, where=dilated > t)
    return out


def _published_multiscale(depth, k: IPBasicConstants, max_depth, extrapolate, blur):
    """IP-Basic's ``fill_in_multiscale`` with constants ``k``; metres in, metres out."""
    t = k.threshold
    out = _dilate_by_range(_published_invert(depth, max_depth, t), depth, k)
    out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, FULL_5)
    out = np.where(out > t, cv2.medianBlur(out, BLUR_SIZE), out)

    below_top = _at_or_below(_top_rows(out > t, 0), out.shape[0])
    out = _fill_where(out, (out <= t) & below_top, FULL_9)
    top = _top_rows(out > t, 0)
    if extrapolate:
        out, allowed = _extend_top(out, top), np.ones(out.shape, bool)
    else:
        allowed = _at_or_below(top, out.shape[0])
    for _ in range(LARGE_FILL_STEPS):
        out = _fill_where(out, (out < t) & allowed, FULL_5)

    smooth = (out > t) & allowed
    out = np.where(smooth, cv2.medianBlur(out, BLUR_SIZE), out)
    if blur == "gaussian":
        blurred = cv2.GaussianBlur(out, (BLUR_SIZE, BLUR_SIZE), 0)
        smooth = (out > t) & allowed
    else:
        blurred = cv2.bilateralFilter(out, BLUR_SIZE, SIGMA_COLOR_MULTISCALE, SIGMA_SPACE)
    return _published_output(np.where(smooth, blurred, out), max_depth, t)


def _published_fast(depth, k: IPBasicConstants, max_depth, extrapolate, blur):
    """IP-Basic's ``fill_in_fast`` (threshold of ``k``); metres in, metres out."""
    t = k.threshold
    out = cv2.dilate(_published_invert(depth, max_depth, t), DIAMOND_5)
    out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, FULL_5)
    out = _fill_where(out, out < t, FULL_7)
    if extrapolate:
        out = _extend_top(out, _top_rows(out > t, 0))
        out = _fill_where(out, out < t, FULL_31)
    out = cv2.medianBlur(out, BLUR_SIZE)
    if blur == "gaussian":
        out = np.where(out > t, cv2.GaussianBlur(out, (BLUR_SIZE, BLUR_SIZE), 0), out)
    else:
        out = cv2.bilateralFilter(out, BLUR_SIZE, SIGMA_COLOR_FAST, SIGMA_SPACE)
    return _published_output(out, max_depth, t)


# --------------------------------------------------------------------------- scaled methods
# On inverted depth, (H, W) float32, exactly 0 = empty. Masks are uint8 0/1 (OpenCV's masked
# copies are much faster than numpy's boolean ones; and cv2.compare is avoided: the bindings
# take a 1x1 array for a scalar).


def _scaled_invert(depth: np.ndarray, far: np.ndarray, offset: float) -> np.ndarray:
    """``(H, W) float32``: ``offset - depth`` at readings ``<= max_depth``, ``0`` elsewhere;
    readings (``>= offset - max_depth > 0``) are thus apart from holes (exactly ``0``)."""
    inverted = offset - depth
    inverted *= (depth > 0) & ~far
    return inverted


def _scaled_uninvert(inverted: np.ndarray, offset: float, max_depth: float) -> np.ndarray:
    """``(H, W) float32`` metres in ``[0, max_depth]`` from inverted depth; empty stays ``0``."""
    out = offset - inverted
    out *= inverted > 0
    # Every value is a max, median or convex combination of readings <= max_depth; the clip
    # only guards against rounding.
    cv2.threshold(out, max_depth, 0, cv2.THRESH_TRUNC, dst=out)
    cv2.threshold(out, 0, 0, cv2.THRESH_TOZERO, dst=out)
    return out


def _filled(inverted: np.ndarray) -> np.ndarray:
    """``(H, W) uint8`` mask, 1 at pixels holding a value (empty pixels are exactly 0)."""
    return (inverted > 0).view(np.uint8)


def _fill_empty(inverted: np.ndarray, kernel: np.ndarray, allowed: np.ndarray | None = None):
    """Fill empty pixels (only those in the uint8 mask ``allowed``, if given) with the
    dilation by ``kernel``; pixels holding a value keep it."""
    empty = (inverted <= 0).view(np.uint8)
    if allowed is not None:
        empty = empty & allowed
    return cv2.copyTo(cv2.dilate(inverted, kernel), empty, inverted.copy())


def _close(inverted: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Morphological closing: fills small holes; never empties a pixel (closing is extensive)."""
    return cv2.morphologyEx(inverted, cv2.MORPH_CLOSE, kernel)


def _median(inverted: np.ndarray) -> np.ndarray:
    """5x5 median at pixels whose whole window holds values; others unchanged (a plain median
    next to a large hole would pull values towards 0, empty, or empty them)."""
    inner = cv2.erode(_filled(inverted), np.ones((BLUR_SIZE, BLUR_SIZE), np.uint8))
    return cv2.copyTo(cv2.medianBlur(inverted, BLUR_SIZE), inner, inverted.copy())


def _gaussian(inverted: np.ndarray) -> np.ndarray:
    """5x5 Gaussian blur over filled pixels only (normalised convolution); empty stays 0."""
    size = (BLUR_SIZE, BLUR_SIZE)
    weight = cv2.GaussianBlur(cv2.threshold(inverted, 0, 1, cv2.THRESH_BINARY)[1], size, 0)
    blurred = cv2.divide(cv2.GaussianBlur(inverted, size, 0), weight)  # NaN where weight 0
    return cv2.copyTo(blurred, _filled(inverted), inverted.copy())


def _bilateral(inverted: np.ndarray, sigma_color: float) -> np.ndarray:
    """5x5 bilateral blur at filled pixels; empty stays 0 (empty neighbours lie at least the
    inversion buffer, many ``sigma_color``, away from any value: their weight vanishes)."""
    blurred = cv2.bilateralFilter(inverted, BLUR_SIZE, sigma_color, SIGMA_SPACE)
    return cv2.copyTo(blurred, _filled(inverted), inverted.copy())


def _final_blur(inverted: np.ndarray, blur: str, scale: float) -> np.ndarray:
    """Median, then Gaussian or bilateral blur (the last step before inverting back)."""
    inverted = _median(inverted)
    if blur == "gaussian":
        return _gaussian(inverted)
    return _bilateral(inverted, SIGMA_COLOR_FAST * scale)


def _below_top(inverted: np.ndarray) -> np.ndarray:
    """``(H, W) uint8`` mask, 1 at or below the topmost value of the pixel's column (columns
    without values: nowhere)."""
    top = _top_rows(inverted > 0, inverted.shape[0])
    return _at_or_below(top, inverted.shape[0]).view(np.uint8)


def _scaled_extend_top(inverted: np.ndarray) -> np.ndarray:
    """Copy each column's topmost value up to row 0; columns without values stay empty."""
    return _extend_top(inverted, _top_rows(inverted > 0, 0))


def _scaled_dilate_by_range(inverted, near_limit: float, medium_limit: float) -> np.ndarray:
    """Dilate far, medium and near readings separately (3, 5 and 7 px crosses); near readings
    are ``> near_limit``, medium ones ``> medium_limit`` (inverted values). Where the dilations
    overlap the nearer range wins, which, the ranges being ordered in value, is the maximum."""
    far = cv2.threshold(inverted, medium_limit, 0, cv2.THRESH_TOZERO_INV)[1]
    medium = cv2.threshold(inverted, near_limit, 0, cv2.THRESH_TOZERO_INV)[1]
    medium = cv2.threshold(medium, medium_limit, 0, cv2.THRESH_TOZERO)[1]
    near = cv2.threshold(inverted, near_limit, 0, cv2.THRESH_TOZERO)[1]
    out = cv2.max(cv2.dilate(far, CROSS_3), cv2.dilate(medium, CROSS_5))
    return cv2.max(out, cv2.dilate(near, CROSS_7))


def _scaled(pipeline: Callable) -> Callable:
    """A scaled method from its pipeline on inverted depth: inversion at ``max_depth`` plus a
    buffer, readings beyond ``max_depth`` excluded and written back unchanged."""

    def method(depth, k: IPBasicConstants, max_depth, extrapolate, blur):
        scale = max_depth / _PAPER_MAX_DEPTH
        offset = max_depth + _PAPER_BUFFER * scale
        far = depth > max_depth
        inverted = pipeline(_scaled_invert(depth, far, offset), k, offset, scale, extrapolate, blur)
        return cv2.copyTo(depth, far.view(np.uint8), _scaled_uninvert(inverted, offset, max_depth))

    return method


def _scaled_fast(inverted, k, offset, scale, extrapolate, blur) -> np.ndarray:
    """The scaled fast pipeline on inverted depth ``(H, W) float32`` (0 = empty)."""
    out = cv2.dilate(inverted, DIAMOND_5)
    out = _close(out, FULL_5)
    out = _fill_empty(out, FULL_7)
    if extrapolate:
        out = _scaled_extend_top(out)
    out = _fill_empty(out, FULL_31)
    return _final_blur(out, blur, scale)


def _scaled_multiscale(inverted, k, offset, scale, extrapolate, blur) -> np.ndarray:
    """The scaled multi-scale pipeline on inverted depth ``(H, W) float32`` (0 = empty)."""
    near_limit, medium_limit = offset - k.near_max * scale, offset - k.medium_max * scale
    out = _scaled_dilate_by_range(inverted, near_limit, medium_limit)
    out = _close(out, FULL_5)
    out = _median(out)
    out = _bilateral(out, SIGMA_COLOR_MULTISCALE * scale)
    out = _fill_empty(out, FULL_9)
    if extrapolate:
        out = _scaled_extend_top(out)
        return _final_blur(_fill_empty(out, FULL_31), blur, scale)
    # Without extrapolation the region above each column's topmost value stays empty: the
    # large-hole fill may not grow into it, and the blurs never fill an empty pixel.
    return _final_blur(_fill_empty(out, FULL_31, _below_top(out)), blur, scale)


# --------------------------------------------------------------------------- the methods

_METHOD_TABLE = {  # name: (pipeline(depth, constants, max_depth, extrapolate, blur), constants)
    "ffb6d": (_published_multiscale, YCB),
    "multiscale": (_published_multiscale, KITTI),
    "fast": (_published_fast, KITTI),
    "multiscale-scaled": (_scaled(_scaled_multiscale), KITTI),
    "fast-scaled": (_scaled(_scaled_fast), KITTI),
}
METHODS = tuple(_METHOD_TABLE)
