"""The batch job behind `kpgen scenes generate`: samples -> shards -> manifest, resumable.

Sample ``i`` of a dataset has the seed ``sample_seed(seed, i)`` and is a pure function of
it, the settings and the library; shard ``k`` holds samples ``k*S .. (k+1)*S - 1``. So any
process on any machine can make any shard, and ``--shard-index i --num-shards n`` (shards
``k`` with ``k % n == i``) splits a dataset over machines with no coordination beyond a
file lock on the manifest. A shard is listed only once it is complete; running the same
command again skips listed shards and remakes the rest, byte for byte.
"""

import multiprocessing
import os
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kpgen.errors import InputError
from kpgen.mesh import load_model
from kpgen.datasets.library import library_entries, read_library
from kpgen.datasets.shards import (FORMAT, FORMAT_VERSION, ShardWriter, locked_manifest, shard_name,
                                   write_manifest)
from kpgen.datasets.synth import SceneSettings, make_assets, render_sample, settings_dict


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


def dataset_header(job: Job, objects: list) -> dict:
    """The manifest without its shards: what must match for a run to resume a dataset."""
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kind": "synthetic",
        "objects": objects, "settings": settings_dict(job.settings), "seed": job.seed,
        "num_scenes": job.num_scenes, "shard_size": job.shard_size,
        "max_instances": job.settings.max_instances,
    }


def open_dataset(job: Job, objects: list) -> set:
    """Create or check the manifest; the files of shards already complete."""
    header = dataset_header(job, objects)
    with locked_manifest(job.out) as manifest:
        if manifest is None:
            write_manifest(job.out, dict(header, shards=[]))
            return set()
        differing = sorted(k for k in header if manifest.get(k) != header[k])
        if differing:
            raise InputError(f"holds a dataset made with other {', '.join(differing)}; "
                             f"use another --out or the same settings", job.out)
        return {s["file"] for s in manifest["shards"] if (job.out / s["file"]).is_file()}


def list_shard(out: Path, entry: dict):
    with locked_manifest(out) as manifest:
        shards = [s for s in manifest["shards"] if s["file"] != entry["file"]] + [entry]
        write_manifest(out, dict(manifest, shards=shards))


# -- making samples, in this process or in workers ------------------------------------------

_context = None


def _start_worker(objects: list, settings: SceneSettings, seed: int, gl: str, threads: int = 0):
    """Load the models and pools once per process; ``threads`` caps the software rasteriser's
    threads (so that parallel workers do not oversubscribe the cores)."""
    global _context
    if threads:
        os.environ["LP_NUM_THREADS"] = str(threads)
    from kpgen.render.renderer import shared_renderer

    models = {o["id"]: load_model(o["mesh"], units=o["units"], name=o["name"]) for o in objects}
    _context = (shared_renderer(gl), make_assets(models, settings, seed), settings)


def _make_sample(seed: int):
    renderer, assets, settings = _context
    return render_sample(renderer, assets, settings, seed)


def generate(job: Job, progress=None) -> dict:
    """Make the shards of ``job`` that are not complete yet; a summary dict.

    ``progress``, when given, is called with the number of samples just finished.
    """
    if job.num_scenes < 1 or job.shard_size < 1:
        raise InputError("--num-scenes and --shard-size must be at least 1")
    if not 0 <= job.shard_index < job.num_shards:
        raise InputError(f"--shard-index must lie in 0..{job.num_shards - 1}")
    objects = library_entries(read_library(job.library), job.n_keypoints, cache_dir=job.out / "keypoints")
    done = open_dataset(job, objects)
    todo = [s for s in shard_plan(job.num_scenes, job.shard_size)
            if s[0] % job.num_shards == job.shard_index and shard_name(s[0]) not in done]
    if todo:
        _run_shards(job, objects, todo, progress)
    return {"shards_made": len(todo), "shards_already_done": len(done),
            "scenes_made": sum(count for _, _, count in todo)}


def _run_shards(job: Job, objects: list, todo: list, progress):
    _, width, height = job.settings.camera()
    seeds = [(k, position, sample_seed(job.seed, start + position))
             for k, start, count in todo for position in range(count)]
    counts = {k: count for k, _, count in todo}
    if job.workers <= 1:
        _start_worker(objects, job.settings, job.seed, job.gl)
        samples = (_make_sample(seed) for _, _, seed in seeds)
        _write_in_order(job, seeds, samples, counts, width, height, progress)
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(job.workers, mp_context=context, initializer=_start_worker,
                             initargs=(objects, job.settings, job.seed, job.gl, 1)) as pool:
        window = deque()
        pending = iter(seeds)

        def results():
            for item in pending:
                window.append(pool.submit(_make_sample, item[2]))
                if len(window) >= 3 * job.workers:
                    yield window.popleft().result()
            while window:
                yield window.popleft().result()

        _write_in_order(job, seeds, results(), counts, width, height, progress)


def _write_in_order(job, seeds, samples, counts, width, height, progress):
    """Stream samples (in ``seeds`` order) into their shards; list each shard when complete."""
    writer = None
    try:
        for (k, position, _), sample in zip(seeds, samples):
            if position == 0:
                writer = ShardWriter(job.out / shard_name(k), counts[k], height, width,
                                     job.settings.max_instances)
            writer.write(position, sample)
            if progress:
                progress(1)
            if position == counts[k] - 1:
                list_shard(job.out, writer.close())
                writer = None
    finally:
        if writer is not None:  # the stream broke off mid-shard: leave no partial shard
            writer.abort()
