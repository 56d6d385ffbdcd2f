"""Random paint for objects whose mesh shows no appearance (``untextured = "painted"``).

A mesh without a texture or colours (CAD, or a scan whose texture file is missing) renders in
one flat colour, and a network trained on it learns that colour, while the real object is
printed, painted or labelled. Painting such objects anew in every scene (domain
randomization, Tobin et al., IROS 2017) leaves their shape as what there is to learn.

A paint is a solid texture: a function of the point in the object's frame, so a surface
point keeps its colour from every view of a scene and no UV map is needed. It is a sum of
plane waves (random directions, wavelengths of 1 to 30 cm) mapped to a palette of 2 to 4
random colours, either as hard-edged bands (printed areas) or as a smooth blend.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from kpgen.geometry import backproject_pixels

WAVES = 5
WAVELENGTH_M = (0.01, 0.3)
NEUTRAL_SHARE = 0.3  # palette colours that are a grey (white, black, silver): labels have them


@dataclass(frozen=True)
class Paint:
    """``directions`` (W,3) unit, ``wavenumbers`` (W,) rad/m, ``phases`` (W,) rad, ``weights``
    (W,) summing to 1, ``palette`` (C,3) uint8 sRGB, ``bands`` the number of hard-edged band
    cycles over the wave sum's range (0 = a smooth blend of the first two colours)."""

    directions: np.ndarray
    wavenumbers: np.ndarray
    phases: np.ndarray
    weights: np.ndarray
    palette: np.ndarray
    bands: int


def _palette_colour(rng) -> np.ndarray:
    if rng.random() < NEUTRAL_SHARE:
        return np.full(3, rng.integers(20, 246), np.uint8)
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(60, 256), rng.integers(50, 256)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0]


def draw_paint(rng) -> Paint:
    """A random `Paint` from the generator ``rng``."""
    directions = rng.normal(size=(WAVES, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wavelengths = np.exp(rng.uniform(*np.log(WAVELENGTH_M), WAVES))
    weights = rng.uniform(0.2, 1.0, WAVES)
    palette = np.stack([_palette_colour(rng) for _ in range(int(rng.integers(2, 5)))])
    bands = int(rng.integers(1, 4)) if rng.random() < 0.7 else 0
    return Paint(directions, 2 * np.pi / wavelengths, rng.uniform(0, 2 * np.pi, WAVES), weights / weights.sum(),
                 palette, bands)


def paint_colours(paint: Paint, points: np.ndarray) -> np.ndarray:
    """(N,3) uint8 sRGB colours of ``paint`` at ``points`` (N,3), metres, object frame."""
    waves = np.sin(points @ paint.directions.T * paint.wavenumbers + paint.phases) @ paint.weights  # (N,) in [-1, 1]
    level = 0.5 + 0.5 * waves
    if not paint.bands:
        a, b = paint.palette[:2].astype(np.float32)
        return np.rint(a + (b - a) * level[:, None]).astype(np.uint8)
    cycle = (level * paint.bands * len(paint.palette)) % len(paint.palette)
    return paint.palette[cycle.astype(np.int64)]


def painted_albedo(rendered, K: np.ndarray, poses: list, paints: list) -> np.ndarray:
    """(H,W,3) uint8: the albedo of ``rendered`` (a `RenderResult`) with each instance i that
    has a paint (``paints[i - 1]``, None: as rendered) painted at its surface points, found
    from the render's exact depth, K (3,3) and its pose ``poses[i - 1]`` (4,4) object to camera."""
    if not any(p is not None for p in paints):
        return rendered.rgb
    albedo = rendered.rgb.copy()
    for index, (paint, pose) in enumerate(zip(paints, poses), 1):
        if paint is None:
            continue
        rows, cols = np.nonzero(rendered.instance == index)
        camera = backproject_pixels(rendered.depth, K, rows, cols)  # (N,3) m
        pose = np.asarray(pose, dtype=np.float64)
        albedo[rows, cols] = paint_colours(paint, (camera - pose[:3, 3]) @ pose[:3, :3])
    return albedo
