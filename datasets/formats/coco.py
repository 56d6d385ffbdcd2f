"""COCO "instances" annotations of a BOP scene (``scene_gt_coco.json``), as BlenderProc's BOP
writer and the BOP toolkit's ``calc_gt_coco`` write them, so that detectors trained on BOP
data (Mask R-CNN and the like) read a kpgen export as they read a ``train_pbr`` folder.

Per scene one document: ``categories`` (``id`` = obj_id, ``name`` = the id as text, as
BlenderProc names them, so that class lists like ``("1", "2")`` match), ``images`` (``id`` =
im_id, ``file_name`` relative to the scene folder), ``annotations`` (ids 1, 2, ... in image
then instance order; instances with no visible pixel get none). An annotation's
``segmentation`` is the uncompressed RLE of the visible mask, ``area`` its pixel count,
``bbox`` the amodal box ``[x, y, w, h]`` (w, h count pixels) of the whole silhouette as far
as it lies inside the image, ``ignore`` true below 10 % visibility.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kpgen.datasets.formats.bop import bop_bbox, shard_box
from kpgen.io import write_atomic

__all__ = ["rle_encode", "instance_annotation", "scene_gt_coco", "save_scene_gt_coco", "IGNORE_BELOW"]

IGNORE_BELOW = 0.1  # visib_fract under which BlenderProc flags an annotation "ignore"


def rle_encode(mask: np.ndarray) -> dict:
    """COCO's uncompressed run-length encoding of a boolean (H,W) mask:
    ``{"counts": [int, ...], "size": [H, W]}``, runs over the pixels in column-major order,
    alternately unset and set, the first run unset (0 when the first pixel is set)."""
    flat = np.asarray(mask, dtype=bool).ravel(order="F")
    changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    counts = np.diff(np.concatenate(([0], changes, [flat.size]))).tolist()
    if flat.size and flat[0]:
        counts.insert(0, 0)
    return {"counts": counts, "size": [int(mask.shape[0]), int(mask.shape[1])]}


def instance_annotation(image_id: int, obj_id: int, visible: np.ndarray, silhouette: np.ndarray,
                        visib_fract: float) -> dict | None:
    """The annotation (without its ``id``) of one instance: ``visible`` (H,W) bool its visible
    pixels, ``silhouette`` (H,W) bool the whole object rendered alone, cut to the image; None
    when either is empty (BlenderProc writes no annotation then)."""
    if not visible.any() or not silhouette.any():
        return None
    height, width = visible.shape
    return {"image_id": int(image_id), "category_id": int(obj_id), "iscrowd": 0, "area": int(visible.sum()),
            "bbox": shard_box(bop_bbox(silhouette)), "segmentation": rle_encode(visible),
            "width": int(width), "height": int(height), "ignore": bool(visib_fract < IGNORE_BELOW)}


def scene_gt_coco(dataset: str, split: str, obj_ids, images: list, annotations: list) -> dict:
    """The scene's COCO document: ``obj_ids`` the library's, ``images`` [{id, file_name, width,
    height}], ``annotations`` those of `instance_annotation` (numbered here, from 1).
    Nothing in it depends on the clock, so an export made twice is the same bytes."""
    return {
        "info": {"description": f"{dataset}_{split}", "url": "", "version": "1.0", "contributor": "kpgen"},
        "licenses": [],
        "categories": [{"id": int(i), "name": str(int(i)), "supercategory": dataset} for i in sorted(obj_ids)],
        "images": images,
        "annotations": [{"id": n, **annotation} for n, annotation in enumerate(annotations, 1)],
    }


def save_scene_gt_coco(path: Path, document: dict):
    """Write a `scene_gt_coco` document as compact JSON (RLE counts are long), whole or not at all."""
    write_atomic(path, (json.dumps(document) + "\n").encode())
