"""SIFT-FPS keypoint selection on rendered views of one object.

1. Every detection of every selection view is lifted onto the surface (object frame).
2. Lifted points closer than a merge radius form one surface cluster, a candidate,
   represented by its strongest detection (an exact surface point).
3. Each candidate is scored by its multi-view repeatability (in how many of the views that
   could detect it, it was detected within ``radius_px``) and its detector response. Given
   real frames with ground truth (`RealFrame`), a candidate seen in at least one of them
   scores ``(1 - real_weight) * rendered + real_weight * real`` repeatability instead
   (`combined_repeatability`); the rule for "seen" and "hit" is `kpgen keypoints check`'s.
4. FPS, weighted by the score, spreads N keypoints over the well-scored candidates.

The same repeatability measure, on held-out views that selection never saw, compares the
result with plain FPS on the surface (the baseline). Rendering lives in `kpgen.render`; this
module works on `View` data only.
"""

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from kpgen.constants import VISIB_TOLERANCE_MM
from kpgen.geometry import project
from kpgen.keypoints.detect import Detections
from kpgen.keypoints.fps import farthest_point_sampling
from kpgen.mesh import sample_surface


@dataclass
class View:
    """One rendered view: pose (4,4) object to camera, K (3,3), image size in pixels,
    ``allowed`` (H,W) bool where detections may lie, the detections, and optionally its RGB."""

    pose: np.ndarray
    K: np.ndarray
    width: int
    height: int
    allowed: np.ndarray
    detections: Detections
    rgb: np.ndarray | None = None


@dataclass(frozen=True)
class SelectSettings:
    """Knobs of the selection; lengths as fractions of the object diameter."""

    n: int = 8
    radius_px: float = 3.0
    merge_fraction: float = 0.01
    min_views: int = 3
    edge_tolerance: float = 0.01
    surface_samples: int = 10000
    seed: int = 0
    real_weight: float = 0.5
    depth_tolerance_m: float = VISIB_TOLERANCE_MM / 1000.0


@dataclass
class RealFrame:
    """One real instance of the object with ground truth: K (3,3), pose (4,4) object to camera,
    detections (D,2) float pixels of the real image (near the instance), visible (H,W) bool the
    instance's visible mask, depth (H,W) float metres of the sensor (0 = hole)."""

    K: np.ndarray
    pose: np.ndarray
    detections: np.ndarray
    visible: np.ndarray
    depth: np.ndarray


@dataclass
class Selection:
    """The outcome: keypoints (n,3) m in the object frame, with per-keypoint figures, and
    the plain-FPS baseline (n,3). ``fallback`` is True when texture was too poor and the
    keypoints are the geometric baseline."""

    keypoints: np.ndarray
    scores: np.ndarray
    repeatability: np.ndarray
    responses: np.ndarray
    baseline: np.ndarray
    fallback: bool
    stats: dict
    warnings: list = field(default_factory=list)


def lift_detections(caster, views, edge_tolerance: float):
    """Object-frame points (M,3), responses (M,) and view indices (M,) of all liftable detections."""
    points, responses, view_ids = [], [], []
    for index, view in enumerate(views):
        if len(view.detections) == 0:
            continue
        lifted, valid = caster.lift(view.K, view.pose, view.detections.uv, edge_tolerance)
        points.append(lifted[valid])
        responses.append(view.detections.response[valid])
        view_ids.append(np.full(int(valid.sum()), index))
    if not points:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=int)
    return np.concatenate(points), np.concatenate(responses), np.concatenate(view_ids)


def merge_into_clusters(points: np.ndarray, responses: np.ndarray, radius: float):
    """Greedy clustering, strongest first: each unclaimed point claims its unclaimed
    neighbours within ``radius``. Returns (representative indices (C,), label per point (M,))."""
    order = np.lexsort((np.arange(len(points)), -responses))
    neighbours = cKDTree(points).query_ball_point(points, radius)
    label = np.full(len(points), -1)
    representatives = []
    for i in order:
        if label[i] >= 0:
            continue
        members = [j for j in neighbours[i] if label[j] < 0]
        label[members] = len(representatives)
        representatives.append(i)
    return np.array(representatives, dtype=int), label


