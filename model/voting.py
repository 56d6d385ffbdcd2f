"""MeanShift voting of FFB6D keypoints and instance clustering (torch, CPU or CUDA).

Every point of an object votes for each of the K keypoints and for the centre of its object:
vote = point + predicted offset (metres, camera frame). The voted position is the mode of the
votes, found with a Gaussian-kernel MeanShift:

    x  <-  sum_i w_i k(x - v_i) v_i / sum_i w_i k(x - v_i),   k(d) = exp(-|d|^2 / (2 h^2))

with bandwidth ``h`` (metres). Nothing here builds an N x N matrix:

* `grouped_mean_shift` / `mean_shift` (all modes of a vote set, or of many independent groups
  at once, e.g. the centre votes of every class of a frame): the votes are first pre-clustered
  on a voxel grid of cell h/4 (weighted voxel centroids, U << N of them); seeds are the
  centroids of voxels of cell h (most populated first, at most ``max_seeds``); seeds move over
  the voxel centroids, converged seeds within ``merge_radius`` merge densest first, and the
  surviving modes take a few exact steps over all votes. Kernel blocks never exceed ``chunk``
  elements: memory O(S U + M N) for S seeds and M modes, time O(S U) per step.
* `batched_modes` (the densest mode of many vote sets at once, the fast path of
  `vote_keypoints` and `vote_instances`): S seeds and the kernel density are taken from an
  evenly strided subsample of m votes per set (m << n), the densest converged seed is then
  refined by MeanShift on all n votes of its set. Time O(B (S m + n)) per step for B sets;
  the refinement moves it to (within micrometres of) the full-data mode; the subsample only
  picks the basin.

Strided picks (index floor((j + 1/2) n / m)) make the seeds deterministic: no random numbers.
Coordinates are centred per set before the kernel is evaluated, so float32 keeps sub-micrometre
precision far from the camera.

Conventions: points and offsets in metres in the camera frame; keypoint order as FFB6D, the K
keypoints first and the centre last in a ``(K+1, 3)`` result.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

DEFAULT_BANDWIDTH = 0.04  # m
DEFAULT_CHUNK = 1 << 22  # kernel elements per block: 16 MiB of float32


@dataclass(frozen=True)
class MeanShiftResult:
    """Modes of one vote set.

    mode (3,) the mode of highest kernel density; modes (M,3) all distinct modes by decreasing
    density; density (M,) the (weighted) kernel sum at each mode; support (M,) int64 the number
    of points within one bandwidth of each mode; labels (N,) int64 the index into ``modes`` of
    the mode nearest to each point. Metres where it applies.
    """

    mode: torch.Tensor
    modes: torch.Tensor
    density: torch.Tensor
    support: torch.Tensor
    labels: torch.Tensor


def _tensor(x, device=None, dtype=None) -> torch.Tensor:
    """``x`` as a floating tensor (numpy arrays become CPU tensors; float32 unless float64)."""
    t = torch.as_tensor(x, device=device)
    if dtype is not None:
        return t.to(dtype)
    if not t.is_floating_point():
        t = t.to(torch.float32)
    return t


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances (B,S,n) between a (B,S,3) and b (B,n,3), via |a|^2 + |b|^2 - 2 a.b,
    clamped at 0. Centre the inputs first for precision."""
    d2 = torch.baddbmm((b * b).sum(-1).unsqueeze(1), a, b.transpose(1, 2), alpha=-2.0)
    d2 += (a * a).sum(-1, keepdim=True)
    return d2.clamp_min_(0.0)


def _log_kernel(a: torch.Tensor, b: torch.Tensor, scale: float) -> torch.Tensor:
    """scale * |a - b|^2 (B,S,n) for a (B,S,3), b (B,n,3) and scale < 0, in two passes (the
    scale folded into one baddbmm). Tiny positive values from rounding are harmless."""
    out = torch.baddbmm((b * b).sum(-1).unsqueeze(1), a, b.transpose(1, 2), beta=scale, alpha=-2.0 * scale)
    return out.add_((a * a).sum(-1, keepdim=True), alpha=scale)


def _kernel(log_k: torch.Tensor) -> torch.Tensor:
    """exp of the log-kernel in place, the exponent clamped at -60 first: below it exp would
    underflow into subnormal floats, which make CPU arithmetic many times slower. The
    resulting floor, exp(-60) = 9e-27, is negligible against any vote in reach."""
    return log_k.clamp_min_(-60.0).exp_()


