"""Sensor-like depth from exact rendered depth: a model of a consumer RGB-D camera.

:func:`apply_sensor` turns exact depth into what a structured-light (Kinect v1 class) or
time-of-flight (Kinect v2 class) camera reads, with a :class:`SensorModel`: edge dropout and
flying pixels at depth discontinuities, axial noise growing with depth, disparity
quantisation, blobs of holes and a working range, every draw from the generator passed in (same
seed, same bytes). :func:`noise_bound` bounds how far a surviving reading lies from the truth.
Depth is ``float32 (H, W)`` metres, ``0`` = no reading. The model step by step, the published
sources of the defaults and their fit to real frames: docs/datasets.md, "Sensor depth".
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.special

from kpgen.datasets.synth.holefill import validated_depth
from kpgen.errors import InputError
from kpgen.io import check_real, read_toml, table_toml

__all__ = [
    "KINDS",
    "SensorModel",
    "apply_sensor",
    "discontinuity_mask",
    "noise_bound",
    "noise_std",
    "quantization_step",
    "sensor_from_toml",
    "sensor_toml",
]

KINDS = ("structured_light", "time_of_flight", "perfect", "custom")

# Stands in for "no reading" in the window filters of the discontinuity test (metres).
_FAR = np.float32(1e6)
# Allowance for float32 rounding in noise_bound (metres): the float32 spacing is 1.2e-7 m at
# 1 m and 4.8e-7 m at 4 m, and a reading goes through a few rounded operations.
_ROUNDING_M = 1e-6
# Hole field: samples of the smoothed noise per hole diameter, and blur sigma per diameter
# (calibrated so that the mean equivalent diameter of the blobs is about hole_size_px at
# hole fractions of a few per cent).
_HOLE_SAMPLES = 3
_HOLE_BLUR_PER_SIZE = 1.8


# --------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class SensorModel:
    """Parameters of a depth sensor; the defaults are a Kinect-v1-class structured-light camera.

    Pixel-sized parameters refer to a depth image whose focal length is ``focal_px`` (640x480
    for the defaults); :func:`apply_sensor` scales them to another image when given its ``K``.
    Build presets with :meth:`structured_light`, :meth:`time_of_flight` and :meth:`perfect`
    (each takes field overrides), or change fields with ``dataclasses.replace``. Every field is
    checked on construction (``ValueError`` on a bad value).

    Attributes:
        kind: label of the preset the model came from, one of :data:`KINDS`. Only a label (for
            records and manifests): the behaviour follows the fields below.
        sigma_base_m: metres, ``>= 0``. Constant part of the axial noise std. Default 1.3 mm:
            fitted (``kpgen sensor fit``) to the robust std of real minus GT-rendered depth on
            the objects of LM-O frame 3 (Kinect, 2.7 mm at 0.95 m) and five YCB-Video frames
            (Xtion, 2.5 to 3.2 mm at 0.9 to 1.1 m), which also holds GT pose and mesh error.
        sigma_linear: metres per metre, ``>= 0``. Part of the std proportional to depth
            (time-of-flight). Default 0.
        sigma_quadratic: 1/metre, ``>= 0``. Part of the std proportional to depth squared
            (structured light; triangulation error grows with ``z**2``). Default 1.5e-3, so that
            with the base of 1.3 mm the std is 1.7 mm at 0.5 m, 2.8 mm at 1 m, 7.3 mm at
            2 m and 39 mm at 5 m (Khoshelham and Elberink 2012: about 4 cm at 5 m; Nguyen et
            al. 2012: 1.9 mm at 1 m, 6.1 mm at 2 m).
        noise_clip_sigma: standard deviations, ``> 0`` (``inf`` allowed). The Gaussian noise is
            clipped at this many standard deviations, which makes :func:`noise_bound` with
            ``k >= noise_clip_sigma`` a hard bound. Default 4 (lowers the std by 0.006 %).
        lateral_sigma_px: pixels, ``>= 0``. Std of a random displacement of each pixel's
            reading (rounded to whole pixels), making depth edges ragged. Default 0 (off);
            Nguyen et al. 2012 measured about 0.8 px on a Kinect v1. When on, readings near
            discontinuities may lie off their pixel's true surface (:attr:`bounded` is false).
        disparity_quantization: quantise disparity in steps of ``subpixel`` (structured light).
            Default true.
        baseline_m: metres, ``> 0``. Projector to IR camera baseline. Default 0.075 (Kinect v1).
        focal_px: pixels, ``> 0``. Focal length of the IR camera, used for the disparity, and
            the focal length the pixel-sized parameters refer to. Default 580 (Kinect v1 IR
            camera at 640x480).
        subpixel: pixels, ``> 0``. Disparity resolution. Default 1/8 (Kinect v1).
        edge_dropout: probability in ``[0, 1]`` that a reading at a depth discontinuity is
            dropped. Default 0.3 (the YCB-Video frames lose 42 % of the readings next to an
            edge, falling to 11 % at 6 px; the LM-O frame only 4 %: scenes vary).
        edge_threshold_m: metres, ``> 0``. Depth jump that makes a discontinuity. Default 0.02:
            larger than the depth change over two pixels of a surface slanted by 70 degrees at
            1.5 m (``2 * 1.5 * tan(70) / 580``, 14 mm), smaller than the step from an object to
            a surface a few centimetres behind it.
        edge_width_px: whole pixels, ``>= 0``. Half-width of the square window of the
            discontinuity test, i.e. how far from the step readings are affected. ``0`` turns
            edge effects off. Default 2.
        flying_pixels: probability in ``[0, 1]`` that a surviving reading at a discontinuity
            between two readings gets a depth drawn uniformly between the window's nearest and
            farthest reading (time-of-flight mixed pixels). Default 0. When on, :attr:`bounded`
            is false.
        hole_fraction: fraction in ``[0, 1]`` of the input's readings removed by random hole
            blobs (missing returns on dark, shiny or steep surfaces). Default 0.01 (the
            YCB-Video frames' objects miss 1.2 % of their interior readings, LM-O's none).
        hole_size_px: pixels, ``> 0``. Typical diameter of a hole blob: the smoothed noise
            that is thresholded has a correlation length proportional to it, calibrated so that
            at ``hole_fraction = 0.02`` the mean blob area is that of a disc of this diameter
            (about 0.8x at 0.5 %, 1.2x at 5 %; blobs vary in size and shape). Default 7 (the fit to the
            YCB-Video frames' interior holes, mean area 83 px at fx 1067, gives 7.3).
        min_depth_m: metres, ``>= 0``. Readings nearer than this become 0. Default 0.5 (what
            Kinect v1 units deliver in practice; the specified default-mode range starts at
            0.8 m, near mode at 0.4 m).
        max_depth_m: metres, ``> min_depth_m`` (``inf`` allowed). Readings farther than this
            become 0. Default 5.0 (Khoshelham and Elberink 2012: 0.5 to 5 m).
    """

    kind: str = "structured_light"
    sigma_base_m: float = 0.0013
    sigma_linear: float = 0.0
    sigma_quadratic: float = 0.0015
    noise_clip_sigma: float = 4.0
    lateral_sigma_px: float = 0.0
    disparity_quantization: bool = True
    baseline_m: float = 0.075
    focal_px: float = 580.0
    subpixel: float = 0.125
    edge_dropout: float = 0.3
    edge_threshold_m: float = 0.02
    edge_width_px: int = 2
    flying_pixels: float = 0.0
    hole_fraction: float = 0.01
    hole_size_px: float = 7.0
    min_depth_m: float = 0.5
    max_depth_m: float = 5.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        for name in ("sigma_base_m", "sigma_linear", "sigma_quadratic", "lateral_sigma_px"):
            check_real(name, getattr(self, name), low=0.0)
        for name in ("baseline_m", "focal_px", "subpixel", "edge_threshold_m", "hole_size_px"):
            check_real(name, getattr(self, name), low=0.0, low_open=True)
        check_real("noise_clip_sigma", self.noise_clip_sigma, low=0.0, low_open=True, inf=True)
        for name in ("edge_dropout", "flying_pixels", "hole_fraction"):
            check_real(name, getattr(self, name), low=0.0, high=1.0)
        if not isinstance(self.disparity_quantization, (bool, np.bool_)):
            raise ValueError(
                f"disparity_quantization must be a bool, got {self.disparity_quantization!r}"
            )
        width = self.edge_width_px
        if not (isinstance(width, numbers.Integral) and not isinstance(width, bool) and width >= 0):
            raise ValueError(f"edge_width_px must be a whole number >= 0, got {width!r}")
        check_real("min_depth_m", self.min_depth_m, low=0.0)
        check_real("max_depth_m", self.max_depth_m, low=0.0, low_open=True, inf=True)
        if not self.max_depth_m > self.min_depth_m:
            raise ValueError(
                f"max_depth_m ({self.max_depth_m}) must be greater than min_depth_m "
                f"({self.min_depth_m})"
            )

    # ----------------------------------------------------------------------- presets

    @classmethod
    def structured_light(cls, **overrides) -> SensorModel:
        """Kinect v1 / PrimeSense-class structured light at 640x480: the class defaults.

        Quadratic noise (2.9 mm at 1 m), disparity steps of 1/8 px (2.9 mm at 1 m), edge
        dropout (30 %), 1 % holes, range 0.5 to 5 m. ``overrides`` replace fields.
        """
        return cls(**{"kind": "structured_light", **overrides})

    @classmethod
    def time_of_flight(cls, **overrides) -> SensorModel:
        """Kinect v2 / Azure-Kinect-class time of flight, pixel sizes for a 640x480 image.

        Noise about linear in distance (2 mm at 1 m, 3 mm at 2 m; approximate), no disparity
        quantisation, a one-pixel edge band where readings are dropped (30 %) or become flying
        pixels (half of the rest), smaller and fewer holes (0.5 %, 6 px), range 0.5 to 4.5 m.
        ``overrides`` replace fields.
        """
        values = dict(
            kind="time_of_flight",
            sigma_base_m=0.001,
            sigma_linear=0.001,
            sigma_quadratic=0.0,
            disparity_quantization=False,
            edge_dropout=0.3,
            edge_threshold_m=0.02,
            edge_width_px=1,
            flying_pixels=0.5,
            hole_fraction=0.005,
            hole_size_px=6.0,
            min_depth_m=0.5,
            max_depth_m=4.5,
        )
        return cls(**{**values, **overrides})

    @classmethod
    def perfect(cls, **overrides) -> SensorModel:
        """The identity: no noise, no quantisation, no dropout, no holes, unlimited range."""
        values = dict(
            kind="perfect",
            sigma_base_m=0.0,
            sigma_linear=0.0,
            sigma_quadratic=0.0,
            lateral_sigma_px=0.0,
            disparity_quantization=False,
            edge_dropout=0.0,
            flying_pixels=0.0,
            hole_fraction=0.0,
            min_depth_m=0.0,
            max_depth_m=math.inf,
        )
        return cls(**{**values, **overrides})

    # ----------------------------------------------------------------------- properties

    @property
    def has_noise(self) -> bool:
        """Whether any axial noise is drawn (some sigma term is non-zero)."""
        return self.sigma_base_m > 0 or self.sigma_linear > 0 or self.sigma_quadratic > 0

    @property
    def bounded(self) -> bool:
        """Whether every surviving reading lies within ``noise_bound(truth, self,
        k=self.noise_clip_sigma)`` of its pixel's true depth: true unless lateral displacement
        or flying pixels are on (or the noise is not clipped), which move readings near
        discontinuities off their pixel's surface by design."""
        return (
            self.lateral_sigma_px == 0
            and self.flying_pixels == 0
            and (math.isfinite(self.noise_clip_sigma) or not self.has_noise)
        )


def sensor_toml(model: SensorModel) -> str:
    """Every field of ``model`` as a TOML ``[sensor]`` table (text), read back by `sensor_from_toml`."""
    return table_toml("sensor", model)


def sensor_from_toml(path) -> SensorModel:
    """The `SensorModel` of a TOML file's ``[sensor]`` table (or its top level when it has
    none, a ``[camera]`` table there left out; fields left out keep the structured-light
    defaults); `InputError` naming the file on an unreadable file, an unknown key or a bad
    value."""
    doc = read_toml(path, "sensor")
    table = doc["sensor"] if "sensor" in doc else {key: value for key, value in doc.items() if key != "camera"}
    known = {item.name for item in dataclasses.fields(SensorModel)}
    unknown = sorted(set(table) - known) if isinstance(table, dict) else None
    if unknown is None or unknown:
        raise InputError(f"[sensor] must be a table of SensorModel fields; unknown: {', '.join(unknown or ['?'])}",
                         path)
    try:
        return SensorModel(**table)
    except ValueError as error:
        raise InputError(f"bad sensor parameter: {error}", path) from None


# --------------------------------------------------------------------------- analytic model


def noise_std(z, model: SensorModel) -> np.ndarray:
    """Std of the axial noise (before clipping) at true depth ``z``.

    Args:
        z: array-like of depths, metres (any shape).
        model: the sensor.

    Returns:
        ``float64`` array of ``z``'s shape, metres:
        ``sigma_base_m + sigma_linear * z + sigma_quadratic * z**2``.
    """
    z = np.asarray(z, dtype=np.float64)
    return model.sigma_base_m + model.sigma_linear * z + model.sigma_quadratic * z * z


def quantization_step(z, model: SensorModel) -> np.ndarray:
    """Distance between neighbouring depth levels at depth ``z``.

    Args:
        z: array-like of depths, metres (any shape).
        model: the sensor.

    Returns:
        ``float64`` array of ``z``'s shape, metres: ``z**2 * subpixel / (focal_px *
        baseline_m)`` with disparity quantisation (to first order; the exact distance between
        the levels ``z1 > z2`` around ``z`` is ``z1 * z2 * subpixel / (focal_px *
        baseline_m)``), else 0.
    """
    z = np.asarray(z, dtype=np.float64)
    if not model.disparity_quantization:
        return np.zeros_like(z)
    return z * z * (model.subpixel / (model.focal_px * model.baseline_m))


def noise_bound(z, model: SensorModel, k: float = 4.0) -> np.ndarray:
    """Per-pixel bound on ``|reading - z|`` for a reading that survives at true depth ``z``.

    ``k * noise_std(z) + quantization_step(z) + 1e-6`` metres: ``k`` standard deviations of the
    noise, one quantisation step (rounding to the nearest level moves a reading by at most half
    the step at the noisy depth, which is below one step at ``z`` for any ``k`` of practical
    size), and 1 micrometre for float32 rounding.

    It is a hard bound when ``k >= model.noise_clip_sigma`` and ``model.bounded`` holds; with a
    smaller ``k`` it is exceeded by the Gaussian tail (for ``k = 3``, by about 0.3 % of the
    readings). Lateral displacement and flying pixels (``model.bounded`` false) move readings
    near discontinuities beyond it.

    Args:
        z: array-like of true depths, metres (any shape), e.g. the ``(H, W)`` rendered depth.
        model: the sensor.
        k: number of noise standard deviations, ``>= 0``.

    Returns:
        ``float64`` array of ``z``'s shape, metres.
    """
    check_real("k", k, low=0.0)
    return k * noise_std(z, model) + quantization_step(z, model) + _ROUNDING_M


def discontinuity_mask(depth: np.ndarray, threshold_m: float, width_px: int) -> np.ndarray:
    """Readings at a depth discontinuity.

    A reading is at a discontinuity when a pixel in the ``(2 width_px + 1)``-square window
    around it has no reading (``0``) or a depth differing from it by more than ``threshold_m``.
    Pixels outside the image do not count.

    Args:
        depth: ``(H, W) float32`` metres, ``0`` = no reading.
        threshold_m: metres, ``> 0``.
        width_px: whole pixels, ``>= 0`` (``0``: nothing is a discontinuity).

    Returns:
        ``(H, W) bool``, false where ``depth`` has no reading.
    """
    depth = validated_depth(depth)
    mask, _, _ = _discontinuities(depth, float(threshold_m), int(width_px), need_range=False)
    return mask


# --------------------------------------------------------------------------- the sensor


def apply_sensor(
    depth: np.ndarray,
    model: SensorModel,
    rng: int | np.random.Generator | np.random.SeedSequence,
    K: np.ndarray | None = None,
) -> np.ndarray:
    """Turn exact rendered depth into sensor-like depth.

    The steps and their order are those of docs/datasets.md, "Sensor depth": discontinuities (dropout,
    flying pixels; decided on the clean depth, after the optional lateral displacement), axial
    noise, disparity quantisation, holes, working range.

    Args:
        depth: ``(H, W)`` floating array, metres, ``0`` = no reading; finite and ``>= 0``. Not
            modified.
        model: the sensor.
        rng: a ``numpy.random.Generator`` (advanced by the draws) or a seed for
            ``numpy.random.default_rng``. Same seed (or Generator state) and inputs, same bytes.
        K: optional ``(3, 3)`` intrinsics of ``depth``. When given, the pixel-sized parameters
            (``lateral_sigma_px``, ``edge_width_px``, ``hole_size_px``) are scaled by
            ``K[0, 0] / model.focal_px``, so that the same sensor is simulated at another
            resolution; the disparity quantisation always uses the sensor's own ``focal_px``
            and ``baseline_m``.

    Returns:
        ``(H, W) float32`` metres, a new array. ``0`` wherever ``depth`` is ``0`` and where a
        reading was dropped; otherwise in ``[min_depth_m, max_depth_m]``. Never negative, never
        NaN. With :meth:`SensorModel.perfect` it equals ``depth`` (as float32).

    Raises:
        ValueError: on a non 2-D, empty, non floating, non finite or negative ``depth``, or a
            bad ``K``.
        TypeError: on a ``model`` that is not a :class:`SensorModel`, or ``rng=None`` (results
            must be reproducible: pass a seed).
    """
    clean = validated_depth(depth)
    if not isinstance(model, SensorModel):
        raise TypeError(f"model must be a SensorModel, got {type(model).__name__}")
    gen = _generator(rng)
    scale = _pixel_scale(K, model)
    valid = clean > 0

    out = clean.copy()
    if model.lateral_sigma_px > 0:
        out = _displace(out, valid, model.lateral_sigma_px * scale, gen)
    width = int(round(model.edge_width_px * scale))
    if width > 0 and (model.edge_dropout > 0 or model.flying_pixels > 0):
        _edge_effects(out, clean, model, width, gen)
    if model.has_noise:
        _add_noise(out, model, gen)
    if model.disparity_quantization:
        _quantize(out, model)
    if model.hole_fraction > 0:
        holes = _hole_mask(valid, model.hole_fraction, model.hole_size_px * scale, gen)
        out[holes] = 0
    _clip_range(out, model.min_depth_m, model.max_depth_m)
    return out


# --------------------------------------------------------------------------- validation


def _generator(rng) -> np.random.Generator:
    """A Generator from a Generator (returned as is), a seed or a SeedSequence."""
    if rng is None:
        raise TypeError("rng must be a seed or a numpy.random.Generator, not None")
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, bool) or not isinstance(rng, (numbers.Integral, np.random.SeedSequence)):
        raise TypeError(f"rng must be a seed or a numpy.random.Generator, got {rng!r}")
    return np.random.default_rng(rng)


