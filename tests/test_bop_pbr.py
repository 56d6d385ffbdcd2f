"""from_bop on a train_pbr split laid out as BlenderProc's BOP writer writes it: rgb as JPEG,
depth in 0.1 mm units (depth_scale 0.1 per frame), mask/ and mask_visib/ per instance,
scene_gt_info.json, scene_gt_coco.json, world-to-camera poses in scene_camera.json. Made
from a kpgen export of a synthetic dataset with known poses, then converted."""

import json

import cv2
import numpy as np
import pytest

from kpgen.datasets.convert.from_bop import from_bop
from kpgen.datasets.convert.to_bop import export_bop
from kpgen.datasets.formats.bop import shard_box
from kpgen.datasets.store.shards import Dataset
from synthetic_bop import SCENES, synthetic_dataset

DEPTH_SCALE = 0.1  # mm per depth image unit, as BlenderProc's examples write train_pbr depth
HALVED = (0, 0, 1)  # (scene, image, instance) whose mask_visib file loses its left half


def as_blenderproc(scene_dir, rng):
    """Rewrite an exported BOP scene as BlenderProc writes one: JPEG colour, depth in
    DEPTH_SCALE units with a sub-millimetre part (a finer sensor than the shards' mm), and
    scene_camera.json with depth_scale and cam_R_w2c / cam_t_w2c."""
    for png in sorted((scene_dir / "rgb").glob("*.png")):
        cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 95])
        png.unlink()
        depth_path = scene_dir / "depth" / png.name
        mm = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED).astype(np.int64)
        finer = mm * 10 + rng.integers(-4, 5, mm.shape)  # rounds back to the same mm
        cv2.imwrite(str(depth_path), np.where(mm > 0, finer, 0).astype(np.uint16))
    path = scene_dir / "scene_camera.json"
    cameras = json.loads(path.read_text())
    for entry in cameras.values():
        entry.update(depth_scale=DEPTH_SCALE, cam_R_w2c=[1, 0, 0, 0, 1, 0, 0, 0, 1], cam_t_w2c=[0, 0, 0])
    path.write_text(json.dumps(cameras))


@pytest.fixture(scope="module")
def pbr(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("pbr")
    made = synthetic_dataset(root, renderer)
    bop = root / "bop"
    export_bop(made["dataset"], bop, renderer=renderer, split="train_pbr")
    rng = np.random.default_rng(0)
    for scene in range(len(SCENES)):
        as_blenderproc(bop / "train_pbr" / f"{scene:06d}", rng)
    camera = json.loads((bop / "camera.json").read_text())
    (bop / "camera.json").write_text(json.dumps(dict(camera, depth_scale=DEPTH_SCALE)))
    scene, image, instance = HALVED
    mask_path = bop / "train_pbr" / f"{scene:06d}" / "mask_visib" / f"{image:06d}_{instance:06d}.png"
    mask = cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)
    columns = np.flatnonzero(mask.any(axis=0))
    cut = (columns.min() + columns.max()) // 2
    mask[:, :cut] = 0
    cv2.imwrite(str(mask_path), mask)
    summary = from_bop(bop, "train_pbr", root / "again", renderer=renderer)
    return dict(made, bop=bop, summary=summary, original=Dataset(made["dataset"]), again=Dataset(root / "again"),
                cut=cut)


def frames_of(pbr):
    """(scene folder, image id, original sample, imported sample) in import order."""
    index = 0
    for scene, frames in enumerate(SCENES):
        for im_id, frame in enumerate(frames):
            yield pbr["bop"] / "train_pbr" / f"{scene:06d}", im_id, pbr["original"][frame], pbr["again"][index]
            index += 1


def test_pbr_split_is_read_with_its_masks(pbr):
    assert pbr["summary"]["masks"] == {0: "mask_visib", 1: "mask_visib"}
    assert pbr["summary"]["frames_skipped"] == [] and pbr["summary"]["instances_dropped"] == 0
    assert len(pbr["again"]) == 4 and pbr["again"].manifest["source"]["split"] == "train_pbr"


def test_pbr_poses_intrinsics_and_depth_at_scale_0_1(pbr):
    for scene_dir, im_id, a, b in frames_of(pbr):
        assert np.array_equal(a.pose, b.pose) and np.array_equal(a.K, b.K)
        assert np.array_equal(a.obj_id, b.obj_id)
        raw = cv2.imread(str(scene_dir / "depth" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert raw.max() >= 10 * int(a.depth.max()) - 4  # 0.1 mm units: at face value 10x too far
        # value * 0.1 mm, rounded to the shards' mm: the millimetres the frame was made with
        assert np.array_equal(b.depth, a.depth)
        assert np.abs(b.depth.astype(np.float64) - raw * DEPTH_SCALE).max() <= 0.5


def test_pbr_jpeg_colour_is_read(pbr):
    for scene_dir, im_id, a, b in frames_of(pbr):
        jpeg = cv2.imread(str(scene_dir / "rgb" / f"{im_id:06d}.jpg"))[..., ::-1]
        assert np.array_equal(b.rgb, jpeg)
        assert np.abs(b.rgb.astype(int) - a.rgb.astype(int)).mean() < 3  # the JPEG of the original


def test_pbr_masks_and_visibility_come_from_the_files(pbr):
    """The instance map is the mask_visib files, not a rendering: the halved mask comes in
    halved; visib_fract and bbox_visib are scene_gt_info.json's."""
    for scene_dir, im_id, a, b in frames_of(pbr):
        info = json.loads((scene_dir / "scene_gt_info.json").read_text())[str(im_id)]
        expected = a.instance.copy()
        if (int(scene_dir.name), im_id) == HALVED[:2]:
            k = HALVED[2]
            halved = (a.instance == k + 1) & (np.arange(a.instance.shape[1])[None] < pbr["cut"])
            assert halved.sum() > 100
            expected[halved] = 0
        assert np.array_equal(b.instance, expected)
        assert np.array_equal(b.visib_fract, np.float32([entry["visib_fract"] for entry in info]))
        assert b.bbox_visib.tolist() == [shard_box(entry["bbox_visib"]) for entry in info]
    hidden = pbr["again"][2]  # box 2 wholly behind box 1
    assert hidden.visib_fract[1] == 0 and not (hidden.instance == 2).any()
