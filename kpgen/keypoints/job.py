"""The job `kpgen select` runs: per mesh load, render views, detect, lift, select, report, write.

The algorithm is in `kpgen.keypoints.select`; this module supplies it with rendered views. The
renderer is the caller's: a `kpgen.render.renderer.Renderer` (anything with ``render_colour`` and
``forget``) for one process, or, for a pool of workers, a picklable function that makes
one in each worker.
"""

import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from kpgen.degrade import Degradation, degrade
from kpgen.errors import InputError, KpgenError
from kpgen.geometry import intrinsics, square_intrinsics
from kpgen.io import write_all_or_nothing
from kpgen.keypoints.appearance import APPEARANCES, compose, normal_model, shading_image
from kpgen.keypoints.detect import detect, inner_mask, make_detector
from kpgen.keypoints.files import build_record, keypoint_files
from kpgen.keypoints.lift import SurfaceCaster
from kpgen.keypoints.select import (SelectSettings, View, holdout_report, keep_more_repeatable, lift_detections,
                                    real_report, select_keypoints)
from kpgen.keypoints.viewpoints import fibonacci_band, fibonacci_sphere, fill_distance, jittered, view_poses
from kpgen.mesh import load_model
from kpgen.signals import raise_pending_stop
from kpgen.timing import StageTimer


# Camera positions taken from given poses are turned by up to this many degrees (uniform, random
# axis), so that selection and held-out views differ even where they reuse one pose.
POSE_JITTER_DEG = 5.0
MIN_IMAGE_SIDE = 32


@dataclass(frozen=True)
class JobSettings:
    """Everything `kpgen select` can be told, with its defaults.

    appearance: what the detector sees (`kpgen.keypoints.appearance`): "auto" is "texture" for a mesh
    with texture or vertex colours and "shading" for one without.
    Viewpoints: the whole sphere by default; ``elevation_deg`` (low, high) limits them to a band
    above the object's x-y plane (+z up), ``distance_m`` (low, high) draws each view's camera
    distance from the bounding-box centre uniformly (default: the distance at which the object
    fills ``fill`` of the image), ``camera_centres`` ((x, y, z), ...) object-frame camera
    positions to draw views from instead (a dataset's poses), each turned by up to
    `POSE_JITTER_DEG`. ``focal_px`` fixes the focal length (default: a 40 degree field of view
    over ``image_size``); with distances given it also sizes the square image to hold the object
    at the nearest one, so that it appears at the pixel size a camera of that focal length gives.
    ``degradation``: photometric degradation of every view before detection (`kpgen.degrade`).
    Held-out views follow the same distribution, with other draws.
    ``real_frames``: `kpgen.keypoints.select.RealFrame`s of the object with ground truth; candidates seen in
    one weigh their real repeatability by ``real_weight`` (`kpgen.keypoints.select.combined_repeatability`),
    and the record reports the real-frame figures of the keypoints and of plain FPS.
    """

    n: int = 8
    views: int = 64
    holdout_views: int = 16
    detector: str = "sift"
    image_size: int = 480
    fill: float = 0.85
    margin_px: int = 4
    radius_px: float = 3.0
    units: str = "auto"
    seed: int = 0
    appearance: str = "auto"
    elevation_deg: tuple | None = None
    distance_m: tuple | None = None
    camera_centres: tuple = ()
    focal_px: float | None = None
    degradation: Degradation = Degradation()
    real_frames: tuple = ()
    real_weight: float = 0.5

    def select_settings(self) -> SelectSettings:
        return SelectSettings(n=self.n, radius_px=self.radius_px, seed=self.seed, real_weight=self.real_weight)


@dataclass
class JobResult:
    """A finished job: the model and its ray caster, the selection, the held-out report, the
    held-out views (with RGB, for pictures), stage timings in seconds, the settings used and the
    appearance the detector saw."""

    model: object
    caster: object
    selection: object
    report: dict
    holdout: list
    timings: dict
    settings: JobSettings
    notes: list = field(default_factory=list)
    wall_s: float = 0.0
    appearance: str = "texture"