def view_hits(caster, views, points: np.ndarray, radius_px: float):
    """For each view and point: could the view detect it, and did it?

    A view "sees" a point when the point is unoccluded, inside the image and inside the
    view's ``allowed`` region; it "hits" it when a detection lies within ``radius_px``.
    Returns two (V,N) bool arrays (seen, hit).
    """
    seen = np.zeros((len(views), len(points)), dtype=bool)
    hit = np.zeros_like(seen)
    for index, view in enumerate(views):
        visible, uv = caster.visible(view.K, view.pose, points, view.width, view.height)
        pixel = np.clip(np.rint(np.nan_to_num(uv)).astype(int), 0, [view.width - 1, view.height - 1])
        visible &= view.allowed[pixel[:, 1], pixel[:, 0]]
        seen[index] = visible
        if len(view.detections) and visible.any():
            distance, _ = cKDTree(view.detections.uv).query(uv[visible], distance_upper_bound=radius_px)
            hit[index, visible] = np.isfinite(distance)
    return seen, hit


def visible_keypoints(uv: np.ndarray, z: np.ndarray, mask: np.ndarray, depth: np.ndarray,
                      model_depth: np.ndarray, tolerance_m: float) -> np.ndarray:
    """(N,) bool: which projected keypoints a real frame shows.

    uv (N,2) pixels and z (N,) metres: the keypoints' projections; mask (H,W) bool: the
    instance's visible mask; depth (H,W) float metres, 0 = hole: the sensor's; model_depth
    (N,) metres: the model's first surface along each keypoint's ray at the GT pose (inf =
    miss). Visible: the nearest pixel is in the image and on the mask, and ``z`` is within
    ``tolerance_m`` of the sensor's depth there, or of ``model_depth`` where that is a hole.
    """
    height, width = mask.shape
    finite = np.all(np.isfinite(uv), axis=1) & (z > 0)
    pixel = np.rint(np.where(finite[:, None], uv, -1)).astype(int)
    inside = finite & (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0) & (pixel[:, 1] < height)
    col, row = np.where(inside, pixel[:, 0], 0), np.where(inside, pixel[:, 1], 0)
    reading = depth[row, col].astype(np.float64)
    reference = np.where(reading > 0, reading, model_depth)
    with np.errstate(invalid="ignore"):  # a missed ray (inf) is not visible
        agrees = np.abs(z - reference) <= tolerance_m
    return inside & mask[row, col] & agrees


def hits(uv: np.ndarray, detections: np.ndarray, radius_px: float) -> np.ndarray:
    """(N,) bool: which of (N,2) pixel positions have one of (D,2) detections at most ``radius_px`` away."""
    if len(detections) == 0 or len(uv) == 0:
        return np.zeros(len(uv), dtype=bool)
    distance, _ = cKDTree(detections).query(uv)
    return distance <= radius_px


def real_frame_hits(caster, frames, points: np.ndarray, radius_px: float, tolerance_m: float):
    """For each `RealFrame` and point: does the frame show it (`visible_keypoints`, the model's
    own depth from ``caster`` where the sensor has a hole), and did a detection hit it (`hits`)?
    The rules of `kpgen keypoints check`. Returns two (F,N) bool arrays (seen, hit)."""
    seen = np.zeros((len(frames), len(points)), dtype=bool)
    hit = np.zeros_like(seen)
    for index, frame in enumerate(frames):
        uv, z = project(frame.K, frame.pose, points)
        finite = np.all(np.isfinite(uv), axis=1) & (z > 0)
        model_depth = np.full(len(points), np.inf)
        if finite.any():
            model_depth[finite] = caster.depth_at(frame.K, frame.pose, uv[finite])
        seen[index] = visible_keypoints(uv, z, frame.visible, frame.depth, model_depth, tolerance_m)
        hit[index, seen[index]] = hits(uv[seen[index]], frame.detections, radius_px)
    return seen, hit


