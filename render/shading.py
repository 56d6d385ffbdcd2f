"""Diffuse shading of an unlit render from its exact depth (deferred Lambert shading).

Software rasterisers spend most of their time in per-pixel PBR shaders; shading the flat
albedo image once, from normals of the exact depth map, costs a few milliseconds instead.
"""

import numpy as np

from kpgen.geometry import normal_components, backproject


def shade(albedo: np.ndarray, depth: np.ndarray, K: np.ndarray, lights, ambient: float) -> np.ndarray:
    """(H,W,3) uint8 lit image: albedo x (ambient + sum of Lambert terms), background kept.

    albedo (H,W,3) uint8; depth (H,W) float32 m, 0 = background; ``lights`` are
    `kpgen.render.renderer.Light` in the camera frame: "directional" shines along its
    vector; "point" sits at its vector and falls off as 1 / max(1, d^2) with distance d (m).
    ``intensity`` scales each light (1 = full albedo when facing it).
    """
    nx, ny, nz = normal_components(depth, K)
    light = [np.full(depth.shape, ambient, dtype=np.float32) for _ in range(3)]
    points = backproject(depth, K) if any(l.kind == "point" for l in lights) else None
    for l in lights:
        vector = np.asarray(l.vector, dtype=np.float32)
        if l.kind == "directional":
            tx, ty, tz = -vector / np.linalg.norm(vector)
            weight = nx * tx + ny * ty + nz * tz
        elif l.kind == "point":
            ox, oy, oz = (vector[i] - points[..., i] for i in range(3))
            squared = ox * ox + oy * oy + oz * oz
            weight = (nx * ox + ny * oy + nz * oz) / np.sqrt(np.maximum(squared, 1e-18))
            weight /= np.maximum(squared, 1.0)
        else:
            raise ValueError(f"unknown light kind {l.kind!r}")
        np.maximum(weight, 0.0, out=weight)
        weight *= np.float32(l.intensity)
        for channel, color in zip(light, l.color):
            channel += weight * np.float32(color)
    factor = np.minimum(np.stack(light, axis=-1), 1.5)
    factor[depth <= 0] = 1.0
    return np.clip(albedo * factor, 0, 255).astype(np.uint8)
