"""Sharded batch jobs: what `scenes generate` and the imports share.

A job's dataset is a list of `ShardTask`, each a pure function of the job's settings, so any
process on any machine can make any shard. `share` keeps the shards of one job (``k %
num_shards == shard_index``) that are not complete yet. A shard is made by the process that
claims it (`ShardClaims`, so that processes started on one folder share the work, each shard
made once), written by `write_listed` and listed in the manifest once complete. The work is
spread over `Workers` in one of two ways:

- `make_shards` (`scenes generate`): a pool makes the samples, one per task, and this process
  streams them in order into the shards; for samples that cost far more than writing them.
- `shard_results` (the imports): each shard is claimed, made and written whole by one
  process of the pool (`claimed_shard`, `stop_point`), so that the writing is spread too.

Either way the bytes depend neither on the number of workers nor on the number of jobs.
"""

import fcntl
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import groupby
from multiprocessing import get_context
from pathlib import Path

from kpgen.datasets.store.shards import MANIFEST, ShardWriter, locked_manifest, shard_name, write_manifest
from kpgen.errors import InputError
from kpgen.signals import raise_pending_stop
from kpgen.timing import StageTimer
from kpgen.workers import WorkerPool

CLAIMS = "claims.lock"


@dataclass(frozen=True)
class ShardTask:
    """Shard ``index``: its ``items`` (what the job turns into samples, in order), the image
    size and padded instance count, and ``entry`` (more keys of its manifest entry)."""

    index: int
    items: object  # a sequence
    height: int
    width: int
    max_instances: int
    entry: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Workers:
    """The processes of a job: ``count`` of them in a pool, each set up by ``start(*args)``;
    with ``count`` 1 this process alone, set up by ``start(*local_args)``. ``start`` and what
    runs in the pool must be module-level (they are pickled)."""

    count: int
    start: object
    args: tuple
    local_args: tuple


class Stopped(Exception):
    """A pool worker's task broken off because its parent stops (see `stop_point`)."""


def check_share(workers: int, shard_index: int, num_shards: int):
    """`InputError` unless there is at least one worker and ``shard_index`` names one of
    ``num_shards`` shares."""
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if num_shards < 1:
        raise InputError(f"--num-shards must be at least 1, got {num_shards}")
    if not 0 <= shard_index < num_shards:
        raise InputError(f"--shard-index must lie in 0..{num_shards - 1}, got {shard_index}")


def share(tasks: list, shard_index: int, num_shards: int, done: set) -> list:
    """The tasks of one job: shards ``k % num_shards == shard_index`` whose files are not in ``done``."""
    return [t for t in tasks if t.index % num_shards == shard_index and shard_name(t.index) not in done]


def listed_shards(out: Path, manifest: dict) -> set:
    """The file names of the shards ``manifest`` lists that are in ``out``."""
    return {s["file"] for s in manifest["shards"] if (out / s["file"]).is_file()}


def list_shard(out: Path, entry: dict):
    """Add (or replace) the shard ``entry`` in the manifest, under its lock."""
    with locked_manifest(out) as manifest:
        if manifest is None:
            raise InputError("the manifest is gone (removed while this job ran); run the same command again",
                             out / MANIFEST)
        shards = [s for s in manifest["shards"] if s["file"] != entry["file"]] + [entry]
        write_manifest(out, dict(manifest, shards=shards))


class ShardClaims:
    """Which process makes which shard, for processes that share a dataset folder.

    Shard ``k`` is claimed by a lock on byte ``k`` of ``claims.lock`` (``fcntl`` record
    locks, which the kernel drops when the holder dies, also on NFS). Record locks belong to
    the process and vanish when it closes any handle of the file, so one handle is kept open.
    """

    def __init__(self, out: Path):
        self._file = open(out / CLAIMS, "a+b")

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


def _claim_unlisted(out: Path, claims: ShardClaims, k: int) -> bool:
    """Claim shard ``k`` unless another process holds it or it is listed already."""
    if not claims.claim(k):
        return False
    with locked_manifest(out) as manifest:
        listed = manifest is not None and shard_name(k) in listed_shards(out, manifest)
    if listed:
        claims.release(k)
    return not listed


