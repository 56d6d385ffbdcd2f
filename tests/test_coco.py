"""scene_gt_coco.json of the BOP export, read back with pycocotools (the COCO API, an
independent RLE decoder), against the shards' instance maps and the rendered silhouettes."""

import json

import numpy as np
import pytest
from pycocotools import mask as coco_mask
from pycocotools.coco import COCO
from scipy.spatial import Delaunay

from kpgen.datasets.convert.to_bop import export_bop
from kpgen.datasets.formats.coco import rle_encode
from kpgen.datasets.store.shards import Dataset
from kpgen.geometry import project
from synthetic_bop import FRAMES, H, K, SCENES, W, synthetic_dataset


# --------------------------------------------------------------------------- the encoder


def test_rle_of_a_small_mask_is_the_column_major_runs():
    mask = np.array([[0, 1, 1],
                     [0, 0, 1]], bool)  # columns top-down: 0 0 | 1 0 | 1 1
    assert rle_encode(mask) == {"counts": [2, 1, 1, 2], "size": [2, 3]}
    assert rle_encode(~mask) == {"counts": [0, 2, 1, 1, 2], "size": [2, 3]}  # starts set: a zero run first
    assert rle_encode(np.zeros((4, 5), bool))["counts"] == [20]
    assert rle_encode(np.ones((4, 5), bool))["counts"] == [0, 20]


@pytest.mark.parametrize("shape", [(1, 1), (3, 7), (48, 64), (65, 31)])
def test_rle_matches_the_coco_api(shape):
    rng = np.random.default_rng(sum(shape))
    masks = [rng.random(shape) < p for p in (0.0, 0.3, 0.95, 1.0)]
    masks.append(np.zeros(shape, bool))
    masks[-1][shape[0] // 2:, shape[1] // 3:] = True  # one blob
    for mask in masks:
        ours = rle_encode(mask)
        compressed = coco_mask.frPyObjects(ours, *shape)  # the COCO API reads our uncompressed RLE ...
        assert np.array_equal(coco_mask.decode(compressed).astype(bool), mask)
        # ... and its own encoder gives the same runs
        assert compressed["counts"] == coco_mask.encode(np.asfortranarray(mask.astype(np.uint8)))["counts"]
        assert coco_mask.area(compressed) == mask.sum()


# --------------------------------------------------------------------------- the export


@pytest.fixture(scope="module")
def exported(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("coco")
    made = synthetic_dataset(root, renderer)
    bop = root / "lmo_like"
    export_bop(made["dataset"], bop, renderer=renderer)
    return dict(made, bop=bop, original=Dataset(made["dataset"]))


def scene_coco(bop, scene):
    path = bop / "test" / f"{scene:06d}" / "scene_gt_coco.json"
    return COCO(str(path)), json.loads(path.read_text())


def test_coco_header_images_and_categories(exported):
    for scene, frames in enumerate(SCENES):
        coco, doc = scene_coco(exported["bop"], scene)
        assert set(doc) == {"info", "licenses", "categories", "images", "annotations"}
        assert doc["categories"] == [{"id": 1, "name": "1", "supercategory": "lmo_like"},
                                     {"id": 2, "name": "2", "supercategory": "lmo_like"}]
        assert sorted(coco.getImgIds()) == list(range(len(frames)))
        for image in doc["images"]:
            assert image["file_name"] == f"rgb/{image['id']:06d}.png"
            assert (exported["bop"] / "test" / f"{scene:06d}" / image["file_name"]).is_file()
            assert (image["width"], image["height"]) == (W, H)
        ids = [a["id"] for a in doc["annotations"]]
        assert ids == list(range(1, len(ids) + 1))  # numbered per scene from 1


def hull_box(uv):
    """[x, y, w, h] of the image's pixel centres inside the convex hull of the projected
    points ``uv`` (N,2): a convex model's silhouette, found without a renderer."""
    u0, v0 = np.maximum(np.floor(uv.min(axis=0)).astype(int), 0)
    u1, v1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int), [W - 1, H - 1])
    us, vs = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
    inside = Delaunay(uv).find_simplex(np.column_stack([us.ravel(), vs.ravel()])) >= 0
    us, vs = us.ravel()[inside], vs.ravel()[inside]
    return [us.min(), vs.min(), us.max() - us.min() + 1, vs.max() - vs.min() + 1]


def test_coco_masks_areas_boxes_and_categories(exported, renderer):
    """Every instance with a visible pixel has one annotation: its decoded mask is the
    shard's instance map, its area the mask's pixel count, its category the obj_id, its box
    the tight box of the object rendered alone, cut to the image (and of the projected
    box's convex hull)."""
    original, models = exported["original"], exported["models"]
    seen = 0
    for scene, frames in enumerate(SCENES):
        coco, _ = scene_coco(exported["bop"], scene)
        for im_id, frame_index in enumerate(frames):
            sample = original[frame_index]
            annotations = coco.loadAnns(coco.getAnnIds(imgIds=[im_id]))
            visible = [k for k in range(len(sample.obj_id)) if (sample.instance == k + 1).any()]
            assert len(annotations) == len(visible)
            for k, annotation in zip(visible, annotations):
                seen += 1
                obj_id, pose = FRAMES[frame_index][k]
                mask = sample.instance == k + 1
                assert annotation["category_id"] == obj_id == sample.obj_id[k]
                assert annotation["iscrowd"] == 0 and annotation["image_id"] == im_id
                assert np.array_equal(coco.annToMask(annotation).astype(bool), mask)
                assert annotation["area"] == mask.sum() == coco_mask.area(coco.annToRLE(annotation))
                alone = renderer.render([(models[obj_id], pose)], K, W, H).instance == 1
                ys, xs = np.nonzero(alone)
                x, y, w, h = annotation["bbox"]
                assert [x, y, w, h] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
                assert [x, y, w, h] == hull_box(project(K, pose, models[obj_id].vertices)[0])
    assert seen == 7  # 8 instances, box 2 of frame 2 wholly hidden


def test_coco_box_is_amodal_and_cut_to_the_image_and_tiny_parts_are_ignored(exported):
    _, first = scene_coco(exported["bop"], 0)
    truncated = next(a for a in first["annotations"] if a["image_id"] == 1 and a["category_id"] == 1)
    x, y, w, h = truncated["bbox"]
    assert x + w == W  # cut by the right border, as BlenderProc's box of mask/
    _, second = scene_coco(exported["bop"], 1)
    occluded = [a for a in second["annotations"] if a["category_id"] == 2]
    assert [a["image_id"] for a in occluded] == [1]  # hidden wholly in image 0: no annotation
    sliver = occluded[0]
    x, y, w, h = sliver["bbox"]
    assert sliver["area"] < 0.1 * w * h and w > 60  # the box spans the hidden part too
    assert sliver["ignore"] is True  # under 10 % visible, as BlenderProc flags it
    assert not any(a["ignore"] for a in first["annotations"] + second["annotations"] if a is not sliver)
