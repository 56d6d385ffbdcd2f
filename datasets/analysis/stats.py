"""Scene statistics of a dataset of shards, and how far they are from another dataset's.

Per instance: visible fraction, distance, in-plane rotation, visible box size; per frame:
instances, depth-hole fraction and the camera elevation over the support plane (replayed for
synthetic table scenes, else estimated from the depth: `plane_elevation_deg`). Each
distribution gets a histogram on fixed bin edges (`BINS`) and quantiles; two datasets'
distributions are compared with the Wasserstein-1 distance and the two-sample
Kolmogorov-Smirnov statistic. The shards are streamed: per-instance arrays and per-frame
scalars only, the depth image one sample at a time. The colour images' statistics (luma,
saturation, gradient, noise, clipping, contact darkening) come from `appearance`, in a second
pass that reads the RGB.
"""

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.stats import ks_2samp, wasserstein_distance

from kpgen.datasets.analysis.appearance import DEFINITIONS, appearance_distances, appearance_stats
from kpgen.datasets.store.shards import Dataset, IMAGE_FIELDS, mm_to_depth
from kpgen.errors import InputError
from kpgen.geometry import support_plane

# Fixed bin edges of each distribution (values outside them are counted as "below"/"above").
BINS = {
    "visib_fract": np.linspace(0.0, 1.0, 21),  # share of the silhouette that is visible
    "instances_per_frame": np.arange(-0.5, 20.5 + 1e-9, 1.0),  # integer counts 0..20
    "distance_m": np.linspace(0.0, 3.0, 31),  # |t|, m
    "inplane_deg": np.linspace(-180.0, 180.0, 25),  # see `inplane_angle_deg`
    "box_px": np.linspace(0.0, 640.0, 33),  # sqrt(w h) of bbox_visib, pixels
    "hole_fraction": np.linspace(0.0, 1.0, 51),  # share of depth == 0 pixels per frame
    "elevation_deg": np.linspace(0.0, 90.0, 19),  # camera over the table plane, degrees
}
UNITS = {"visib_fract": "", "instances_per_frame": "", "distance_m": "m", "inplane_deg": "deg",
         "box_px": "px", "hole_fraction": "", "elevation_deg": "deg"}
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
VISIBLE_BELOW = (0.9, 0.5, 0.2)
POSE_MATCH_M = 1e-5  # replayed and stored poses agree to float32 rounding


def distance_m(pose: np.ndarray) -> np.ndarray:
    """(N,3,4) object-to-camera poses, m -> (N,) |t|: camera centre to object origin, m."""
    return np.linalg.norm(np.asarray(pose, dtype=np.float64)[:, :, 3], axis=1)


def inplane_angle_deg(pose: np.ndarray) -> np.ndarray:
    """(N,3,4) poses -> (N,) in-plane rotation in degrees, (-180, 180].

    The rotation about the camera's optical axis: the first angle gamma of the decomposition
    R = Rz(gamma) Ry(beta) Rx(alpha) (camera axes), i.e. the direction of the object's x axis
    projected orthographically on the image plane, measured from the image x axis (right)
    towards the image y axis (down). A rotation about the optical axis by 30 degrees gives 30.
    """
    R = np.asarray(pose, dtype=np.float64)[:, :, :3]
    return np.degrees(np.arctan2(R[:, 1, 0], R[:, 0, 0]))


def box_size_px(bbox_visib: np.ndarray) -> np.ndarray:
    """(N,4) int x, y, w, h -> (N,) sqrt(w h) in pixels; instances with no visible pixel
    (w or h <= 0) are left out."""
    box = np.asarray(bbox_visib, dtype=np.float64).reshape(-1, 4)
    seen = (box[:, 2] > 0) & (box[:, 3] > 0)
    return np.sqrt(box[seen, 2] * box[seen, 3])


def hole_fraction(depth_mm: np.ndarray) -> float:
    """(H,W) uint16 depth -> share of pixels without a reading (depth == 0)."""
    return float(np.count_nonzero(depth_mm == 0)) / depth_mm.size


def elevation_deg(camera_from_world: np.ndarray) -> float:
    """4x4 world-to-camera transform of a scene whose support plane is world z = 0, facing +z
    -> the elevation of the optical axis over that plane, degrees (90 = looking straight down)."""
    return float(np.degrees(np.arcsin(np.clip(-camera_from_world[2, 2], -1.0, 1.0))))