def combined_repeatability(rendered: np.ndarray, real_seen: np.ndarray, real_hit: np.ndarray,
                           real_weight: float) -> np.ndarray:
    """(N,): ``(1 - real_weight) * rendered + real_weight * real`` repeatability for the points
    seen in at least one real frame ((F,N) bool ``real_seen``, ``real_hit``), ``rendered`` elsewhere."""
    real = repeatability(real_seen, real_hit)
    return np.where(real_seen.any(axis=0), (1.0 - real_weight) * rendered + real_weight * real, rendered)


def real_report(caster, frames, selection, settings: SelectSettings) -> dict:
    """Pooled real-frame figures of the keypoints and of the baseline: frames, per set the
    visible keypoint-instances, the hits among them and their share (None when none is visible)."""
    report = {"frames": len(frames), "radius_px": settings.radius_px, "weight": settings.real_weight,
              "depth_tolerance_m": settings.depth_tolerance_m}
    for key, points in (("keypoints", selection.keypoints), ("baseline", selection.baseline)):
        seen, hit = real_frame_hits(caster, frames, points, settings.radius_px, settings.depth_tolerance_m)
        visible, hits = int(seen.sum()), int(hit.sum())
        report[key] = {"visible": visible, "hits": hits, "share": hits / visible if visible else None}
    return report