def write_listed(out: Path, task: ShardTask, samples, timer=None, written=None):
    """Stream ``samples`` (one per item of ``task``) into its shard file, then list it; an
    error or an interrupt leaves no file. ``timer`` hears "write"; ``written()`` is called
    after each sample, then `stop_point`."""
    timer = timer or StageTimer()
    writer = ShardWriter(out / shard_name(task.index), len(task.items), task.height, task.width,
                         task.max_instances)
    try:
        for position, sample in enumerate(samples):
            with timer("write"):
                writer.write(position, sample)
            if written:
                written()
            stop_point()
        entry = writer.close()
    except BaseException:
        writer.abort()
        raise
    list_shard(out, dict(entry, **task.entry))


# -- samples made in a pool, shards written here (scenes generate) ------------------------------


def make_shards(out: Path, todo: list, workers: Workers, make, progress=None) -> list:
    """Make the shards of ``todo`` that this process can claim from ``make(item)`` (in the
    pool's processes); the indices of those made. ``progress()`` is called after each sample."""
    if not todo:
        return []
    claims = ShardClaims(out)
    made = []
    try:
        with _results(workers, make, _claimed(out, todo, claims)) as results:
            for task, group in groupby(results, key=lambda result: result[0]):
                write_listed(out, task, (sample for _, sample in group), written=progress)
                claims.release(task.index)
                made.append(task.index)
    finally:
        claims.close()
    return made


def _claimed(out: Path, todo: list, claims: ShardClaims):
    """(task, item) of every item of the shards of ``todo`` that this process claims, shard
    by shard, as they are asked for."""
    for task in todo:
        if _claim_unlisted(out, claims, task.index):
            for item in task.items:
                yield task, item


@contextmanager
def _results(workers: Workers, make, claimed):
    """An iterator of (task, ``make(item)``) over ``claimed``, in its order."""
    if workers.count <= 1:
        workers.start(*workers.local_args)
        yield ((task, make(item)) for task, item in claimed)
        return
    with WorkerPool(workers.count, workers.start, workers.args) as pool:
        yield _in_order(pool, make, claimed, 3 * workers.count)


def _in_order(pool: WorkerPool, make, claimed, window: int):
    """The results of ``make`` on the claimed items, in order, with up to ``window`` items
    submitted ahead (so that every worker has one queued, and memory stays bounded)."""
    pending = deque()
    for task, item in claimed:
        pending.append((task, pool.submit(make, item)))
        if len(pending) >= window:
            task, future = pending.popleft()
            yield task, future.result()
    while pending:
        task, future = pending.popleft()
        yield task, future.result()


# -- whole shards made in a pool (the imports) ---------------------------------------------------


@contextmanager
def claimed_shard(out: Path, k: int):
    """Yields whether this process holds shard ``k`` (False: another one holds it, or it is
    listed), for as long as the block runs."""
    claims = ShardClaims(out)
    try:
        yield _claim_unlisted(out, claims, k)
    finally:
        claims.close()  # drops the claim


@contextmanager
def shard_results(workers: Workers, make, todo: list):
    """An iterator of (task, ``make(task)``) over ``todo``, in order: in this process, or in a
    pool of up to ``workers.count``. On an error or an interrupt here, the pool's workers are
    told to stop (`stop_point` raises `Stopped` in them) and awaited."""
    if not todo:
        yield iter(())
        return
    if workers.count <= 1 or len(todo) == 1:
        workers.start(*workers.local_args)
        yield ((task, make(task)) for task in todo)
        return
    stop = get_context("spawn").Event()
    with WorkerPool(min(workers.count, len(todo)), _start_stoppable, (stop, workers.start, workers.args)) as pool:
        futures = [pool.submit(make, task) for task in todo]
        try:
            yield ((task, future.result()) for task, future in zip(todo, futures))
        except BaseException:
            stop.set()
            raise


_stop = None  # in a pool worker of `shard_results`: the parent's stop event


def _start_stoppable(stop, start, args):
    global _stop
    _stop = stop
    start(*args)


def stop_point():
    """Where a job may stop: raises a stop signal held back in this process
    (`raise_pending_stop`), and `Stopped` in a pool worker whose parent stops."""
    raise_pending_stop()
    if _stop is not None and _stop.is_set():
        raise Stopped("the job stops")
