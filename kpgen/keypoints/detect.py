"""2D keypoint detection (OpenCV SIFT, ORB, AKAZE) restricted to the inside of an object's mask.

The mask is eroded by a margin first, so corners of the silhouette against the background
(which move with the viewpoint and the background) never count as keypoints.
"""

from dataclasses import dataclass

import cv2
import numpy as np

DETECTORS = ("sift", "orb", "akaze")


@dataclass
class Detections:
    """Keypoints of one image: uv (N,2) float64 sub-pixel positions (pixel centres at
    integers), response (N,) float64 detector strength, size (N,) float64 diameter in pixels."""

    uv: np.ndarray
    response: np.ndarray
    size: np.ndarray

    def __len__(self):
        return len(self.uv)


def make_detector(name: str):
    """The OpenCV feature detector called ``name`` (one of `DETECTORS`), with its defaults."""
    name = name.lower()
    if name == "sift":
        return cv2.SIFT_create()
    if name == "orb":
        return cv2.ORB_create(nfeatures=2000)
    if name == "akaze":
        return cv2.AKAZE_create()
    raise ValueError(f"unknown detector {name!r}; use one of {', '.join(DETECTORS)}")


def inner_mask(mask: np.ndarray, margin: int) -> np.ndarray:
    """The (H,W) bool mask eroded by ``margin`` pixels (a disc), so it keeps away from the silhouette."""
    if margin <= 0:
        return mask.astype(bool)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
    return cv2.erode(mask.astype(np.uint8), disc, borderValue=0).astype(bool)


def detect(detector, rgb: np.ndarray, allowed: np.ndarray) -> Detections:
    """Detect keypoints in an (H,W,3) uint8 RGB image where the (H,W) bool ``allowed`` is set
    (see `inner_mask`). Only the bounding box of ``allowed`` (plus a border for the
    detector's filters) is processed.
    """
    rows, cols = np.nonzero(allowed.any(axis=1))[0], np.nonzero(allowed.any(axis=0))[0]
    if len(rows) == 0:
        return Detections(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    pad = 16
    top, left = max(rows[0] - pad, 0), max(cols[0] - pad, 0)
    bottom, right = min(rows[-1] + pad + 1, allowed.shape[0]), min(cols[-1] + pad + 1, allowed.shape[1])
    gray = cv2.cvtColor(np.ascontiguousarray(rgb[top:bottom, left:right]), cv2.COLOR_RGB2GRAY)
    keypoints = detector.detect(gray, allowed[top:bottom, left:right].astype(np.uint8))
    if not keypoints:
        return Detections(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    uv = np.array([k.pt for k in keypoints], dtype=np.float64) + [left, top]
    # OpenCV's mask test rounds positions; keep only keypoints whose nearest pixel is allowed.
    ij = np.clip(np.rint(uv).astype(int), 0, [allowed.shape[1] - 1, allowed.shape[0] - 1])
    keep = allowed[ij[:, 1], ij[:, 0]]
    response = np.array([k.response for k in keypoints], dtype=np.float64)
    size = np.array([k.size for k in keypoints], dtype=np.float64)
    return Detections(uv[keep], response[keep], size[keep])
