"""Diffuse shading of an unlit render from its exact depth (deferred Lambert shading).

Software rasterisers spend most of their time in per-pixel PBR shaders; shading the flat
albedo image once, from normals of the exact depth map, costs a few milliseconds instead.
"""

import numpy as np

from kpgen.geometry import backproject, normals_from_depth


def shade(albedo: np.ndarray, depth: np.ndarray, K: np.ndarray, lights, ambient: float) -> np.ndarray:
    """(H,W,3) uint8 lit image: albedo x (ambient + sum of Lambert terms), background kept.

    albedo (H,W,3) uint8; depth (H,W) float32 m, 0 = background; ``lights`` are
    `kpgen.render.renderer.Light` in the camera frame: "directional" shines along its
    vector; "point" sits at its vector and falls off as 1 / max(1, d^2) with distance d (m).
    ``intensity`` scales each light (1 = full albedo when facing it).
    """
    normals = normals_from_depth(depth, K)
    light = np.full(depth.shape + (3,), ambient, dtype=np.float32)
    points = backproject(depth, K) if any(l.kind == "point" for l in lights) else None
    for l in lights:
        vector = np.asarray(l.vector, dtype=np.float32)
        if l.kind == "directional":
            weight = normals @ (-vector / np.linalg.norm(vector))
        elif l.kind == "point":
            offset = vector - points
            squared = np.einsum("ijk,ijk->ij", offset, offset)
            weight = np.einsum("ijk,ijk->ij", normals, offset) / np.sqrt(np.maximum(squared, 1e-18))
            weight /= np.maximum(squared, 1.0)
        else:
            raise ValueError(f"unknown light kind {l.kind!r}")
        np.maximum(weight, 0.0, out=weight)
        light += (weight * np.float32(l.intensity))[..., None] * np.asarray(l.color, dtype=np.float32)
    lit = albedo * np.minimum(light, 1.5)
    lit = np.where((depth > 0)[..., None], lit, albedo)
    return np.clip(lit, 0, 255).astype(np.uint8)
