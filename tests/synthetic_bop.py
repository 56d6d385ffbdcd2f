"""A small synthetic kpgen dataset with known poses, for the BOP export tests (COCO
annotations, train_pbr round trip): two coloured boxes, four frames in two shards, each
instance's visib_fract as the generator writes it (visible pixels over the whole
silhouette)."""

import numpy as np
from scipy.spatial.transform import Rotation

from kpgen.datasets.store.shards import (FORMAT, FORMAT_VERSION, Sample, depth_to_mm, shard_name, write_manifest,
                                         write_shard)
from kpgen.geometry import intrinsics, to_homogeneous
from kpgen.mesh import load_model
from kpgen.render.silhouette import silhouettes
from kpgen.objects import ObjectRecord
from meshes import write_box

K = intrinsics(572.4114, 573.57043, 325.2611, 242.04899)  # LineMOD's Kinect
W, H = 640, 480
EXTENTS = {1: (0.10, 0.06, 0.04), 2: (0.05, 0.05, 0.12)}


def _pose(angles, t):
    return to_homogeneous(Rotation.from_euler("xyz", angles, degrees=True).as_matrix(), t)


# Per frame, (obj_id, 4x4 pose) of its instances. Box 1 faces the camera 0.5 m away in frames
# 2 and 3 (114 x 69 px); box 2 lies on its side 0.9 m away behind it (76 x 32 px).
FRAMES = [
    [(1, _pose((20, 30, 10), (0.00, 0.00, 0.80))), (2, _pose((-10, 45, 60), (0.05, 0.03, 0.65)))],  # overlap
    [(1, _pose((5, 5, 5), (0.40, -0.05, 0.75))),  # cut by the right border
     (2, _pose((70, -20, 5), (-0.08, 0.02, 0.90)))],
    [(1, _pose((0, 0, 0), (0.0, 0.0, 0.5))), (2, _pose((0, 90, 0), (0.0, 0.0, 0.9)))],  # box 2 wholly hidden
    [(1, _pose((0, 0, 0), (0.0, 0.0, 0.5))), (2, _pose((0, 90, 0), (0.035, 0.0, 0.9)))],  # a 4 % sliver shows
]
SCENES = [(0, 1), (2, 3)]  # the frames of each shard (BOP scene)


def synthetic_dataset(root, renderer) -> dict:
    """The dataset written under ``root``: {"dataset": its folder, "models": {obj_id:
    ObjectModel}, "frames": FRAMES}. The manifest's keypoints are the box corners, so that
    `export_bop` writes keypoint files and `from_bop` runs no SIFT-FPS."""
    meshes = root / "meshes"
    meshes.mkdir(parents=True)
    models, objects = {}, []
    for obj_id, extents in EXTENTS.items():
        path = write_box(meshes, extents, name=f"box_{obj_id}.ply")
        model = models[obj_id] = load_model(path, units="m", name=f"box_{obj_id}")
        objects.append(ObjectRecord(obj_id, f"box_{obj_id}", str(path), model.mesh_hash, "m", model.diameter,
                                    False, model.corners, model.center, model.corners).to_json())
    samples = []
    for seed, frame in enumerate(FRAMES):
        result = renderer.render([(models[i], p) for i, p in frame], K, W, H)
        depth = depth_to_mm(result.depth)
        whole = [shape.count for shape in silhouettes(renderer, [(models[i], p) for i, p in frame], K, W, H)]
        visible = [np.count_nonzero(result.instance == k) for k in range(1, len(frame) + 1)]
        samples.append(Sample(
            rgb=result.rgb, depth=depth, depth_filled=depth, instance=result.instance, K=K.astype(np.float32),
            obj_id=np.array([i for i, _ in frame], np.int16),
            pose=np.stack([p[:3] for _, p in frame]).astype(np.float32),
            visib_fract=np.divide(visible, whole, dtype=np.float32), bbox_visib=np.full((len(frame), 4), -1, np.int32),
            seed=seed))
    dataset = root / "dataset"
    dataset.mkdir()
    shards = [write_shard(dataset / shard_name(n), [samples[i] for i in frames]) for n, frames in enumerate(SCENES)]
    write_manifest(dataset, {"format": FORMAT, "format_version": FORMAT_VERSION, "objects": objects,
                             "settings": {}, "seed": 0, "shards": shards})
    return {"dataset": dataset, "models": models, "frames": FRAMES}
