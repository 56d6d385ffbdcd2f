"""The import job every real-dataset reader shares: frames in, shards and a manifest out.

A reader (BOP, YCB-Video, LineMOD) scans and checks its source, then hands `run_import` an
`ImportPlan`: the manifest's ``source`` and ``settings``, the object library, and the frames,
each with ``size`` (height, width), ``name`` (scene id, image id), ``obj_ids`` (the object
id of each ground-truth instance) and ``source`` (the file that lists its ground truth),
plus ``make_sample(frame, models, timer)`` that turns one frame into a `Sample`. `run_import` selects or reads the keypoints, streams the frames into
shards (a shard ends after ``shard_size`` frames or where the image size changes), lists each
complete shard in the manifest with the frames it holds, and resumes an interrupted run: the
listed shards whose checksums still hold are kept, the rest written again.

`assemble_sample` is the part of ``make_sample`` that is the same for every reader: instance
masks rendered at the ground-truth poses where a reader has none, the visible fraction and
box as the BOP toolkit counts them (the whole silhouette, the part outside the image too), and
the filled depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kpgen.constants import MAX_INSTANCES, VISIB_TOLERANCE_MM
from kpgen.datasets.formats.bop import bop_bbox, shard_box
from kpgen.datasets.store.shards import (FORMAT, FORMAT_VERSION, MANIFEST, Sample, ShardWriter, depth_to_mm,
                                         mm_to_depth, read_manifest, sha256_file, shard_name, write_manifest)
from kpgen.datasets.synth.holefill import fill_depth
from kpgen.errors import InputError
from kpgen.geometry import to_homogeneous
from kpgen.render.silhouette import rendered_silhouette
from kpgen.signals import raise_pending_stop, signals_held
from kpgen.timing import StageTimer

__all__ = ["ImportPlan", "import_settings", "run_import", "assemble_sample", "rendered_instances"]


@dataclass
class ImportPlan:
    """What a reader found: ``source`` and ``settings`` (the manifest's; a resumed run must
    match them; settings hold ``shard_size``, ``n_keypoints`` and ``holefill``), ``library``
    ([`LibraryObject`]), ``frames`` (in output order), ``make_sample(frame, models, timer)`` ->
    (Sample, instances dropped), and ``notes`` (lines for the user)."""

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
    height, width = instance.shape
    visib = np.zeros(len(gt), np.float32)
    bbox = np.full((len(gt), 4), -1, np.int32)
    for k, (obj_id, _) in enumerate(gt):
        if gt_info is not None:
            visib[k] = float(gt_info[k]["visib_fract"])
            bbox[k] = shard_box(np.asarray(gt_info[k]["bbox_visib"], dtype=np.float64).round())
        else:
            mask = instance == k + 1
            px_all = rendered_silhouette(renderer, models[obj_id], pose4[k], K, width, height)[1]
            visib[k] = mask.sum() / px_all if px_all else 0.0
            bbox[k] = shard_box(bop_bbox(mask))
    return visib, bbox


# =========================================================================== the job


def run_import(plan: ImportPlan, out_dir, renderer, progress=None) -> dict:
    """Write the frames of ``plan`` as a kpgen dataset in ``out_dir`` (created when absent; a
    folder holding this very import is resumed, any other non-empty folder refused).
    ``progress(done, total)`` is called after each frame of this run.

    Returns: out_dir, samples, shards, shards_written, shards_resumed, instances_dropped (in
    the frames this run converted), objects (ids), seconds (per stage) and notes. A failed or
    interrupted run keeps only its complete, listed shards (none: the folder is left as it
    was found), and the same call again continues."""
    out_dir = Path(out_dir).absolute()
    shard_size = plan.settings["shard_size"]
    if shard_size < 1:
        raise InputError(f"shard_size must be at least 1, got {shard_size}")
    # Imported once the input is known to be sound (they take a second): meshes, SIFT-FPS;
    # not broken off by a stop signal (an interrupted import of open3d makes the process exit 1).
    with signals_held():
        from kpgen.datasets.library import library_records

    base = {"format": FORMAT, "format_version": FORMAT_VERSION, "seed": None, "source": plan.source,
            "settings": plan.settings}
    notes = list(plan.notes)
    existed = out_dir.exists()
    old = _previous_run(out_dir, base)  # before the (slow) library, so a wrong folder fails fast
    try:
        records = library_records(plan.library, plan.settings["n_keypoints"], renderer, notify=notes.append)
        base["objects"] = [record.to_json() for record in records]
        done = _resumable_shards(out_dir, old, base["objects"], notes)
        write_manifest(out_dir, dict(base, shards=done))
        models = {record.id: record.model() for record in records}
        job = _Shards(out_dir, base, models, plan.make_sample, progress, len(plan.frames), StageTimer())
        shards, dropped = job.write(_shard_plan(plan.frames, shard_size, models), done)
    except BaseException:
        if old is None:
            _leave_as_found(out_dir, existed)
        raise
    if done:
        notes.append(f"resumed: {len(done)} shard(s) already listed in {out_dir / MANIFEST} were kept")
    return {"out_dir": str(out_dir), "samples": sum(s["samples"] for s in shards), "shards": len(shards),
            "shards_written": len(shards) - len(done), "shards_resumed": len(done), "instances_dropped": dropped,
            "objects": sorted(models), "seconds": job.timer.as_dict(), "notes": notes}


@dataclass
class _Shards:
    """The shard writing of one `run_import`: what every shard needs, and the frame count."""

    out_dir: Path
    base: dict
    models: dict
    make_sample: object
    progress: object
    total: int
    timer: StageTimer

    def write(self, plan: list, done: list) -> tuple:
        """(all shard entries, instances dropped): the shards of ``plan`` after the ``done``
        ones written one by one, each listed in the manifest once it is complete."""
        shards, dropped = list(done), 0
        finished = sum(len(chunk) for chunk, _, _ in plan[:len(done)])
        for chunk, max_instances, size in plan[len(done):]:
            entry, lost = self._shard(len(shards), chunk, max_instances, size, finished)
            shards.append(entry)
            dropped += lost
            finished += len(chunk)
            write_manifest(self.out_dir, dict(self.base, shards=shards))
        return shards, dropped

    def _shard(self, index: int, chunk: list, max_instances: int, size: tuple, finished: int) -> tuple:
        """(manifest entry with its frames, instances dropped) of shard ``index`` written from
        the frames ``chunk``; a failed shard leaves no file behind."""
        height, width = size
        writer, dropped = None, 0
        try:
            writer = ShardWriter(self.out_dir / shard_name(index), len(chunk), height, width, max_instances)
            for position, frame in enumerate(chunk):
                raise_pending_stop()  # a stop signal that landed in a finaliser was swallowed there
                sample, lost = self.make_sample(frame, self.models, self.timer)
                if sample.rgb.shape[:2] != (height, width):
                    raise InputError(f"frame {frame.name} is {sample.rgb.shape[1]}x{sample.rgb.shape[0]}, "
                                     f"its image header said {width}x{height}", frame.source)
                dropped += lost
                with self.timer("write"):
                    writer.write(position, sample)
                if self.progress is not None:
                    self.progress(finished + position + 1, self.total)
            raise_pending_stop()
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        return dict(writer.close(), frames=[list(frame.name) for frame in chunk]), dropped


def _leave_as_found(out_dir: Path, existed: bool):
    """After a failed first run: unless a shard was completed (kept for the rerun), remove the
    manifest and, when the run made the folder, the folder with what is left in it (the
    lock file; failed shards remove their own temporary files)."""
    if any(out_dir.glob("shard-*.h5")):
        return
    (out_dir / MANIFEST).unlink(missing_ok=True)
    if not existed:
        (out_dir / "manifest.lock").unlink(missing_ok=True)
        try:
            out_dir.rmdir()
        except OSError:  # something else was put there meanwhile: leave it
            pass


def _previous_run(out_dir: Path, base: dict) -> dict | None:
    """The manifest of an earlier run of this import in ``out_dir``, None for a new or empty
    folder (created); `InputError` for a folder holding anything else."""
    if (out_dir / MANIFEST).is_file():
        old = read_manifest(out_dir)
        if old.get("source") != base["source"] or old.get("settings") != base["settings"]:
            raise InputError("folder holds another dataset (different source or settings); "
                             "choose an empty or new folder", out_dir)
        return old
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError("output path exists and is not a folder", out_dir)
        leftovers = [p for p in out_dir.iterdir() if not p.name.endswith(".tmp") and p.name != "manifest.lock"]
        if leftovers:
            raise InputError("output folder is not empty and holds no kpgen dataset", out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"cannot create output folder ({error.strerror or error})", out_dir) from None
    return None


def _resumable_shards(out_dir: Path, old: dict | None, objects: list, notes: list) -> list:
    """The shard entries of the earlier run that can be kept: the first ones listed, in
    order, whose files are there with the listed checksum (from the first missing or
    damaged one on, the shards are written again, said in ``notes``)."""
    if old is None:
        return []
    if [(o.get("id"), o.get("mesh_sha256")) for o in old.get("objects", [])] != [
            (o["id"], o["mesh_sha256"]) for o in objects]:
        raise InputError("folder holds a conversion with other object models; choose an empty or new folder",
                         out_dir)
    done = []
    for k, entry in enumerate(old.get("shards", [])):
        path = out_dir / entry["file"]
        if entry["file"] != shard_name(k) or not path.is_file():
            break
        if sha256_file(path) != entry["sha256"]:
            notes.append(f"{path} was damaged since it was written: it and the shards after it are written again")
            break
        done.append(entry)
    return done


def _shard_plan(frames: list, shard_size: int, models) -> list:
    """(frames, most instances, (height, width)) of each shard: runs of at most
    ``shard_size`` consecutive frames of one image size, so that every shard is streamed to
    disk frame by frame. ``models``: the object ids with a model."""
    plan, chunk, size = [], [], None
    for frame in frames:
        if chunk and (len(chunk) == shard_size or frame.size != size):
            plan.append((chunk, size))
            chunk = []
        chunk.append(frame)
        size = frame.size
    if chunk:
        plan.append((chunk, size))
    return [(c, max(_instances(f, models) for f in c), s) for c, s in plan]


def _instances(frame, models) -> int:
    """The number of ``frame``'s instances with a model; `InputError` beyond MAX_INSTANCES."""
    count = sum(obj_id in models for obj_id in frame.obj_ids)
    if count > MAX_INSTANCES:
        raise InputError(f"frame {frame.name} has {count} instances, more than {MAX_INSTANCES}", frame.source)
    return count
