"""Photographic colour from rendered colour: a model of a consumer RGB camera.

:func:`apply_camera` turns a rendered image into what a Kinect-class colour camera delivers,
with a :class:`CameraModel`. The input's sRGB curve is undone, and in linear light (the
camera's order): defocus and motion blur (optics, exposure time), vignetting (lens), exposure
(fixed or metered), the RGGB colour filter mosaic, Poisson-Gaussian noise on the raw signal,
clipping at saturation, demosaicing and a wrong white balance (the image processor); then the
sRGB encoding with an optional extra tone gamma, 8-bit rounding and JPEG compression. Images
are ``(H, W, 3) uint8`` RGB. Every draw comes from the generator passed in (same seed, same
bytes); :func:`draw_camera` makes the per-image draws. The fit of the defaults to real frames:
`kpgen.datasets.analysis.camera_fit`.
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

from kpgen.degrade import jpeg_roundtrip
from kpgen.errors import InputError
from kpgen.io import check_real, read_toml, table_toml
from kpgen.render.environment import srgb_decode, srgb_encode

__all__ = [
    "BAYER",
    "DEFOCUS_KERNELS",
    "EXPOSURES",
    "KINDS",
    "LUMA",
    "CameraDraw",
    "CameraModel",
    "apply_camera",
    "camera_from_toml",
    "camera_model",
    "camera_toml",
    "disk_kernel",
    "draw_camera",
    "exposure_gain",
    "gaussian_kernel",
    "line_kernel",
    "metered_luminance",
    "vignette",
]

KINDS = ("kinect", "ideal", "custom")
EXPOSURES = ("fixed", "mean", "percentile")
DEFOCUS_KERNELS = ("gaussian", "disk")
BAYER = ("off", "bilinear", "edge_aware")
# Rec. 709 / sRGB luminance weights of linear R, G, B.
LUMA = (0.2126, 0.7152, 0.0722)

# OpenCV names a Bayer layout by the second and third pixels of its second row: its "BG"
# codes read the RGGB mosaic.
_DEMOSAIC = {"bilinear": cv2.COLOR_BayerBG2RGB, "edge_aware": cv2.COLOR_BayerBG2RGB_EA}
# Linear light between the integer stages (demosaicing, encoding) is carried in 16 bits: an
# error below 0.03 of an 8-bit sRGB level, so encoding a decoded level returns it exactly.
_LEVELS = 65535
_GAUSS_TRUNCATE = 4.0  # Gaussian kernels reach this many sigma (99.99 % of the weight)
_SUBSAMPLES = 8  # per pixel and axis: disk coverage and line samples of the blur kernels
_BORDER = cv2.BORDER_REFLECT_101
_MAX_RADIUS_PX = 20.0
_MAX_LENGTH_PX = 50.0


# --------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class CameraModel:
    """Parameters of a colour camera; the defaults are :meth:`kinect`, fitted to real frames.

    Pixel sizes refer to the image given to :func:`apply_camera`. Ranges are ``(low, high)``
    pairs, one value drawn uniformly per image (:func:`draw_camera`). Linear light is the
    sRGB-decoded signal, ``1`` = the sensor's saturation. Build presets with :meth:`kinect` and
    :meth:`ideal` (each takes field overrides), or change fields with ``dataclasses.replace``;
    every field is checked on construction (``ValueError`` naming the field).

    Attributes:
        kind: label of the preset the model came from, one of :data:`KINDS` (records only).
        exposure: one of :data:`EXPOSURES`. ``"fixed"``: the linear signal is scaled by
            ``2 ** exposure_ev``. ``"mean"`` / ``"percentile"``: auto-exposure, the gain that
            brings the mean (or the ``ae_percentile`` percentile) of the linear luminance
            (:data:`LUMA`) after the optics to ``ae_target``, within ``ae_limit_ev``, then
            ``exposure_ev`` as exposure compensation.
        exposure_ev: stops (EV), finite. Fixed exposure, or the compensation on top of the
            metered one.
        exposure_spread_ev: stops, ``>= 0``. Std of a Gaussian EV offset drawn per image (an
            auto-exposure that settles imperfectly).
        ae_target: linear luminance in ``(0, 1]`` the metered statistic is brought to.
        ae_percentile: percent in ``(0, 100]``, the statistic of ``"percentile"`` metering
            (measured on every second pixel of every second row).
        ae_limit_ev: stops, ``>= 0``. Largest metered correction either way (a black image
            gets ``+ae_limit_ev``).
        white_balance_spread: ``>= 0``. Std of the natural log of the R and B gains of a wrong
            white balance (G keeps gain 1), drawn per image: 0.1 gives R/G errors of about
            10 %.
        vignetting: fraction in ``[0, 1)`` of the light lost at the image corners. The falloff
            is the cos^4 law, ``(1 + rho**2 tan(phi)**2) ** -2`` at ``rho`` = distance from the
            centre over the distance to the corners, with ``phi`` the field angle at which
            ``cos(phi)**4 = 1 - vignetting``.
        defocus_kernel: one of :data:`DEFOCUS_KERNELS`: a Gaussian of std ``r`` (the drawn
            radius), or a uniform disk of radius ``r`` integrated over each pixel's area; second
            moment per axis ``r**2``, or ``r**2 / 4 + 1 / 12``.
        defocus_radius_px: range of the defocus radius, pixels, ``0 <= low <= high <= 20``.
        motion_length_px: range of the length of a straight motion-blur path, pixels,
            ``0 <= low <= high <= 50``, centred on each pixel, at an angle drawn uniformly.
        noise_a: ``>= 0``. Poisson (shot noise) part: the variance of the raw linear signal
            ``I`` is ``noise_a * I + noise_b`` (Gaussian, per pixel and per channel of the
            mosaic, before demosaicing).
        noise_b: ``>= 0``. Signal-independent (read noise) variance, linear units squared.
        bayer: one of :data:`BAYER`. ``"off"``: three channels per pixel. Otherwise one RGGB
            mosaic sample per pixel, demosaiced by OpenCV's bilinear or edge-aware method.
        tone_gamma: ``0.2 .. 5``. Extra tone curve: the output is ``srgb(I ** (1 /
            tone_gamma))``; 1 = plain sRGB, above 1 lifts the mid tones.
        jpeg_quality: range of the JPEG quality (OpenCV / libjpeg, 4:2:0), whole numbers
            ``1 <= low <= high <= 100``, or ``(0, 0)``: no JPEG.
    """

    kind: str = "kinect"
    exposure: str = "mean"
    exposure_ev: float = 0.0
    exposure_spread_ev: float = 0.15
    ae_target: float = 0.368
    ae_percentile: float = 50.0
    ae_limit_ev: float = 1.0
    white_balance_spread: float = 0.1
    vignetting: float = 0.1
    defocus_kernel: str = "gaussian"
    defocus_radius_px: tuple = (0.31, 0.51)
    motion_length_px: tuple = (0.0, 1.5)
    noise_a: float = 2.6e-3
    noise_b: float = 0.0
    bayer: str = "bilinear"
    tone_gamma: float = 1.0
    jpeg_quality: tuple = (0, 0)

    def __post_init__(self) -> None:
        for name, allowed in (("kind", KINDS), ("exposure", EXPOSURES), ("defocus_kernel", DEFOCUS_KERNELS),
                              ("bayer", BAYER)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        check_real("exposure_ev", self.exposure_ev)
        for name in ("exposure_spread_ev", "ae_limit_ev", "white_balance_spread", "noise_a", "noise_b"):
            check_real(name, getattr(self, name), low=0.0)
        check_real("ae_target", self.ae_target, low=0.0, high=1.0, low_open=True)
        check_real("ae_percentile", self.ae_percentile, low=0.0, high=100.0, low_open=True)
        check_real("vignetting", self.vignetting, low=0.0, high=1.0, high_open=True)
        check_real("tone_gamma", self.tone_gamma, low=0.2, high=5.0)
        object.__setattr__(self, "defocus_radius_px", _range("defocus_radius_px", self.defocus_radius_px,
                                                             _MAX_RADIUS_PX))
        object.__setattr__(self, "motion_length_px", _range("motion_length_px", self.motion_length_px,
                                                            _MAX_LENGTH_PX))
        object.__setattr__(self, "jpeg_quality", _quality_range(self.jpeg_quality))

    # ----------------------------------------------------------------------- presets

    @classmethod
    def kinect(cls, **overrides) -> CameraModel:
        """Kinect v1 / PrimeSense (Asus Xtion) class RGB camera at 640x480: the class defaults.

        Fitted with `kpgen.datasets.analysis.camera_fit.fit_camera` (these defaults as base)
        to the 20 real frames of YCB-Video video 0001 (Xtion; the PNGs read with cv2):

        - ``noise_a`` 2.6e-3, ``noise_b`` 0: the variance left by a plane in the flattest 8x8
          blocks reads ``1.11e-3 I`` over linear intensities 0.22 to 0.9 (an output noise std
          of 4.3 to 3.8 levels), which the model's own output, mosaiced and demosaiced, reads
          the same. The bins below 0.2 (carpet texture) fall off the line as outliers; the
          darkest (``I`` = 0.01, 6e-6) shows no signal-independent floor.
        - ``defocus_radius_px`` 0.31 to 0.51, Gaussian: the lower quartile of the 25-75 % rise
          of the edges is 1.13 px (0.98 to 1.27 per frame; 1.10 on the model's output).
        - ``jpeg_quality`` none: the DCT coefficients show no quantisation (which the fit finds
          at qualities up to 88).
        - ``ae_target`` 0.368: the median mean linear luminance of the frames (0.34 to 0.38).

        Chosen, one static scene cannot give them: ``bayer`` bilinear (the share of the noise
        variance a 3x3 high-pass keeps is 0.16 on the frames, 0.12 with bilinear, 0.28 with
        edge-aware demosaicing, 1.0 without a mosaic); ``white_balance_spread`` 0.1 (the white
        table reads R/G 1.1 to 1.25 and B/G 1.05 to 1.3; grey-world R/G of the LM-O frames
        1.06 to 1.12, B/G 0.91 to 0.97); ``vignetting`` 0.1 (the table is as bright at a
        bottom corner as at the centre); ``motion_length_px`` 0 to 1.5 (a slow hand-held
        move); ``exposure_spread_ev`` 0.15, ``ae_limit_ev`` 1, ``tone_gamma`` 1.
        ``overrides`` replace fields.
        """
        return cls(**{"kind": "kinect", **overrides})

    @classmethod
    def ideal(cls, **overrides) -> CameraModel:
        """The identity: no effect at all, :func:`apply_camera` returns its input's bytes."""
        values = dict(kind="ideal", exposure="fixed", exposure_ev=0.0, exposure_spread_ev=0.0,
                      white_balance_spread=0.0, vignetting=0.0, defocus_radius_px=(0.0, 0.0),
                      motion_length_px=(0.0, 0.0), noise_a=0.0, noise_b=0.0, bayer="off", tone_gamma=1.0,
                      jpeg_quality=(0, 0))
        return cls(**{**values, **overrides})

    # ----------------------------------------------------------------------- properties

    @property
    def has_noise(self) -> bool:
        """Whether sensor noise is drawn."""
        return self.noise_a > 0 or self.noise_b > 0

    @property
    def linear(self) -> bool:
        """Whether any effect works in linear light (all but JPEG): else the image is kept."""
        return (self.exposure != "fixed" or self.exposure_ev != 0 or self.exposure_spread_ev > 0
                or self.white_balance_spread > 0 or self.vignetting > 0 or self.defocus_radius_px[1] > 0
                or self.motion_length_px[1] > 0 or self.has_noise or self.bayer != "off" or self.tone_gamma != 1)


def _range(name, value, limit: float) -> tuple:
    """``(low, high)`` floats from a pair with ``0 <= low <= high <= limit``; ValueError otherwise."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ValueError(f"{name} must be a pair [low, high], got {value!r}")
    for end in value:
        check_real(name, end, low=0.0, high=limit)
    if value[0] > value[1]:
        raise ValueError(f"{name} must have low <= high, got {list(value)!r}")
    return float(value[0]), float(value[1])


def _quality_range(value) -> tuple:
    """``jpeg_quality`` as a pair of ints, ``(0, 0)`` or ``1 <= low <= high <= 100``."""
    low, high = _range("jpeg_quality", value, 100.0)
    if low != int(low) or high != int(high) or (high > 0 and low < 1):
        raise ValueError(f"jpeg_quality must be whole numbers 1 <= low <= high <= 100, or [0, 0]; got {list(value)!r}")
    return int(low), int(high)


def camera_toml(model: CameraModel) -> str:
    """Every field of ``model`` as a TOML ``[camera]`` table (text), read back by `camera_from_toml`."""
    return table_toml("camera", model)


def camera_from_toml(path) -> CameraModel:
    """The `CameraModel` of a TOML file's ``[camera]`` table (or its top level when the file
    has no tables; fields left out keep the :meth:`CameraModel.kinect` defaults); `InputError`
    naming the file on an unreadable file, no ``[camera]`` table beside other tables, an
    unknown key or a bad value (the message names the key)."""
    doc = read_toml(path, "camera")
    if "camera" in doc:
        table = doc["camera"]
    elif any(isinstance(value, dict) for value in doc.values()):
        raise InputError(f"holds no [camera] table (tables: {', '.join(sorted(doc))})", path)
    else:
        table = doc
    if not isinstance(table, dict):
        raise InputError("camera must be a table of CameraModel fields", path)
    unknown = sorted(set(table) - {item.name for item in dataclasses.fields(CameraModel)})
    if unknown:
        raise InputError(f"[camera] has unknown keys: {', '.join(unknown)}", path)
    try:
        return CameraModel(**table)
    except ValueError as error:
        raise InputError(f"bad camera parameter: {error}", path) from None


def camera_model(name: str, source="config") -> CameraModel:
    """The preset ``name`` ("kinect", "ideal"), or the `camera_from_toml` file ``name`` ends in
    .toml (as `kpgen sensor fit` writes it); `InputError` naming ``source`` otherwise."""
    if name.endswith(".toml"):
        return camera_from_toml(name)
    presets = {"kinect": CameraModel.kinect, "ideal": CameraModel.ideal}
    if name not in presets:
        raise InputError(f"camera {name!r} is not one of {', '.join(presets)}, nor a camera .toml file", source)
    return presets[name]()


# --------------------------------------------------------------------------- draws


@dataclass(frozen=True)
class CameraDraw:
    """What :func:`draw_camera` draws for one image.

    Attributes:
        ev_offset: stops added to the exposure. wb_gains: ``(3,)`` R, G, B gains (G = 1).
        defocus_radius_px, motion_length_px: pixels. motion_angle_rad: radians in ``[0, pi)``
            from the x axis towards y (down). jpeg_quality: 1..100, 0 = no JPEG.
    """

    ev_offset: float
    wb_gains: tuple
    defocus_radius_px: float
    motion_length_px: float
    motion_angle_rad: float
    jpeg_quality: int


def draw_camera(model: CameraModel, rng) -> CameraDraw:
    """The per-image draws of ``model``: 4 uniforms and 3 normals from ``rng`` (a Generator,
    advanced, or a seed), in the same number whatever the model; `apply_camera` makes them
    first, so ``draw_camera(model, default_rng(s))`` is what ``apply_camera(..., default_rng(s))``
    uses."""
    gen = _generator(rng)
    u = gen.random(4)
    z = gen.standard_normal(3)
    gains = np.exp(model.white_balance_spread * np.array([z[1], 0.0, z[2]]))
    (r_low, r_high), (l_low, l_high) = model.defocus_radius_px, model.motion_length_px
    q_low, q_high = model.jpeg_quality
    quality = min(q_low + int(u[3] * (q_high - q_low + 1)), q_high)
    return CameraDraw(ev_offset=float(model.exposure_spread_ev * z[0]), wb_gains=tuple(float(g) for g in gains),
                      defocus_radius_px=float(r_low + (r_high - r_low) * u[0]),
                      motion_length_px=float(l_low + (l_high - l_low) * u[1]),
                      motion_angle_rad=float(math.pi * u[2]), jpeg_quality=int(quality))


def _generator(rng) -> np.random.Generator:
    """A Generator from a Generator (returned as is) or a seed."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, bool) or not isinstance(rng, (numbers.Integral, np.random.SeedSequence)):
        raise TypeError(f"rng must be a seed or a numpy.random.Generator, got {rng!r}")
    return np.random.default_rng(rng)


