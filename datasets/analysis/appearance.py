"""Appearance statistics of the colour images of a dataset, and how far two datasets' are apart.

Each statistic is measured over two regions of every frame: ``objects`` (the pixels of the
instance masks, ``instance > 0``) and ``frame`` (every pixel). All are computed on the 8-bit RGB
image; "8-bit units" are steps of the 0..255 scale.

- ``luma``: BT.601 luma ``Y = 0.299 R + 0.587 G + 0.114 B`` per pixel, 8-bit units.
- ``saturation``: HSV saturation ``(max - min) / max`` of R, G, B per pixel (0 where max = 0):
  0 for grey, 1 for a pure colour.
- ``gradient``: Sobel gradient magnitude of the luma, the 3x3 kernels divided by 8 so that a
  linear ramp of slope s (8-bit units per pixel) gives s; per pixel whose 3x3 neighbourhood lies
  in the region (`interior`).
- ``noise``: per frame, a robust estimate of the sensor noise std of the luma (8-bit units):
  the residual of Immerkaer's 3x3 mask ``[1,-2,1] x [1,-2,1]`` (zero on any ``f(x) + g(y)``, so
  on smooth shading; std 6 sigma on white noise of std sigma), on the interior pixels whose
  gradient is at most their median (the flat half: no edges where at least half the pixels
  are away from one, and for white noise independent of the residual), as ``1.4826 MAD / 6``. Noise added independently to R, G and B with std
  sigma gives a luma noise of 0.67 sigma; noise-free renders give about 0.
- ``clipped``: per frame, the share of the region's pixels with any channel >= CLIP_LEVEL.
- ``contact_ratio`` (objects only): per instance, the darkening of the support just below the
  object. For every image column the instance's mask reaches, its lowest mask pixel b; the
  column counts when the rows b + CONTACT_NEAR and b + CONTACT_FAR are all inside the image
  and background (``instance == 0``). The ratio is the mean luma of the near rows over that of
  the far rows, over the counted columns (at least CONTACT_MIN_COLUMNS, far luma at least 1):
  1 when the support is evenly lit, below 1 under a contact shadow.

Pixel distributions (luma, saturation, gradient) are summed into histograms on fixed bins
(`PIXEL_BINS`), so a dataset streams in bounded memory; per-frame and per-instance values are
kept as they are (one float each). Two datasets are compared by the Wasserstein-1 distance of
each statistic, in its unit (on the histograms' bin centres, weighted by the counts: within half
a bin of the exact figure).
"""

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.stats import wasserstein_distance

from kpgen.datasets.store.shards import Dataset

REGIONS = ("objects", "frame")
# name -> (low, high, bins): fixed histogram bins of the per-pixel distributions
PIXEL_BINS = {"luma": (0.0, 255.0, 510), "saturation": (0.0, 1.0, 200), "gradient": (0.0, 182.0, 364)}
FRAME_VALUES = ("noise", "clipped")
UNITS = {"luma": "8-bit", "saturation": "0-1", "gradient": "8-bit/px", "noise": "8-bit", "clipped": "share",
         "contact_ratio": "ratio"}
DEFINITIONS = {
    "luma": "0.299 R + 0.587 G + 0.114 B per pixel, 8-bit units",
    "saturation": "HSV S = (max - min) / max of R, G, B per pixel (0 for grey, 1 for a pure colour)",
    "gradient": "Sobel magnitude of the luma, kernels / 8 (a ramp of slope s gives s), per pixel whose 3x3 "
                "neighbourhood is in the region",
    "noise": "per frame: 1.4826 MAD / 6 of Immerkaer's [1,-2,1]x[1,-2,1] luma residual on the flatter half "
             "(by gradient) of the region's interior pixels; sensor noise std of the luma, 8-bit units",
    "clipped": "per frame: share of the region's pixels with any channel >= 250",
    "contact_ratio": "per instance: mean luma of the background 2-5 px below the mask's lowest pixel of each "
                     "column over that 10-17 px below (columns where both bands are background); < 1 = darkening",
    "regions": "_objects: pixels with instance > 0; _frame: every pixel",
}
QUARTILES = (0.25, 0.5, 0.75)
LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114], np.float32)
SOBEL_SCALE = 1.0 / 8.0
IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
IMMERKAER_STD = 6.0  # sqrt(sum IMMERKAER^2): residual std over the noise std
MAD_TO_STD = 1.4826
NOISE_MIN_PIXELS = 100
CLIP_LEVEL = 250
CONTACT_NEAR = np.arange(2, 6)  # rows below the mask's lowest pixel, px
CONTACT_FAR = np.arange(10, 18)
CONTACT_MIN_COLUMNS = 5