def plane_elevation_deg(depth_m: np.ndarray, K: np.ndarray, keep: np.ndarray, seed: int = 0) -> float | None:
    """Elevation (degrees, 90 = looking straight down) of the camera over the dominant plane of
    the (H,W) float depth (m, 0 = no reading) at the (H,W) bool pixels ``keep`` (those of no
    instance), with intrinsics K (3,3); None when the plane is not clear
    (`kpgen.geometry.support_plane`). The elevation is the angle between the optical axis and
    the plane: arcsin |n_z|.
    """
    plane = support_plane(depth_m, K, keep, seed)
    return None if plane is None else float(np.degrees(np.arcsin(min(1.0, abs(plane[0][2])))))


def sample_plane_elevation(sample, seed: int) -> float | None:
    """`plane_elevation_deg` of a `Sample` (its sensor depth and K) over its pixels of no instance."""
    return plane_elevation_deg(mm_to_depth(sample.depth), sample.K.astype(np.float64), sample.instance == 0, seed)


def distribution(values: np.ndarray, edges: np.ndarray) -> dict:
    """Histogram of ``values`` (n,) on ``edges`` (B+1,), out-of-range counts, quantiles."""
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    counts, _ = np.histogram(values, bins=edges)
    result = {"count": int(values.size), "edges": [round(float(e), 6) for e in edges],
              "histogram": counts.tolist(),
              "below": int(np.count_nonzero(values < edges[0])), "above": int(np.count_nonzero(values > edges[-1]))}
    if values.size:
        result.update(mean=float(values.mean()), min=float(values.min()), max=float(values.max()),
                      quantiles={f"q{round(q * 100):02d}": float(np.quantile(values, q)) for q in QUANTILES})
    return result


def comparison(a: np.ndarray, b: np.ndarray) -> dict:
    """Wasserstein-1 distance (in the values' unit) and two-sample KS statistic (and p-value)
    between the samples ``a`` (n,) and ``b`` (m,); None for both when either is empty."""
    a, b = (np.asarray(v, dtype=np.float64) for v in (a, b))
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if not a.size or not b.size:
        return {"wasserstein": None, "ks": None, "ks_pvalue": None}
    ks = ks_2samp(a, b)
    return {"wasserstein": float(wasserstein_distance(a, b)), "ks": float(ks.statistic),
            "ks_pvalue": float(ks.pvalue)}


def object_share_distance(a: dict, b: dict) -> float | None:
    """Total-variation distance (0..1) between two object-id -> instance-count tables."""
    total_a, total_b = sum(a.values()), sum(b.values())
    if not total_a or not total_b:
        return None
    ids = set(a) | set(b)
    return 0.5 * sum(abs(a.get(i, 0) / total_a - b.get(i, 0) / total_b) for i in ids)


@dataclass
class SceneValues:
    """The raw values of a dataset: per instance (visib_fract, distance_m, inplane_deg,
    box_px), per frame (instances_per_frame, hole_fraction, elevation_deg), object counts."""

    values: dict = field(default_factory=lambda: {name: [] for name in BINS})
    objects: dict = field(default_factory=dict)
    elevation_note: str = ""

    def array(self, name: str) -> np.ndarray:
        parts = self.values[name]
        return np.concatenate([np.atleast_1d(np.asarray(p, dtype=np.float64)) for p in parts]) if parts \
            else np.zeros(0)


def scene_values(folder) -> SceneValues:
    """Stream the dataset ``folder``: per shard its instance columns, per sample its depth."""
    dataset = Dataset(folder)
    found = SceneValues()
    for shard in dataset.shards:
        obj_id = shard.column("obj_id")
        valid = obj_id >= 0
        pose = shard.column("pose")[valid]
        found.values["visib_fract"].append(shard.column("visib_fract")[valid])
        found.values["distance_m"].append(distance_m(pose))
        found.values["inplane_deg"].append(inplane_angle_deg(pose))
        found.values["box_px"].append(box_size_px(shard.column("bbox_visib")[valid]))
        found.values["instances_per_frame"].append(valid.sum(axis=1))
        for i, count in zip(*np.unique(obj_id[valid], return_counts=True)):
            found.objects[int(i)] = found.objects.get(int(i), 0) + int(count)
    replayed = table_elevations(dataset)
    skip = tuple(name for name in IMAGE_FIELDS if name not in ("depth", "instance"))
    holes, planes = [], []
    for i in range(len(dataset)):
        sample = dataset.read(i, skip)
        holes.append(hole_fraction(sample.depth))
        if replayed is None:
            planes.append(sample_plane_elevation(sample, seed=i))
    found.values["hole_fraction"] = [holes]
    if replayed is None:
        found.values["elevation_deg"] = [[e for e in planes if e is not None]]
        found.elevation_note = (f"estimated from the depth: the dominant plane of the pixels of no instance "
                                f"(seeded RANSAC, least squares); {planes.count(None)} of {len(planes)} frames "
                                f"without a clear plane left out")
    else:
        found.values["elevation_deg"], found.elevation_note = replayed
    return found


