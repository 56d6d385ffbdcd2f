"""Procedural images for synthetic scenes: backgrounds, table tops, distractor colours.

Every function takes a `numpy.random.Generator` and returns (H,W,3) uint8 RGB.
"""

import cv2
import numpy as np

KINDS = ("noise", "gradient", "tiles", "stripes", "blobs")


def _colour(rng) -> np.ndarray:
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(40, 255), rng.integers(60, 255)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def smooth_noise(rng, height: int, width: int, cells: int) -> np.ndarray:
    """(H,W) float32 in [0,1]: random values on a ``cells``-wide grid, smoothly interpolated."""
    grid = rng.random((max(2, cells * height // max(width, 1)), max(2, cells))).astype(np.float32)
    return cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def noise(rng, height: int, width: int) -> np.ndarray:
    """Multi-scale coloured noise between two random colours."""
    t = sum(smooth_noise(rng, height, width, c) * w for c, w in ((4, 0.5), (16, 0.3), (64, 0.2)))
    a, b = _colour(rng), _colour(rng)
    return (a + (b - a) * t[..., None]).astype(np.uint8)


def gradient(rng, height: int, width: int) -> np.ndarray:
    """A linear gradient in a random direction with a little grain."""
    angle = rng.uniform(0, 2 * np.pi)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    t = (x * np.cos(angle) + y * np.sin(angle))
    t = (t - t.min()) / max(float(np.ptp(t)), 1.0)
    a, b = _colour(rng), _colour(rng)
    grain = rng.normal(0, 6, (height, width, 1)).astype(np.float32)
    return np.clip(a + (b - a) * t[..., None] + grain, 0, 255).astype(np.uint8)


def tiles(rng, height: int, width: int) -> np.ndarray:
    """Tiles of random colours with grout lines, like a floor or a tablecloth."""
    size = int(rng.integers(24, 96))
    rows, cols = -(-height // size), -(-width // size)
    palette = np.stack([_colour(rng) for _ in range(int(rng.integers(2, 5)))])
    grid = palette[rng.integers(0, len(palette), (rows, cols))]
    image = np.repeat(np.repeat(grid, size, axis=0), size, axis=1)[:height, :width]
    image[::size] = image[:, ::size] = 40
    return image.astype(np.uint8)


def stripes(rng, height: int, width: int) -> np.ndarray:
    """Wood-like stripes: a warped sine of random frequency and colours."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    warp = smooth_noise(rng, height, width, 6) * rng.uniform(10, 60)
    t = 0.5 + 0.5 * np.sin((x + warp) / rng.uniform(3, 20))
    a, b = _colour(rng), _colour(rng)
    return (a + (b - a) * t[..., None]).astype(np.uint8)


def blobs(rng, height: int, width: int) -> np.ndarray:
    """Random filled circles and rectangles over a noise base: clutter with corners and edges."""
    image = np.ascontiguousarray(noise(rng, height, width))
    for _ in range(int(rng.integers(20, 60))):
        colour = tuple(int(c) for c in _colour(rng))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        r = int(rng.integers(4, max(5, min(height, width) // 8)))
        if rng.random() < 0.5:
            cv2.circle(image, (x, y), r, colour, -1, cv2.LINE_AA)
        else:
            cv2.rectangle(image, (x - r, y - r // 2), (x + r, y + r // 2), colour, -1)
    return image


def procedural_image(rng, height: int, width: int, kind: str | None = None) -> np.ndarray:
    """One image of ``kind`` (one of `KINDS`), or of a random kind."""
    kind = kind or KINDS[int(rng.integers(len(KINDS)))]
    return {"noise": noise, "gradient": gradient, "tiles": tiles, "stripes": stripes, "blobs": blobs}[kind](
        rng, height, width)
