"""`ShardDataset`: kpgen shards as plain tensors for any PyTorch trainer (`kpgen.ShardDataset`).

Each item is a dict of the ``fields`` asked for, torch tensors and numbers, in the conventions
of docs/design.md (metres, OpenCV camera, object-to-camera poses); M is the item's instance
count, K the library's keypoint count. Works with any DataLoader and worker count (HDF5 files
open lazily, one handle per process); `ShardDataset.collate` batches items of different M.
docs/other_trainers.md shows a segmentation network trained on it.
"""

import numpy as np
import torch

from kpgen.datasets.store.shards import Dataset

# field -> what it is (the docstring of each item)
FIELDS = {
    "rgb": "float32 (3,H,W) colour in [0, 1]",
    "depth": "float32 (H,W) sensor depth, metres, 0 = no reading",
    "depth_filled": "float32 (H,W) hole-filled depth, metres",
    "instance": "int64 (H,W) instance map: 0 background, i the i-th instance (1-based)",
    "masks": "uint8 (M,H,W) each instance's visible mask",
    "pose": "float32 (M,3,4) object to camera, metres",
    "K": "float32 (3,3) intrinsics",
    "obj_id": "int64 (M,) object ids of the library",
    "keypoints": "float32 (M,K,3) the library keypoints in the camera frame, metres",
    "boxes": "float32 (M,4) visible boxes x1, y1, x2, y2 in pixels (torchvision's convention); -1 when hidden",
    "visib_fract": "float32 (M,) visible fraction of each instance",
    "index": "int: the item's index",
}
IMAGE_FIELDS = {"rgb": "rgb", "depth": "depth", "depth_filled": "depth_filled", "instance": "instance",
                "masks": "instance"}


class ShardDataset(torch.utils.data.Dataset):
    """The samples of a kpgen dataset folder (`kpgen scenes generate`, `kpgen shards from-*`)
    as dicts of ``fields`` (default: all of `FIELDS`)."""

    def __init__(self, folder, fields=tuple(FIELDS)):
        unknown = sorted(set(fields) - set(FIELDS))
        if unknown:
            raise ValueError(f"unknown fields {', '.join(unknown)}; known: {', '.join(FIELDS)}")
        self.fields = tuple(fields)
        self.data = Dataset(folder)
        records = {r.id: r for r in self.data.records()}
        self.keypoints = {i: np.asarray(r.keypoints, dtype=np.float64) for i, r in records.items()}
        read = {IMAGE_FIELDS[f] for f in self.fields if f in IMAGE_FIELDS}
        self._skip = tuple(f for f in ("rgb", "depth", "depth_filled", "instance") if f not in read)

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, index: int) -> dict:
        sample = self.data.read(int(index), self._skip)
        return {name: self._field(name, sample, int(index)) for name in self.fields}

    def _field(self, name: str, sample, index: int):
        if name == "rgb":
            return torch.from_numpy(np.ascontiguousarray(sample.rgb.transpose(2, 0, 1))).float() / 255.0
        if name in ("depth", "depth_filled"):
            return torch.from_numpy(getattr(sample, name).astype(np.float32) * np.float32(0.001))
        if name == "instance":
            return torch.from_numpy(sample.instance.astype(np.int64))
        if name == "masks":
            count = len(sample.obj_id)
            return torch.from_numpy((sample.instance[None] == np.arange(1, count + 1)[:, None, None]).astype(np.uint8))
        if name == "pose":
            return torch.from_numpy(sample.pose.astype(np.float32))
        if name == "K":
            return torch.from_numpy(sample.K.astype(np.float32))
        if name == "obj_id":
            return torch.from_numpy(sample.obj_id.astype(np.int64))
        if name == "keypoints":
            return torch.from_numpy(self._keypoints(sample))
        if name == "boxes":
            box = sample.bbox_visib.astype(np.float32).reshape(-1, 4)  # x, y, w, h counting pixels
            corners = np.column_stack([box[:, :2], box[:, :2] + box[:, 2:]])
            return torch.from_numpy(np.where(box[:, 2:3] < 0, np.float32(-1), corners).astype(np.float32))
        if name == "visib_fract":
            return torch.from_numpy(sample.visib_fract.astype(np.float32))
        return index

    def _keypoints(self, sample) -> np.ndarray:
        count = len(next(iter(self.keypoints.values()))) if self.keypoints else 0
        out = np.zeros((len(sample.obj_id), count, 3), np.float32)
        for m, (obj, pose) in enumerate(zip(sample.obj_id, sample.pose.astype(np.float64))):
            out[m] = self.keypoints[int(obj)] @ pose[:, :3].T + pose[:, 3]
        return out

    @staticmethod
    def collate(items: list) -> dict:
        """A batch of items: image fields stacked (B, ...) when the images share a size, the
        per-instance fields (M differs) as lists of tensors, numbers as a tensor."""
        batch = {}
        for name in items[0]:
            values = [item[name] for item in items]
            if isinstance(values[0], int):
                batch[name] = torch.tensor(values)
            elif name in ("rgb", "depth", "depth_filled", "instance", "K") and \
                    len({tuple(v.shape) for v in values}) == 1:
                batch[name] = torch.stack(values)
            else:
                batch[name] = values
        return batch
