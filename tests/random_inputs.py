"""Valid random FFB6D inputs with brute-force KNN in torch: the reference for the network's
tests and the forward benchmark (which adds this folder to its path)."""

import torch

from kpgen.model.net.config import FFB6DConfig
from kpgen.model.net.inputs import FFB6DInputs


def knn(query: torch.Tensor, ref: torch.Tensor, k: int, max_elements: int = 1 << 24) -> torch.Tensor:
    """Brute-force KNN: (B, M, 3) queries, (B, R, 3) references -> (B, M, k) int64, nearest
    first. Works in chunks of queries so that no distance block exceeds ``max_elements``."""
    if k > ref.shape[1]:
        raise ValueError(f"knn: k={k} neighbours requested among only {ref.shape[1]} points")
    b, m, _ = query.shape
    step = max(1, max_elements // max(1, ref.shape[1] * b))
    out = []
    for lo in range(0, m, step):
        d = torch.cdist(query[:, lo:lo + step], ref, compute_mode="donot_use_mm_for_euclid_dist")
        out.append(d.topk(k, dim=2, largest=False, sorted=True).indices)
    return torch.cat(out, dim=1)


def random_inputs(config: FFB6DConfig, batch: int = 1, height: int | None = None,
                  width: int | None = None, n_points: int | None = None,
                  generator: torch.Generator | int | None = None) -> FFB6DInputs:
    """Valid random inputs: a random smooth depth surface seen by a pinhole camera, N distinct
    random pixels on it as points (random colours and unit normals), a shuffled sub-sampling
    pyramid and every KNN index by brute force (``knn``). Same generator seed, same tensors.
    """
    h, w = config.image_size if height is None else (height, width)
    n = config.n_points if n_points is None else n_points
    if isinstance(generator, int) or generator is None:
        generator = torch.Generator().manual_seed(0 if generator is None else generator)
    if n > h * w:
        raise ValueError(f"random_inputs: {n} points need at least as many pixels, image {h}x{w}")
    counts = config.point_counts(n)
    if counts[3] < config.k_neighbors:
        raise ValueError(f"random_inputs: N={n} leaves {counts[3]} level-3 points, fewer than "
                         f"k_neighbors={config.k_neighbors}")
    g = generator

    def rand(*shape):
        return torch.rand(*shape, generator=g)

    # depth: tilted plane + a few Gaussian bumps, 0.5 .. 1.5 m
    vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                            torch.arange(w, dtype=torch.float32), indexing="ij")
    depth = 0.8 + 0.3 * rand(batch, 1, 1) * vv / h + 0.2 * rand(batch, 1, 1) * uu / w
    for _ in range(3):
        cu, cv, amp = rand(batch, 1, 1) * w, rand(batch, 1, 1) * h, 0.3 * (rand(batch, 1, 1) - 0.5)
        depth = depth + amp * torch.exp(-((uu - cu) ** 2 + (vv - cv) ** 2) / (0.02 * h * w))
    f = 1.1 * w
    xyz_map = torch.stack([(uu - w / 2) / f * depth, (vv - h / 2) / f * depth, depth], dim=-1)
    xyz_flat = xyz_map.reshape(batch, h * w, 3)

    rgb = rand(batch, 3, h, w)
    choose = torch.stack([torch.randperm(h * w, generator=g)[:n] for _ in range(batch)])
    pts_xyz = torch.gather(xyz_flat, 1, choose.unsqueeze(-1).expand(batch, n, 3))
    pts_rgb = torch.gather(rgb.reshape(batch, 3, h * w), 2,
                           choose.unsqueeze(1).expand(batch, 3, n)).transpose(1, 2)
    normal = torch.randn(batch, n, 3, generator=g)
    normal = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    points = torch.cat([pts_xyz, pts_rgb, normal], dim=-1).contiguous()

    k = config.k_neighbors
    xyz = [pts_xyz.contiguous()]
    neighbors, pool, up = [], [], []
    for i in range(4):
        cur = xyz[i]
        perm = torch.stack([torch.randperm(cur.shape[1], generator=g) for _ in range(batch)])
        sub = torch.gather(cur, 1, perm[:, :counts[i + 1], None].expand(batch, counts[i + 1], 3))
        xyz.append(sub.contiguous())
        neighbors.append(knn(cur, cur, k))
        pool.append(knn(sub, cur, k))
        up.append(knn(cur, sub, 1))

    r2p, p2r = [], []
    for st in config.fusion_stages(h, w):
        s = st["stride"]
        stage_map = xyz_map[:, ::s, ::s].reshape(batch, -1, 3).contiguous()
        pts = xyz[st["point_level"]]
        r2p.append(knn(pts, stage_map, config.r2p_neighbors))
        p2r.append(knn(stage_map, pts, 1))
    return FFB6DInputs(rgb=rgb, points=points, choose=choose, xyz=xyz, neighbors=neighbors,
                       pool=pool, up=up, r2p=r2p, p2r=p2r)
