"""Photometric and depth augmentation of synthetic RGB-D samples for FFB6D training.

Every draw comes from the `numpy.random.Generator` passed in, so the same generator state gives
the same bytes. Augmentation is meant for synthetic training data only: leave it off
(``augment=None``) for real and validation data.
"""

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kpgen.datasets.synth.textures import procedural_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass
class AugmentConfig:
    """What `augment_rgbd` does; each step runs with its probability ``p_*``.

    - background: replace the RGB of background pixels (instance 0) by a random image of
      ``background_folder`` (resized to the frame), or by a procedural image
      (`kpgen.datasets.synth.textures.procedural_image`) when no folder is given. Depth is kept.
    - colour jitter: brightness factor 1 +- ``brightness``, contrast 1 +- ``contrast`` (about the
      mean grey), saturation 1 +- ``saturation`` (blend with grey).
    - HSV shift: hue +- ``hue_shift`` (OpenCV hue units, 180 = full turn), saturation and value
      +- ``sat_shift`` / ``val_shift`` (0..255 units).
    - blur: Gaussian, sigma uniform in ``blur_sigma`` pixels.
    - RGB noise: Gaussian, std ``rgb_noise_std`` (0..255 units).
    - depth noise: on valid depth, Gaussian with std ``depth_noise_std + depth_noise_quad * z**2``
      metres (z in metres, a Kinect-like axial model).
    """

    p_background: float = 0.0
    background_folder: str | None = None
    p_color: float = 0.8
    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.25
    p_hsv: float = 0.5
    hue_shift: float = 6.0
    sat_shift: float = 20.0
    val_shift: float = 20.0
    p_blur: float = 0.3
    blur_sigma: tuple = (0.4, 1.4)
    p_rgb_noise: float = 0.3
    rgb_noise_std: float = 4.0
    p_depth_noise: float = 0.8
    depth_noise_std: float = 0.0008
    depth_noise_quad: float = 0.0012

    def __post_init__(self):
        for name in ("p_background", "p_color", "p_hsv", "p_blur", "p_rgb_noise", "p_depth_noise"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"AugmentConfig.{name} must be in [0, 1], got {value}")
        if self.background_folder is not None and not Path(self.background_folder).is_dir():
            raise ValueError(f"AugmentConfig.background_folder {self.background_folder!r} is not a folder")


def background_files(folder) -> list:
    """The image files of ``folder``, sorted (so a seed picks the same one everywhere)."""
    if folder is None:
        return []
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"background folder {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def random_background(rng: np.random.Generator, height: int, width: int, files=()) -> np.ndarray:
    """(H,W,3) uint8 RGB: a random image of ``files`` resized to the frame, else a procedural one."""
    if files:
        path = files[int(rng.integers(len(files)))]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"cannot read background image {path}")
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    return procedural_image(rng, height, width)


def augment_rgbd(rgb: np.ndarray, depth: np.ndarray, instance: np.ndarray, config: AugmentConfig,
                 rng: np.random.Generator, background_images=()):
    """Augmented copies of one frame.

    rgb (H,W,3) uint8; depth (H,W) float32 metres, 0 = no reading; instance (H,W) uint8, 0 =
    background. Returns ``(rgb uint8 (H,W,3), depth float32 (H,W) m)``; pixels without depth
    keep 0, valid ones stay above 1 mm.
    """
    h, w = rgb.shape[:2]
    out = rgb
    if rng.random() < config.p_background:
        bg = random_background(rng, h, w, background_images)
        out = np.where((instance == 0)[..., None], bg, out)
    if rng.random() < config.p_color:
        b = 1.0 + rng.uniform(-config.brightness, config.brightness)
        c = 1.0 + rng.uniform(-config.contrast, config.contrast)
        s = 1.0 + rng.uniform(-config.saturation, config.saturation)
        out = np.ascontiguousarray(out)
        grey = cv2.cvtColor(out, cv2.COLOR_RGB2GRAY)
        out = cv2.addWeighted(out, s, cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB), 1.0 - s, 0.0)  # saturation
        mean = float(cv2.mean(grey)[0])
        lut = np.clip(((np.arange(256) - mean) * c + mean) * b, 0, 255)  # contrast, brightness
        out = cv2.LUT(out, np.rint(lut).astype(np.uint8))
    if rng.random() < config.p_hsv:
        hsv = cv2.cvtColor(np.ascontiguousarray(out), cv2.COLOR_RGB2HSV)
        dh = int(np.rint(rng.uniform(-config.hue_shift, config.hue_shift)))
        ds = int(np.rint(rng.uniform(-config.sat_shift, config.sat_shift)))
        dv = int(np.rint(rng.uniform(-config.val_shift, config.val_shift)))
        i = np.arange(256)
        lut = np.stack([(i + dh) % 180, np.clip(i + ds, 0, 255), np.clip(i + dv, 0, 255)], -1)
        hsv = cv2.LUT(hsv, lut.astype(np.uint8)[None])
        out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if rng.random() < config.p_blur:
        sigma = float(rng.uniform(*config.blur_sigma))
        out = cv2.GaussianBlur(np.ascontiguousarray(out), (0, 0), sigma)
    if rng.random() < config.p_rgb_noise:
        # OpenCV's generator, seeded from ``rng`` (deterministic), is 5x faster than numpy's here
        cv2.setRNGSeed(int(rng.integers(2 ** 31)))
        noise = np.empty(out.shape, np.int16)
        cv2.randn(noise, (0.0, 0.0, 0.0), (float(config.rgb_noise_std),) * 3)  # per channel
        out = cv2.add(np.ascontiguousarray(out).astype(np.int16), noise)
        out = np.clip(out, 0, 255).astype(np.uint8)
    out_depth = depth
    if rng.random() < config.p_depth_noise:
        z = depth.astype(np.float32)
        std = np.float32(config.depth_noise_std) + np.float32(config.depth_noise_quad) * z * z
        noisy = z + rng.standard_normal(z.shape, dtype=np.float32) * std
        out_depth = np.where(z > 0, np.maximum(noisy, np.float32(0.001)), np.float32(0)).astype(np.float32)
    return np.ascontiguousarray(out, dtype=np.uint8), out_depth
