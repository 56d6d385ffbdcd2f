"""`kpgen shards export-bop` read back with a reader that is not kpgen's: plain json,
plyfile, OpenCV and numpy, checked against the BOP format as the BOP toolkit documents it
(docs/bop_datasets_format.md of thodan/bop_toolkit) and computes it (scripts/calc_gt_info.py,
calc_gt_masks.py, calc_model_info.py; misc.calc_2d_bbox).

The truth side is the source dataset read through kpgen's shard reader, its box meshes read
with plyfile, and the silhouettes of the (convex) boxes found without a renderer: the image's
pixel centres inside the convex hull of the model's vertices projected with the exported
K, R and t.

The source is `synthetic_bop.synthetic_dataset` (two boxes, four frames in two shards) made
over in two ways: its sensor depth gets holes (its filled depth keeps none), so that the
sensor depth, the filled depth and px_count_valid tell apart; and the first shard records BOP
frame ids (scene 5, images 3 and 10) as an importer does, while the second keeps the default
(scene = shard index 1, image = position 0, 1).
"""

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from plyfile import PlyData
from scipy.spatial import Delaunay

from kpgen.cli.main import main
from kpgen.datasets.convert.to_bop import export_bop
from kpgen.datasets.store.shards import Dataset, frame_ids, read_manifest, write_manifest, write_shard
from kpgen.geometry import to_homogeneous
from kpgen.render.silhouette import rendered_silhouette
from synthetic_bop import FRAMES, H, K, W, synthetic_dataset

# (scene_id, im_id) of samples 0..3: shard 0 with recorded frames, shard 1 without.
RECORDED = [[5, 3], [5, 10]]
IDS = [(5, 3), (5, 10), (1, 0), (1, 1)]
SCENE_DIRS = ["000001", "000005"]


def holes(shape) -> np.ndarray:
    """(H,W) bool: where the made-over sensor depth reads 0 (every 5th pixel on a diagonal)."""
    v, u = np.mgrid[:shape[0], :shape[1]]
    return (u + v) % 5 == 0