def repeatability(seen: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """(N,) fraction of the views that see each point in which it was detected; 0 when none sees it."""
    count = seen.sum(axis=0)
    return np.where(count > 0, hit.sum(axis=0) / np.maximum(count, 1), 0.0)


def score(repeat: np.ndarray, responses: np.ndarray) -> np.ndarray:
    """(N,) score in [0,1]: repeatability, scaled by 0.5-1.0 with the response's rank among the candidates."""
    rank = np.argsort(np.argsort(responses, kind="stable"), kind="stable")
    return repeat * (0.5 + 0.5 * rank / max(len(responses) - 1, 1))


def spread(points: np.ndarray) -> float:
    """Mean distance from each of (N,3) points to its nearest other point, metres."""
    distance, _ = cKDTree(points).query(points, k=2)
    return float(distance[:, 1].mean())


def plain_fps_keypoints(model, settings: SelectSettings) -> np.ndarray:
    """(n,3) metres, object frame: plain FPS over ``settings.surface_samples`` points drawn on
    the surface with ``settings.seed`` (the baseline of every selection, ``NAME_fps_N_kps.txt``)."""
    surface = sample_surface(model, settings.surface_samples, np.random.default_rng(settings.seed))
    return surface[farthest_point_sampling(surface, settings.n, start="center")]


def select_keypoints(model, caster, views, lifted, settings: SelectSettings, real_frames=()) -> Selection:
    """Choose ``settings.n`` SIFT-FPS keypoints of ``model`` from its selection ``views``;
    ``lifted`` is what `lift_detections` made of them. ``real_frames`` (`RealFrame`s) join the
    score as `combined_repeatability` says."""
    n = settings.n
    baseline = plain_fps_keypoints(model, settings)

    points, responses, _ = lifted
    stats = {"detections": int(sum(len(v.detections) for v in views)), "lifted": len(points)}
    notes = []
    if len(points):
        reps, labels = merge_into_clusters(points, responses, settings.merge_fraction * model.diameter)
        candidates = points[reps]
        cluster_response = np.bincount(labels, weights=responses) / np.bincount(labels)
        seen, hit = view_hits(caster, views, candidates, settings.radius_px)
        repeat = repeatability(seen, hit)
        eligible = (seen.sum(axis=0) >= settings.min_views) & (hit.sum(axis=0) >= 2)
    else:
        candidates, cluster_response, repeat = np.zeros((0, 3)), np.zeros(0), np.zeros(0)
        eligible = np.zeros(0, dtype=bool)
    stats.update(candidates=len(candidates), repeatable_candidates=int(eligible.sum()))
    scored_repeat = repeat
    if real_frames:
        real_seen, real_hit = real_frame_hits(caster, real_frames, candidates, settings.radius_px,
                                              settings.depth_tolerance_m)
        scored_repeat = combined_repeatability(repeat, real_seen, real_hit, settings.real_weight)
        stats.update(real_frames=len(real_frames), real_seen_candidates=int(real_seen.any(axis=0).sum()))

    if eligible.sum() < n:
        notes.append(
            f"only {int(eligible.sum())} repeatable keypoint candidates for -n {n} "
            f"(texture too poor for this detector); falling back to plain FPS on the surface")
        return Selection(baseline, np.zeros(n), np.zeros(n), np.zeros(n), baseline, True, stats, notes)
    if eligible.sum() < 3 * n:
        notes.append(f"only {int(eligible.sum())} repeatable candidates for -n {n}; "
                     f"keypoints may bunch together")

    index = np.nonzero(eligible)[0]
    s = score(scored_repeat[index], cluster_response[index])
    keep = min(len(index), max(3 * n, int(np.sum(s >= np.median(s)))))
    order = np.argsort(-s, kind="stable")[:keep]
    best, best_score = index[order], s[order]
    pick = farthest_point_sampling(candidates[best], n, start="center", weights=best_score)
    chosen = best[pick]
    stats["well_scored_candidates"] = int(keep)
    stats["spread_vs_plain_fps"] = spread(candidates[chosen]) / spread(baseline) if n > 1 else 1.0
    if stats["spread_vs_plain_fps"] < 0.5:
        notes.append(f"keypoints cover the object unevenly (spread "
                     f"{stats['spread_vs_plain_fps']:.2f} of plain FPS): its texture is concentrated")
    return Selection(
        keypoints=candidates[chosen],
        scores=best_score[pick],
        repeatability=repeat[chosen],
        responses=cluster_response[chosen],
        baseline=baseline,
        fallback=False,
        stats=stats,
        warnings=notes,
    )


def holdout_report(caster, views, selection: Selection, radius_px: float) -> dict:
    """Repeatability of the keypoints and of the baseline on held-out ``views``.

    Per point: the fraction of the held-out views that see it in which a detection lies
    within ``radius_px`` (0 for a point no held-out view sees), and the mean over points.
    """
    report = {"views": len(views), "radius_px": radius_px}
    # Both sets in one pass: each view's rays are cast once (its camera-frame triangles built once).
    split = len(selection.keypoints)
    seen, hit = view_hits(caster, views, np.concatenate([selection.keypoints, selection.baseline]), radius_px)
    for key, columns in (("keypoints", slice(None, split)), ("baseline", slice(split, None))):
        per_point = repeatability(seen[:, columns], hit[:, columns])
        report[key] = {"per_point": per_point.tolist(), "seen_views": seen[:, columns].sum(axis=0).tolist(),
                       "mean": float(per_point.mean())}
    return report


def keep_more_repeatable(selection: Selection, report: dict):
    """(selection, report) after comparing on the held-out views: ``selection`` as it is when its
    keypoints repeat at least as often as plain FPS's, else plain FPS (``fallback`` True, a
    warning saying why, and the report's "keypoints" figures those of the baseline). The
    report's "selected_mean" keeps the selection's own held-out figure either way."""
    selected, plain = report["keypoints"]["mean"], report["baseline"]["mean"]
    report = dict(report, selected_mean=selected)
    if selection.fallback or selected >= plain:
        return selection, report
    zeros = np.zeros(len(selection.baseline))
    note = (f"plain FPS repeats more often on the held-out views ({plain:.3f} vs {selected:.3f} for the "
            f"selected keypoints); keeping plain FPS")
    chosen = replace(selection, keypoints=selection.baseline, scores=zeros, repeatability=zeros, responses=zeros,
                     fallback=True, warnings=[*selection.warnings, note])
    return chosen, dict(report, keypoints=report["baseline"])
