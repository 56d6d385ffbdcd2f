"""A contact sheet of views with keypoints drawn: the picture of a `kpgen select` run."""

import cv2
import numpy as np

KEYPOINT_COLOR = (40, 220, 40)  # RGB: SIFT-FPS keypoints
BASELINE_COLOR = (230, 60, 60)  # RGB: plain-FPS baseline
DETECTION_COLOR = (250, 220, 60)  # RGB: raw detections of the view


def draw_view(view, caster, keypoints: np.ndarray, baseline: np.ndarray, tile: int) -> np.ndarray:
    """One view's RGB resized to ``tile`` x ``tile`` with detections (dots), keypoints
    (green rings, filled when visible, numbered) and baseline points (red crosses when visible)."""
    scale = tile / max(view.width, view.height)
    image = cv2.resize(view.rgb, (round(view.width * scale), round(view.height * scale)),
                       interpolation=cv2.INTER_AREA)
    image = np.ascontiguousarray(image)
    for u, v in view.detections.uv * scale:
        cv2.circle(image, (round(u), round(v)), 1, DETECTION_COLOR, -1, cv2.LINE_AA)
    visible, uv = caster.visible(view.K, view.pose, baseline, view.width, view.height)
    for (u, v), seen in zip(uv * scale, visible):
        if seen:
            cv2.drawMarker(image, (round(u), round(v)), BASELINE_COLOR, cv2.MARKER_CROSS, 9, 2)
    visible, uv = caster.visible(view.K, view.pose, keypoints, view.width, view.height)
    for k, ((u, v), seen) in enumerate(zip(uv * scale, visible)):
        if not np.all(np.isfinite([u, v])):
            continue
        centre = (round(u), round(v))
        cv2.circle(image, centre, 5, KEYPOINT_COLOR, -1 if seen else 1, cv2.LINE_AA)
        if seen:
            cv2.putText(image, str(k), (centre[0] + 6, centre[1] - 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.35, KEYPOINT_COLOR, 1, cv2.LINE_AA)
    return image


def contact_sheet(views, caster, keypoints, baseline, title: str, columns: int = 4,
                  tile: int = 256, max_views: int = 8) -> np.ndarray:
    """(H,W,3) uint8 RGB grid of up to ``max_views`` views with a title and legend on top."""
    tiles = [draw_view(v, caster, keypoints, baseline, tile) for v in views[:max_views]]
    legend = [("SIFT-FPS keypoint (filled: visible)", KEYPOINT_COLOR),
              ("plain FPS baseline", BASELINE_COLOR), ("detections", DETECTION_COLOR)]
    return grid(tiles, title, legend, columns, tile)


def grid(tiles, title: str, legend, columns: int, tile: int) -> np.ndarray:
    """(H,W,3) uint8 RGB sheet of ``tiles`` ((h,w,3) uint8, each at most ``tile`` x ``tile``),
    ``columns`` a row, under a title line and a legend line of (text, RGB colour) pairs."""
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * tile + 36, columns * tile, 3), 255, dtype=np.uint8)
    for i, image in enumerate(tiles):
        top, left = 36 + (i // columns) * tile, (i % columns) * tile
        sheet[top:top + image.shape[0], left:left + image.shape[1]] = image
    cv2.putText(sheet, title, (8, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    x = 8
    for text, color in legend:
        cv2.circle(sheet, (x + 4, 28), 4, color, -1, cv2.LINE_AA)
        cv2.putText(sheet, text, (x + 12, 32), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        x += 20 + 7 * len(text)
    return sheet