@pytest.fixture(scope="module")
def export(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("bop_format")
    made = synthetic_dataset(root, renderer)
    folder = made["dataset"]
    source = Dataset(folder)
    manifest, shards, start = read_manifest(folder), [], 0
    for entry in manifest["shards"]:
        samples = [source[start + i] for i in range(entry["samples"])]
        start += entry["samples"]
        samples = [dataclasses.replace(s, depth=np.where(holes(s.depth.shape), 0, s.depth).astype(np.uint16),
                                       depth_filled=s.depth) for s in samples]
        shards.append(write_shard(folder / entry["file"], samples))
    shards[0]["frames"] = RECORDED
    write_manifest(folder, dict(manifest, shards=shards))
    bop = root / "bop"
    result = CliRunner().invoke(main, ["shards", "export-bop", str(folder), str(bop)])
    assert result.exit_code == 0, (result.output, result.exception)
    original = Dataset(folder)
    assert frame_ids(original) == IDS  # the truth side reads the ids made above
    return {"bop": bop, "summary": json.loads(result.output), "original": original, "models": made["models"],
            "meshes": {int(o["id"]): Path(o["mesh"]) for o in original.objects}}


# --------------------------------------------------------------------------- plain readers


def read_json(path: Path):
    return json.loads(path.read_text())


def read_png(path: Path) -> np.ndarray:
    assert path.is_file(), path
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image


def ply_vertices(path: Path) -> np.ndarray:
    """(V,3) float64 vertex positions of a PLY, read by plyfile."""
    vertex = PlyData.read(str(path))["vertex"]
    return np.column_stack([vertex["x"], vertex["y"], vertex["z"]]).astype(np.float64)


def scene_dir(bop: Path, scene: int) -> Path:
    return bop / "test" / f"{scene:06d}"


def images(scene: int) -> list:
    """[(im_id, sample index)] of ``scene``."""
    return [(im, i) for i, (s, im) in enumerate(IDS) if s == scene]


def instances():
    """(scene, im_id, sample index, gt index, obj_id, 4x4 source pose) of every instance."""
    for i, (scene, im_id) in enumerate(IDS):
        for k, (obj_id, pose) in enumerate(FRAMES[i]):
            yield scene, im_id, i, k, obj_id, pose


def bop_box(mask: np.ndarray, offset=(0, 0)) -> list:
    """[x, y, w, h] of a bool mask as misc.calc_2d_bbox writes it (w = x_max - x_min, not
    the pixel count), [-1, -1, -1, -1] for an empty mask; ``offset`` (x, y) of pixel (0, 0)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min() + offset[0]), int(ys.min() + offset[1]), int(np.ptp(xs)), int(np.ptp(ys))]


def hull_silhouette(K_, R, t_mm, vertices_mm):
    """(in-image mask (H,W) bool, whole silhouette (h,w) bool, its (x, y) offset) of a convex
    model: the pixel centres inside the convex hull of its projected vertices, on the image
    plane extended by one image size on every side, as calc_gt_info.py renders it."""
    camera = vertices_mm @ np.asarray(R).T + np.asarray(t_mm)
    assert (camera[:, 2] > 0).all()
    uv = np.unique((camera @ np.asarray(K_).T)[:, :2] / camera[:, 2:], axis=0)  # corners split per face: once
    x0, y0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 1, [-W, -H])
    x1, y1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 1, [2 * W - 1, 2 * H - 1])
    us, vs = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
    whole = (Delaunay(uv).find_simplex(np.column_stack([us.ravel(), vs.ravel()])) >= 0).reshape(us.shape)
    in_image = np.zeros((H, W), bool)
    inside = (us >= 0) & (us < W) & (vs >= 0) & (vs < H)
    in_image[vs[inside & whole], us[inside & whole]] = True
    return in_image, whole, (int(x0), int(y0))


def exported_pose(bop: Path, scene: int, im_id: int, k: int):
    """(obj_id, R (3,3), t (3,) mm, K (3,3)) of one instance, as the exported JSON reads."""
    folder = scene_dir(bop, scene)
    entry = read_json(folder / "scene_gt.json")[str(im_id)][k]
    K_ = np.reshape(read_json(folder / "scene_camera.json")[str(im_id)]["cam_K"], (3, 3))
    return entry["obj_id"], np.reshape(entry["cam_R_m2c"], (3, 3)), np.asarray(entry["cam_t_m2c"], float), K_


# --------------------------------------------------------------------------- layout and names


def test_cli_writes_the_bop_layout_with_six_digit_names(export):
    bop, summary = export["bop"], export["summary"]
    assert (summary["scenes"], summary["images"], summary["instances"]) == (2, 4, 8)
    assert sorted(p.name for p in bop.iterdir()) == ["camera.json", "models", "test"]
    assert sorted(p.name for p in (bop / "test").iterdir()) == SCENE_DIRS
    for scene in (1, 5):
        folder = scene_dir(bop, scene)
        expected = {f"{im:06d}.png" for im, _ in images(scene)}
        masks = {f"{im:06d}_{k:06d}.png" for s, im, _, k, _, _ in instances() if s == scene}
        assert {p.name for p in (folder / "rgb").iterdir()} == expected
        assert {p.name for p in (folder / "depth").iterdir()} == expected
        assert {p.name for p in (folder / "mask").iterdir()} == masks
        assert {p.name for p in (folder / "mask_visib").iterdir()} == masks
        keys = {str(im) for im, _ in images(scene)}
        for name in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"):
            table = read_json(folder / name)
            assert set(table) == keys, name
    assert {p.name for p in (bop / "models").glob("*.ply")} == {"obj_000001.ply", "obj_000002.ply"}


# --------------------------------------------------------------------------- scene_gt.json


def test_scene_gt_is_row_major_rotation_and_millimetre_translation(export):
    bop, original = export["bop"], export["original"]
    asymmetric = 0
    for scene in (1, 5):
        gt = read_json(scene_dir(bop, scene) / "scene_gt.json")
        for im_id, index in images(scene):
            sample = original[index]
            entries = gt[str(im_id)]
            assert len(entries) == len(sample.obj_id)
            for entry, obj_id, pose in zip(entries, sample.obj_id, sample.pose):
                assert set(entry) == {"cam_R_m2c", "cam_t_m2c", "obj_id"}
                assert type(entry["obj_id"]) is int and entry["obj_id"] == int(obj_id)
                assert len(entry["cam_R_m2c"]) == 9 and len(entry["cam_t_m2c"]) == 3
                R = np.reshape(entry["cam_R_m2c"], (3, 3))  # saved row-wise
                assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
                np.testing.assert_allclose(R, pose[:, :3], rtol=0, atol=1e-7)
                if not np.allclose(pose[:, :3], pose[:, :3].T, atol=1e-3):
                    asymmetric += 1  # a transposed R fails here
                    assert not np.allclose(R.T, pose[:, :3], atol=1e-3)
                t = np.asarray(entry["cam_t_m2c"])
                np.testing.assert_allclose(t, pose[:, 3].astype(np.float64) * 1000.0, rtol=0, atol=1e-6)
                assert 400 < t[2] < 1000  # mm: the boxes stand 0.5 to 0.9 m away
    assert asymmetric >= 5


# --------------------------------------------------------------------------- images


def test_scene_camera_rgb_and_depth_in_millimetres(export):
    bop, original = export["bop"], export["original"]
    camera = read_json(bop / "camera.json")
    assert (camera["width"], camera["height"]) == (W, H)
    np.testing.assert_allclose([camera["fx"], camera["fy"], camera["cx"], camera["cy"]],
                               [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-6)
    for scene in (1, 5):
        folder = scene_dir(bop, scene)
        cameras = read_json(folder / "scene_camera.json")
        for im_id, index in images(scene):
            sample = original[index]
            entry = cameras[str(im_id)]
            assert len(entry["cam_K"]) == 9
            # row-wise: [fx, 0, cx, 0, fy, cy, 0, 0, 1]; a transposed K puts cx at index 6
            np.testing.assert_allclose(np.reshape(entry["cam_K"], (3, 3)), sample.K, rtol=1e-7)
            np.testing.assert_allclose(np.reshape(entry["cam_K"], (3, 3)), K, rtol=1e-6)
            scale = entry["depth_scale"]
            depth = read_png(folder / "depth" / f"{im_id:06d}.png")
            assert depth.dtype == np.uint16 and depth.shape == (H, W)
            mm = depth.astype(np.float64) * scale
            assert np.array_equal(mm, sample.depth.astype(np.float64))  # the sensor depth, in mm
            assert not np.array_equal(mm, sample.depth_filled.astype(np.float64))  # not the filled one
            assert 400 < np.median(mm[mm > 0]) < 1000
            rgb = read_png(folder / "rgb" / f"{im_id:06d}.png")
            assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
            assert np.array_equal(rgb[..., ::-1], sample.rgb)  # OpenCV reads BGR
            assert not np.array_equal(sample.rgb[..., 0], sample.rgb[..., 2])  # a channel swap would show


# --------------------------------------------------------------------------- masks and gt info


def test_masks_are_binary_visible_part_and_projected_silhouette(export):
    bop, original = export["bop"], export["original"]
    for scene, im_id, index, k, obj_id, _ in instances():
        folder = scene_dir(bop, scene)
        stem = f"{im_id:06d}_{k:06d}.png"
        mask, visib = read_png(folder / "mask" / stem), read_png(folder / "mask_visib" / stem)
        for image in (mask, visib):
            assert image.dtype == np.uint8 and image.shape == (H, W)
            assert set(np.unique(image).tolist()) <= {0, 255}
        mask, visib = mask == 255, visib == 255
        assert np.array_equal(visib, original[index].instance == k + 1)
        assert not (visib & ~mask).any()  # the visible part lies in the silhouette
        exported_id, R, t, K_ = exported_pose(bop, scene, im_id, k)
        assert exported_id == obj_id
        vertices = ply_vertices(bop / "models" / f"obj_{obj_id:06d}.ply")
        hull, _, _ = hull_silhouette(K_, R, t, vertices)
        assert mask.any() and (mask != hull).sum() <= 2, (scene, im_id, k)


class CountingRenderer:
    """The real renderer, counting its mask renders."""

    def __init__(self, renderer):
        self.renderer, self.mask_renders = renderer, 0

    def render_masks(self, *args, **kwargs):
        self.mask_renders += 1
        return self.renderer.render_masks(*args, **kwargs)


def test_instances_wholly_in_view_are_not_rendered_again(export, renderer, tmp_path):
    """An instance of a generated sample with visib_fract 1 has its visible mask as its
    silhouette; the export renders only the others, and every mask/ file equals the
    instance rendered alone."""
    original, models = export["original"], export["models"]
    counting = CountingRenderer(renderer)
    export_bop(original.folder, tmp_path / "bop", counting)
    fractions = [float(f) for index in range(len(original)) for f in original[index].visib_fract]
    assert 0 < counting.mask_renders <= sum(f < 1 for f in fractions) < len(fractions)
    for scene, im_id, index, k, obj_id, _ in instances():
        mask = read_png(scene_dir(tmp_path / "bop", scene) / "mask" / f"{im_id:06d}_{k:06d}.png") == 255
        pose = original[index].pose[k].astype(np.float64)
        alone = rendered_silhouette(renderer, models[obj_id], to_homogeneous(pose[:, :3], pose[:, 3]), K, W, H)[0]
        assert np.array_equal(mask, alone), (scene, im_id, k)


def test_scene_gt_info_counts_fractions_and_boxes(export):
    bop = export["bop"]
    seen = {"occluded": 0, "truncated": 0, "hidden": 0}
    for scene, im_id, index, k, obj_id, _ in instances():
        folder = scene_dir(bop, scene)
        info = read_json(folder / "scene_gt_info.json")[str(im_id)]
        assert len(info) == len(FRAMES[index])
        entry = info[k]
        assert {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                "visib_fract"} <= set(entry)
        stem = f"{im_id:06d}_{k:06d}.png"
        mask = read_png(folder / "mask" / stem) == 255
        visib = read_png(folder / "mask_visib" / stem) == 255
        depth = read_png(folder / "depth" / f"{im_id:06d}.png")
        _, R, t, K_ = exported_pose(bop, scene, im_id, k)
        in_image, whole, offset = hull_silhouette(K_, R, t, ply_vertices(bop / "models" / f"obj_{obj_id:06d}.ply"))

        assert entry["px_count_visib"] == visib.sum()
        assert entry["bbox_visib"] == bop_box(visib)
        # the whole silhouette, the part outside the image included
        assert abs(entry["px_count_all"] - int(whole.sum())) <= 2
        # calc_gt_info.py leaves the box of a wholly hidden instance at -1 (tested below)
        seen_box = entry["bbox_obj"] if entry["px_count_visib"] else bop_box(mask)
        assert np.abs(np.subtract(seen_box, bop_box(whole, offset))).max() <= 1
        assert entry["px_count_valid"] == (mask & (depth > 0)).sum() < mask.sum()
        expected = entry["px_count_visib"] / entry["px_count_all"] if entry["px_count_all"] else 0.0
        assert entry["visib_fract"] == pytest.approx(expected, rel=1e-12)
        truncated = whole.sum() > in_image.sum()  # cut by the image border
        if truncated:
            seen["truncated"] += 1
            assert entry["px_count_all"] > mask.sum()
            x, _, w, _ = entry["bbox_obj"]
            assert x + w >= W  # not clipped to the image
        else:
            assert entry["px_count_all"] == mask.sum()
            assert seen_box == bop_box(mask)
        if entry["px_count_visib"] == 0:
            seen["hidden"] += 1
            assert entry["visib_fract"] == 0.0 and entry["bbox_visib"] == [-1, -1, -1, -1]
        elif entry["visib_fract"] < 1 and not truncated:
            seen["occluded"] += 1
    assert seen == {"occluded": 2, "truncated": 1, "hidden": 1}


def test_bbox_obj_of_a_wholly_hidden_instance_is_minus_one_as_calc_gt_info_writes(export):
    """calc_gt_info.py computes bbox_obj only `if px_count_visib > 0` and leaves it
    [-1, -1, -1, -1] otherwise; box 2 of frame 2 (scene 1, image 0) is wholly hidden."""
    info = read_json(scene_dir(export["bop"], 1) / "scene_gt_info.json")["0"][1]
    assert info["px_count_visib"] == 0 and info["px_count_all"] > 0
    assert info["bbox_obj"] == [-1, -1, -1, -1]


# --------------------------------------------------------------------------- models


def test_models_are_millimetre_plys_with_their_bop_info(export):
    bop = export["bop"]
    info = read_json(bop / "models" / "models_info.json")
    assert set(info) == {"1", "2"}
    for obj_id, mesh in export["meshes"].items():
        path = bop / "models" / f"obj_{obj_id:06d}.ply"
        ply = PlyData.read(str(path))
        assert {"x", "y", "z", "nx", "ny", "nz"} <= {p.name for p in ply["vertex"].properties}
        vertices = ply_vertices(path)
        source = ply_vertices(mesh) * 1000.0  # the source box, metres
        # the same points in mm (the export may split vertices per face): each way, one within 1e-3 mm
        distances = np.linalg.norm(vertices[:, None] - source[None], axis=2)
        assert distances.min(axis=1).max() < 1e-3 and distances.min(axis=0).max() < 1e-3
        faces = np.stack(ply["face"]["vertex_indices"])
        assert faces.shape[1] == 3 and faces.min() >= 0 and faces.max() < len(vertices)
        normals = np.column_stack([ply["vertex"][n] for n in ("nx", "ny", "nz")]).astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
        assert (np.sum(normals * vertices, axis=1) > 0).all()  # outward, on a box centred at the origin

        entry = info[str(obj_id)]
        diameter = np.linalg.norm(vertices[:, None] - vertices[None], axis=2).max()  # every pair
        assert entry["diameter"] == pytest.approx(diameter, abs=1e-3)
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        for axis, name in enumerate("xyz"):
            assert entry[f"min_{name}"] == pytest.approx(lo[axis], abs=1e-3)
            assert entry[f"size_{name}"] == pytest.approx(hi[axis] - lo[axis], abs=1e-3)
    assert info["1"]["size_x"] == pytest.approx(100.0, abs=1e-3)  # the 0.10 m side, in mm