def gaussian_weights(a: torch.Tensor, b: torch.Tensor, bandwidth: float) -> torch.Tensor:
    """Gaussian kernel exp(-|a - b|^2 / (2 h^2)) (B,S,n) between a (B,S,3) and b (B,n,3),
    h = ``bandwidth`` m (floored at exp(-60), see `_kernel`)."""
    return _kernel(_log_kernel(a, b, -0.5 / (bandwidth * bandwidth)))


def _shift(seeds: torch.Tensor, points: torch.Tensor, weights: torch.Tensor | None,
           bandwidth: float, iterations: int, tol: float = 0.0):
    """MeanShift of seeds (B,S,3) over points (B,n,3) with weights (B,n) (None = all 1).

    Runs ``iterations`` steps, or fewer once no seed moves more than ``tol`` metres (``tol``
    = 0 never stops early, avoiding a device sync per step). Returns the moved seeds (B,S,3)
    and the weighted kernel sum (B,S) at their positions before the last step (the density
    used to rank them). A seed whose kernel sum underflows to 0 stays where it is.
    """
    w = torch.ones(points.shape[:2], dtype=points.dtype, device=points.device) if weights is None else weights
    # One bmm gives the weighted vote sum and the kernel sum: k @ [w v | w].
    wp = torch.cat([points * w.unsqueeze(-1), w.unsqueeze(-1)], -1)
    scale = -0.5 / (bandwidth * bandwidth)
    pn = ((points * points).sum(-1) * scale).unsqueeze(1)  # (B,1,n), once for all steps
    pt = points.transpose(1, 2)
    x = seeds
    density = torch.zeros(seeds.shape[:2], dtype=seeds.dtype, device=seeds.device)
    for _ in range(iterations):
        log_k = torch.baddbmm(pn, x, pt, alpha=-2.0 * scale).add_((x * x).sum(-1, keepdim=True), alpha=scale)
        acc = torch.bmm(_kernel(log_k), wp)
        density = acc[..., 3]
        moved = acc[..., :3] / density.clamp_min(1e-30).unsqueeze(-1)
        moved = torch.where((density > 0).unsqueeze(-1), moved, x)
        if tol > 0 and float((moved - x).norm(dim=-1).max()) <= tol:
            return moved, density
        x = moved
    return x, density