# --------------------------------------------------------------------------- the camera


def apply_camera(rgb: np.ndarray, model: CameraModel, rng) -> np.ndarray:
    """Turn a rendered image into what the camera ``model`` delivers.

    Args:
        rgb: ``(H, W, 3) uint8`` sRGB image. Not modified.
        model: the camera.
        rng: a ``numpy.random.Generator`` (advanced by the draws) or a seed. Same seed (or
            Generator state) and inputs, same bytes.

    Returns:
        ``(H, W, 3) uint8``, a new array; equal to ``rgb`` with :meth:`CameraModel.ideal`.

    Raises:
        ValueError: on an ``rgb`` that is not ``(H, W, 3) uint8`` or is empty.
        TypeError: on a ``model`` that is not a :class:`CameraModel`, or ``rng=None``.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.size == 0:
        raise ValueError(f"rgb must be a non-empty (H, W, 3) uint8 image, got {rgb.dtype} {rgb.shape}")
    if not isinstance(model, CameraModel):
        raise TypeError(f"model must be a CameraModel, got {type(model).__name__}")
    gen = _generator(rng)
    draw = draw_camera(model, gen)
    out = _develop(np.ascontiguousarray(rgb), model, draw, gen) if model.linear else rgb.copy()
    return jpeg_roundtrip(out, draw.jpeg_quality) if draw.jpeg_quality else out


def _develop(rgb: np.ndarray, model: CameraModel, draw: CameraDraw, gen) -> np.ndarray:
    """``(H, W, 3) uint8``: the linear-light stages of `apply_camera` on ``rgb``, 8-bit sRGB out."""
    light = cv2.LUT(rgb, _decode_lut())  # (H, W, 3) float32 linear
    light = _blur(light, model.defocus_kernel, draw.defocus_radius_px, draw.motion_length_px, draw.motion_angle_rad)
    if model.vignetting > 0:
        light = cv2.multiply(light, _vignette_rgb(light.shape[:2], model.vignetting))
    gain = exposure_gain(light, model, draw.ev_offset)
    mosaic = model.bayer != "off"
    raw = _mosaic(light) if mosaic else light
    if gain != 1:
        raw *= np.float32(gain)
    if model.has_noise:
        _add_noise(raw, model.noise_a, model.noise_b, gen)
    np.clip(raw, 0.0, 1.0, out=raw)  # the sensor saturates
    _white_balance(raw, draw.wb_gains, mosaic)
    levels = _to_levels(raw)
    if mosaic:
        levels = cv2.cvtColor(levels, _DEMOSAIC[model.bayer])
    return np.take(_encode_lut(float(model.tone_gamma)), levels)


def exposure_gain(light: np.ndarray, model: CameraModel, ev_offset: float = 0.0) -> float:
    """Linear gain of the exposure: ``2 ** (exposure_ev + ev_offset)``, times the metered gain
    ``ae_target / metered_luminance`` (within ``ae_limit_ev`` stops) in the auto modes.

    Args:
        light: ``(H, W, 3) float32`` linear light reaching the sensor.
    """
    ev = model.exposure_ev + ev_offset
    if model.exposure != "fixed":
        statistic = metered_luminance(light, model)
        metered = math.log2(model.ae_target / statistic) if statistic > 0 else math.inf
        ev += min(max(metered, -model.ae_limit_ev), model.ae_limit_ev)
    return 2.0 ** ev


def metered_luminance(light: np.ndarray, model: CameraModel) -> float:
    """What auto-exposure meters: the mean of the linear luminance of ``(H, W, 3)`` ``light``
    (``model.exposure`` "mean", or "fixed"), or its ``ae_percentile`` percentile on every
    second pixel of every second row ("percentile")."""
    if model.exposure == "percentile":
        return float(np.percentile(light[::2, ::2] @ np.float32(LUMA), model.ae_percentile))
    return float(np.dot(cv2.mean(light)[:3], LUMA))


def _mosaic(light: np.ndarray) -> np.ndarray:
    """``(H, W) float32``: the RGGB samples of ``(H, W, 3)`` light (R at even rows and columns)."""
    raw = np.empty(light.shape[:2], np.float32)
    raw[0::2, 0::2] = light[0::2, 0::2, 0]
    raw[0::2, 1::2] = light[0::2, 1::2, 1]
    raw[1::2, 0::2] = light[1::2, 0::2, 1]
    raw[1::2, 1::2] = light[1::2, 1::2, 2]
    return raw


def _add_noise(raw: np.ndarray, a: float, b: float, gen) -> None:
    """Add Gaussian noise of variance ``a * raw + b`` to every sample of ``raw``, in place."""
    sigma = np.maximum(raw, 0) * np.float32(a)
    sigma += np.float32(b)
    np.sqrt(sigma, out=sigma)
    sigma *= np.take(_normal_table(), gen.integers(0, 1 << 16, size=raw.shape, dtype=np.uint16))
    raw += sigma


@functools.lru_cache(maxsize=1)
def _normal_table() -> np.ndarray:
    """``(65536,) float32`` standard normal quantiles at ``(i + 0.5) / 65536``: indexed by uniform
    ``uint16`` draws, a normal sample (cut at 4.3 std, variance 0.99998), four times faster than
    drawing normals. Read-only."""
    table = scipy.special.ndtri((np.arange(1 << 16) + 0.5) / (1 << 16)).astype(np.float32)
    table.flags.writeable = False
    return table


def _white_balance(raw: np.ndarray, gains: tuple, mosaic: bool) -> None:
    """Multiply the R, G, B samples of ``raw`` (an RGGB mosaic ``(H, W)`` when ``mosaic``, else
    ``(H, W, 3)``) by ``gains``, in place."""
    red, green, blue = (np.float32(g) for g in gains)
    if not mosaic:
        raw *= np.array([red, green, blue], np.float32)
        return
    raw[0::2, 0::2] *= red
    raw[0::2, 1::2] *= green
    raw[1::2, 0::2] *= green
    raw[1::2, 1::2] *= blue


def _to_levels(light: np.ndarray) -> np.ndarray:
    """``uint16`` of ``light``'s shape: linear light clipped to ``[0, 1]`` in steps of 1/65535."""
    scaled = np.clip(light, 0.0, 1.0) * np.float32(_LEVELS)
    scaled += np.float32(0.5)
    return scaled.astype(np.uint16)