def resolve_appearance(model, settings: JobSettings) -> str:
    """The `kpgen.keypoints.appearance.APPEARANCES` entry the job uses for ``model``; `InputError` when
    it asks for the texture of a mesh that has none."""
    if settings.appearance == "auto":
        return "texture" if model.has_appearance else "shading"
    if settings.appearance not in APPEARANCES:
        raise ValueError(f"unknown appearance {settings.appearance!r}; use auto or one of {', '.join(APPEARANCES)}")
    if settings.appearance not in ("shading", "photographic") and not model.has_appearance:
        raise InputError(f"mesh has no vertex colours or texture for --appearance {settings.appearance}; "
                         f"use --appearance shading (or auto)", model.path)
    return settings.appearance


def image_side(model, settings: JobSettings) -> int:
    """Side in pixels of the square views: ``image_size``, or with ``focal_px`` and given
    distances the smallest that holds the object's bounding sphere at the nearest one with
    ``fill`` (at least `MIN_IMAGE_SIDE`, at most 4096)."""
    if settings.focal_px is None or not (settings.distance_m or settings.camera_centres):
        return settings.image_size
    if settings.camera_centres:
        nearest = np.linalg.norm(np.asarray(settings.camera_centres) - model.center, axis=1).min()
    else:
        nearest = settings.distance_m[0]
    half_angle = np.arcsin(min(model.radius / nearest, 1.0))
    span = 2.0 * settings.focal_px * np.tan(min(half_angle, np.radians(80.0)))
    return int(np.clip(np.ceil(span / settings.fill), MIN_IMAGE_SIDE, 4096))


def camera_setup(model, settings: JobSettings):
    """(K, distance): the square camera of side `image_side` and the distance at which the
    model fills ``settings.fill`` of it (used where no distances are given)."""
    size = image_side(model, settings)
    if settings.focal_px is None:
        K = square_intrinsics(size)
    else:
        c = (size - 1) / 2.0
        K = intrinsics(settings.focal_px, settings.focal_px, c, c)
    return K, fill_distance(model.radius, K, (size, size), settings.fill)


def _poses(model, settings: JobSettings, count: int, held_out: bool, distance: float) -> np.ndarray:
    """(count,4,4) poses looking at the bounding-box centre; see `JobSettings` for the distribution."""
    rng = np.random.default_rng([settings.seed, 1 if held_out else 0])
    if settings.camera_centres:
        offsets = np.asarray(settings.camera_centres, dtype=float) - model.center
        order = np.random.default_rng(settings.seed).permutation(len(offsets))
        picked = offsets[order[(np.arange(count) + (settings.views if held_out else 0)) % len(offsets)]]
        distances = np.linalg.norm(picked, axis=1)
        return view_poses(jittered(picked, POSE_JITTER_DEG, rng), model.center, distances)
    if settings.elevation_deg is None:
        directions = fibonacci_sphere(count)
        if held_out:
            rotation = Rotation.random(random_state=np.random.default_rng(settings.seed + 1)).as_matrix()
            directions = directions @ rotation.T
    else:
        directions = fibonacci_band(count, settings.elevation_deg)
        if held_out:  # a random turn about +z keeps the band
            directions = directions @ Rotation.from_euler("z", rng.uniform(0, 2 * np.pi)).as_matrix().T
    if settings.distance_m is not None:
        distance = rng.uniform(*settings.distance_m, count)
    return view_poses(directions, model.center, distance)


def selection_poses(model, settings: JobSettings, distance: float) -> np.ndarray:
    """(V,4,4) poses of the selection views: a Fibonacci sphere (or band) around the bounding-box
    centre at ``distance`` (m) unless `JobSettings` gives distances or camera centres."""
    return _poses(model, settings, settings.views, False, distance)


def holdout_poses(model, settings: JobSettings, distance: float) -> np.ndarray:
    """(H,4,4) poses of held-out views, from the selection views' distribution with other draws:
    a Fibonacci sphere under a seeded random rotation (a band under a random turn about +z),
    other distances, other camera centres where there are enough, so that none coincides with a
    selection view."""
    return _poses(model, settings, settings.holdout_views, True, distance)


