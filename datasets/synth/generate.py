"""The batch job behind `kpgen scenes generate`: samples -> shards -> manifest, resumable.

Sample ``i`` of a dataset has the seed ``sample_seed(seed, i)`` and is a pure function of
it, the settings and the library; shard ``k`` holds samples ``k*S .. (k+1)*S - 1``. So any
process on any machine can make any shard, and ``--shard-index i --num-shards n`` (shards
``k`` with ``k % n == i``) splits a dataset over machines with no coordination beyond file
locks: one on the manifest, and one per shard that the process making it holds (so processes
started on one folder with the same settings share the work, each shard made once). A shard
is listed only once it is complete; running the same command again skips listed shards and
remakes the rest, byte for byte. The shard machinery (claims, worker pool, writing in order)
is `kpgen.datasets.store.batch`, which the imports share.
"""

import os
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from kpgen.datasets.library import library_records, read_library, select_objects
from kpgen.datasets.store.batch import ShardTask, Workers, check_share, listed_shards, make_shards, share
from kpgen.datasets.store.shards import FORMAT, FORMAT_VERSION, MANIFEST, locked_manifest, write_manifest
from kpgen.datasets.synth.into import RealFrames, render_into
from kpgen.datasets.synth.scene import make_assets, render_sample
from kpgen.datasets.synth.settings import SceneSettings, settings_dict
from kpgen.errors import InputError
from kpgen.render.renderer import shared_renderer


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
                                  notify=notify, select_all=partial(select_objects, n_keypoints=job.n_keypoints,
                                                                    gl=job.gl, cache_dir=job.out / "keypoints",
                                                                    workers=job.workers))
        header = dataset_header(job, [record.to_json() for record in objects])
        if manifest is None:
            write_manifest(job.out, dict(header, shards=[]))
            return objects, set()
        _check_same_dataset(manifest, header, job.out)
        return objects, listed_shards(job.out, manifest)


# -- making samples, in this process or in workers ------------------------------------------

_context = None


def _start_worker(objects: list, settings: SceneSettings, seed: int, gl: str, threads: int = 0):
    """Load the models and pools once per process; ``threads`` caps the software rasteriser's
    threads (so that parallel workers do not oversubscribe the cores)."""
    global _context
    if threads:
        os.environ["LP_NUM_THREADS"] = str(threads)
    models = {record.id: record.model() for record in objects}
    real = RealFrames(settings.into, {r.id: r.name for r in objects}, settings.into_objects) if settings.into else None
    _context = (shared_renderer(gl), make_assets(models, settings, seed), settings, seed, real)


def _make_sample(index: int):
    renderer, assets, settings, seed, real = _context
    if real:
        return render_into(renderer, assets, settings, real, sample_seed(seed, index))
    return render_sample(renderer, assets, settings, sample_seed(seed, index))


def generate(job: Job, progress=None, notify=None) -> dict:
    """Make the shards of ``job`` that are not complete yet; a summary dict.

    ``progress``, when given, is called with the number of samples just finished;
    ``notify(line)`` hears which keypoints each object uses.
    """
    if job.num_scenes < 1 or job.shard_size < 1:
        raise InputError("--num-scenes and --shard-size must be at least 1")
    check_share(job.workers, job.shard_index, job.num_shards)
    objects, done = open_dataset(job, notify)
    _, width, height = job.settings.camera()
    tasks = [ShardTask(k, range(start, start + count), height, width, job.settings.max_instances)
             for k, start, count in shard_plan(job.num_scenes, job.shard_size)]
    todo = share(tasks, job.shard_index, job.num_shards, done)
    local = (objects, job.settings, job.seed, job.gl)
    workers = Workers(job.workers, _start_worker, (*local, 1), local)
    made = make_shards(job.out, todo, workers, _make_sample, progress and (lambda: progress(1)))
    return {"shards_made": len(made), "shards_already_done": len(done),
            "shards_made_elsewhere": len(todo) - len(made),
            "scenes_made": sum(len(task.items) for task in todo if task.index in made)}