# --------------------------------------------------------------------------- optics


def _blur(light: np.ndarray, kind: str, radius: float, length: float, angle: float) -> np.ndarray:
    """``(H, W, 3) float32`` ``light`` blurred by defocus (``kind``, ``radius`` px) and a motion
    path (``length`` px at ``angle``); ``light`` itself when both are 0."""
    if radius > 0 and kind == "gaussian":
        g = gaussian_kernel(radius)
        light = cv2.sepFilter2D(light, -1, g, g, borderType=_BORDER)
    elif radius > 0:
        light = cv2.filter2D(light, -1, disk_kernel(radius), borderType=_BORDER)
    if length > 0:
        light = cv2.filter2D(light, -1, line_kernel(length, angle), borderType=_BORDER)
    return light


def gaussian_kernel(sigma: float) -> np.ndarray:
    """``(k,) float32`` sampled Gaussian of std ``sigma`` px (``> 0``) to ``_GAUSS_TRUNCATE``
    sigma, summing to 1; applied along x and y."""
    half = int(math.ceil(_GAUSS_TRUNCATE * sigma))
    g = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    return (g / g.sum()).astype(np.float32)


def disk_kernel(radius: float) -> np.ndarray:
    """``(k, k) float32`` summing to 1: the share of each pixel covered by a disk of ``radius``
    px at the centre pixel's centre (``_SUBSAMPLES**2`` samples per pixel); ``[[1]]`` for a
    disk too small to cover a sample."""
    half = int(math.ceil(radius))
    n = 2 * half + 1
    s = (np.arange(n * _SUBSAMPLES) + 0.5) / _SUBSAMPLES - (half + 0.5)
    inside = (s[:, None] ** 2 + s[None, :] ** 2) <= radius**2
    cover = inside.reshape(n, _SUBSAMPLES, n, _SUBSAMPLES).sum(axis=(1, 3)).astype(np.float64)
    return (cover / cover.sum()).astype(np.float32) if cover.sum() > 0 else np.ones((1, 1), np.float32)