def table_elevations(dataset: Dataset) -> tuple | None:
    """([per-frame elevations, degrees] or [], a note saying where they come from or why none);
    None when the dataset records no support plane (not a kpgen table-scene dataset).

    Shards record no support plane. For `kpgen scenes generate` table scenes the layout is a
    pure function of the sample's seed, so it is drawn again (no rendering) and its camera
    gives the elevation; it is kept only where the replayed object poses equal the stored ones.
    """
    manifest = dataset.manifest
    settings = manifest.get("settings") or {}
    if settings.get("placement") != "table" or "seed" not in manifest:
        return None
    from kpgen.datasets.synth.scene import make_assets, sample_scene
    from kpgen.datasets.synth.settings import settings_from_dict

    try:
        models = {r.id: r.model() for r in dataset.records()}
    except InputError as error:
        return [], f"unknown: the layouts cannot be replayed ({error})"
    scene_settings = settings_from_dict(settings, dataset.folder / "manifest.json")
    assets = make_assets(models, scene_settings, manifest["seed"])
    elevations = []
    for i in range(len(dataset)):
        sample = dataset.read(i, skip=tuple(IMAGE_FIELDS))
        scene_rng = np.random.default_rng(np.random.SeedSequence(int(sample.seed)).spawn(4)[0])
        scene = sample_scene(assets, scene_settings, scene_rng)
        replayed = np.array([p[:3] for _, _, p in scene.objects]).reshape(-1, 3, 4)
        if replayed.shape != sample.pose.shape or not np.allclose(replayed, sample.pose, atol=POSE_MATCH_M):
            return [], (f"unknown: sample {i}'s layout replayed from its seed differs from the stored poses "
                        f"(made by another kpgen version?)")
        elevations.append(elevation_deg(scene.others[-1][1]))
    return [elevations], "replayed from each sample's seed (table plane z = 0 of the generator)"


def dataset_stats(found: SceneValues) -> dict:
    """The JSON-ready statistics of one dataset's values."""
    visib = found.array("visib_fract")
    distances = {name: distribution(found.array(name), edges) for name, edges in BINS.items()}
    total = sum(found.objects.values())
    return {
        "summary": {
            "frames": int(found.array("instances_per_frame").size),
            "instances": int(visib.size),
            **{f"visible_below_{v}": (float(np.mean(visib < v)) if visib.size else None) for v in VISIBLE_BELOW},
            "median_distance_m": distances["distance_m"].get("quantiles", {}).get("q50"),
            "mean_instances_per_frame": distances["instances_per_frame"].get("mean"),
        },
        "distributions": distances,
        "elevation": found.elevation_note,
        "objects": {str(i): {"instances": c, "share": c / total} for i, c in sorted(found.objects.items())},
    }


def compare(found: SceneValues, other: SceneValues) -> dict:
    """Per distribution the distances of ``found`` to ``other``, and the object-share distance."""
    return {"distances": {name: comparison(found.array(name), other.array(name)) for name in BINS},
            "objects_total_variation": object_share_distance(found.objects, other.objects)}


# -- the picture ------------------------------------------------------------------------------

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]  # RGB
PANEL_W, PANEL_H, MARGIN = 420, 260, 40