def _pixel_scale(K, model: SensorModel) -> float:
    """``K[0, 0] / model.focal_px`` (1 without ``K``): image pixels per sensor pixel."""
    if K is None:
        return 1.0
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or not K[0, 0] > 0:
        raise ValueError(f"K must be a finite (3, 3) intrinsics matrix with fx > 0, got {K!r}")
    return float(K[0, 0]) / model.focal_px


# --------------------------------------------------------------------------- the steps
# Each takes and (where it says so) modifies in place (H, W) float32 metres, 0 = no reading.


def _displace(depth: np.ndarray, valid: np.ndarray, sigma_px: float, gen) -> np.ndarray:
    """``(H, W) float32``: each reading replaced by that of a pixel displaced by a rounded
    Gaussian offset of std ``sigma_px`` in x and in y (clamped to the image); no reading stays
    no reading."""
    h, w = depth.shape
    table = _offset_table(float(sigma_px))
    draws = gen.integers(0, table.size, size=(2, h, w), dtype=np.uint16)
    map_x = table[draws[0]]
    map_x += np.arange(w, dtype=np.float32)[None, :]
    map_y = table[draws[1]]
    map_y += np.arange(h, dtype=np.float32)[:, None]
    moved = cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    moved[~valid] = 0
    return moved


@functools.lru_cache(maxsize=16)
def _offset_table(sigma_px: float) -> np.ndarray:
    """``(65536,) float32`` whole-pixel offsets ``rint(sigma_px * Phi^-1((i + 0.5) / 65536))``.

    Indexing it with uniform ``uint16`` draws samples a rounded Gaussian of std ``sigma_px``
    (inverse-CDF sampling at 2**-16 resolution, so the tails beyond 4.3 std are cut): three
    times faster than drawing normals. Read-only, shared between calls.
    """
    p = (np.arange(1 << 16, dtype=np.float64) + 0.5) / (1 << 16)
    table = np.rint(sigma_px * scipy.special.ndtri(p)).astype(np.float32)
    table.flags.writeable = False
    return table


