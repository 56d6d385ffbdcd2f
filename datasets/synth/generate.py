"""The batch job behind `kpgen scenes generate`: samples -> shards -> manifest, resumable.

Sample ``i`` of a dataset has the seed ``sample_seed(seed, i)`` and is a pure function of
it, the settings and the library; shard ``k`` holds samples ``k*S .. (k+1)*S - 1``. So any
process on any machine can make any shard, and ``--shard-index i --num-shards n`` (shards
``k`` with ``k % n == i``) splits a dataset over machines with no coordination beyond file
locks: one on the manifest, and one per shard that the process making it holds (so processes
started on one folder with the same settings share the work, each shard made once). A shard
is listed only once it is complete; running the same command again skips listed shards and
remakes the rest, byte for byte.
"""

import fcntl
import os
from collections import deque
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from kpgen.datasets.library import library_records, read_library, select_object
from kpgen.datasets.store.shards import (FORMAT, FORMAT_VERSION, MANIFEST, ShardWriter, locked_manifest, shard_name,
                                         write_manifest)
from kpgen.datasets.synth.scene import make_assets, render_sample
from kpgen.datasets.synth.settings import SceneSettings, settings_dict
from kpgen.errors import InputError
from kpgen.render.renderer import shared_renderer
from kpgen.signals import raise_pending_stop
from kpgen.workers import WorkerPool


@dataclass(frozen=True)
class Job:
    """One `kpgen scenes generate` invocation."""

    library: Path
    out: Path
    num_scenes: int
    settings: SceneSettings
    seed: int = 0
    shard_size: int = 500
    shard_index: int = 0
    num_shards: int = 1
    workers: int = 1
    n_keypoints: int = 8
    gl: str = "egl"