def histogram_panel(name: str, histograms: list, edges: np.ndarray) -> np.ndarray:
    """(PANEL_H, PANEL_W, 3) uint8 BGR: one bin group per bin, one bar per dataset's share of
    its own values (``histograms`` a list of (B,) counts), the tallest share at the top."""
    img = np.full((PANEL_H, PANEL_W, 3), 255, np.uint8)
    shares = [np.asarray(h, float) / max(1, np.sum(h)) for h in histograms]
    top = max([s.max() for s in shares if s.size] + [1e-9])
    left, right, bottom, upper = MARGIN, PANEL_W - 10, PANEL_H - MARGIN, 28
    cv2.rectangle(img, (left, upper), (right, bottom), (0, 0, 0), 1)
    bins = len(edges) - 1
    group = (right - left) / bins
    bar = group / (len(shares) + 0.5)
    for k, share in enumerate(shares):
        colour = COLOURS[k % len(COLOURS)][::-1]
        for b, value in enumerate(share):
            x0 = left + b * group + k * bar + bar / 4
            y = bottom - value / top * (bottom - upper)
            if value > 0:
                cv2.rectangle(img, (round(x0), round(y)), (round(x0 + bar) - 1, bottom), colour, -1)
    unit = f" ({UNITS[name]})" if UNITS[name] else ""
    text = lambda s, xy, scale=0.4: cv2.putText(img, s, xy, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1,  # noqa: E731
                                                cv2.LINE_AA)
    text(name + unit, (left, 18), 0.5)
    text(f"{edges[0]:g}", (left - 5, bottom + 15))
    text(f"{edges[-1]:g}", (right - 30, bottom + 15))
    text(f"{top:.2f}", (2, upper + 10), 0.35)
    return img


def histogram_sheet(names: list, stats: list) -> np.ndarray:
    """BGR uint8 image: a panel per distribution, the datasets' histograms side by side in each,
    and a legend of ``names`` (one per entry of ``stats``, `dataset_stats` dicts)."""
    panels = [histogram_panel(name, [s["distributions"][name]["histogram"] for s in stats], edges)
              for name, edges in BINS.items()]
    panels += [np.full_like(panels[0], 255)] * (-len(panels) % 2)
    rows = [np.hstack(panels[i:i + 2]) for i in range(0, len(panels), 2)]
    legend = np.full((24 * len(names) + 8, rows[0].shape[1], 3), 255, np.uint8)
    for k, name in enumerate(names):
        colour = COLOURS[k % len(COLOURS)][::-1]
        cv2.rectangle(legend, (10, 8 + 24 * k), (26, 24 + 24 * k), colour, -1)
        cv2.putText(legend, name, (34, 22 + 24 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([legend, *rows])


def stats_report(folder, others=()) -> tuple:
    """(the JSON dict, the BGR picture) of the dataset ``folder`` compared with each of ``others``."""
    found, looks = scene_values(folder), appearance_stats(folder)
    mine = dataset_stats(found)
    report = {"dataset": str(folder), **mine, "appearance": looks.summary(),
              "definitions": {"distance_m": "|t| of the object-to-camera pose (camera centre to object origin)",
                              "inplane_deg": "atan2(R[1,0], R[0,0]): gamma of R = Rz Ry Rx about the camera axes",
                              "box_px": "sqrt(w h) of bbox_visib, instances with visible pixels",
                              "hole_fraction": "share of depth == 0 pixels of the sensor depth per frame",
                              "visible_below_X": "share of instances with visib_fract < X",
                              "histogram": "counts on the fixed edges; below/above count values outside",
                              "appearance": DEFINITIONS},
              "compared": []}
    names, all_stats = [str(folder)], [mine]
    for other in others:
        theirs_values, their_looks = scene_values(other), appearance_stats(other)
        theirs = dataset_stats(theirs_values)
        report["compared"].append({"dataset": str(other), **theirs, "appearance": their_looks.summary(),
                                   **compare(found, theirs_values),
                                   "appearance_distances": appearance_distances(looks, their_looks)})
        names.append(str(other))
        all_stats.append(theirs)
    return report, histogram_sheet(names, all_stats)


def camera_centres(folder, object_id: int):
    """(camera centres ((x, y, z), ...) in the object frame, metres; mean focal length, pixels) of
    every instance of ``object_id`` in the kpgen dataset ``folder``."""
    dataset = Dataset(folder)
    centres, focals = [], []
    for shard in dataset.shards:
        ids, poses, K = shard.column("obj_id"), shard.column("pose").astype(float), shard.column("K")
        sample, slot = np.nonzero(ids == object_id)
        R, t = poses[sample, slot, :, :3], poses[sample, slot, :, 3]
        centres += (-np.einsum("nji,nj->ni", R, t)).tolist()
        focals += (0.5 * (K[sample, 0, 0] + K[sample, 1, 1])).tolist()
    if not centres:
        raise InputError(f"no instance of object {object_id} in the dataset", folder)
    return tuple(map(tuple, centres)), float(np.mean(focals))