def _discontinuities(depth: np.ndarray, threshold: float, width: int, need_range: bool):
    """Discontinuity mask of clean ``depth`` and, if ``need_range``, the window's nearest and
    farthest readings.

    Returns:
        ``(mask, near, far)``: ``(H, W) bool``, and ``(H, W) float32`` metres or ``None``.
    """
    if width <= 0:
        return np.zeros(depth.shape, bool), None, None
    kernel = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
    empty_far = np.where(depth > 0, depth, _FAR)
    # Square max / min filters (OpenCV's border for dilate / erode is neutral).
    highest = cv2.dilate(empty_far, kernel)  # _FAR where a pixel of the window has no reading
    nearest = cv2.erode(empty_far, kernel)  # nearest reading of the window
    thr = np.float32(threshold)
    mask = (depth > 0) & ((highest - depth > thr) | (depth - nearest > thr))
    farthest = cv2.dilate(depth, kernel) if need_range else None  # farthest reading
    return mask, nearest, farthest


def _edge_effects(out, clean, model: SensorModel, width: int, gen) -> None:
    """Drop readings at discontinuities of ``clean`` with probability ``edge_dropout`` and turn
    survivors into flying pixels with probability ``flying_pixels``; modifies ``out``."""
    need_range = model.flying_pixels > 0
    mask, nearest, farthest = _discontinuities(
        clean, model.edge_threshold_m, width, need_range=need_range
    )
    idx = np.flatnonzero(mask)
    draws = gen.random((2, idx.size))
    flat = out.reshape(-1)
    dropped = draws[0] < model.edge_dropout
    if need_range:
        lo, hi = nearest.reshape(-1)[idx], farthest.reshape(-1)[idx]
        flying = ~dropped & (draws[1] < model.flying_pixels) & (hi - lo > model.edge_threshold_m)
        # draws[1] / p is uniform on [0, 1) given draws[1] < p: reuse it for the depth.
        frac = (draws[1][flying] / model.flying_pixels).astype(np.float32)
        flat[idx[flying]] = lo[flying] + frac * (hi[flying] - lo[flying])
    flat[idx[dropped]] = 0


