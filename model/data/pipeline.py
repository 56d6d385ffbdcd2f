"""The FFB6D input pipeline: from one shard sample to the network's inputs.

`frame_inputs` turns one RGB-D frame (colour, hole-filled depth in metres, K) into the
network's inputs, a dict of numpy arrays (points, normals, the KNN index pyramids of the
RandLA-Net stages, the pixel-point indices of every fusion of `kpgen.model.stages.FUSIONS`);
`build_inputs` does it for a `kpgen.datasets.store.shards.Sample` and adds the training
targets. KNN is exact (`kpgen.model.data.camera_knn.CameraKNN`). The contract, field by field
with dtypes and shapes, and how the fusion indices are built: docs/training.md, "Network inputs".
"""

from dataclasses import dataclass

import cv2
import numpy as np

from kpgen.datasets.store.shards import mm_to_depth
from kpgen.geometry import backproject_pixels, normals_at
from kpgen.model.data.augment import AugmentConfig, augment_rgbd
from kpgen.model.data.camera_knn import CameraKNN
from kpgen.model.stages import ENCODER_FUSIONS, FUSIONS, POINT_STAGES, map_size, point_pyramid
from kpgen.timing import StageTimer

STAGES = ("read", "resize", "augment", "points", "knn", "fusion", "targets")


def _pairs(fusions) -> tuple:
    return tuple((f.stride, f.point_level) for f in fusions)


@dataclass(frozen=True)
class InputConfig:
    """Settings of the FFB6D inputs; the network side must match them (docs/training.md, "Network inputs").

    n_points: N, points per sample. min_points: fewer pixels with valid depth than this raise
    ValueError. max_depth: metres; filled depth beyond it counts as no depth. n_stages: point
    encoder stages, each sub-sampling by ``sub_sampling``. knn: neighbours per point (neighbors,
    pool) and pixels per point (r2p). enc_fusions / dec_fusions: (cnn_stride, point_stage) pairs,
    by default those of `FUSIONS` (what the network reads).
    normal_filter_px: diameter of the edge-preserving (bilateral) filter applied to the depth
    before `normals_from_depth` (0 = none); normal_filter_depth_m: its range sigma in metres;
    normal_filter_sigma_px: its spatial sigma. The filter is for normals only: xyz stays the
    unfiltered depth's. It removes the millimetre quantisation noise of uint16 depth, which
    alone tilts central-difference normals by about 6 degrees (median) at 1 m. xyz_maps: also
    return the XYZ map of every CNN stride (field ``xyz_maps``; for inspection, the network
    does not read them).
    resolution: (H, W), multiples of 8, that every frame is brought to first (`fit_frame`), or
    (0, 0) to take frames as they come. resize: how, one of `RESIZE_MODES`: "downscale" scales
    the whole frame down to ``resolution``; "crop" cuts a ``resolution`` window out of it at
    full resolution, centred on the instances, or with ``random_crop`` (training) at a seeded
    random place that still holds their centre. A frame without instance masks
    (`frame_inputs`: eval, predict) is not cropped: it keeps the pixel scale of the crops.
    """

    n_points: int = 12288
    min_points: int = 400
    max_depth: float = 6.0
    n_stages: int = POINT_STAGES
    sub_sampling: int = 4
    knn: int = 16
    enc_fusions: tuple = _pairs(FUSIONS[:ENCODER_FUSIONS])
    dec_fusions: tuple = _pairs(FUSIONS[ENCODER_FUSIONS:])
    normal_filter_px: int = 7
    normal_filter_depth_m: float = 0.01
    normal_filter_sigma_px: float = 3.0
    xyz_maps: bool = False
    resolution: tuple = (0, 0)
    resize: str = "downscale"
    random_crop: bool = False

    def __post_init__(self):
        object.__setattr__(self, "resolution", tuple(int(v) for v in self.resolution))
        check_resolution(self.resolution, self.resize)
        object.__setattr__(self, "enc_fusions", tuple((int(s), int(p)) for s, p in self.enc_fusions))
        object.__setattr__(self, "dec_fusions", tuple((int(s), int(p)) for s, p in self.dec_fusions))
        if self.sub_sampling < 1 or self.n_stages < 1 or self.knn < 1:
            raise ValueError("InputConfig: sub_sampling, n_stages and knn must be at least 1")
        if self.n_points // self.sub_sampling ** self.n_stages < 1:
            raise ValueError(f"InputConfig: n_points {self.n_points} leaves no point after "
                             f"{self.n_stages} sub-samplings by {self.sub_sampling}")
        if self.min_points < 1 or self.max_depth <= 0:
            raise ValueError("InputConfig: min_points must be >= 1 and max_depth > 0")
        for stride, stage in self.enc_fusions + self.dec_fusions:
            if stride < 1 or not 0 <= stage <= self.n_stages:
                raise ValueError(f"InputConfig: bad fusion (stride {stride}, point stage {stage})")

    @property
    def stage_sizes(self) -> list:
        """[N_0, ..., N_{n_stages}] (`point_pyramid`)."""
        return point_pyramid(self.n_points, self.sub_sampling, self.n_stages)

    @property
    def map_strides(self) -> tuple:
        """The distinct CNN strides of all fusions, ascending."""
        return tuple(sorted({s for s, _ in self.enc_fusions + self.dec_fusions}))

    @property
    def enc_strides(self) -> tuple:
        return tuple(s for s, _ in self.enc_fusions)

    @property
    def dec_strides(self) -> tuple:
        return tuple(s for s, _ in self.dec_fusions)


