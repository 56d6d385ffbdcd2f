"""The input contract of the FFB6D network (``kpgen.model.net.ffb6d.FFB6D.forward``).

The input pipeline (``kpgen.model.data.pipeline``) produces exactly :class:`FFB6DInputs`
(the tests build valid random ones with brute-force KNN, ``tests/random_inputs.py``).
Notation: B batch, H x W image (multiples of 8), N points, four encoder stages with
random sub-sampling by ``config.sub_sampling`` (4): N_0 = N, N_{i+1} = N_i // 4 (i = 0..3), so
five point levels N_0..N_4 (12288, 3072, 768, 192, 48 for the full configuration).

Point levels (sub-sampling is chosen by the pipeline): the level-(i+1) points are the first
N_{i+1} points of level i after a seeded random shuffle of level i (the shuffle order is the
level's point order). ``xyz[0] = points[..., :3]``.

Fusion stages, s = 0..6: the rows of ``kpgen.model.stages.FUSIONS``, the one stage
table (``FFB6DConfig.fusion_stages`` gives each row's map size and switches). Each pairs a CNN
feature map of size H_s x W_s = H/S x W/S with the points of one level. The XYZ map of a stage is
the full-resolution camera-frame XYZ map (back-projected depth, metres) resized to H_s x W_s with
nearest interpolation, i.e. ``xyz_map[::S, ::S]`` (pixel (v, u) of the stage map is full-image
pixel (S*v, S*u)); pixels without depth keep xyz = 0 (as the official pipeline). Pixel indices
into a stage map are flat: v * W_s + u.

All index tensors are int64 and 0-based. KNN is by Euclidean distance in 3D, nearest first.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from kpgen.model.stages import FUSIONS, POINT_STAGES

from kpgen.model.net.config import FFB6DConfig


@dataclass
class FFB6DInputs:
    """One batch for ``FFB6D.forward``; shapes for batch B, image H x W, levels N_0..N_4.

    rgb: float32 (B, 3, H, W), RGB in [0, 1] (the model applies the ImageNet normalisation).
    points: float32 (B, N, 9): xyz (m, camera frame), rgb in [0, 1], unit normal (camera frame).
    choose: int64 (B, N): flat pixel index v * W + u of each point in the full image.
    xyz: 5 float32 tensors, xyz[i] (B, N_i, 3), the level-i points (xyz[0] = points[..., :3];
        xyz[i+1] = xyz[i][first N_{i+1} after the pipeline's seeded shuffle]). The network reads
        xyz[0..3]; xyz[4] is kept for the fusion indices of encoder stage 3.
    neighbors: 4 int64 tensors, neighbors[i] (B, N_i, K): K nearest level-i points of each
        level-i point, itself included (first). K = config.k_neighbors (16).
    pool: 4 int64 tensors, pool[i] (B, N_{i+1}, K): K nearest level-i points of each
        level-(i+1) point (the encoder max-pools stage i's features over them).
    up: 4 int64 tensors, up[i] (B, N_i, 1): the nearest level-(i+1) point of each level-i point
        (decoder nearest up-sampling).
    r2p: 7 int64 tensors (the fusion stages), r2p[s] (B, N_l, R): the R nearest pixels of the
        stage-s XYZ map (flat index into H_s x W_s) of each point of the stage's level l, by 3D
        distance. R = config.r2p_neighbors (16). ``None`` allowed where that stage's
        pixel-to-point fusion is switched off.
    p2r: 7 int64 tensors, p2r[s] (B, H_s * W_s, 1): the nearest level-l point of each pixel of
        the stage-s XYZ map. ``None`` allowed where point-to-pixel fusion is switched off.
    """

    rgb: torch.Tensor
    points: torch.Tensor
    choose: torch.Tensor
    xyz: list
    neighbors: list
    pool: list
    up: list
    r2p: list
    p2r: list

    @property
    def batch_size(self) -> int:
        return self.rgb.shape[0]

    @classmethod
    def from_batch(cls, batch: dict) -> "FFB6DInputs":
        """The network's view of a batch from ``kpgen.model.data.dataset.collate`` (made with
        `pipeline_config`): its encoder and decoder fusion indices, in stage order."""
        return cls(rgb=batch["rgb"], points=batch["points"], choose=batch["choose"], xyz=batch["xyz"],
                   neighbors=batch["neighbors"], pool=batch["pool"], up=batch["up"],
                   r2p=batch["r2p_enc"] + batch["r2p_dec"], p2r=batch["p2r_enc"] + batch["p2r_dec"])

    def to(self, device, non_blocking: bool = False) -> "FFB6DInputs":
        """A copy with every tensor moved to ``device``."""
        def move(x):
            if isinstance(x, list):
                return [move(v) for v in x]
            return None if x is None else x.to(device, non_blocking=non_blocking)
        return FFB6DInputs(**{f.name: move(getattr(self, f.name)) for f in dataclasses.fields(self)})

    def point_counts(self) -> list[int]:
        return [x.shape[1] for x in self.xyz]

    def check(self, config: FFB6DConfig, check_ranges: bool = False) -> None:
        """Raise ``ValueError`` on any shape (and, with ``check_ranges``, index) violation."""
        b, c, h, w = self.rgb.shape
        if c != 3 or h % 8 or w % 8:
            raise ValueError(f"rgb must be (B, 3, H, W) with H, W multiples of 8, got "
                             f"{tuple(self.rgb.shape)}")
        n = self.points.shape[1]
        counts = config.point_counts(n)

        def need(name, t, shape, hi=None):
            if t is None:
                raise ValueError(f"{name} is None but the configuration needs it")
            if tuple(t.shape) != tuple(shape):
                raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {tuple(shape)}")
            if check_ranges and hi is not None and t.numel():
                lo_v, hi_v = int(t.min()), int(t.max())
                if lo_v < 0 or hi_v >= hi:
                    raise ValueError(f"{name} holds indices in [{lo_v}, {hi_v}], valid [0, {hi})")

        need("points", self.points, (b, n, config.in_channels))
        need("choose", self.choose, (b, n), h * w)
        levels, fusions = POINT_STAGES, len(FUSIONS)
        for name, lst, length in (("xyz", self.xyz, levels + 1), ("neighbors", self.neighbors, levels),
                                  ("pool", self.pool, levels), ("up", self.up, levels),
                                  ("r2p", self.r2p, fusions), ("p2r", self.p2r, fusions)):
            if len(lst) != length:
                raise ValueError(f"{name} needs {length} tensors, got {len(lst)}")
        k = config.k_neighbors
        for i in range(levels + 1):
            need(f"xyz[{i}]", self.xyz[i], (b, counts[i], 3))
        for i in range(levels):
            need(f"neighbors[{i}]", self.neighbors[i], (b, counts[i], k), counts[i])
            need(f"pool[{i}]", self.pool[i], (b, counts[i + 1], k), counts[i])
            need(f"up[{i}]", self.up[i], (b, counts[i], 1), counts[i + 1])
        for s, st in enumerate(config.fusion_stages(h, w)):
            hs, ws = st["map_size"]
            nl = counts[st["point_level"]]
            if st["r2p"]:
                need(f"r2p[{s}]", self.r2p[s], (b, nl, config.r2p_neighbors), hs * ws)
            if st["p2r"]:
                need(f"p2r[{s}]", self.p2r[s], (b, hs * ws, 1), nl)