def view_image(renderer, model, normals, pose, K, size: int, appearance: str):
    """(rgb (H,W,3) uint8, mask (H,W) bool): the image the detector sees in one view (see
    `kpgen.keypoints.appearance.compose`) and the object's pixels; ``normals`` is the model's
    `kpgen.keypoints.appearance.normal_model` (None for "texture")."""
    albedo = shading = None
    if appearance != "shading":
        albedo, depth = renderer.render_colour([(model, pose)], K, size, size)
    if appearance not in ("texture", "photographic"):
        normal_rgb, depth = renderer.render_colour([(normals, pose)], K, size, size)
        shading = shading_image(normal_rgb, depth > 0, pose[:3, :3], K)
    return compose(appearance, albedo, shading), depth > 0


def capture_views(renderer, model, poses, K, size: int, detector, margin_px: int, timer: StageTimer,
                  keep_rgb: bool = False, appearance: str = "texture", normals=None,
                  degradation: Degradation = Degradation(), seed=(0,)) -> list:
    """Render the model at each pose as ``appearance`` says (unlit texture by default), degrade
    view i with the seed ``[*seed, i]`` and detect keypoints inside its eroded mask (the colour
    pass's silhouette is enough: the margin erodes it by several pixels).

    Detection of one view runs in a thread while the next view renders (OpenCV and the
    software rasteriser both release the GIL).
    """

    def detect_view(index, pose, rgb, mask):
        with timer("detect"):
            rgb = degrade(rgb, degradation, [*seed, index])
            allowed = inner_mask(mask, margin_px)
            found = detect(detector, rgb, allowed)
        return View(pose, K, size, size, allowed, found, rgb if keep_rgb else None)

    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = []
        for index, pose in enumerate(poses):
            raise_pending_stop()
            with timer("render"):
                rgb, mask = view_image(renderer, model, normals, pose, K, size, appearance)
            pending.append(pool.submit(detect_view, index, pose, rgb, mask))
        return [future.result() for future in pending]


def run_job(path, settings: JobSettings, renderer, name: str | None = None) -> JobResult:
    """Run SIFT-FPS for the mesh at ``path`` with a `kpgen.render.renderer.Renderer`; of the selection
    and plain FPS, the one more repeatable on the held-out views is kept.

    Stage timings are summed per stage; detection overlaps rendering, so they add up to
    more than ``wall_s``.
    """
    start = time.perf_counter()
    timer = StageTimer()
    with timer("load"):
        model = load_model(path, units=settings.units, name=name)
        appearance = resolve_appearance(model, settings)
        if settings.n > SelectSettings.surface_samples:
            raise InputError(f"-n {settings.n} is larger than the {SelectSettings.surface_samples} "
                             f"surface candidates", path)
        caster = SurfaceCaster(model)
        normals = normal_model(model) if appearance not in ("texture", "photographic") else None
    K, distance = camera_setup(model, settings)
    size = image_side(model, settings)
    detector = make_detector(settings.detector)
    capture = partial(capture_views, renderer, model, K=K, size=size, detector=detector,
                      margin_px=settings.margin_px, timer=timer, appearance=appearance, normals=normals,
                      degradation=settings.degradation)
    views = capture(poses=selection_poses(model, settings, distance), seed=(settings.seed, 0))
    select_settings = settings.select_settings()
    with timer("lift"):
        lifted = lift_detections(caster, views, select_settings.edge_tolerance)
    with timer("select"):
        selection = select_keypoints(model, caster, views, lifted, select_settings, settings.real_frames)
    holdout = capture(poses=holdout_poses(model, settings, distance), seed=(settings.seed, 1), keep_rgb=True)
    if normals is not None:
        renderer.forget(normals)
    with timer("report"):
        report = holdout_report(caster, holdout, selection, settings.radius_px)
        selection, report = keep_more_repeatable(selection, report)
        if settings.real_frames:
            report["real_frames"] = real_report(caster, settings.real_frames, selection, select_settings)
    return JobResult(model, caster, selection, report, holdout, timer.as_dict(), settings,
                     list(model.notes), time.perf_counter() - start, appearance)