def _add_noise(out: np.ndarray, model: SensorModel, gen) -> None:
    """Add clipped Gaussian axial noise of std ``noise_std(out)`` to the readings of ``out``."""
    noise = gen.standard_normal(out.shape, dtype=np.float32)
    clip = model.noise_clip_sigma
    if math.isfinite(clip):
        np.clip(noise, -clip, clip, out=noise)
    sigma = out * np.float32(model.sigma_quadratic)
    sigma += np.float32(model.sigma_linear)
    sigma *= out
    sigma += np.float32(model.sigma_base_m)
    sigma *= out > 0  # no reading stays no reading
    noise *= sigma
    out += noise


def _quantize(out: np.ndarray, model: SensorModel) -> None:
    """Round the disparity of every reading of ``out`` to a multiple of ``subpixel``; a
    reading whose disparity rounds to 0 (or that is not positive) becomes 0. In place."""
    steps = np.float32(model.focal_px * model.baseline_m / model.subpixel)  # f b / q
    positive = out > 0
    levels = np.zeros_like(out)
    np.divide(steps, out, out=levels, where=positive)  # disparity in steps of subpixel
    np.rint(levels, out=levels)
    quantized = np.zeros_like(out)
    np.divide(steps, levels, out=quantized, where=levels > 0)
    out[...] = quantized