RESIZE_MODES = ("downscale", "crop")


def check_resolution(resolution, resize: str):
    """ValueError unless ``resolution`` is (0, 0) or (H, W), positive multiples of 8, and
    ``resize`` one of `RESIZE_MODES`."""
    if resize not in RESIZE_MODES:
        raise ValueError(f"resize {resize!r} is not one of {', '.join(RESIZE_MODES)}")
    if len(resolution) != 2:
        raise ValueError(f"resolution needs two numbers [H, W], got {list(resolution)}")
    h, w = resolution
    if (h, w) != (0, 0) and (h <= 0 or w <= 0 or h % 8 or w % 8):
        raise ValueError(f"resolution {list(resolution)}: H and W must be positive multiples of 8 "
                         f"(or [0, 0] for the frames' own size)")


def nearest_sources(size: int, new_size: int) -> np.ndarray:
    """(new_size,) int64: for each pixel of a row (or column) of ``new_size`` pixels spanning
    the extent of ``size`` pixels, the source pixel whose centre is nearest its centre. Pixel
    d's centre lies at (d + 0.5) * size / new_size - 0.5 source pixels (centres at integers,
    the outer edges kept); rounding half up gives floor((d + 0.5) * size / new_size), here in
    integers."""
    d = np.arange(new_size, dtype=np.int64)
    return np.minimum(((2 * d + 1) * size) // (2 * new_size), size - 1)


def scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """(3,3) float64 intrinsics of ``K``'s image scaled by ``sx`` across and ``sy`` down with its
    outer edges kept (what `cv2.resize` does): with pixel centres at integers,
    u' + 0.5 = sx (u + 0.5), so K' = S K with S = [[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2],
    [0, 0, 1]]."""
    S = np.array([[sx, 0.0, 0.5 * (sx - 1.0)], [0.0, sy, 0.5 * (sy - 1.0)], [0.0, 0.0, 1.0]])
    return S @ np.asarray(K, dtype=np.float64)


def crop_origin(instance, size: tuple, frame: tuple, rng: np.random.Generator | None = None) -> tuple:
    """(row, col) of the top-left corner of a ``size`` (h, w) window in a ``frame`` (H, W) image,
    always inside it: centred on the bounding box of the instance pixels (``instance`` (H,W) > 0;
    the image centre without any), or, with ``rng``, uniformly random among the windows that
    hold that centre."""
    (h, w), (H, W) = size, frame
    on = np.flatnonzero(np.asarray(instance).reshape(-1))
    if len(on):
        rows, cols = np.divmod(on, W)
        centre = ((rows.min() + rows.max()) // 2, (cols.min() + cols.max()) // 2)
    else:
        centre = (H // 2, W // 2)
    origin = []
    for c, n, total in zip(centre, (h, w), (H, W)):
        if rng is None:
            origin.append(int(min(max(c - n // 2, 0), total - n)))
        else:  # windows [o, o + n) holding c and inside the image
            origin.append(int(rng.integers(max(0, c - n + 1), min(total - n, c) + 1)))
    return tuple(origin)


def fit_frame(rgb, depth, instance, K, config: InputConfig, rng=None, name: str = "frame") -> tuple:
    """(rgb, depth, instance, K) brought to ``config.resolution`` the ``config.resize`` way
    (`InputConfig`); unchanged with resolution (0, 0), a frame of that size already, or a crop
    without ``instance`` (None stays None).

    rgb (H,W,3) uint8; depth (H,W) float32 m; instance (H,W) uint8 or None; K (3,3) float64.
    Downscaling averages the colour over pixel areas (``cv2.INTER_AREA``) and takes depth and
    masks from the nearest source pixel (`nearest_sources`: no depth mixes across an edge), with
    K' = `scaled_intrinsics`. A crop slices all three and moves the principal point by the
    window's origin. rng: the Generator of a random crop (``config.random_crop``). ValueError
    starting with ``name`` for a frame smaller than the resolution.
    """
    H, W = depth.shape
    size = config.resolution
    if size in ((0, 0), (H, W)) or (config.resize == "crop" and instance is None):
        return rgb, depth, instance, K
    h, w = size
    if h > H or w > W:
        raise ValueError(f"{name}: the frame is {W}x{H} pixels, smaller than the resolution {w}x{h} "
                         f"({config.resize}) it should be brought to")
    if config.resize == "downscale":
        rows, cols = nearest_sources(H, h)[:, None], nearest_sources(W, w)[None, :]
        rgb = cv2.resize(np.asarray(rgb), (w, h), interpolation=cv2.INTER_AREA)
        return rgb, depth[rows, cols], None if instance is None else np.asarray(instance)[rows, cols], \
            scaled_intrinsics(K, w / W, h / H)
    top, left = crop_origin(instance, size, (H, W), rng if config.random_crop else None)
    window = (slice(top, top + h), slice(left, left + w))
    K = np.array(K, dtype=np.float64)
    K[:2, 2] -= (left, top)
    return (np.ascontiguousarray(np.asarray(rgb)[window]), np.ascontiguousarray(depth[window]),
            np.ascontiguousarray(np.asarray(instance)[window]), K)


class ObjectTable:
    """Keypoints (n_kp,3) and centre (3,) in metres, object frame, per object id, from manifest
    "objects" entries (dicts with id, keypoints, center). All objects need the same n_kp."""

    def __init__(self, objects):
        self.keypoints, self.center = {}, {}
        counts = set()
        for entry in objects:
            oid = int(entry["id"])
            kps = np.asarray(entry["keypoints"], dtype=np.float64).reshape(-1, 3)
            self.keypoints[oid] = kps
            self.center[oid] = np.asarray(entry["center"], dtype=np.float64).reshape(3)
            counts.add(len(kps))
        if len(counts) > 1:
            raise ValueError(f"objects have different keypoint counts {sorted(counts)}; FFB6D needs one")
        self.n_kp = counts.pop() if counts else 0

    def lookup(self, obj_ids, name="sample"):
        """(M,n_kp,3) keypoints and (M,3) centres of ``obj_ids``."""
        missing = sorted({int(o) for o in obj_ids} - set(self.keypoints))
        if missing:
            raise ValueError(f"{name}: object ids {missing} are not in the object library")
        kps = np.stack([self.keypoints[int(o)] for o in obj_ids]) if len(obj_ids) else np.zeros((0, self.n_kp, 3))
        cen = np.stack([self.center[int(o)] for o in obj_ids]) if len(obj_ids) else np.zeros((0, 3))
        return kps, cen


class CNNMap:
    """The XYZ map of the CNN feature map of ``stride`` (docs/training.md, "Network inputs") and a
    `CameraKNN` over its valid pixels; ``depth`` (H,W) float32 m, 0 = no depth."""

    def __init__(self, depth: np.ndarray, K: np.ndarray, stride: int):
        h, w = depth.shape
        self.shape = map_size(h, w, stride)
        hs, ws = self.shape
        # source pixel of each map row and column: what cv2.INTER_NEAREST takes
        self.source_rows, self.source_cols = (np.arange(hs) * h) // hs, (np.arange(ws) * w) // ws
        ok = depth[self.source_rows[:, None], self.source_cols[None, :]].reshape(-1) > 0
        self.valid, self.invalid = np.flatnonzero(ok), np.flatnonzero(~ok)
        self.xyz = backproject_pixels(depth, K, *self.source_pixel(self.valid))  # (V,3) float64
        self.knn = CameraKNN(self.xyz, K) if len(self.valid) else None

    def image(self) -> np.ndarray:
        """The XYZ map, float32 (H_s,W_s,3) metres, 0 at pixels without depth."""
        out = np.zeros((self.shape[0] * self.shape[1], 3), np.float32)
        out[self.valid] = self.xyz
        return out.reshape(*self.shape, 3)

    def source_pixel(self, index: np.ndarray) -> tuple:
        """(rows, cols) in the full image of the map pixels with flat indices ``index``."""
        r, c = np.divmod(index, self.shape[1])
        return self.source_rows[r], self.source_cols[c]

    def fusion_indices(self, points: np.ndarray, points_knn: CameraKNN, k: int) -> tuple:
        """(r2p (P,k), p2r (H_s*W_s,1)) int64 of the points (P,3) that ``points_knn`` holds."""
        r2p = np.zeros((len(points), k), np.int64) if self.knn is None else self.valid[self.knn.query(points, k)]
        p2r = np.empty((self.shape[0] * self.shape[1], 1), np.int64)
        p2r[self.valid] = points_knn.query(self.xyz, 1)
        if len(self.invalid):
            rows, cols = self.source_pixel(self.invalid)
            p2r[self.invalid] = points_knn.query_pixels(np.column_stack([cols, rows]), 1)
        return r2p, p2r


def choose_points(valid: np.ndarray, n_points: int, min_points: int, rng: np.random.Generator,
                  name: str = "sample") -> np.ndarray:
    """(N,) int64 flat pixel indices of ``n_points`` pixels of the (H,W) bool mask ``valid``, in a
    seeded random order; repeats the chosen order (wrap) when fewer valid pixels than N."""
    pixels = np.flatnonzero(valid)
    count = len(pixels)
    if count < min_points:
        raise ValueError(f"{name}: only {count} pixels with valid depth; at least {min_points} are needed")
    if count >= n_points:
        pick = rng.choice(count, n_points, replace=False)
    else:
        pick = np.resize(rng.permutation(count), n_points)
    return pixels[pick].astype(np.int64)


def smoothed_depth(depth: np.ndarray, config: InputConfig) -> np.ndarray:
    """The depth (H,W) float32 m that normals are computed from (bilateral filter, see InputConfig)."""
    if config.normal_filter_px <= 1:
        return depth
    out = cv2.bilateralFilter(depth, config.normal_filter_px, config.normal_filter_depth_m,
                              config.normal_filter_sigma_px)
    return np.where(depth > 0, out, np.float32(0)).astype(np.float32)


def build_inputs(sample, objects, config: InputConfig = InputConfig(), rng=None,
                 augment: AugmentConfig | None = None, aug_rng=None, background_images=(),
                 name: str = "sample", timings: StageTimer | None = None, crop_rng=None) -> dict:
    """The FFB6D inputs and training targets of one `Sample` (fields: docs/training.md, "Network inputs"), the
    frame first brought to ``config.resolution`` (`fit_frame`; its masks and K with it).

    objects: an `ObjectTable` or manifest "objects" entries. rng: Generator (or seed) for the
    point choice; aug_rng: Generator for augmentation (default: ``rng``), used only when
    ``augment`` is given; crop_rng: Generator (or seed) of a random crop. name: how errors call
    the sample. timings: a `StageTimer` that adds up the seconds of each stage (keys of `STAGES`
    but "read").
    """
    rng = np.random.default_rng(rng)
    table = objects if isinstance(objects, ObjectTable) else ObjectTable(objects)
    timer = timings or StageTimer()
    with timer("resize"):
        rgb, depth, instance_map, K = fit_frame(
            np.asarray(sample.rgb), mm_to_depth(sample.depth_filled), np.asarray(sample.instance),
            shard_precision(sample.K), config, np.random.default_rng(crop_rng), name)
    with timer("augment"):
        if augment is not None:
            rgb, depth = augment_rgbd(rgb, depth, instance_map, augment,
                                      rng if aug_rng is None else aug_rng, background_images)
    out = network_inputs(rgb, depth, K, config, rng, name, timer)
    with timer("targets"):
        out.update(targets(out, sample, table, instance_map, name))
    out["seed"] = np.int64(getattr(sample, "seed", -1))
    return out


def frame_inputs(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, config: InputConfig = InputConfig(),
                 rng=None, name: str = "frame", timings: StageTimer | None = None) -> dict:
    """The network's inputs of one RGB-D frame, without targets: rgb, points, choose, xyz,
    neighbors, pool, up, r2p_enc, p2r_enc, r2p_dec, p2r_dec, K, index (-1), and xyz_maps with
    ``config.xyz_maps`` (docs/training.md, "Network inputs"). The frame is first downscaled to
    ``config.resolution`` as in training (`fit_frame`; "crop" keeps the whole frame, at the
    crops' pixel scale); "K" is then the intrinsics of the image the inputs come from.

    rgb (H,W,3) uint8; depth (H,W) float32 m, the hole-filled depth, 0 = none; K (3,3), used
    as float32 (what a shard holds), so a frame gives the same inputs from a file as from a
    dataset. rng:
    Generator (or seed) of the point choice. ValueError starting with ``name`` when too few
    pixels have depth or the frame is smaller than the resolution. timings: as for `build_inputs`.
    """
    timer = timings or StageTimer()
    with timer("resize"):
        rgb, depth, _, K = fit_frame(rgb, depth, None, shard_precision(K), config, name=name)
    return network_inputs(rgb, depth, K, config, rng, name, timer)


def shard_precision(K) -> np.ndarray:
    """(3,3) float64 ``K`` at the float32 precision shards store, so a frame gives the same
    inputs from a file as from a dataset."""
    return np.asarray(K, dtype=np.float32).astype(np.float64)


def network_inputs(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, config: InputConfig, rng=None,
                   name: str = "frame", timings: StageTimer | None = None) -> dict:
    """`frame_inputs` of a frame already at the network's resolution; K (3,3) float64."""
    rng = np.random.default_rng(rng)
    timer = timings or StageTimer()
    with timer("points"):
        valid = (depth > 0) & (depth <= config.max_depth)
        depth = np.where(valid, depth, np.float32(0))
        choose = choose_points(valid, config.n_points, config.min_points, rng, name)
        points = _point_features(rgb, depth, K, choose, config)
        rgb_chw = np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / np.float32(255)
    with timer("knn"):
        xyz = [np.ascontiguousarray(points[:n, :3]) for n in config.stage_sizes]
        stage_knn = [CameraKNN(x, K) for x in xyz]
        neighbors, pool, up = _pyramid_indices(xyz, stage_knn, config)
    with timer("fusion"):
        maps = {stride: CNNMap(depth, K, stride) for stride in config.map_strides}
        enc = [maps[s].fusion_indices(xyz[p], stage_knn[p], config.knn) for s, p in config.enc_fusions]
        dec = [maps[s].fusion_indices(xyz[p], stage_knn[p], config.knn) for s, p in config.dec_fusions]
    return {
        "rgb": rgb_chw, "points": points, "choose": choose,
        "xyz": xyz, "neighbors": neighbors, "pool": pool, "up": up,
        "r2p_enc": [e[0] for e in enc], "p2r_enc": [e[1] for e in enc],
        "r2p_dec": [d[0] for d in dec], "p2r_dec": [d[1] for d in dec],
        "K": K.astype(np.float32), "index": np.int64(-1),
        **({"xyz_maps": [maps[s].image() for s in config.map_strides]} if config.xyz_maps else {}),
    }


def _point_features(rgb, depth, K, choose, config: InputConfig) -> np.ndarray:
    """(N,9) float32: xyz (m), rgb [0,1] and unit normal of the pixels ``choose``."""
    rows, cols = np.divmod(choose, rgb.shape[1])
    points = np.empty((len(choose), 9), np.float32)
    points[:, :3] = backproject_pixels(depth, K, rows, cols)
    points[:, 3:6] = rgb[rows, cols] / np.float32(255)
    points[:, 6:] = normals_at(smoothed_depth(depth, config), K, rows, cols)
    return points


def _pyramid_indices(xyz: list, stage_knn: list, config: InputConfig) -> tuple:
    """(neighbors, pool, up) of the point levels ``xyz`` (docs/training.md, "Network inputs")."""
    neighbors, pool, up = [], [], []
    for i in range(config.n_stages):
        nb = stage_knn[i].query(xyz[i], config.knn)
        neighbors.append(nb)
        pool.append(np.ascontiguousarray(nb[:len(xyz[i + 1])]))
        up.append(stage_knn[i + 1].query(xyz[i], 1))
    return neighbors, pool, up


def targets(inputs: dict, sample, table: ObjectTable, instance_map: np.ndarray, name: str = "sample") -> dict:
    """The training targets of ``sample`` at the points of ``inputs`` (`frame_inputs`): labels,
    instance, keypoint_offset, center_offset, obj_id, pose, keypoints_cam, center_cam."""
    points, choose = inputs["points"], inputs["choose"]
    n = len(choose)
    obj_id = np.asarray(sample.obj_id, dtype=np.int64)
    pose = np.asarray(sample.pose, dtype=np.float64).reshape(-1, 3, 4)
    m = len(obj_id)
    inst = instance_map.reshape(-1)[choose].astype(np.int64) - 1
    if inst.max(initial=-1) >= m:
        raise ValueError(f"{name}: the instance map names instance {int(inst.max())} but the sample has {m}")
    kp_obj, cen_obj = table.lookup(obj_id, name)
    R, t = pose[:, :, :3], pose[:, :, 3]
    kp_cam32 = (np.einsum("mij,mkj->mki", R, kp_obj) + t[:, None, :]).astype(np.float32)
    cen_cam32 = (np.einsum("mij,mj->mi", R, cen_obj) + t).astype(np.float32)
    on = inst >= 0
    labels = np.zeros(n, np.int64)
    labels[on] = obj_id[inst[on]]
    keypoint_offset = np.zeros((table.n_kp, n, 3), np.float32)
    center_offset = np.zeros((n, 3), np.float32)
    if on.any():
        p_on = points[on, :3]
        keypoint_offset[:, on] = kp_cam32[inst[on]].transpose(1, 0, 2) - p_on[None]
        center_offset[on] = cen_cam32[inst[on]] - p_on
    return {"labels": labels, "instance": inst, "keypoint_offset": keypoint_offset, "center_offset": center_offset,
            "obj_id": obj_id, "pose": pose.astype(np.float32), "keypoints_cam": kp_cam32, "center_cam": cen_cam32}