def luma(rgb: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 RGB -> (H,W) float32 BT.601 luma, 8-bit units."""
    return rgb.astype(np.float32) @ LUMA_WEIGHTS


def saturation(rgb: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 RGB -> (H,W) float32 HSV saturation (max - min) / max, 0..1 (0 where max = 0)."""
    high, low = rgb.max(axis=2).astype(np.float32), rgb.min(axis=2).astype(np.float32)
    return np.divide(high - low, high, out=np.zeros_like(high), where=high > 0)


def gradient_magnitude(y: np.ndarray) -> np.ndarray:
    """(H,W) float32 luma -> (H,W) Sobel gradient magnitude, 8-bit units per pixel (a ramp of
    slope s gives s away from the border)."""
    gx = cv2.Sobel(y, cv2.CV_32F, 1, 0, ksize=3, scale=SOBEL_SCALE)
    gy = cv2.Sobel(y, cv2.CV_32F, 0, 1, ksize=3, scale=SOBEL_SCALE)
    return np.hypot(gx, gy)


def interior(region: np.ndarray) -> np.ndarray:
    """(H,W) bool -> (H,W) bool: the pixels whose 3x3 neighbourhood lies in ``region`` and in the image."""
    return cv2.erode(region.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                     borderValue=0).astype(bool)


def noise_level(y: np.ndarray, gradient: np.ndarray, inner: np.ndarray) -> float | None:
    """Robust noise std (8-bit units) of the (H,W) float32 luma ``y`` on the (H,W) bool
    ``inner`` pixels (see the module docstring); ``gradient`` is `gradient_magnitude(y)`.
    None with fewer than NOISE_MIN_PIXELS pixels."""
    if np.count_nonzero(inner) < NOISE_MIN_PIXELS:
        return None
    flat = inner & (gradient <= np.median(gradient[inner]))
    residual = cv2.filter2D(y, cv2.CV_32F, IMMERKAER)[flat]
    return float(MAD_TO_STD * np.median(np.abs(residual - np.median(residual))) / IMMERKAER_STD)


def clipped_share(rgb: np.ndarray, region: np.ndarray) -> float | None:
    """Share of the (H,W) bool ``region``'s pixels of (H,W,3) uint8 ``rgb`` with any channel
    >= CLIP_LEVEL; None for an empty region."""
    if not region.any():
        return None
    return float(np.count_nonzero((rgb[region] >= CLIP_LEVEL).any(axis=1))) / np.count_nonzero(region)


def contact_ratio(y: np.ndarray, instance: np.ndarray, index: int) -> float | None:
    """Near-band over far-band background luma just below instance ``index`` of the (H,W)
    uint8 ``instance`` map, on the (H,W) float32 luma ``y`` (see the module docstring); None
    when fewer than CONTACT_MIN_COLUMNS columns count."""
    mask = instance == index
    height = mask.shape[0]
    columns = np.flatnonzero(mask.any(axis=0))
    bottom = height - 1 - np.argmax(mask[::-1, columns], axis=0)
    offsets = np.concatenate([CONTACT_NEAR, CONTACT_FAR])
    rows = bottom[:, None] + offsets[None, :]
    inside = rows < height
    rows = np.minimum(rows, height - 1)
    free = inside & (instance[rows, columns[:, None]] == 0)
    counted = free.all(axis=1)
    if np.count_nonzero(counted) < CONTACT_MIN_COLUMNS:
        return None
    band = y[rows[counted], columns[counted, None]]
    near, far = band[:, :CONTACT_NEAR.size].mean(), band[:, CONTACT_NEAR.size:].mean()
    return float(near / far) if far >= 1.0 else None


def _histogram(values: np.ndarray, name: str) -> np.ndarray:
    low, high, bins = PIXEL_BINS[name]
    return np.histogram(values, bins=bins, range=(low, high))[0].astype(np.int64)


def frame_appearance(rgb: np.ndarray, instance: np.ndarray) -> dict:
    """One frame's measurements: ``{"<stat>_<region>": (B,) int64 histogram counts}`` for the
    pixel statistics, ``{"<stat>_<region>": float or None}`` for noise and clipped, and
    ``"contact_ratio"``: a list of floats, one per instance where it is defined.
    ``rgb`` (H,W,3) uint8, ``instance`` (H,W) uint8 (0 = background)."""
    y, sat = luma(rgb), saturation(rgb)
    grad = gradient_magnitude(y)
    found = {}
    for region_name, region in zip(REGIONS, (instance > 0, np.ones(instance.shape, bool))):
        inner = interior(region)
        found[f"luma_{region_name}"] = _histogram(y[region], "luma")
        found[f"saturation_{region_name}"] = _histogram(sat[region], "saturation")
        found[f"gradient_{region_name}"] = _histogram(grad[inner], "gradient")
        found[f"noise_{region_name}"] = noise_level(y, grad, inner)
        found[f"clipped_{region_name}"] = clipped_share(rgb, region)
    ratios = (contact_ratio(y, instance, int(i)) for i in np.unique(instance) if i > 0)
    found["contact_ratio"] = [r for r in ratios if r is not None]
    return found


def bin_centres(name: str) -> np.ndarray:
    """(B,) centres of the fixed bins of the pixel statistic ``name`` (luma, saturation, gradient)."""
    low, high, bins = PIXEL_BINS[name]
    edges = np.linspace(low, high, bins + 1)
    return 0.5 * (edges[:-1] + edges[1:])


def histogram_quantile(counts: np.ndarray, name: str, q: float) -> float | None:
    """Quantile ``q`` of the pixel statistic ``name`` from its (B,) histogram ``counts``, linear
    within a bin; None for an empty histogram."""
    total = counts.sum()
    if not total:
        return None
    low, high, bins = PIXEL_BINS[name]
    edges = np.linspace(low, high, bins + 1)
    cumulative = np.concatenate([[0.0], np.cumsum(counts) / total])
    return float(np.interp(q, cumulative, edges))


def stat_kind(name: str) -> str:
    """"luma_frame" -> "luma": the statistic of a "<stat>_<region>" name."""
    return name if name == "contact_ratio" else name.rsplit("_", 1)[0]


@dataclass
class AppearanceStats:
    """A dataset's appearance: ``histograms`` name -> (B,) int64 counts of the pixel
    statistics, ``values`` name -> list of per-frame (noise, clipped) or per-instance
    (contact_ratio) floats, and the number of ``frames``."""

    histograms: dict = field(default_factory=lambda: {f"{s}_{r}": np.zeros(PIXEL_BINS[s][2], np.int64)
                                                      for s in PIXEL_BINS for r in REGIONS})
    values: dict = field(default_factory=lambda: {**{f"{s}_{r}": [] for s in FRAME_VALUES for r in REGIONS},
                                                  "contact_ratio": []})
    frames: int = 0

    def add(self, rgb: np.ndarray, instance: np.ndarray):
        """Add one frame: (H,W,3) uint8 RGB and its (H,W) uint8 instance map."""
        found = frame_appearance(rgb, instance)
        for name in self.histograms:
            self.histograms[name] += found[name]
        for name in FRAME_VALUES:
            for region in REGIONS:
                if found[f"{name}_{region}"] is not None:
                    self.values[f"{name}_{region}"].append(found[f"{name}_{region}"])
        self.values["contact_ratio"] += found["contact_ratio"]
        self.frames += 1

    def names(self) -> list:
        """Every statistic's name, in report order."""
        return [*self.histograms, *self.values]

    def summary(self) -> dict:
        """name -> {unit, count, q25, q50, q75} (quartiles None when there is no value)."""
        result = {}
        for name in self.names():
            if name in self.histograms:
                counts = self.histograms[name]
                count = int(counts.sum())
                quartiles = [histogram_quantile(counts, stat_kind(name), q) for q in QUARTILES]
            else:
                values = np.asarray(self.values[name], np.float64)
                count = int(values.size)
                quartiles = [float(np.quantile(values, q)) if values.size else None for q in QUARTILES]
            result[name] = {"unit": UNITS[stat_kind(name)], "count": count,
                            **{f"q{round(q * 100)}": v for q, v in zip(QUARTILES, quartiles)}}
        return result


def appearance_stats(source) -> AppearanceStats:
    """The `AppearanceStats` of a dataset folder (streamed, one sample at a time, depth not
    read) or of an iterable of `Sample`-like objects with ``rgb`` and ``instance``."""
    if isinstance(source, (str, Path)):
        dataset = Dataset(source)
        source = (dataset.read(i, skip=("depth", "depth_filled")) for i in range(len(dataset)))
    found = AppearanceStats()
    for sample in source:
        found.add(sample.rgb, sample.instance)
    return found


def appearance_distances(a: AppearanceStats, b: AppearanceStats) -> dict:
    """name -> {"wasserstein": W1 between ``a``'s and ``b``'s distribution (None when either
    is empty), "unit": its unit}."""
    result = {}
    for name in a.names():
        if name in a.histograms:
            wa, wb = a.histograms[name], b.histograms[name]
            centres = bin_centres(stat_kind(name))
            distance = (wasserstein_distance(centres, centres, wa, wb) if wa.sum() and wb.sum() else None)
        else:
            va, vb = a.values[name], b.values[name]
            distance = wasserstein_distance(va, vb) if va and vb else None
        result[name] = {"wasserstein": None if distance is None else float(distance), "unit": UNITS[stat_kind(name)]}
    return result