def _hole_mask(valid: np.ndarray, fraction: float, size_px: float, gen) -> np.ndarray:
    """``(H, W) bool``: blobs covering ``round(fraction * valid.sum())`` of the ``valid``
    pixels: the largest values of Gaussian noise smoothed in proportion to ``size_px``."""
    h, w = valid.shape
    # Smooth at a reduced resolution (about 3 samples per blob diameter) and upsample
    # bilinearly: cheap, and the field is smooth at the scale of a pixel either way.
    factor = max(1, int(size_px // _HOLE_SAMPLES))
    small = gen.standard_normal((-(-h // factor) + 1, -(-w // factor) + 1), dtype=np.float32)
    sigma = size_px / (_HOLE_BLUR_PER_SIZE * factor)
    field = cv2.GaussianBlur(small, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    if factor > 1:
        size = (field.shape[1] * factor, field.shape[0] * factor)
        field = cv2.resize(field, size, interpolation=cv2.INTER_LINEAR)
    field = np.ascontiguousarray(field[:h, :w])
    n_valid = int(np.count_nonzero(valid))
    n_holes = int(round(fraction * n_valid))
    if n_holes == 0:
        return np.zeros((h, w), bool)
    if n_holes >= n_valid:
        return valid.copy()
    # The n_holes largest field values among the valid pixels (ties have probability ~0).
    ranked = np.where(valid, field, -np.inf).reshape(-1)
    kth = ranked.size - n_holes
    threshold = np.partition(ranked, kth)[kth]
    return valid & (field >= threshold)


def _clip_range(out: np.ndarray, min_depth: float, max_depth: float) -> None:
    """Set readings outside ``[min_depth, max_depth]`` (and any non-positive value) to 0."""
    keep = out >= np.float32(min_depth)
    keep &= out > 0
    if math.isfinite(max_depth):
        keep &= out <= np.float32(max_depth)
    out[~keep] = 0
