"""The silhouette of one object rendered alone, including what falls outside the image.

BOP's ``px_count_all`` and ``bbox_obj`` (and so ``visib_fract``) count the whole silhouette
on the image plane extended by one image size on every side. Only the window around the
object's projected bounding box is rendered: an integer shift of the principal point keeps
the pixel grid, so the result is exact and costs a fraction of a full render.
"""

from dataclasses import dataclass

import numpy as np

from kpgen.geometry import mask_extent, project


@dataclass
class Silhouette:
    """mask (h,w) bool of the window whose top-left pixel is (left, top) in image pixels."""

    mask: np.ndarray
    left: int
    top: int

    @property
    def count(self) -> int:
        return int(np.count_nonzero(self.mask))

    def in_image(self, width: int, height: int) -> np.ndarray:
        """(H,W) bool: the part of the silhouette inside the image."""
        full = np.zeros((height, width), dtype=bool)
        x0, y0 = max(self.left, 0), max(self.top, 0)
        x1 = min(self.left + self.mask.shape[1], width)
        y1 = min(self.top + self.mask.shape[0], height)
        if x1 > x0 and y1 > y0:
            full[y0:y1, x0:x1] = self.mask[y0 - self.top:y1 - self.top, x0 - self.left:x1 - self.left]
        return full

    def box(self):
        """(x_min, y_min, x_max, y_max) inclusive, image pixels; None when empty."""
        extent = mask_extent(self.mask)
        return None if extent is None else tuple(v + o for v, o in zip(extent, (self.left, self.top) * 2))

    def bop_figures(self, width: int, height: int) -> tuple:
        """(in-image mask (H,W) bool, px_count_all, bbox_obj [x, y, w, h]) as the BOP toolkit
        counts them: the count and box include the part outside the image, w = x_max - x_min,
        and an empty silhouette's box is [-1, -1, -1, -1]."""
        box = self.box()
        bbox_obj = [-1, -1, -1, -1] if box is None else [box[0], box[1], box[2] - box[0], box[3] - box[1]]
        return self.in_image(width, height), self.count, bbox_obj


def _window(model, pose, K, width: int, height: int):
    """(lo, hi) pixel corners of the window that holds the silhouette, within the 3x canvas."""
    lo, hi = np.array([-width, -height]), np.array([2 * width, 2 * height])
    uv, z = project(K, pose, model.corners)
    if np.all(z > 0):
        lo, hi = (np.clip(np.floor(uv.min(axis=0)).astype(int) - 1, lo, hi),
                  np.clip(np.ceil(uv.max(axis=0)).astype(int) + 2, lo, hi))
    return lo, hi


def silhouettes(renderer, instances, K: np.ndarray, width: int, height: int) -> list:
    """`Silhouette` of each of ``instances`` ((model, 4x4 pose) pairs) rendered alone, each in
    its own window: a render's cost grows with its pixels, so one window per instance is
    cheaper than whole images shared by instances that cannot hide each other."""
    return [silhouette(renderer, model, pose, K, width, height) for model, pose in instances]


def silhouette(renderer, model, pose: np.ndarray, K: np.ndarray, width: int, height: int) -> Silhouette:
    """``model`` rendered alone at ``pose`` (4x4) on the image plane extended to
    [-W, 2W) x [-H, 2H) pixels."""
    lo, hi = _window(model, pose, K, width, height)
    if np.any(hi <= lo):
        return Silhouette(np.zeros((0, 0), dtype=bool), 0, 0)
    window = np.array(K, dtype=np.float64)
    window[0, 2] -= lo[0]
    window[1, 2] -= lo[1]
    ids, _ = renderer.render_masks([(model, pose)], window, int(hi[0] - lo[0]), int(hi[1] - lo[1]))
    return Silhouette(ids > 0, int(lo[0]), int(lo[1]))


def rendered_silhouette(renderer, model, pose: np.ndarray, K: np.ndarray, width: int, height: int):
    """(in-image mask (H,W) bool, px_count_all, bbox_obj) of ``model`` rendered alone at
    ``pose`` (4,4) metres; as the BOP toolkit, px_count_all and bbox_obj include the part
    outside the image."""
    return silhouette(renderer, model, pose, np.asarray(K, dtype=np.float64), width, height).bop_figures(width, height)