def _shift_blocks(seeds: torch.Tensor, points: torch.Tensor, weights: torch.Tensor | None,
                  bandwidth: float, iterations: int, tol: float, chunk: int):
    """`_shift` of seeds (G,S,3) over points (G,n,3), a block of seeds at a time so that a
    kernel block has at most ``chunk`` elements (G*s*n). Returns seeds (G,S,3), density (G,S)."""
    g, s_total, n = seeds.shape[0], seeds.shape[1], points.shape[1]
    step = max(1, chunk // max(1, g * n))
    if step >= s_total:
        return _shift(seeds, points, weights, bandwidth, iterations, tol)
    out, dens = [], []
    for start in range(0, s_total, step):
        x, d = _shift(seeds[:, start:start + step], points, weights, bandwidth, iterations, tol)
        out.append(x)
        dens.append(d)
    return torch.cat(out, 1), torch.cat(dens, 1)


def _voxels(points: torch.Tensor, groups: torch.Tensor, cell: float, weights: torch.Tensor | None):
    """Voxel-grid pre-clustering within groups: the weighted centroid of the points (N,3) of
    each occupied voxel of side ``cell`` (m) of each group (N,) int64. Returns centroids (U,3),
    mass (U,) (point count when ``weights`` is None), group (U,), sorted by group."""
    cells = torch.floor(points / cell).to(torch.int64)
    cells -= cells.min(0).values
    span = cells.max(0).values + 1
    keys = ((groups * span[0] + cells[:, 0]) * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, inverse = torch.unique(keys, return_inverse=True)
    u = int(inverse.max()) + 1
    w = torch.ones(points.shape[0], dtype=points.dtype, device=points.device) if weights is None else weights
    mass = torch.zeros(u, dtype=points.dtype, device=points.device).index_add_(0, inverse, w)
    sums = torch.zeros((u, 3), dtype=points.dtype, device=points.device).index_add_(0, inverse, points * w[:, None])
    group = torch.zeros(u, dtype=torch.int64, device=points.device).scatter_(0, inverse, groups)
    keep = mass > 0
    return sums[keep] / mass[keep, None], mass[keep], group[keep]


def _pad(values: torch.Tensor, group: torch.Tensor, n_groups: int):
    """Rows (U,D) sorted by group (U,) into a padded (G,W,D) tensor and its validity (G,W);
    W = the largest group (at least 1)."""
    counts = torch.bincount(group, minlength=n_groups)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(group.shape[0], device=group.device) - starts[group]
    width = max(1, int(counts.max())) if group.numel() else 1
    out = torch.zeros((n_groups, width) + values.shape[1:], dtype=values.dtype, device=values.device)
    out[group, rank] = values
    valid = torch.zeros((n_groups, width), dtype=torch.bool, device=values.device)
    valid[group, rank] = True
    return out, valid


def _top_per_group(score: torch.Tensor, group: torch.Tensor, n_groups: int, limit: int) -> torch.Tensor:
    """Indices of the rows with the ``limit`` highest scores (U,) within each group (U,),
    sorted by group, then by decreasing score."""
    order = torch.argsort(score, descending=True, stable=True)
    order = order[torch.argsort(group[order], stable=True)]
    g = group[order]
    counts = torch.bincount(g, minlength=n_groups)
    rank = torch.arange(g.shape[0], device=g.device) - (torch.cumsum(counts, 0) - counts)[g]
    return order[rank < limit]


def non_maximum_suppression(modes: torch.Tensor, density: torch.Tensor, valid: torch.Tensor,
                            radius: float) -> torch.Tensor:
    """Greedy merging of converged seeds (G,S,3) with densities (G,S) and validity (G,S): a
    seed within ``radius`` (m) of a denser kept seed of its group is dropped. Computed as the
    fixed point of keep_i = valid_i and no kept denser seed j within reach, which equals the
    sequential densest-first greedy result and is reached in a few parallel steps.
    Returns keep (G,S) bool."""
    s = modes.shape[1]
    near = squared_distances(modes, modes) < radius * radius
    idx = torch.arange(s, device=modes.device)
    denser = (density.unsqueeze(1) > density.unsqueeze(2)) | (
        (density.unsqueeze(1) == density.unsqueeze(2)) & (idx[None, None] < idx[None, :, None]))
    blockers = near & denser & valid.unsqueeze(1)  # [g, i, j]: j can suppress i
    keep = valid.clone()
    for _ in range(s):
        new = valid & ~(blockers & keep.unsqueeze(1)).any(-1)
        if bool((new == keep).all()):
            break
        keep = new
    return keep


@dataclass(frozen=True)
class GroupModes:
    """MeanShift modes of G groups of points at once.

    modes (G,M,3) m by decreasing density within a group, valid (G,M) bool (padding false),
    density (G,M), support (G,M) int64 (points within one bandwidth), labels (N,) int64 the
    index into its group's modes of each point's nearest mode.
    """

    modes: torch.Tensor
    valid: torch.Tensor
    density: torch.Tensor
    support: torch.Tensor
    labels: torch.Tensor


def grouped_mean_shift(points, groups=None, bandwidth: float = DEFAULT_BANDWIDTH, iterations: int = 30,
                       seeds=None, weights=None, max_seeds: int = 64, min_seed_count: int = 1,
                       merge_radius: float | None = None, min_support: int = 1, grid: float | None = 0.25,
                       refine_iterations: int = 5, tol: float = 1e-6, chunk: int = DEFAULT_CHUNK) -> GroupModes:
    """Gaussian-kernel MeanShift of points (N,3) m in independent groups (N,) int64 in [0, G)
    (None: one group), all groups in the same batched tensor operations; never O(N^2).

    Method: (1) voxel-grid pre-clustering: within each group the points become the weighted
    centroids of voxels of side ``grid * bandwidth`` (``grid`` None or 0: the points
    themselves), U voxels; (2) seeds: the centroids of the voxels of side ``bandwidth`` holding
    at least ``min_seed_count`` points, the ``max_seeds`` most populated of each group (or, for
    one group, ``seeds``: an int S = S strided points, or (S,3) start positions); (3) seeds move
    over the voxel centroids for at most ``iterations`` steps, stopping once all moved less than
    ``tol`` m; (4) converged seeds within ``merge_radius`` (default ``bandwidth``) merge,
    densest first (`non_maximum_suppression`); (5) each mode takes ``refine_iterations`` exact
    steps over all points of its group, so modes are fixed points of the full-data MeanShift;
    (6) support and nearest-mode labels over all points; modes with fewer than ``min_support``
    points within one bandwidth are dropped, except the densest of each group. Kernel blocks
    hold at most ``chunk`` elements: memory O(G S U) and O(G M n) in blocks (n the largest
    group, S seeds, M modes), never N x N.
    """
    points = _tensor(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(f"points must be (N,3) with N > 0, got {tuple(points.shape)}")
    dev, dt, n_pts = points.device, points.dtype, points.shape[0]
    groups = (torch.zeros(n_pts, dtype=torch.int64, device=dev) if groups is None
              else torch.as_tensor(groups, device=dev).to(torch.int64).reshape(-1))
    if groups.shape[0] != n_pts or int(groups.min()) < 0:
        raise ValueError("groups must be (N,) non-negative integers")
    n_groups = int(groups.max()) + 1
    w = None if weights is None else _tensor(weights, dev, dt).reshape(-1)
    wf = torch.ones(n_pts, dtype=dt, device=dev) if w is None else w
    mass_g = torch.zeros(n_groups, dtype=dt, device=dev).index_add_(0, groups, wf)
    origin = torch.zeros((n_groups, 3), dtype=dt, device=dev).index_add_(0, groups, points * wf[:, None])
    origin = origin / mass_g.clamp_min(1e-30)[:, None]
    centred = points - origin[groups]

    # (1) pre-clustering and the padded point sets
    order = torch.argsort(groups, stable=True)
    full, full_valid = _pad(centred[order], groups[order], n_groups)
    full_w, _ = _pad(wf[order], groups[order], n_groups)
    if grid:
        coarse, mass, cgroup = _voxels(centred, groups, grid * bandwidth, w)
        coarse, _ = _pad(coarse, cgroup, n_groups)
        mass, _ = _pad(mass, cgroup, n_groups)
    else:
        coarse, mass = full, full_w
    # (2) seeds
    if seeds is None:
        s_pts, s_cnt, s_grp = _voxels(centred, groups, bandwidth, None)
        top = _top_per_group(s_cnt, s_grp, n_groups, max_seeds)
        s_pts, s_cnt, s_grp = s_pts[top], s_cnt[top], s_grp[top]
        start, s_valid = _pad(s_pts, s_grp, n_groups)
        s_cnt, _ = _pad(s_cnt, s_grp, n_groups)
        s_valid &= (s_cnt >= min_seed_count) | (torch.arange(start.shape[1], device=dev) == 0)[None]
    else:
        if n_groups != 1:
            raise ValueError("explicit seeds work with one group only")
        if isinstance(seeds, int):
            start = strided_seeds(centred, seeds)
        else:
            start = _tensor(seeds, dev, dt).reshape(-1, 3) - origin[0]
        start = start[None]
        s_valid = torch.ones(start.shape[:2], dtype=torch.bool, device=dev)
    # (3) shift, (4) merge
    moved, density = _shift_blocks(start, coarse, mass, bandwidth, iterations, tol, chunk)
    density = torch.where(s_valid, density, torch.full_like(density, -1.0))
    keep = non_maximum_suppression(moved, density, s_valid, bandwidth if merge_radius is None else merge_radius)
    rank = torch.argsort(torch.where(keep, density, torch.full_like(density, -2.0)), dim=1, descending=True,
                         stable=True)
    width = max(1, int(keep.sum(1).max()))
    rank = rank[:, :width]
    modes = torch.gather(moved, 1, rank.unsqueeze(-1).expand(-1, -1, 3))
    m_valid = torch.gather(keep, 1, rank)
    # (5) refine on all points
    modes, density = _shift_blocks(modes, full, full_w, bandwidth, refine_iterations, tol, chunk)
    # (6) support, labels, dropping weak modes
    support = _support(modes, m_valid, full, full_valid, bandwidth, chunk)
    first = torch.arange(width, device=dev)[None] == 0
    m_valid = m_valid & ((support >= min_support) | first)
    nearest = _nearest(modes, m_valid, full, chunk)
    # compact the valid modes to the front (they stay in density order)
    rank = torch.argsort((~m_valid).to(torch.uint8), dim=1, stable=True)
    remap = torch.empty_like(rank).scatter_(1, rank, torch.arange(width, device=dev).expand_as(rank))
    modes = torch.gather(modes, 1, rank.unsqueeze(-1).expand(-1, -1, 3)) + origin[:, None]
    density = torch.gather(density, 1, rank)
    support = torch.gather(support, 1, rank)
    m_valid = torch.gather(m_valid, 1, rank)
    # labels back in the points' order
    padded_labels = torch.gather(remap, 1, nearest)
    labels = torch.empty(n_pts, dtype=torch.int64, device=dev)
    labels[order] = padded_labels[full_valid]
    return GroupModes(modes, m_valid, density, support, labels)


def _support(modes: torch.Tensor, m_valid: torch.Tensor, points: torch.Tensor, p_valid: torch.Tensor,
             bandwidth: float, chunk: int) -> torch.Tensor:
    """Per mode (G,M) the number of valid points (G,n) within ``bandwidth``; blocks of at most
    ``chunk`` distances."""
    g, m = modes.shape[:2]
    step = max(1, chunk // max(1, g * m))
    support = torch.zeros((g, m), dtype=torch.int64, device=modes.device)
    for start in range(0, points.shape[1], step):
        d2 = squared_distances(modes, points[:, start:start + step])  # (G, M, n)
        support += ((d2 < bandwidth * bandwidth) & p_valid[:, None, start:start + step]).sum(-1)
    return support * m_valid


def _nearest(modes: torch.Tensor, m_valid: torch.Tensor, points: torch.Tensor, chunk: int) -> torch.Tensor:
    """Per point (G,n) the index of its nearest valid mode (G,M); blocks of at most ``chunk``
    distances."""
    g, m = modes.shape[:2]
    if m == 1:
        return torch.zeros(points.shape[:2], dtype=torch.int64, device=points.device)
    step = max(1, chunk // max(1, g * m))
    nearest = []
    for start in range(0, points.shape[1], step):
        d2 = squared_distances(points[:, start:start + step], modes)  # (G, n, M)
        d2.masked_fill_(~m_valid.unsqueeze(1), float("inf"))
        nearest.append(d2.argmin(-1))
    return torch.cat(nearest, 1)


def mean_shift(points, bandwidth: float = DEFAULT_BANDWIDTH, iterations: int = 30, seeds=None,
               weights=None, max_seeds: int = 64, merge_radius: float | None = None,
               min_support: int = 1, **kwargs) -> MeanShiftResult:
    """Gaussian-kernel MeanShift of points (N,3) m without an N x N matrix: the modes, the
    densest one first, their density and support and each point's nearest mode. Method and
    options as `grouped_mean_shift` (one group): voxel-grid pre-clustering of cell
    bandwidth/4, voxel-grid seeds (or ``seeds``: an int S of strided points, or (S,3) start
    positions), merging, exact refinement on all points. Works on the device of ``points``."""
    r = grouped_mean_shift(points, None, bandwidth, iterations, seeds, weights, max_seeds,
                           merge_radius=merge_radius, min_support=min_support, **kwargs)
    v = r.valid[0]
    return MeanShiftResult(r.modes[0, 0], r.modes[0][v], r.density[0][v], r.support[0][v], r.labels)


def strided_seeds(points, count: int) -> torch.Tensor:
    """``count`` of the points (N,3) at evenly strided indices floor((j + 1/2) N / count)."""
    points = _tensor(points)
    n = points.shape[0]
    idx = ((torch.arange(count, device=points.device, dtype=torch.float64) + 0.5) * n / count)
    return points[idx.to(torch.int64).clamp_(max=n - 1)]


def batched_modes(points, counts=None, bandwidth: float = DEFAULT_BANDWIDTH, iterations: int = 5,
                  num_seeds: int = 16, sample: int = 256, refine_iterations: int = 3) -> torch.Tensor:
    """The densest MeanShift mode of each of B vote sets at once: points (B,n,3) m, of which
    the first counts[b] of set b are votes and the rest padding (counts (B,) int, None = all
    n). Returns (B,3) m; NaN for a set without votes.

    Seeds (``num_seeds`` per set) and the density that ranks them come from ``sample`` strided
    votes of each set; ``iterations`` steps move the seeds, then the densest is refined for
    ``refine_iterations`` steps on all votes of its set (see the module docstring).
    """
    points = _tensor(points)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B,n,3), got {tuple(points.shape)}")
    b, n, _ = points.shape
    dev = points.device
    if n == 0:
        return torch.full((b, 3), float("nan"), dtype=points.dtype, device=dev)
    if counts is None:
        count, w = torch.full((b,), n, device=dev, dtype=torch.int64), None
    else:
        count = torch.as_tensor(counts, device=dev).to(torch.int64).reshape(b)
        w = (torch.arange(n, device=dev)[None] < count[:, None]).to(points.dtype)

    def picks(m: int, size: torch.Tensor) -> torch.Tensor:
        """(B,m) strided indices into the first size[b] items of each set."""
        j = (torch.arange(m, device=dev, dtype=torch.float64) + 0.5) / m
        return (j[None] * size[:, None]).to(torch.int64).clamp_(min=0, max=max(n - 1, 0))

    m = min(sample, n)
    sub = torch.gather(points, 1, picks(m, count).unsqueeze(-1).expand(b, m, 3))
    origin = sub.mean(1, keepdim=True)
    sub = sub - origin
    s = min(num_seeds, m)
    seeds = torch.gather(sub, 1, picks(s, torch.full_like(count, m)).unsqueeze(-1).expand(b, s, 3))
    moved, density = _shift(seeds, sub, None, bandwidth, iterations)
    best = torch.gather(moved, 1, density.argmax(1).view(b, 1, 1).expand(b, 1, 3))
    best, _ = _shift(best, points - origin, w, bandwidth, refine_iterations)
    out = (best + origin)[:, 0]
    return torch.where((count > 0).unsqueeze(1), out, torch.full_like(out, float("nan")))


def _stack_votes(points: torch.Tensor, keypoint_offsets: torch.Tensor, center_offsets: torch.Tensor):
    """Votes (K+1,N,3): points (N,3) plus keypoint offsets (K,N,3) and centre offsets (N,3)."""
    offsets = torch.cat([keypoint_offsets, center_offsets.unsqueeze(0)], 0)
    return points.unsqueeze(0) + offsets


def vote_keypoints(points, keypoint_offsets, center_offsets, mask, bandwidth: float = DEFAULT_BANDWIDTH,
                   **kwargs) -> torch.Tensor:
    """Voted keypoints and centre (K+1,3) m of one instance: the MeanShift mode of
    point + offset over the points selected by ``mask`` (N,) bool, for each of the K keypoint
    offsets (K,N,3) and the centre offsets (N,3); camera frame. Keyword arguments go to
    `batched_modes`. NaN rows when the mask is empty."""
    points = _tensor(points)
    mask = torch.as_tensor(mask, device=points.device, dtype=torch.bool)
    kp = _tensor(keypoint_offsets, points.device, points.dtype)
    ctr = _tensor(center_offsets, points.device, points.dtype)
    votes = _stack_votes(points[mask], kp[:, mask], ctr[mask])
    if votes.shape[1] == 0:
        return torch.full((votes.shape[0], 3), float("nan"), dtype=points.dtype, device=points.device)
    return batched_modes(votes, None, bandwidth, **kwargs)


def vote_instances(points, keypoint_offsets, center_offsets, masks, bandwidth: float = DEFAULT_BANDWIDTH,
                   **kwargs) -> torch.Tensor:
    """`vote_keypoints` for I instances at once, one batched MeanShift: masks (I,N) bool.
    Returns (I,K+1,3) m; NaN rows for an empty mask."""
    points = _tensor(points)
    masks = torch.as_tensor(masks, device=points.device, dtype=torch.bool).reshape(-1, points.shape[0])
    kp = _tensor(keypoint_offsets, points.device, points.dtype)
    ctr = _tensor(center_offsets, points.device, points.dtype)
    n_inst, k1 = masks.shape[0], kp.shape[0] + 1
    if n_inst == 0:
        return torch.zeros((0, k1, 3), dtype=points.dtype, device=points.device)
    rows, cols = torch.nonzero(masks, as_tuple=True)  # sorted by instance
    count = torch.bincount(rows, minlength=n_inst)
    width = max(1, int(count.max()))
    rank = torch.arange(rows.shape[0], device=points.device) - (torch.cumsum(count, 0) - count)[rows]
    index = torch.zeros((n_inst, width), dtype=torch.int64, device=points.device)
    index[rows, rank] = cols
    votes = _stack_votes(points, kp, ctr)  # (K+1, N, 3)
    which = torch.arange(k1, device=points.device)
    votes = votes[which[None, :, None], index[:, None, :]]  # (I, K+1, width, 3), one gather
    out = batched_modes(votes.reshape(n_inst * k1, width, 3), count.repeat_interleave(k1), bandwidth, **kwargs)
    return out.reshape(n_inst, k1, 3)


def cluster_centers(votes, bandwidth: float = DEFAULT_BANDWIDTH, min_support: int = 1,
                    groups=None, **kwargs) -> torch.Tensor:
    """Instance labels (N,) int64 of centre votes (N,3) m: MeanShift modes of the votes
    (`grouped_mean_shift`: modes closer than ``bandwidth`` merge, modes with fewer than
    ``min_support`` votes within one bandwidth are dropped) and each vote takes its nearest
    mode, label 0 the densest. Separates the instances of one class; with ``groups`` (N,)
    (e.g. the class of each vote) the groups are clustered independently in one batched call
    and labels count within each group."""
    kwargs.setdefault("min_seed_count", max(1, min_support // 4))
    kwargs.setdefault("tol", 1e-4)  # labels need no micrometres
    kwargs.setdefault("refine_iterations", 2)
    kwargs.setdefault("iterations", 15)
    return grouped_mean_shift(votes, groups, bandwidth, min_support=min_support, **kwargs).labels


def instances_from_predictions(points, seg_labels, center_offsets, keypoint_offsets=None,
                               min_points: int = 30, bandwidth: float = DEFAULT_BANDWIDTH,
                               background: int = 0, **kwargs):
    """Object instances of one frame from per-point predictions.

    points (N,3) m camera frame; seg_labels (N,) int class of each point (``background`` =
    none); center_offsets (N,3) m. The centre votes (point + offset) of every predicted class
    with at least ``min_points`` points are clustered with `cluster_centers`, all classes in
    one batched MeanShift; each cluster of at least ``min_points`` points is one instance.
    ``keypoint_offsets`` (K,N,3) is accepted for call-site symmetry with `vote_instances` and
    not used (instances come from the centre votes, as in FFB6D). Keyword arguments go to
    `grouped_mean_shift`. Returns a list of (class_id int, point_mask (N,) bool tensor),
    classes in increasing order, within a class the densest instance first.
    """
    del keypoint_offsets
    points = _tensor(points)
    seg = torch.as_tensor(seg_labels, device=points.device).reshape(-1).to(torch.int64)
    if seg.shape[0] != points.shape[0]:
        raise ValueError(f"seg_labels has {seg.shape[0]} entries for {points.shape[0]} points")
    votes = points + _tensor(center_offsets, points.device, points.dtype)
    classes, counts = torch.unique(seg, return_counts=True)
    wanted = [c for c, n in zip(classes.tolist(), counts.tolist()) if c != background and n >= min_points]
    if not wanted:
        return []
    lut = torch.full((int(classes.max()) - int(classes.min()) + 1,), -1, dtype=torch.int64, device=points.device)
    lut[torch.tensor(wanted, device=points.device) - int(classes.min())] = torch.arange(len(wanted),
                                                                                         device=points.device)
    group = lut[seg - int(classes.min())]
    idx = torch.nonzero(group >= 0).squeeze(1)
    labels = cluster_centers(votes[idx], bandwidth, min_support=min_points, groups=group[idx], **kwargs)
    # one id per (class, cluster); count them all in one go
    n_max = int(labels.max()) + 1
    inst = group[idx] * n_max + labels
    sizes = torch.bincount(inst, minlength=len(wanted) * n_max).tolist()
    inst_of_point = torch.full((points.shape[0],), -1, dtype=torch.int64, device=points.device)
    inst_of_point[idx] = inst
    out = []
    for gi, cls in enumerate(wanted):
        for c in range(n_max):
            if sizes[gi * n_max + c] >= min_points:
                out.append((int(cls), inst_of_point == gi * n_max + c))
    return out
