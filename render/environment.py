"""Environment light: what surrounds a scene, as an equirectangular radiance image, and the
two lookups deferred shading takes from it.

Directions are in the environment's frame, +z up. A direction (x, y, z) has polar angle
``theta = arccos z`` and azimuth ``phi = atan2(y, x)``; an (H, W) image holds it at row
``theta / pi * H - 0.5`` and column ``(phi + pi) / (2 pi) * W - 0.5`` (row 0 at the zenith).

- Diffuse: irradiance from the 9 spherical-harmonic coefficients of the radiance (the
  order-2 approximation of Ramamoorthi and Hanrahan, 2001, within a few percent for any
  environment).
- Specular: radiance along the reflected ray, from copies blurred for `ROUGHNESS_LEVELS`
  (a Gaussian in angle, about the GGX lobe's width; prefiltering as in real-time engines).

Radiance is linear and scaled so that its mean over the sphere is 1: an environment of
mean 1 lights a white diffuse surface to 1 whichever way it faces.
"""

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kpgen.errors import InputError
from kpgen.io import IMAGE_SUFFIXES

ROUGHNESS_LEVELS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
_FILTER_SIZE = (64, 128)  # (H, W) of the prefiltered copies


@dataclass(frozen=True, eq=False)
class Environment:
    """radiance (H,W,3) float32, linear, mean 1 over the sphere; sh (9,3) its coefficients;
    levels: one (h,w,3) float32 copy per `ROUGHNESS_LEVELS`, blurred for that roughness."""

    radiance: np.ndarray
    sh: np.ndarray
    levels: tuple


def make_environment(radiance: np.ndarray) -> Environment:
    """An `Environment` of an equirectangular (H,W,3) linear radiance image (any scale)."""
    radiance = np.asarray(radiance, dtype=np.float32)
    radiance = radiance / max(float(_sphere_mean(radiance)), 1e-12)
    small = cv2.resize(radiance, _FILTER_SIZE[::-1], interpolation=cv2.INTER_AREA)
    levels = tuple(_blurred(small, _lobe_radians(r)) for r in ROUGHNESS_LEVELS)
    return Environment(radiance, _sh_coefficients(small), levels)


def load_environments(folder: str) -> list:
    """`Environment`s of the equirectangular images in ``folder`` (.hdr/.exr as linear radiance,
    8-bit images as sRGB); `InputError` naming the folder when it holds none."""
    path = Path(folder)
    if not path.is_dir():
        raise InputError("environment folder not found", path)
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in (*IMAGE_SUFFIXES, ".hdr", ".exr"))
    found = []
    for file in files:
        image = cv2.imread(str(file), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR)
        if image is None:
            raise InputError("cannot read environment image", file)
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        linear = image.astype(np.float32) if image.dtype == np.float32 else srgb_to_linear(image)
        found.append(make_environment(linear))
    if not found:
        raise InputError("no environment images (.hdr, .exr, .png, .jpg) in folder", path)
    return found


def srgb_decode(v) -> np.ndarray:
    """Linear light (float64) of sRGB-encoded values ``v`` in [0, 1], any shape (IEC 61966-2-1)."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def srgb_encode(x) -> np.ndarray:
    """sRGB encoding (float64) of linear values ``x`` in [0, 1], any shape; inverse of `srgb_decode`."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)


_DECODE = srgb_decode(np.arange(256) / 255.0).astype(np.float32)


def srgb_to_linear(image: np.ndarray) -> np.ndarray:
    """(...) uint8 sRGB -> float32 linear in [0, 1] (a table of the 256 levels)."""
    return _DECODE[image]


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """(...) float linear -> uint8 sRGB, clipped to [0, 1] first."""
    c = np.clip(linear, 0.0, 1.0).astype(np.float32)
    c = np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055)
    return np.rint(c * 255).astype(np.uint8)


def irradiance(env: Environment, normals: np.ndarray) -> np.ndarray:
    """(3,N) float32 irradiance / pi at unit ``normals`` (3,N) (environment frame): the light
    a white Lambertian surface facing each normal reflects."""
    return np.maximum(env.sh.T @ _sh_basis(normals), 0.0).astype(np.float32)


