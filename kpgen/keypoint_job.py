"""The job `kpgen select` runs: per mesh load, render views, detect, lift, select, report, write.

The algorithm is in `kpgen.select`; this module supplies it with rendered views. The
renderer is the caller's: a `kpgen.render.Renderer` (anything with ``render_colour`` and
``forget``) for one process, or, for a pool of workers, a picklable function that makes
one in each worker.
"""

import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from kpgen.contact_sheet import contact_sheet
from kpgen.detect import detect, inner_mask, make_detector
from kpgen.errors import InputError, KpgenError
from kpgen.signals import raise_pending_stop
from kpgen.geometry import square_intrinsics
from kpgen.io import write_all_or_nothing
from kpgen.keypoint_io import build_record, keypoint_files
from kpgen.lift import SurfaceCaster
from kpgen.mesh import load_model
from kpgen.select import SelectSettings, View, holdout_report, lift_detections, select_keypoints
from kpgen.timing import StageTimer
from kpgen.viewpoints import fibonacci_sphere, fill_distance, view_poses
from kpgen.workers import WorkerPool


@dataclass(frozen=True)
class JobSettings:
    """Everything `kpgen select` can be told, with its defaults."""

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

    def select_settings(self) -> SelectSettings:
        return SelectSettings(n=self.n, radius_px=self.radius_px, seed=self.seed)


@dataclass
class JobResult:
    """A finished job: the model and its ray caster, the selection, the held-out report, the
    held-out views (with RGB, for pictures), stage timings in seconds, and the settings used."""

    model: object
    caster: object
    selection: object
    report: dict
    holdout: list
    timings: dict
    settings: JobSettings
    notes: list = field(default_factory=list)
    wall_s: float = 0.0


def camera_setup(model, settings: JobSettings):
    """(K, distance): a square camera and the distance at which the model fills ``settings.fill``."""
    size = settings.image_size
    K = square_intrinsics(size)
    return K, fill_distance(model.radius, K, (size, size), settings.fill)


def selection_poses(model, settings: JobSettings, distance: float) -> np.ndarray:
    """(V,4,4) poses of the selection views: a Fibonacci sphere around the bounding-box centre."""
    return view_poses(fibonacci_sphere(settings.views), model.center, distance)


def holdout_poses(model, settings: JobSettings, distance: float) -> np.ndarray:
    """(H,4,4) poses of held-out views: a Fibonacci sphere under a seeded random rotation,
    so that none coincides with a selection view."""
    rotation = Rotation.random(random_state=np.random.default_rng(settings.seed + 1)).as_matrix()
    directions = fibonacci_sphere(settings.holdout_views) @ rotation.T
    return view_poses(directions, model.center, distance)


def capture_views(renderer, model, poses, K, size: int, detector, margin_px: int, timer: StageTimer,
                  keep_rgb: bool = False) -> list:
    """Render the model unlit at each pose and detect keypoints inside its eroded mask (the
    colour pass's silhouette is enough: the margin erodes it by several pixels).

    Detection of one view runs in a thread while the next view renders (OpenCV and the
    software rasteriser both release the GIL).
    """

    def detect_view(pose, rgb, depth):
        with timer("detect"):
            allowed = inner_mask(depth > 0, margin_px)
            found = detect(detector, rgb, allowed)
        return View(pose, K, size, size, allowed, found, rgb if keep_rgb else None)

    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = []
        for pose in poses:
            raise_pending_stop()
            with timer("render"):
                rgb, depth = renderer.render_colour([(model, pose)], K, size, size)
            pending.append(pool.submit(detect_view, pose, rgb, depth))
        return [future.result() for future in pending]


def run_job(path, settings: JobSettings, renderer, name: str | None = None) -> JobResult:
    """Run SIFT-FPS for the mesh at ``path`` with a `kpgen.render.Renderer`.

    Stage timings are summed per stage; detection overlaps rendering, so they add up to
    more than ``wall_s``.
    """
    start = time.perf_counter()
    timer = StageTimer()
    with timer("load"):
        model = load_model(path, units=settings.units, name=name)
        if not model.has_appearance:
            raise InputError("mesh has no vertex colours or texture; SIFT needs appearance", path)
        if settings.n > SelectSettings.surface_samples:
            raise InputError(f"-n {settings.n} is larger than the {SelectSettings.surface_samples} "
                             f"surface candidates", path)
        caster = SurfaceCaster(model)
    K, distance = camera_setup(model, settings)
    detector = make_detector(settings.detector)
    views = capture_views(renderer, model, selection_poses(model, settings, distance), K,
                          settings.image_size, detector, settings.margin_px, timer)
    select_settings = settings.select_settings()
    with timer("lift"):
        lifted = lift_detections(caster, views, select_settings.edge_tolerance)
    with timer("select"):
        selection = select_keypoints(model, caster, views, lifted, select_settings)
    holdout = capture_views(renderer, model, holdout_poses(model, settings, distance), K,
                            settings.image_size, detector, settings.margin_px, timer, keep_rgb=True)
    with timer("report"):
        report = holdout_report(caster, holdout, selection, settings.radius_px)
    return JobResult(model, caster, selection, report, holdout, timer.as_dict(), settings,
                     list(model.notes), time.perf_counter() - start)


def write_result(result: JobResult, out_dir, vis: bool = False) -> list:
    """Write the keypoint files of ``result`` into ``out_dir``, all or nothing; their paths."""
    model, selection = result.model, result.selection
    settings = asdict(result.settings)
    settings["selection"] = asdict(result.settings.select_settings())
    record = build_record(model, selection, result.report, settings)
    picture = None
    if vis:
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
    summary = {"keypoints": len(result.selection.keypoints),
               "method": "plain-fps-fallback" if result.selection.fallback else "sift-fps",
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