def line_kernel(length: float, angle: float) -> np.ndarray:
    """``(k, l) float32`` summing to 1: a segment of ``length`` px at ``angle`` (radians from
    the x axis towards y) through the centre pixel's centre, as evenly spaced points splatted
    bilinearly; empty border rows and columns cut (it stays centred)."""
    n = max(2, int(math.ceil(length * _SUBSAMPLES)))
    t = ((np.arange(n) + 0.5) / n - 0.5) * length
    half = int(math.ceil(length / 2)) + 1
    x, y = t * math.cos(angle) + half, t * math.sin(angle) + half
    ix, iy = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - ix, y - iy
    out = np.zeros((2 * half + 1, 2 * half + 1))
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            np.add.at(out, (iy + dy, ix + dx), wy * wx)
    out[out < 1e-9 * n] = 0.0  # splat weights of points on a pixel row or column
    rows, cols = np.flatnonzero(out.any(axis=1)), np.flatnonzero(out.any(axis=0))
    r, c = min(rows[0], out.shape[0] - 1 - rows[-1]), min(cols[0], out.shape[1] - 1 - cols[-1])
    out = out[r:out.shape[0] - r, c:out.shape[1] - c]
    return (out / out.sum()).astype(np.float32)


@functools.lru_cache(maxsize=8)
def vignette(shape: tuple, strength: float) -> np.ndarray:
    """``(H, W) float32`` relative illumination: ``(1 + rho**2 t**2) ** -2`` with ``t**2 =
    (1 - strength) ** -0.5 - 1`` (the cos^4 law), ``rho`` = the pixel centre's distance from
    the image centre over that of the corner pixels; 1 at the centre, ``1 - strength`` at the
    corners. Read-only, shared between calls."""
    h, w = shape
    cy, cx = (h - 1) / 2, (w - 1) / 2
    y, x = np.ogrid[:h, :w]
    rho2 = ((x - cx) ** 2 + (y - cy) ** 2) / max(cx**2 + cy**2, 1e-12)
    t2 = (1.0 - strength) ** -0.5 - 1.0
    out = (1.0 / (1.0 + rho2 * t2) ** 2).astype(np.float32)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=8)
def _vignette_rgb(shape: tuple, strength: float) -> np.ndarray:
    """``(H, W, 3) float32`` `vignette` repeated for the three channels. Read-only."""
    out = np.repeat(vignette(shape, strength)[..., None], 3, axis=2)
    out.flags.writeable = False
    return out


# --------------------------------------------------------------------------- encoding



@functools.lru_cache(maxsize=1)
def _decode_lut() -> np.ndarray:
    """``(256,) float32`` linear light of each 8-bit sRGB level."""
    return srgb_decode(np.arange(256) / 255.0).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _encode_lut(tone_gamma: float) -> np.ndarray:
    """``(65536,) uint8``: the 8-bit output level of each 16-bit linear level, through the tone
    gamma and the sRGB curve. Read-only."""
    light = (np.arange(_LEVELS + 1) / _LEVELS) ** (1.0 / tone_gamma)
    out = np.rint(srgb_encode(light) * 255).astype(np.uint8)
    out.flags.writeable = False
    return out