def specular(env: Environment, directions: np.ndarray, roughness: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """(3,N) float32 radiance along unit ``directions`` (3,N) prefiltered for ``roughness``
    (N,) in [0, 1], interpolated between the two nearest `ROUGHNESS_LEVELS`. ``groups`` (N,)
    int >= 0 puts points of one roughness together (one group per material): one lookup per
    group, in a copy blended for its roughness."""
    h, w = env.levels[0].shape[:2]
    cols, rows = equirect_coordinates(directions, h, w)
    out = np.zeros(directions.shape, dtype=np.float32)
    order = np.argsort(groups, kind="stable")
    counts = np.bincount(groups)
    starts = np.concatenate([[0], np.cumsum(counts)])
    for k in np.flatnonzero(counts):
        chosen = order[starts[k]:starts[k + 1]]
        value = float(np.clip(roughness[chosen[0]], 0.0, 1.0))
        out[:, chosen] = sample_points(_wrapped(_level(env, value)), cols[chosen] + 1, rows[chosen],
                                       cv2.BORDER_REPLICATE).T
    return out


def _level(env: Environment, roughness: float) -> np.ndarray:
    """(h,w,3) float32 prefiltered copy for ``roughness``, blended from the two nearest levels."""
    position = roughness * (len(ROUGHNESS_LEVELS) - 1)
    low = min(int(position), len(ROUGHNESS_LEVELS) - 2)
    t = np.float32(position - low)
    return env.levels[low] + (env.levels[low + 1] - env.levels[low]) * t


def equirect_coordinates(directions: np.ndarray, h: int, w: int) -> tuple:
    """(cols (N,), rows (N,)) float32 pixel coordinates of unit ``directions`` (3,N) in an
    (h, w) equirectangular image (see the module docstring)."""
    theta = np.arccos(np.clip(directions[2], -1.0, 1.0))
    phi = np.arctan2(directions[1], directions[0])
    return (phi + np.pi) * np.float32(w / (2 * np.pi)) - 0.5, theta * np.float32(h / np.pi) - 0.5


def _wrapped(image: np.ndarray) -> np.ndarray:
    """``image`` (h,w,3) with one column wrapped round on each side, for bilinear sampling in azimuth."""
    return np.concatenate([image[:, -1:], image, image[:, :1]], axis=1)


def lookup(image: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(3,N) float32 bilinear samples of an equirectangular (H,W,3) image along unit
    ``directions`` (3,N); wraps in azimuth."""
    cols, rows = equirect_coordinates(directions, *image.shape[:2])
    return sample_points(_wrapped(image), cols + 1, rows, cv2.BORDER_REPLICATE).T


def sample_points(image: np.ndarray, cols: np.ndarray, rows: np.ndarray, border: int) -> np.ndarray:
    """(N,C) bilinear samples of an (H,W,C) image at (N,) float pixel coordinates (OpenCV's
    remap, with the points laid out in rows short enough for it)."""
    n, width = len(cols), 1024
    padded = -(-n // width) * width
    maps = [np.resize(np.asarray(c, dtype=np.float32), padded).reshape(-1, width) for c in (cols, rows)]
    out = cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(padded, -1)[:n]


# -- spherical harmonics and prefiltering -------------------------------------------------------


def pixel_directions(h: int, w: int):
    """((h,w,3) unit directions at an (h, w) equirectangular image's pixel centres, (h,1) solid
    angle per pixel, sr)."""
    theta = (np.arange(h) + 0.5) / h * np.pi
    phi = (np.arange(w) + 0.5) / w * 2 * np.pi - np.pi
    st = np.sin(theta)[:, None]
    d = np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), np.cos(theta)[:, None]), axis=-1)
    return d, (st * (np.pi / h) * (2 * np.pi / w))


def _sphere_mean(image: np.ndarray) -> float:
    """The solid-angle weighted mean of an equirectangular image over the sphere (all channels)."""
    _, area = pixel_directions(*image.shape[:2])
    return float((image.mean(axis=-1) * area).sum() / (4 * np.pi))


def _sh_basis(d: np.ndarray) -> np.ndarray:
    """(9,...) float32 real spherical harmonics of order 0-2 at unit directions (3,...)."""
    x, y, z = d[0], d[1], d[2]
    return np.stack([
        np.full_like(x, 0.282095),
        0.488603 * y, 0.488603 * z, 0.488603 * x,
        1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1),
        1.092548 * x * z, 0.546274 * (x * x - y * y)]).astype(np.float32)


# The cosine lobe's convolution weight per band (A_l / pi): irradiance / pi.
_BAND_WEIGHTS = np.array([1.0] + [2.0 / 3.0] * 3 + [0.25] * 5, dtype=np.float32)


def _sh_coefficients(radiance: np.ndarray) -> np.ndarray:
    """(9,3) coefficients whose `_sh_basis` sum is irradiance / pi of ``radiance`` (h,w,3)."""
    d, area = pixel_directions(*radiance.shape[:2])
    basis = _sh_basis(np.moveaxis(d, -1, 0)) * area.astype(np.float32)
    coefficients = np.einsum("khw,hwc->kc", basis, radiance)
    return (coefficients * _BAND_WEIGHTS[:, None]).astype(np.float32)


def _lobe_radians(roughness: float) -> float:
    """Angular std (rad) of the Gaussian that stands in for the GGX reflection lobe of ``roughness``."""
    return 0.5 * roughness * roughness


def _blurred(image: np.ndarray, sigma: float) -> np.ndarray:
    """``image`` (h,w,3) blurred by ``sigma`` radians (measured at the equator: that a pixel
    spans less angle near the poles is ignored), wrapping in azimuth."""
    h, w = image.shape[:2]
    sigma_px = sigma / np.pi * h
    if sigma_px < 0.3:
        return image.copy()
    pad = min(w, int(np.ceil(3 * sigma_px * w / h)) + 1)
    wrapped = np.concatenate([image[:, -pad:], image, image[:, :pad]], axis=1)
    blurred = cv2.GaussianBlur(wrapped, (0, 0), sigmaX=sigma_px * w / (2 * h), sigmaY=sigma_px,
                               borderType=cv2.BORDER_REFLECT)
    return np.ascontiguousarray(blurred[:, pad:pad + w])