def write_result(result: JobResult, out_dir, vis: bool = False) -> list:
    """Write the keypoint files of ``result`` into ``out_dir``, all or nothing; their paths."""
    model, selection = result.model, result.selection
    given = result.settings  # of camera centres and real frames, how many were given, not the lists
    settings = asdict(replace(given, camera_centres=len(given.camera_centres), real_frames=len(given.real_frames)))
    settings["selection"] = asdict(given.select_settings())
    record = build_record(model, selection, result.report, settings)
    record["appearance"] = result.appearance
    record["repeatability"]["selected_mean"] = result.report["selected_mean"]
    if "real_frames" in result.report:
        record["real_frames"] = result.report["real_frames"]
    picture = None
    if vis:
        from kpgen.keypoints.contact_sheet import contact_sheet  # only for pictures

        report = result.report
        title = (f"{model.name}: {len(selection.keypoints)} {record['method']} keypoints, held-out "
                 f"repeatability {report['keypoints']['mean']:.2f} vs plain FPS {report['baseline']['mean']:.2f}")
        sheet = contact_sheet(result.holdout, result.caster, selection.keypoints,
                              selection.baseline, title)
        picture = cv2.imencode(".png", sheet[..., ::-1])[1].tobytes()
    files = keypoint_files(model.name, model, selection, record, picture)
    out_dir = Path(out_dir)
    write_all_or_nothing(out_dir, files, "keypoint file")
    return [out_dir / name for name in files]


@dataclass
class Outcome:
    """What happened to one mesh of a batch: its name, written files or the error message."""

    path: str
    name: str
    files: list = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    error: str | None = None


def run_and_write(path, settings: JobSettings, name, out_dir, vis: bool, renderer) -> Outcome:
    """Run one mesh and write its files; a user error becomes the outcome's ``error``."""
    try:
        result = run_job(path, settings, renderer, name=name)
        renderer.forget(result.model)
        files = write_result(result, out_dir, vis)
    except KpgenError as error:
        return Outcome(str(path), name or "", error=str(error))
    report = result.report
    method = "plain-fps-fallback" if result.selection.fallback else "sift-fps"
    summary = {"keypoints": len(result.selection.keypoints), "method": f"{method} on {result.appearance}",
               "repeatability": report["keypoints"]["mean"], "baseline": report["baseline"]["mean"],
               "seconds": result.wall_s}
    return Outcome(str(path), result.model.name, [str(f) for f in files], summary, result.notes,
                   result.selection.warnings)


def run_batch(jobs, settings: JobSettings, out_dir, vis: bool, workers: int, make_renderer):
    """Run ``jobs`` (a list of (path, name or None)); yields an `Outcome` per mesh as each finishes.

    ``make_renderer()`` gives this process's renderer; with ``workers`` > 1 the meshes run in
    that many processes, each calling it once for a GL context of its own.
    """
    if workers <= 1 or len(jobs) == 1:
        renderer = make_renderer()
        for path, name in jobs:
            yield run_and_write(path, settings, name, out_dir, vis, renderer)
        return
    from kpgen.workers import WorkerPool  # multiprocessing only for a pool

    with WorkerPool(workers, _start_worker, (make_renderer,)) as pool:
        futures = [pool.submit(_run_in_worker, path, settings, name, out_dir, vis) for path, name in jobs]
        for future in as_completed(futures):
            raise_pending_stop()
            yield future.result()


_worker_renderer = None


def _start_worker(make_renderer):
    global _worker_renderer
    _worker_renderer = make_renderer()


def _run_in_worker(path, settings: JobSettings, name, out_dir, vis: bool) -> Outcome:
    return run_and_write(path, settings, name, out_dir, vis, _worker_renderer)
