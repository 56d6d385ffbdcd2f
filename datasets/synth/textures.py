"""Procedural images for synthetic scenes: backgrounds, table tops, distractor colours, and
the materials of tables and rooms (wood, laminate, cloth, paper, paint), which mimic the
statistics of the real thing: grain along one direction, planks and seams, a woven thread
pattern, paper fibres, the faint mottling of a painted wall.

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


def _tone(rng, hue: tuple, saturation: tuple, value: tuple) -> np.ndarray:
    """(3,) float32 RGB of a colour drawn in HSV ranges (hue 0-180 as OpenCV, the others 0-255)."""
    hsv = np.uint8([[[rng.uniform(*hue), rng.uniform(*saturation), rng.uniform(*value)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def _grain(rng, height: int, width: int, along: int) -> np.ndarray:
    """(H,W) float32 in [0,1]: wood grain, fine streaks stretched ``along`` times along x, warped."""
    streaks = cv2.resize(rng.random((height, max(2, width // along))).astype(np.float32), (width, height),
                         interpolation=cv2.INTER_CUBIC)
    warp = (smooth_noise(rng, height, width, 5) - 0.5) * height * 0.15
    rows = (np.arange(height)[:, None] + warp).astype(np.float32)
    cols = np.broadcast_to(np.arange(width, dtype=np.float32), (height, width))
    rings = 0.5 + 0.5 * np.sin(rows / rng.uniform(2.0, 6.0) + smooth_noise(rng, height, width, 3) * 6)
    grain = 0.6 * cv2.remap(streaks, cols, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT) + 0.4 * rings
    return np.clip(grain, 0, 1)


def wood(rng, height: int, width: int) -> np.ndarray:
    """Solid wood: brown to honey tones, grain along x with slow rings and a little figure."""
    light = _tone(rng, (8, 20), (70, 170), (150, 230))
    dark = light * rng.uniform(0.45, 0.7)
    t = _grain(rng, height, width, int(rng.integers(20, 60)))
    return np.clip(dark + (light - dark) * t[..., None], 0, 255).astype(np.uint8)


def laminate(rng, height: int, width: int) -> np.ndarray:
    """Laminate flooring or a desk top: planks of wood print, each its own shade, with dark seams."""
    plank = int(rng.integers(max(8, height // 10), max(9, height // 4)))
    image = wood(rng, height, width).astype(np.float32)
    for top in range(0, height, plank):
        image[top:top + plank] *= rng.uniform(0.85, 1.1)
        image[top:top + 1] *= 0.55
        offset = int(rng.integers(0, width))
        length = int(rng.integers(width // 3, width + 1))
        for seam in range(offset % length, width, length):
            image[top:top + plank, seam:seam + 1] *= 0.6
    return np.clip(image, 0, 255).astype(np.uint8)


def cloth(rng, height: int, width: int) -> np.ndarray:
    """A woven tablecloth: warp and weft threads of two close colours, some in a check pattern."""
    period = int(rng.integers(3, 7))
    y, x = np.mgrid[0:height, 0:width]
    over = ((x // period + y // period) % 2).astype(np.float32)
    thread = 0.5 + 0.5 * np.cos(np.pi * ((x % period) / period - 0.5)) * np.cos(np.pi * ((y % period) / period - 0.5))
    base = _colour(rng)
    other = base * rng.uniform(0.6, 0.9) if rng.random() < 0.6 else _colour(rng)
    check = int(rng.integers(8, 40)) * period
    stripes = ((x // check + y // check) % 2).astype(np.float32) if rng.random() < 0.5 else np.zeros((height, width))
    colour = base + (other - base) * np.clip(0.5 * over + stripes, 0, 1)[..., None]
    fuzz = smooth_noise(rng, height, width, width // 2) * 0.15 + 0.85
    return np.clip(colour * (0.75 + 0.25 * thread)[..., None] * fuzz[..., None], 0, 255).astype(np.uint8)


def paper(rng, height: int, width: int) -> np.ndarray:
    """Paper or card: a pale tone, faint blotches and fibres."""
    tone = _tone(rng, (0, 180), (0, 35), (200, 250))
    blotches = smooth_noise(rng, height, width, 6) * 0.06
    fibres = cv2.GaussianBlur(rng.random((height, width)).astype(np.float32), (0, 0), 0.8) * 0.08
    return np.clip(tone * (0.93 + blotches + fibres)[..., None], 0, 255).astype(np.uint8)


def paint(rng, height: int, width: int) -> np.ndarray:
    """A painted wall: one mostly muted colour with faint roller mottling."""
    tone = _tone(rng, (0, 180), (0, 90), (120, 245))
    mottle = smooth_noise(rng, height, width, 12) * 0.05 + smooth_noise(rng, height, width, 48) * 0.03
    return np.clip(tone * (0.96 + mottle)[..., None], 0, 255).astype(np.uint8)


MATERIALS = ("wood", "laminate", "cloth", "paper")  # what table tops are made of


def procedural_image(rng, height: int, width: int, kind: str | None = None) -> np.ndarray:
    """One image of ``kind`` (one of `KINDS`, `MATERIALS` or "paint"), or of a random `KINDS`."""
    kind = kind or KINDS[int(rng.integers(len(KINDS)))]
    return {"noise": noise, "gradient": gradient, "tiles": tiles, "stripes": stripes, "blobs": blobs,
            "wood": wood, "laminate": laminate, "cloth": cloth, "paper": paper, "paint": paint}[kind](
        rng, height, width)
