"""Screen-space ambient occlusion from an exact depth map.

Around each pixel, points of the depth map at `DIRECTIONS` directions and two distances
(half and all of ``radius`` metres, turned into pixels at the scene's median depth) are
tested against the pixel's tangent plane: a neighbour above it hides part of the sky in
proportion to the cosine of its elevation, fading out with its distance. A flat surface is
therefore never darkened and creases and contacts are. Computed at half resolution and
resized: occlusion is smooth, and this keeps it to milliseconds.
"""

import cv2
import numpy as np

from kpgen.geometry import backproject, normal_components

DIRECTIONS = 8
_BIAS = 0.1  # the cosine below which a neighbour does not count (hides noise on curved surfaces)


def ambient_occlusion(depth: np.ndarray, K: np.ndarray, radius: float, strength: float = 1.0) -> np.ndarray:
    """(H,W) float32 in [0,1], the share of the sky each pixel of ``depth`` (H,W, m) sees
    (1 = open, and where there is no surface); ``radius`` m, ``strength`` scales the darkening."""
    h, w = depth.shape
    out = np.ones((h, w), dtype=np.float32)
    if not (depth > 0).any() or radius <= 0 or strength <= 0:
        return out
    small = cv2.resize(depth, (w // 2, h // 2), interpolation=cv2.INTER_NEAREST)
    half_K = K.copy().astype(float)
    half_K[:2] /= 2
    half_K[:2, 2] -= 0.25  # pixel centres of the half-size grid
    occlusion = _occlusion(small, half_K, radius)
    occlusion = cv2.resize(occlusion, (w, h), interpolation=cv2.INTER_LINEAR)
    present = depth > 0
    out[present] = np.clip(1.0 - strength * occlusion[present], 0.0, 1.0)
    return out


def _occlusion(depth: np.ndarray, K: np.ndarray, radius: float) -> np.ndarray:
    """(h,w) float32 mean occlusion in [0,1] of each pixel's neighbours within ``radius`` m."""
    points = np.moveaxis(backproject(depth, K).astype(np.float32), -1, 0)  # (3,h,w): one plane per axis
    normals = normal_components(depth, K)
    present = depth > 0
    pixels = radius * K[0, 0] / float(np.median(depth[present]))
    inverse_square = np.float32(1.0 / radius ** 2)
    h, w = depth.shape
    reach = int(np.ceil(pixels)) + 1
    padded = np.pad(points, ((0, 0), (reach, reach), (reach, reach)), mode="edge")  # shifts become views
    padded_present = np.pad(present, reach, mode="edge")
    total = np.zeros(depth.shape, dtype=np.float32)
    for angle in np.arange(DIRECTIONS) * (2 * np.pi / DIRECTIONS):
        for fraction in (0.5, 1.0):
            du = int(round(np.cos(angle) * pixels * fraction))
            dv = int(round(np.sin(angle) * pixels * fraction))
            if du == 0 and dv == 0:
                continue
            window = (slice(reach + dv, reach + dv + h), slice(reach + du, reach + du + w))
            offset = [shifted[window] - c for shifted, c in zip(padded, points)]
            squared = offset[0] * offset[0] + offset[1] * offset[1] + offset[2] * offset[2]
            along = offset[0] * normals[0] + offset[1] * normals[1] + offset[2] * normals[2]
            cosine = along / np.sqrt(np.maximum(squared, 1e-12))
            fade = np.clip(1.0 - squared * inverse_square, 0.0, 1.0)
            hidden = np.maximum(cosine - _BIAS, 0.0) * fade
            total += np.where(padded_present[window], hidden, 0.0)
    return np.where(present, total / ((1 - _BIAS) * 2 * DIRECTIONS), 0.0).astype(np.float32)

