"""The import job every real-dataset reader shares: frames in, shards and a manifest out.

A reader (BOP, YCB-Video, LineMOD) scans and checks its source, then hands `run_import` an
`ImportPlan`: the manifest's ``source`` and ``settings``, the object library, and the frames,
each with ``size`` (height, width), ``name`` (scene id, image id), ``obj_ids`` (the object
id of each ground-truth instance) and ``source`` (the file that lists its ground truth),
plus ``make_sample(frame, models, renderer, timer=timer)`` that turns one frame into a `Sample`
(module-level, or a `functools.partial` of one, since workers receive it pickled).
`run_import` selects or reads the keypoints, cuts the frames into shards (a shard ends after
``shard_size`` frames or where the image size changes) and makes them with the machinery of
`scenes generate` (`kpgen.datasets.store.batch`): the shards ``k % num_shards ==
shard_index`` of this job, each claimed (so that jobs on one folder share them), converted and
written whole by one of ``workers`` processes, each with its own renderer. Each complete shard
is listed in the manifest with the frames it holds; a run again keeps the listed shards whose
checksums still hold and makes the others. The bytes are those of one job with one worker.

`assemble_sample` is the part of ``make_sample`` that is the same for every reader: instance
masks rendered at the ground-truth poses where a reader has none, the visible fraction and
box as the BOP toolkit counts them (the whole silhouette, the part outside the image too), and
the filled depth.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from kpgen.constants import MAX_INSTANCES, VISIB_TOLERANCE_MM
from kpgen.datasets.formats.bop import bop_bbox, shard_box
from kpgen.datasets.store.batch import (CLAIMS, ShardTask, Workers, check_share, claimed_shard, shard_results, share,
                                        write_listed)
from kpgen.datasets.store.shards import (FORMAT, FORMAT_VERSION, MANIFEST, Sample, depth_to_mm, locked_manifest,
                                         mm_to_depth, read_manifest, sha256_file, shard_name, write_manifest)
from kpgen.datasets.synth.holefill import fill_depth
from kpgen.errors import InputError
from kpgen.geometry import to_homogeneous
from kpgen.render.renderer import shared_renderer
from kpgen.render.silhouette import silhouettes
from kpgen.signals import signals_held
from kpgen.timing import StageTimer

__all__ = ["ImportPlan", "import_settings", "run_import", "assemble_sample", "rendered_instances"]

_LOCKS = ("manifest.lock", CLAIMS)  # what a dataset folder holds beside its files


@dataclass
class ImportPlan:
    """What a reader found: ``source`` and ``settings`` (the manifest's; a resumed run must
    match them; settings hold ``shard_size``, ``n_keypoints`` and ``holefill``), ``library``
    ([`LibraryObject`]), ``frames`` (in output order), ``make_sample(frame, models, renderer,
    timer=timer)`` -> (Sample, instances dropped), and ``notes`` (lines for the user)."""

    source: dict
    settings: dict
    library: list
    frames: list
    make_sample: object
    notes: list


def import_settings(kind: str, shard_size: int, n_keypoints: int, holefill: str, keypoints_dir, **more) -> dict:
    """The manifest ``settings`` of an import of ``kind``: these, then ``more`` (a reader's own),
    and the absolute ``keypoints_dir`` (or None)."""
    return {"kind": kind, "shard_size": shard_size, "n_keypoints": n_keypoints, **more, "holefill": holefill,
            "keypoints_dir": None if keypoints_dir is None else str(Path(keypoints_dir).absolute())}


# =========================================================================== one frame


def assemble_sample(rgb, depth, K, gt: list, models: dict, renderer, holefill: str, instance=None, gt_info=None,
                 timer=None, tolerance_mm: float = VISIB_TOLERANCE_MM) -> Sample:
    """The `Sample` of one real frame.

    Args:
        rgb: (H,W,3) uint8. depth: (H,W) uint16 mm, 0 = no reading. K: (3,3).
        gt: [(obj_id, pose (3,4) float metres object to camera)] of the instances kept.
        models: object id -> `ObjectModel`, for every id of ``gt``.
        holefill: the `fill_depth` method of ``depth_filled``.
        instance: (H,W) uint8 instance map (k = gt[k-1]) when the reader has masks; else the
            instances are rendered together and a pixel stays with its instance only where
            the sensor has no reading or reads at most ``tolerance_mm`` in front of it.
        gt_info: per instance {"visib_fract", "bbox_visib" (BOP box)} when the reader has
            them; else computed from the instance map and each silhouette rendered alone.
        timer: a `StageTimer` that hears "masks", "visibility" and "holefill".
    """
    timer = timer or StageTimer()
    poses = np.array([pose for _, pose in gt], np.float64).reshape(-1, 3, 4)
    pose4 = [to_homogeneous(p[:, :3], p[:, 3]) for p in poses]
    with timer("masks"):
        if instance is None:
            instance = rendered_instances(gt, pose4, models, renderer, K, depth, tolerance_mm)
    with timer("visibility"):
        visib, bbox = _visibility(gt, instance, pose4, models, renderer, K, gt_info)
    with timer("holefill"):
        filled = depth_to_mm(fill_depth(mm_to_depth(depth), method=holefill))
    return Sample(rgb=rgb, depth=depth, depth_filled=filled, instance=instance, K=np.asarray(K, np.float32),
                  obj_id=np.array([obj_id for obj_id, _ in gt], np.int16), pose=poses.astype(np.float32),
                  visib_fract=visib, bbox_visib=bbox, seed=-1)


def rendered_instances(gt: list, pose4: list, models: dict, renderer, K, depth, tolerance_mm: float) -> np.ndarray:
    """(H,W) uint8 instance map of the ``gt`` instances rendered together at their poses
    ``pose4`` ((4,4) each), cut where the sensor ``depth`` (uint16 mm) reads more than
    ``tolerance_mm`` in front (so occluders without a model cut the masks)."""
    height, width = depth.shape
    if not gt:
        return np.zeros((height, width), np.uint8)
    instance, rendered = renderer.render_masks([(models[obj_id], p) for (obj_id, _), p in zip(gt, pose4)],
                                               np.asarray(K, np.float64), width, height)
    instance = instance.copy()
    visible = (depth == 0) | (rendered.astype(np.float64) * 1000.0 - depth <= tolerance_mm)
    instance[~visible] = 0
    return instance


def _visibility(gt: list, instance, pose4: list, models: dict, renderer, K, gt_info) -> tuple:
    """(visib_fract (M,) float32, bbox_visib (M,4) int32 shard boxes): from ``gt_info`` when
    given, else the instance's pixels over its whole silhouette rendered alone."""
    if gt_info is not None:
        visib = [float(info["visib_fract"]) for info in gt_info]
        boxes = [shard_box(np.asarray(info["bbox_visib"], dtype=np.float64).round()) for info in gt_info]
    else:
        height, width = instance.shape
        alone = silhouettes(renderer, [(models[obj_id], p) for (obj_id, _), p in zip(gt, pose4)],
                            np.asarray(K, np.float64), width, height)
        masks = [instance == k for k in range(1, len(gt) + 1)]
        visib = [m.sum() / shape.count if shape.count else 0.0 for m, shape in zip(masks, alone)]
        boxes = [shard_box(bop_bbox(m)) for m in masks]
    return np.array(visib, np.float32).reshape(-1), np.array(boxes, np.int32).reshape(-1, 4)


# =========================================================================== the job


def run_import(plan: ImportPlan, out_dir, renderer, progress=None, workers: int = 1, shard_index: int = 0,
               num_shards: int = 1) -> dict:
    """Write the frames of ``plan`` as a kpgen dataset in ``out_dir`` (created when absent; a
    folder holding this very import is resumed, any other non-empty folder refused).

    ``renderer`` renders in this process (keypoint selection; the frames too with one worker).
    ``workers`` > 1 makes the shards in a pool of that many processes, each with the process
    renderer of ``renderer.gl``, one shard per process at a time (converted, written and
    listed there). The job makes the shards ``k % num_shards == shard_index`` (jobs on one
    folder share them, see `kpgen.datasets.store.batch`). ``progress(done, total)`` is called
    after each shard this run writes (frames; total: those of the shards it set out to make).

    Returns: out_dir, samples and shards (what the manifest lists at the end), shards_written,
    shards_resumed (of this job's share), shards_made_elsewhere, instances_dropped (in the
    frames this run converted), objects (ids), seconds (per stage, summed over the workers)
    and notes. A failed or interrupted run keeps only its complete, listed shards (none: the
    folder is left as it was found), and the same call again continues."""
    out_dir = Path(out_dir).absolute()
    shard_size, n_keypoints = plan.settings["shard_size"], plan.settings["n_keypoints"]
    if shard_size < 1:
        raise InputError(f"shard_size must be at least 1, got {shard_size}")
    check_share(workers, shard_index, num_shards)
    # Imported once the input is known to be sound (they take a second): meshes, SIFT-FPS;
    # not broken off by a stop signal (an interrupted import of open3d makes the process exit 1).
    with signals_held():
        from kpgen.datasets.library import library_records, select_objects

    base = {"format": FORMAT, "format_version": FORMAT_VERSION, "seed": None, "source": plan.source,
            "settings": plan.settings}
    notes = list(plan.notes)
    existed = out_dir.exists()
    old = _previous_run(out_dir, base)  # before the (slow) library, so a wrong folder fails fast
    try:
        select = partial(select_objects, n_keypoints=n_keypoints, gl=renderer.gl, workers=workers, renderer=renderer)
        records = library_records(plan.library, n_keypoints, notify=notes.append, select_all=select)
        base["objects"] = [record.to_json() for record in records]
        mine = share(_shard_tasks(plan.frames, shard_size, {record.id for record in records}), shard_index,
                     num_shards, set())
        done = _open_dataset(out_dir, base, {shard_name(task.index) for task in mine}, notes)
        todo = [task for task in mine if shard_name(task.index) not in done]
        tally = _Tally(progress, sum(len(task.items) for task in todo))
        pool = Workers(workers, _start_importer, (records, plan.make_sample, renderer.gl, None, 1),
                       (records, plan.make_sample, renderer.gl, renderer))
        with shard_results(pool, partial(_import_shard, out_dir), todo) as results:
            for task, result in results:
                tally.add(task, result)
    except BaseException:
        if old is None:
            _leave_as_found(out_dir, existed)
        raise
    if done:
        notes.append(f"resumed: {len(done)} shard(s) already listed in {out_dir / MANIFEST} were kept")
    listed = read_manifest(out_dir)["shards"]
    return {"out_dir": str(out_dir), "samples": sum(s["samples"] for s in listed), "shards": len(listed),
            "shards_written": len(tally.made), "shards_resumed": len(done),
            "shards_made_elsewhere": len(todo) - len(tally.made),
            "instances_dropped": tally.dropped, "objects": sorted(record.id for record in records),
            "seconds": tally.timer.as_dict(), "notes": notes}


# -- making shards, in this process or in workers

_context = None


def _start_importer(records: list, make_sample, gl: str, renderer=None, threads: int = 0):
    """Set up a process that makes shards: the models of ``records`` and ``renderer``, else
    the process's renderer for ``gl``; ``threads`` caps the software rasteriser's threads."""
    global _context
    if threads:
        os.environ["LP_NUM_THREADS"] = str(threads)
    _context = (make_sample, {record.id: record.model() for record in records}, renderer or shared_renderer(gl))


def _import_shard(out_dir: Path, task: ShardTask) -> tuple | None:
    """(instances dropped, seconds per stage) of shard ``task`` converted, written and listed by
    this process; None when another process holds it or has listed it."""
    make_sample, models, renderer = _context
    timer, dropped = StageTimer(), []

    def samples():
        for frame in task.items:
            sample, lost = make_sample(frame, models, renderer, timer=timer)
            if sample.rgb.shape[:2] != frame.size:
                raise InputError(f"frame {frame.name} is {sample.rgb.shape[1]}x{sample.rgb.shape[0]}, "
                                 f"its image header said {frame.size[1]}x{frame.size[0]}", frame.source)
            dropped.append(lost)
            yield sample

    with claimed_shard(out_dir, task.index) as ours:
        if not ours:
            return None
        write_listed(out_dir, task, samples(), timer)
    return sum(dropped), dict(timer.seconds)


@dataclass
class _Tally:
    """The shards of one run: ``progress(frames done, total)``, instances dropped, seconds per
    stage (summed over the workers), the indices made."""

    progress: object
    total: int
    done: int = 0
    dropped: int = 0
    timer: StageTimer = field(default_factory=StageTimer)
    made: list = field(default_factory=list)

    def add(self, task: ShardTask, result: tuple | None):
        """Count shard ``task`` as `_import_shard` returned it (None: made elsewhere)."""
        if result is None:
            return
        dropped, seconds = result
        self.made.append(task.index)
        self.dropped += dropped
        for stage, value in seconds.items():
            self.timer.seconds[stage] += value
        self.done += len(task.items)
        if self.progress is not None:
            self.progress(self.done, self.total)


# -- the dataset folder


def _leave_as_found(out_dir: Path, existed: bool):
    """After a failed first run: unless a shard was completed (kept for the rerun) or another
    job is writing one, remove the manifest and, when the run made the folder, the folder with
    what is left in it (the lock files; failed shards remove their own temporary files)."""
    if any(out_dir.glob("shard-*")):
        return
    (out_dir / MANIFEST).unlink(missing_ok=True)
    if not existed:
        for name in _LOCKS:
            (out_dir / name).unlink(missing_ok=True)
        try:
            out_dir.rmdir()
        except OSError:  # something else was put there meanwhile: leave it
            pass


def _previous_run(out_dir: Path, base: dict) -> dict | None:
    """The manifest of an earlier run of this import in ``out_dir``, None for a new or empty
    folder (created); `InputError` for a folder holding anything else."""
    if (out_dir / MANIFEST).is_file():
        old = read_manifest(out_dir)
        _check_same_import(out_dir, old, base)
        return old
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError("output path exists and is not a folder", out_dir)
        leftovers = [p for p in out_dir.iterdir() if not p.name.endswith(".tmp") and p.name not in _LOCKS]
        if leftovers:
            raise InputError("output folder is not empty and holds no kpgen dataset", out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"cannot create output folder ({error.strerror or error})", out_dir) from None
    return None


def _check_same_import(out_dir: Path, manifest: dict, base: dict):
    """`InputError` unless ``manifest`` is of the import ``base`` describes: the same source and
    settings and, when ``base`` has them, objects of the same ids and meshes."""
    if manifest.get("source") != base["source"] or manifest.get("settings") != base["settings"]:
        raise InputError("folder holds another dataset (different source or settings); "
                         "choose an empty or new folder", out_dir)
    if "objects" in base and [(o.get("id"), o.get("mesh_sha256")) for o in manifest.get("objects", [])] != [
            (o["id"], o["mesh_sha256"]) for o in base["objects"]]:
        raise InputError("folder holds a conversion with other object models; choose an empty or new folder",
                         out_dir)


def _open_dataset(out_dir: Path, base: dict, mine: set, notes: list) -> set:
    """The files of ``mine`` (this job's shards) already complete. Under the manifest lock (jobs
    started together on one folder make one manifest): writes the manifest, or checks the one
    there and writes it with this run's library and without the shards of ``mine`` whose files
    are missing or changed since they were listed (said in ``notes``)."""
    with locked_manifest(out_dir) as manifest:
        if manifest is None:
            write_manifest(out_dir, dict(base, shards=[]))
            return set()
        _check_same_import(out_dir, manifest, base)
        kept = [entry for entry in manifest["shards"] if entry["file"] not in mine or _intact(out_dir, entry, notes)]
        write_manifest(out_dir, dict(base, shards=kept))
    return {entry["file"] for entry in kept} & mine


def _intact(out_dir: Path, entry: dict, notes: list) -> bool:
    """Whether the listed shard ``entry`` is there with its listed checksum (a note when not)."""
    path = out_dir / entry["file"]
    if not path.is_file():
        return False
    if sha256_file(path) != entry["sha256"]:
        notes.append(f"{path} was damaged since it was written: it is written again")
        return False
    return True


def _shard_tasks(frames: list, shard_size: int, ids: set) -> list:
    """The `ShardTask` of each shard, listing its frames: runs of at most ``shard_size``
    consecutive frames of one image size, so that every shard is streamed to disk frame by
    frame. ``ids``: the object ids with a model."""
    runs, chunk = [], []
    for frame in frames:
        if chunk and (len(chunk) == shard_size or frame.size != chunk[-1].size):
            runs.append(chunk)
            chunk = []
        chunk.append(frame)
    if chunk:
        runs.append(chunk)
    return [ShardTask(k, run, *run[0].size, max(_instances(frame, ids) for frame in run),
                      {"frames": [list(frame.name) for frame in run]}) for k, run in enumerate(runs)]


def _instances(frame, ids: set) -> int:
    """The number of ``frame``'s instances with a model; `InputError` beyond MAX_INSTANCES."""
    count = sum(obj_id in ids for obj_id in frame.obj_ids)
    if count > MAX_INSTANCES:
        raise InputError(f"frame {frame.name} has {count} instances, more than {MAX_INSTANCES}", frame.source)
    return count