def sample_seed(seed: int, index: int) -> int:
    """The seed of sample ``index`` of a dataset made with ``seed`` (63 bits, fits int64)."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def shard_plan(num_scenes: int, shard_size: int) -> list:
    """(shard index, first sample, sample count) of every shard of the dataset."""
    return [(k, start, min(shard_size, num_scenes - start))
            for k, start in enumerate(range(0, num_scenes, shard_size))]


def dataset_header(job: Job, objects: list | None) -> dict:
    """The manifest without its shards: what must match for a run to resume a dataset
    (without "objects" when ``objects`` is None)."""
    header = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kind": "synthetic",
        "objects": objects, "settings": settings_dict(job.settings), "seed": job.seed,
        "num_scenes": job.num_scenes, "shard_size": job.shard_size,
        "max_instances": job.settings.max_instances,
    }
    if objects is None:
        del header["objects"]
    return header


def _check_same_dataset(manifest: dict, header: dict, out: Path):
    differing = sorted(k for k in header if manifest.get(k) != header[k])
    if differing:
        raise InputError(f"holds a dataset made with other {', '.join(differing)}; "
                         f"use another --out or the same settings", out)


def open_dataset(job: Job, notify=None) -> tuple:
    """(object records, files of the shards already complete): create the manifest, or check that
    the one there was made with the same settings and library.

    All under the manifest lock: the settings are checked before any keypoints are selected,
    and a second process started on the same folder waits, then finds the keypoints cached.
    """
    with locked_manifest(job.out) as manifest:
        if manifest is not None:
            _check_same_dataset(manifest, dataset_header(job, None), job.out)
        (job.out / (MANIFEST + ".tmp")).unlink(missing_ok=True)  # left by a job killed mid-write
        objects = library_records(read_library(job.library), job.n_keypoints, cache_dir=job.out / "keypoints",
                                  notify=notify, select_all=partial(library_keypoints, job))
        header = dataset_header(job, [record.to_json() for record in objects])
        if manifest is None:
            write_manifest(job.out, dict(header, shards=[]))
            return objects, set()
        _check_same_dataset(manifest, header, job.out)
        return objects, listed_shards(job.out, manifest)


def library_keypoints(job: Job, objects: list) -> list:
    """The `select_object` results of ``objects`` (cached in the dataset's ``keypoints/``), in
    order: one after another in this process with one worker, else one object per task in a
    pool of up to ``job.workers`` processes, each with a GL context of its own."""
    cache_dir = job.out / "keypoints"
    if job.workers <= 1:
        renderer = shared_renderer(job.gl)
        return [select_object(obj, job.n_keypoints, renderer, cache_dir) for obj in objects]
    with WorkerPool(min(job.workers, len(objects)), _start_selector, (job.gl,)) as pool:
        futures = [pool.submit(_select_in_worker, obj, job.n_keypoints, job.gl, cache_dir) for obj in objects]
        results = []
        for future in futures:
            results.append(future.result())
            raise_pending_stop()
        return results


def listed_shards(out: Path, manifest: dict) -> set:
    return {s["file"] for s in manifest["shards"] if (out / s["file"]).is_file()}


def list_shard(out: Path, entry: dict):
    with locked_manifest(out) as manifest:
        shards = [s for s in manifest["shards"] if s["file"] != entry["file"]] + [entry]
        write_manifest(out, dict(manifest, shards=shards))


class ShardClaims:
    """Which process makes which shard, for processes that share a dataset folder.

    Shard ``k`` is claimed by a lock on byte ``k`` of ``claims.lock`` (``fcntl`` record
    locks, which the kernel drops when the holder dies, also on NFS). Record locks belong to
    the process and vanish when it closes any handle of the file, so one handle is kept open.
    """

    def __init__(self, out: Path):
        self._file = open(out / "claims.lock", "a+b")

    def claim(self, k: int) -> bool:
        """True when this process now holds shard ``k``; False when another one does."""
        try:
            fcntl.lockf(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, k)
        except OSError:
            return False
        return True

    def release(self, k: int):
        fcntl.lockf(self._file, fcntl.LOCK_UN, 1, k)

    def close(self):
        self._file.close()


# -- making samples, in this process or in workers ------------------------------------------

_context = None


def _start_worker(objects: list, settings: SceneSettings, seed: int, gl: str, threads: int = 0):
    """Load the models and pools once per process; ``threads`` caps the software rasteriser's
    threads (so that parallel workers do not oversubscribe the cores)."""
    global _context
    if threads:
        os.environ["LP_NUM_THREADS"] = str(threads)
    models = {record.id: record.model() for record in objects}
    _context = (shared_renderer(gl), make_assets(models, settings, seed), settings)


def _start_selector(gl: str):
    """Set up a keypoint-selection worker: one software-rasteriser thread (the workers share
    the cores) and the process's renderer, loaded before its first object."""
    os.environ["LP_NUM_THREADS"] = "1"
    shared_renderer(gl)


def _select_in_worker(obj, n_keypoints: int, gl: str, cache_dir: Path) -> tuple:
    return select_object(obj, n_keypoints, shared_renderer(gl), cache_dir)


def _make_sample(seed: int):
    renderer, assets, settings = _context
    return render_sample(renderer, assets, settings, seed)


def generate(job: Job, progress=None, notify=None) -> dict:
    """Make the shards of ``job`` that are not complete yet; a summary dict.

    ``progress``, when given, is called with the number of samples just finished;
    ``notify(line)`` hears which keypoints each object uses.
    """
    if job.num_scenes < 1 or job.shard_size < 1:
        raise InputError("--num-scenes and --shard-size must be at least 1")
    if not 0 <= job.shard_index < job.num_shards:
        raise InputError(f"--shard-index must lie in 0..{job.num_shards - 1}")
    objects, done = open_dataset(job, notify)
    todo = [s for s in shard_plan(job.num_scenes, job.shard_size)
            if s[0] % job.num_shards == job.shard_index and shard_name(s[0]) not in done]
    claims = ShardClaims(job.out)
    try:
        made = _run_shards(job, objects, todo, claims, progress) if todo else []
    finally:
        claims.close()
    counts = dict((k, count) for k, _, count in todo)
    return {"shards_made": len(made), "shards_already_done": len(done),
            "shards_made_elsewhere": len(todo) - len(made), "scenes_made": sum(counts[k] for k in made)}


def _claimed(job: Job, todo: list, claims: ShardClaims):
    """(shard, position, seed) of every sample of the shards of ``todo`` that this process
    claims, shard by shard, as they are asked for; shards that another process holds or
    has finished meanwhile are passed over."""
    for k, start, count in todo:
        if not claims.claim(k):
            continue
        with locked_manifest(job.out) as manifest:
            finished = shard_name(k) in listed_shards(job.out, manifest)
        if finished:
            claims.release(k)
            continue
        for position in range(count):
            yield k, position, sample_seed(job.seed, start + position)


def _run_shards(job: Job, objects: list, todo: list, claims: ShardClaims, progress) -> list:
    """Make the claimable shards of ``todo``; the indices of those made."""
    _, width, height = job.settings.camera()
    counts = {k: count for k, _, count in todo}
    seeds = _claimed(job, todo, claims)
    if job.workers <= 1:
        _start_worker(objects, job.settings, job.seed, job.gl)
        samples = ((item, _make_sample(item[2])) for item in seeds)
        return _write_in_order(job, samples, counts, claims, width, height, progress)
    with WorkerPool(job.workers, _start_worker, (objects, job.settings, job.seed, job.gl, 1)) as pool:
        window = deque()

        def results():
            for item in seeds:
                window.append((item, pool.submit(_make_sample, item[2])))
                if len(window) >= 3 * job.workers:
                    item, future = window.popleft()
                    yield item, future.result()
            while window:
                item, future = window.popleft()
                yield item, future.result()

        return _write_in_order(job, results(), counts, claims, width, height, progress)


def _write_in_order(job, samples, counts, claims, width, height, progress) -> list:
    """Stream (item, sample) pairs, in shard order, into their shards; list each shard when
    complete and release its claim; the indices of the shards listed."""
    writer, made = None, []
    try:
        for (k, position, _), sample in samples:
            if position == 0:
                writer = ShardWriter(job.out / shard_name(k), counts[k], height, width,
                                     job.settings.max_instances)
            writer.write(position, sample)
            raise_pending_stop()
            if progress:
                progress(1)
            if position == counts[k] - 1:
                list_shard(job.out, writer.close())
                writer = None
                claims.release(k)
                made.append(k)
    finally:
        if writer is not None:  # the stream broke off mid-shard: leave no partial shard
            writer.abort()
    return made
