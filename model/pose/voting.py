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


@dataclass(frozen=True)
class MeanShiftOptions:
    """How `grouped_mean_shift` searches; lengths in metres."""

    bandwidth: float = DEFAULT_BANDWIDTH
    iterations: int = 30  # most steps of the seeds over the voxel centroids
    max_seeds: int = 64  # seeds per group: the most populated voxels of side bandwidth
    min_seed_count: int = 1  # points a seed voxel must hold
    merge_radius: float | None = None  # converged seeds closer than this merge (None: bandwidth)
    min_support: int = 1  # modes with fewer points within one bandwidth are dropped, but the densest
    grid: float | None = 0.25  # side of the pre-clustering voxels in bandwidths (None or 0: none)
    refine_iterations: int = 5  # exact steps over all points of the group
    tol: float = 1e-6  # a seed that moved less than this has converged
    chunk: int = DEFAULT_CHUNK  # most elements of one kernel block


@dataclass(frozen=True)
class _Groups:
    """Points (N,3) centred per group on its weighted mean ``origin`` (G,3); groups (N,);
    weights (N,) or None; ``order`` sorts the points by group; ``full`` (G,n,3), ``valid``
    (G,n) and ``full_weights`` (G,n) hold them padded per group."""

    centred: torch.Tensor
    groups: torch.Tensor
    weights: torch.Tensor | None
    origin: torch.Tensor
    order: torch.Tensor
    full: torch.Tensor
    valid: torch.Tensor
    full_weights: torch.Tensor

    @property
    def count(self) -> int:
        return self.origin.shape[0]


def grouped_mean_shift(points, groups=None, options: MeanShiftOptions = MeanShiftOptions(), seeds=None,
                       weights=None) -> GroupModes:
    """Gaussian-kernel MeanShift of points (N,3) m in independent groups (N,) int64 in [0, G)
    (None: one group), all groups in the same batched tensor operations; never O(N^2).

    Method (settings in ``options``): (1) voxel-grid pre-clustering: within each group the
    points become the weighted centroids of voxels of side ``grid * bandwidth``, U voxels;
    (2) seeds: the centroids of the voxels of side ``bandwidth`` holding at least
    ``min_seed_count`` points, the ``max_seeds`` most populated of each group (or, for one
    group, ``seeds``: an int S = S strided points, or (S,3) start positions); (3) seeds move
    over the voxel centroids for at most ``iterations`` steps, stopping once all moved less
    than ``tol``; (4) converged seeds within ``merge_radius`` merge, densest first
    (`non_maximum_suppression`); (5) each mode takes ``refine_iterations`` exact steps over
    all points of its group, so modes are fixed points of the full-data MeanShift; (6)
    support and nearest-mode labels over all points; modes with fewer than ``min_support``
    points within one bandwidth are dropped, except the densest of each group. Kernel blocks
    hold at most ``chunk`` elements: memory O(G S U) and O(G M n) in blocks (n the largest
    group, S seeds, M modes), never N x N. Optional point ``weights`` (N,).
    """
    o = options
    g = _centred_groups(points, groups, weights)
    coarse, mass = _coarse_points(g, o)
    start, start_valid = _start_seeds(g, seeds, o)
    moved, density = _shift_blocks(start, coarse, mass, o.bandwidth, o.iterations, o.tol, o.chunk)
    modes, valid = _merged_modes(moved, density, start_valid, o)
    modes, density = _shift_blocks(modes, g.full, g.full_weights, o.bandwidth, o.refine_iterations, o.tol, o.chunk)
    return _supported_modes(g, modes, valid, density, o)


def _centred_groups(points, groups, weights) -> _Groups:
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
    mass = torch.zeros(n_groups, dtype=dt, device=dev).index_add_(0, groups, wf)
    origin = torch.zeros((n_groups, 3), dtype=dt, device=dev).index_add_(0, groups, points * wf[:, None])
    origin = origin / mass.clamp_min(1e-30)[:, None]
    centred = points - origin[groups]
    order = torch.argsort(groups, stable=True)
    full, valid = _pad(centred[order], groups[order], n_groups)
    full_weights, _ = _pad(wf[order], groups[order], n_groups)
    return _Groups(centred, groups, w, origin, order, full, valid, full_weights)


def _coarse_points(g: _Groups, o: MeanShiftOptions) -> tuple:
    """(1) The voxel centroids (G,U,3) and their mass (G,U) that the seeds move over."""
    if not o.grid:
        return g.full, g.full_weights
    coarse, mass, cgroup = _voxels(g.centred, g.groups, o.grid * o.bandwidth, g.weights)
    coarse, _ = _pad(coarse, cgroup, g.count)
    mass, _ = _pad(mass, cgroup, g.count)
    return coarse, mass


