"""The BOP export job: a kpgen dataset of shards as a BOP folder that the BOP toolkit reads."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from kpgen.datasets.convert.export import load_models, object_entries, staged_export, write_keypoint_record
from kpgen.datasets.formats.bop import (bop_bbox, save_camera, save_models_info, save_scene_camera, save_scene_gt,
                                        save_scene_gt_info)
from kpgen.datasets.formats.coco import instance_annotation, save_scene_gt_coco, scene_gt_coco
from kpgen.datasets.formats.ply import write_model_ply
from kpgen.datasets.store.shards import Dataset, MANIFEST, frame_ids
from kpgen.errors import InputError
from kpgen.geometry import to_homogeneous
from kpgen.io import write_image
from kpgen.render.silhouette import Silhouette, silhouettes
from kpgen.signals import raise_pending_stop, stop_signals_first

__all__ = ["export_bop"]


@stop_signals_first
def export_bop(dataset_dir, bop_dir, renderer, split: str = "test", keypoint_files: bool = True) -> dict:
    """Write the kpgen dataset ``dataset_dir`` as a BOP folder ``bop_dir`` (refused when it
    exists and is not empty). Written to a temporary sibling folder and renamed at the end.
    ``renderer``: the `kpgen.render.renderer.Renderer` that renders the ``mask/`` silhouettes (its
    owner makes and closes it).

    Scenes and images keep the ids of `frame_ids`: those an importer recorded (BOP scene and
    image ids, YCB-Video video and frame numbers, ...), else scene = shard index and image =
    position in the shard:
    ``rgb/IMAGE.png``, ``depth/IMAGE.png`` (the sensor depth, uint16 mm, depth_scale 1.0),
    ``mask/IMAGE_GT.png`` (the instance rendered alone, exact), ``mask_visib/IMAGE_GT.png``
    (from the instance map), ``scene_gt.json``, ``scene_camera.json``, ``scene_gt_info.json``
    (bbox_obj, bbox_visib, px_count_all, px_count_valid, px_count_visib, visib_fract, computed
    from these masks as the BOP toolkit does), ``scene_gt_coco.json`` (COCO instances from the
    same masks, as BlenderProc writes it: see `kpgen.datasets.formats.coco`), ``camera.json`` (from
    the first sample), and
    ``models/obj_XXXXXX.ply`` (mm, see `write_model_ply`) with ``models/models_info.json``
    (`ObjectModel.bop_info`; symmetric objects get ``"kpgen_symmetric": true``, as kpgen knows
    no symmetry transforms to write). With ``keypoint_files``, each model also gets its
    library keypoints as ``obj_XXXXXX_N_kps.txt`` + ``obj_XXXXXX_keypoints.json`` (hash of the
    written PLY), so `from_bop` on the export reuses them instead of running SIFT-FPS; BOP
    tools ignore these files.

    Meshes load from the manifest objects' "mesh" paths and "units". Returns a summary:
    bop_dir, split, scenes, images, instances, objects, notes.
    """
    dataset = Dataset(dataset_dir)
    bop_dir = Path(bop_dir).absolute()
    if bop_dir.exists() and (not bop_dir.is_dir() or any(bop_dir.iterdir())):
        raise InputError("BOP output folder exists and is not empty; choose a new folder", bop_dir)
    manifest_path = Path(dataset_dir) / MANIFEST
    entries = object_entries(dataset, manifest_path)
    models, notes = load_models(entries, manifest_path, bop_names=True)
    with staged_export(bop_dir) as tmp:
        notes += _export_models(tmp / "models", bop_dir / "models", models, entries, dataset_dir, keypoint_files)
        images = instances = 0
        camera = None
        scenes = _scenes(dataset, manifest_path)
        for scene, frames in scenes.items():
            scene_images, scene_instances, first = _export_scene(
                tmp / split / f"{scene:06d}", dataset, frames, models, renderer, manifest_path, (bop_dir.name, split))
            images, instances, camera = images + scene_images, instances + scene_instances, camera or first
        if camera is not None:
            save_camera(tmp / "camera.json", *camera)
    return {"bop_dir": str(bop_dir), "split": split, "scenes": len(scenes), "images": images,
            "instances": instances, "objects": sorted(models), "notes": notes}


def _export_models(models_dir: Path, final_dir: Path, models: dict, entries: dict, dataset_dir,
                   keypoint_files: bool) -> list:
    """``models/`` (written in ``models_dir``, to be renamed ``final_dir``): a PLY per model,
    models_info.json and (with ``keypoint_files``) the library keypoints; the notes of
    `write_model_ply`."""
    models_dir.mkdir()
    info, notes = {}, []
    for obj_id, model in models.items():
        ply = models_dir / f"obj_{obj_id:06d}.ply"
        notes += write_model_ply(ply, model)
        info[obj_id] = model.bop_info()
        if entries[obj_id].get("symmetric"):
            info[obj_id]["kpgen_symmetric"] = True
        if keypoint_files and entries[obj_id].get("keypoints"):
            write_keypoint_record(models_dir, f"obj_{obj_id:06d}", ply, final_dir / ply.name, model, entries[obj_id],
                             dataset_dir)
    save_models_info(models_dir / "models_info.json", info)
    return notes


def _scenes(dataset: Dataset, manifest_path: Path) -> dict:
    """{scene id: [(image id, sample index)] in image order}, scenes in id order; `InputError`
    for an id that is no BOP folder name (0..999999)."""
    scenes = {}
    for index, (scene, im_id) in enumerate(frame_ids(dataset)):
        if not (0 <= scene <= 999999 and 0 <= im_id <= 999999):
            raise InputError(f"frame {[scene, im_id]} of sample {index} has no BOP name (ids 0..999999)",
                             manifest_path)
        scenes.setdefault(scene, []).append((im_id, index))
    return {scene: sorted(frames) for scene, frames in sorted(scenes.items())}


def _export_scene(scene_dir: Path, dataset: Dataset, frames: list, models: dict, renderer, manifest_path: Path,
                  names: tuple) -> tuple:
    """Write the samples ``frames`` ([(image id, sample index)]) as the BOP scene ``scene_dir``
    of ``names`` (BOP dataset, split); (images, instances, (K, width, height) of its first
    image or None)."""
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True)
    scene_gt, scene_camera, scene_info = {}, {}, {}
    coco_images, coco_annotations = [], []
    camera = None
    for im_id, index in frames:
        raise_pending_stop()  # a stop signal that landed in a finaliser was swallowed there
        sample = dataset[index]
        for obj_id in sample.obj_id:
            if int(obj_id) not in models:
                raise InputError(f"sample {index}: object {int(obj_id)} is not in the manifest's objects",
                                 manifest_path)
        height, width = sample.depth.shape
        camera = camera or (sample.K, width, height)
        scene_camera[im_id] = sample.K
        scene_gt[im_id] = [(int(obj_id), pose) for obj_id, pose in zip(sample.obj_id, sample.pose)]
        scene_info[im_id], annotations = _export_image(scene_dir, im_id, sample, models, renderer)
        coco_images.append({"id": im_id, "file_name": f"rgb/{im_id:06d}.png", "width": width, "height": height})
        coco_annotations += annotations
    save_scene_gt(scene_dir / "scene_gt.json", scene_gt)
    save_scene_camera(scene_dir / "scene_camera.json", scene_camera)
    save_scene_gt_info(scene_dir / "scene_gt_info.json", scene_info)
    save_scene_gt_coco(scene_dir / "scene_gt_coco.json",
                       scene_gt_coco(*names, models, coco_images, coco_annotations))
    return len(frames), sum(len(g) for g in scene_gt.values()), camera


def _export_image(scene_dir: Path, im_id: int, sample, models: dict, renderer) -> tuple:
    """One sample's images and masks written; (its scene_gt_info.json entries, computed from
    the masks as the BOP toolkit does, its COCO annotations from the same masks)."""
    stem = f"{im_id:06d}"
    height, width = sample.depth.shape
    write_image(scene_dir / "rgb" / f"{stem}.png", cv2.cvtColor(sample.rgb, cv2.COLOR_RGB2BGR))
    write_image(scene_dir / "depth" / f"{stem}.png", sample.depth.astype(np.uint16))
    infos, annotations = [], []
    for k, (obj_id, shape) in enumerate(zip(sample.obj_id, _silhouettes(sample, models, renderer))):
        mask, px_all, bbox_obj = shape.bop_figures(width, height)
        visib = sample.instance == k + 1
        write_image(scene_dir / "mask" / f"{stem}_{k:06d}.png", mask.astype(np.uint8) * 255)
        write_image(scene_dir / "mask_visib" / f"{stem}_{k:06d}.png", visib.astype(np.uint8) * 255)
        px_visib = int(visib.sum())
        visib_fract = px_visib / px_all if px_all else 0.0
        if not px_visib:  # as calc_gt_info.py: the box of an instance is left out when none of it is seen
            bbox_obj = [-1, -1, -1, -1]
        infos.append({"bbox_obj": bbox_obj, "bbox_visib": bop_bbox(visib), "px_count_all": px_all,
                      "px_count_valid": int((mask & (sample.depth > 0)).sum()), "px_count_visib": px_visib,
                      "visib_fract": visib_fract})
        annotation = instance_annotation(im_id, int(obj_id), visib, mask, visib_fract)
        if annotation is not None:
            annotations.append(annotation)
    return infos, annotations


def _silhouettes(sample, models: dict, renderer) -> list:
    """The `Silhouette` of each instance of ``sample`` rendered alone.

    In a generated sample (seed >= 0) an instance's visible pixels lie in its silhouette by
    construction, so visib_fract exactly 1 means that the silhouette is the visible mask: it
    is taken from the instance map, not rendered (exact while 9 W H < 2^25, so that no
    fraction below 1 rounds to 1 in float32). The others are rendered by `silhouettes`.
    """
    height, width = sample.instance.shape
    in_view = [sample.seed >= 0 and 9 * width * height < 2 ** 25 and float(f) == 1.0 for f in sample.visib_fract]
    poses = [to_homogeneous(p[:, :3], p[:, 3]) for p in sample.pose.astype(np.float64)]
    rendered = iter(silhouettes(renderer, [(models[int(o)], p) for o, p, seen in zip(sample.obj_id, poses, in_view)
                                           if not seen], np.asarray(sample.K, np.float64), width, height))
    return [Silhouette(sample.instance == k + 1, 0, 0) if seen else next(rendered) for k, seen in enumerate(in_view)]