def _start_seeds(g: _Groups, seeds, o: MeanShiftOptions) -> tuple:
    """(2) Start positions (G,S,3), centred, and their validity (G,S)."""
    dev = g.centred.device
    if seeds is None:
        s_pts, s_cnt, s_grp = _voxels(g.centred, g.groups, o.bandwidth, None)
        top = _top_per_group(s_cnt, s_grp, g.count, o.max_seeds)
        s_pts, s_cnt, s_grp = s_pts[top], s_cnt[top], s_grp[top]
        start, valid = _pad(s_pts, s_grp, g.count)
        s_cnt, _ = _pad(s_cnt, s_grp, g.count)
        valid &= (s_cnt >= o.min_seed_count) | (torch.arange(start.shape[1], device=dev) == 0)[None]
        return start, valid
    if g.count != 1:
        raise ValueError("explicit seeds work with one group only")
    if isinstance(seeds, int):
        start = strided_seeds(g.centred, seeds)
    else:
        start = _tensor(seeds, dev, g.centred.dtype).reshape(-1, 3) - g.origin[0]
    start = start[None]
    return start, torch.ones(start.shape[:2], dtype=torch.bool, device=dev)


def _merged_modes(moved: torch.Tensor, density: torch.Tensor, valid: torch.Tensor, o: MeanShiftOptions):
    """(4) The converged seeds that survive merging, densest first: modes (G,M,3), valid (G,M)."""
    density = torch.where(valid, density, torch.full_like(density, -1.0))
    keep = non_maximum_suppression(moved, density, valid, o.bandwidth if o.merge_radius is None else o.merge_radius)
    rank = torch.argsort(torch.where(keep, density, torch.full_like(density, -2.0)), dim=1, descending=True,
                         stable=True)
    rank = rank[:, :max(1, int(keep.sum(1).max()))]
    return torch.gather(moved, 1, rank.unsqueeze(-1).expand(-1, -1, 3)), torch.gather(keep, 1, rank)


def _supported_modes(g: _Groups, modes: torch.Tensor, valid: torch.Tensor, density: torch.Tensor,
                     o: MeanShiftOptions) -> GroupModes:
    """(6) Drop weakly supported modes, label every point, move the valid modes to the front
    (in density order) and back to the camera frame."""
    dev, width = modes.device, modes.shape[1]
    support = _support(modes, valid, g.full, g.valid, o.bandwidth, o.chunk)
    first = torch.arange(width, device=dev)[None] == 0
    valid = valid & ((support >= o.min_support) | first)
    nearest = _nearest(modes, valid, g.full, o.chunk)
    rank = torch.argsort((~valid).to(torch.uint8), dim=1, stable=True)
    remap = torch.empty_like(rank).scatter_(1, rank, torch.arange(width, device=dev).expand_as(rank))
    modes = torch.gather(modes, 1, rank.unsqueeze(-1).expand(-1, -1, 3)) + g.origin[:, None]
    labels = torch.empty(g.centred.shape[0], dtype=torch.int64, device=dev)
    labels[g.order] = torch.gather(remap, 1, nearest)[g.valid]
    return GroupModes(modes, torch.gather(valid, 1, rank), torch.gather(density, 1, rank),
                      torch.gather(support, 1, rank), labels)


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


def mean_shift(points, seeds=None, weights=None, **options) -> MeanShiftResult:
    """Gaussian-kernel MeanShift of points (N,3) m without an N x N matrix: the modes, the
    densest one first, their density and support and each point's nearest mode. Method as
    `grouped_mean_shift` (one group), ``options`` the fields of `MeanShiftOptions`; ``seeds``
    an int S of strided points or (S,3) start positions. Works on the device of ``points``."""
    r = grouped_mean_shift(points, None, MeanShiftOptions(**options), seeds, weights)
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
                    groups=None, **options) -> torch.Tensor:
    """Instance labels (N,) int64 of centre votes (N,3) m: MeanShift modes of the votes
    (`grouped_mean_shift`: modes closer than ``bandwidth`` merge, modes with fewer than
    ``min_support`` votes within one bandwidth are dropped) and each vote takes its nearest
    mode, label 0 the densest. Separates the instances of one class; with ``groups`` (N,)
    (e.g. the class of each vote) the groups are clustered independently in one batched call
    and labels count within each group. ``options`` override fields of `MeanShiftOptions`;
    the defaults here are coarser than its own, since labels need no micrometres."""
    settings = {"min_seed_count": max(1, min_support // 4), "tol": 1e-4, "refine_iterations": 2,
                "iterations": 15, **options}
    return grouped_mean_shift(votes, groups, MeanShiftOptions(bandwidth, min_support=min_support,
                                                              **settings)).labels


def instances_from_predictions(points, seg_labels, center_offsets, keypoint_offsets=None,
                               min_points: int = 30, bandwidth: float = DEFAULT_BANDWIDTH,
                               background: int = 0, **kwargs):
    """Object instances of one frame from per-point predictions.

    points (N,3) m camera frame; seg_labels (N,) int class of each point (``background`` =
    none); center_offsets (N,3) m. The centre votes (point + offset) of every predicted class
    with at least ``min_points`` points are clustered with `cluster_centers`, all classes in
    one batched MeanShift; each cluster of at least ``min_points`` points is one instance.
    ``keypoint_offsets`` (K,N,3) is accepted for call-site symmetry with `vote_instances` and
    not used (instances come from the centre votes, as in FFB6D). Keyword arguments are
    `MeanShiftOptions` fields for `cluster_centers`. Returns a list of (class_id int, point_mask (N,) bool tensor),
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
