"""HDF5 shards and the dataset manifest (DESIGN.md, "Shards").

A dataset is a folder: ``manifest.json`` plus ``shard-00000.h5``, ``shard-00001.h5``, ...
A shard is complete only when the manifest lists it. Writers write ``NAME.tmp``, flush,
fsync and rename, and only then list the shard, so a killed job leaves nothing half-written.
Writing is deterministic: the same samples give the same bytes.
"""

import fcntl
import hashlib
import json
import os
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from kpgen.errors import InputError

FORMAT = "kpgen-shards"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
MAX_DEPTH_MM = 65535


@dataclass
class Sample:
    """One RGB-D frame with its ground truth; M = its number of instances.

    rgb (H,W,3) uint8; depth, depth_filled (H,W) uint16 mm, 0 = hole; instance (H,W) uint8,
    0 = background, i = instance i-1; K (3,3) float32; obj_id (M,) int16; pose (M,3,4)
    float32 object to camera, metres; visib_fract (M,) float32; bbox_visib (M,4) int32 x, y,
    w, h; seed int, the seed that regenerates the sample (-1 for real data).
    """

    rgb: np.ndarray
    depth: np.ndarray
    depth_filled: np.ndarray
    instance: np.ndarray
    K: np.ndarray
    obj_id: np.ndarray
    pose: np.ndarray
    visib_fract: np.ndarray
    bbox_visib: np.ndarray
    seed: int = -1


IMAGE_FIELDS = {"rgb": np.uint8, "depth": np.uint16, "depth_filled": np.uint16, "instance": np.uint8}
INSTANCE_FIELDS = {"obj_id": (np.int16, (), -1), "pose": (np.float32, (3, 4), np.nan),
                   "visib_fract": (np.float32, (), np.nan), "bbox_visib": (np.int32, (4,), -1)}


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H,W) float metres -> uint16 millimetres, rounded and clipped (never wrapped); 0 stays 0."""
    mm = np.rint(np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0) * 1000.0)
    return np.clip(mm, 0, MAX_DEPTH_MM).astype(np.uint16)


def mm_to_depth(depth_mm: np.ndarray) -> np.ndarray:
    """(H,W) uint16 millimetres -> float32 metres."""
    return depth_mm.astype(np.float32) / 1000.0


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.h5"


def sha256_file(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class ShardWriter:
    """Streams ``count`` samples into the shard ``path``: written to ``path.tmp`` sample by
    sample (so a shard never has to fit in memory), then flushed, fsynced and renamed by
    `close`, which returns the manifest entry (file, samples, sha256).

    ``max_instances`` is M, the padded instance axis. The bytes depend only on the samples.
    """

    def __init__(self, path, count: int, height: int, width: int, max_instances: int,
                 compression_level: int = 1):
        self.path = Path(path)
        self.count = count
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.max_instances = max(1, max_instances)
        self._file = None
        try:
            self._file = h5py.File(self.tmp, "w", libver="earliest")
            self._create_datasets(count, height, width, compression_level)
        except BaseException:
            self.abort()
            raise

    def _create_datasets(self, count: int, height: int, width: int, compression_level: int):
        self._file.attrs["format"] = FORMAT
        self._file.attrs["format_version"] = FORMAT_VERSION
        options = {"compression": "gzip", "compression_opts": compression_level, "shuffle": True,
                   "track_times": False}  # no timestamps: equal samples give equal bytes
        n, m = count, self.max_instances
        for name, dtype in IMAGE_FIELDS.items():
            shape = (n, height, width, 3) if name == "rgb" else (n, height, width)
            self._file.create_dataset(name, shape=shape, dtype=dtype, chunks=(1, *shape[1:]), **options)
        self._file.create_dataset("K", shape=(n, 3, 3), dtype=np.float32, track_times=False)
        self._file.create_dataset("seed", shape=(n,), dtype=np.int64, track_times=False)
        for name, (dtype, tail, fill) in INSTANCE_FIELDS.items():
            self._file.create_dataset(name, shape=(n, m, *tail), dtype=dtype, chunks=(1, m, *tail),
                                      fillvalue=fill, track_times=False)

    def write(self, index: int, sample: Sample):
        f, m = self._file, len(sample.obj_id)
        if m > self.max_instances:
            raise ValueError(f"sample has {m} instances; the shard holds at most {self.max_instances}")
        for name in IMAGE_FIELDS:
            f[name][index] = getattr(sample, name)
        f["K"][index] = sample.K
        f["seed"][index] = sample.seed
        for name, (dtype, tail, fill) in INSTANCE_FIELDS.items():
            padded = np.full((self.max_instances, *tail), fill, dtype=dtype)
            padded[:m] = np.asarray(getattr(sample, name), dtype=dtype).reshape(m, *tail)
            f[name][index] = padded

    def close(self) -> dict:
        self._file.close()
        with open(self.tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        entry = {"file": self.path.name, "samples": self.count, "sha256": sha256_file(self.tmp)}
        os.replace(self.tmp, self.path)
        return entry

    def abort(self):
        """Drop the unfinished shard (also when an interrupt left the HDF5 handle unclosable)."""
        try:
            if self._file is not None:
                self._file.close()
        finally:
            self.tmp.unlink(missing_ok=True)


def write_shard(path, samples: list, compression_level: int = 1) -> dict:
    """Write ``samples`` to the shard ``path`` atomically; its manifest entry (file, samples, sha256)."""
    if not samples:
        raise ValueError("a shard needs at least one sample")
    height, width = samples[0].rgb.shape[:2]
    writer = ShardWriter(path, len(samples), height, width, max(len(s.obj_id) for s in samples),
                         compression_level)
    try:
        for i, sample in enumerate(samples):
            writer.write(i, sample)
    except BaseException:
        writer.abort()
        raise
    return writer.close()


class UnreadableSample(InputError):
    """A sample whose stored bytes cannot be decoded (a truncated or damaged shard)."""


class ShardReader:
    """Reads samples of one shard; opens the HDF5 file lazily (one handle per process)."""

    def __init__(self, path):
        self.path = Path(path)
        self._file = None
        self._pid = None

    def _handle(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            try:
                self._file = h5py.File(self.path, "r")
            except OSError as error:
                raise InputError(f"cannot open shard ({error})", self.path) from None
            self._pid = os.getpid()
            check_format(self._file, self.path)
        return self._file

    def __len__(self) -> int:
        return len(self._handle()["seed"])

    def __getitem__(self, i: int) -> Sample:
        return self.read(i)

    def read(self, i: int, skip=()) -> Sample:
        """Sample ``i``; the image fields named in ``skip`` are not read (None in the Sample).
        `InputError` naming the shard and the sample when its bytes cannot be decoded."""
        f = self._handle()
        try:
            obj_id = f["obj_id"][i]
            valid = obj_id >= 0
            fields = {name: None if name in skip else f[name][i] for name in IMAGE_FIELDS}
            fields.update({name: f[name][i][valid] for name in INSTANCE_FIELDS})
            return Sample(K=f["K"][i], seed=int(f["seed"][i]), **fields)
        except (OSError, KeyError, ValueError, RuntimeError, TypeError) as error:
            # h5py reports damaged chunks and headers as any of these
            raise UnreadableSample(f"sample {i} is unreadable ({type(error).__name__}: "
                                   f"{str(error)[:160]}); the shard is damaged", self.path) from None

    def close(self):
        if self._file is not None:
            self._file.close()
            self._file = None


def check_format(f: h5py.File, path):
    name, version = f.attrs.get("format"), f.attrs.get("format_version")
    if name != FORMAT:
        raise InputError(f"not a kpgen shard (format {name!r})", path)
    if version != FORMAT_VERSION:
        raise InputError(f"shard format version {version} is not supported (this kpgen reads {FORMAT_VERSION})", path)


# -- the manifest --------------------------------------------------------------------


def read_manifest(folder) -> dict:
    """The dataset's manifest; `InputError` when it is missing, unreadable or of another format."""
    path = Path(folder) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("not a kpgen dataset (no manifest.json)", folder) from None
    except (OSError, ValueError) as error:
        raise InputError(f"unreadable manifest ({error})", path) from None
    if manifest.get("format") != FORMAT:
        raise InputError(f"not a kpgen dataset manifest (format {manifest.get('format')!r})", path)
    if manifest.get("format_version") != FORMAT_VERSION:
        raise InputError(f"dataset format version {manifest.get('format_version')} is not supported "
                         f"(this kpgen reads {FORMAT_VERSION})", path)
    return manifest


def write_manifest(folder, manifest: dict):
    """Write the manifest atomically, shards sorted by file name, so equal content gives equal bytes."""
    folder = Path(folder)
    manifest = dict(manifest, shards=sorted(manifest.get("shards", []), key=lambda s: s["file"]))
    tmp = folder / (MANIFEST + ".tmp")
    with open(tmp, "w") as handle:
        handle.write(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, folder / MANIFEST)


@contextmanager
def locked_manifest(folder):
    """Exclusive access to the manifest across processes and machines sharing the folder
    (``flock`` on ``manifest.lock``); yields the manifest dict (or None when there is none),
    which the caller may change and `write_manifest`."""
    folder = Path(folder)
    with open(folder / "manifest.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield read_manifest(folder) if (folder / MANIFEST).exists() else None
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


class Dataset:
    """A dataset folder: its manifest and the samples of its listed shards, in shard order."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.manifest = read_manifest(self.folder)
        self.shards = [ShardReader(self.folder / s["file"]) for s in self.manifest["shards"]]
        counts = [s["samples"] for s in self.manifest["shards"]]
        self._starts = np.cumsum([0] + counts)

    @property
    def objects(self) -> list:
        """The object library: dicts with id, name, mesh_sha256, diameter, keypoints, center, corners."""
        return self.manifest["objects"]

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getitem__(self, i: int) -> Sample:
        return self.read(i)

    def read(self, i: int, skip=()) -> Sample:
        """Sample ``i``; the image fields named in ``skip`` are not read (None in the Sample)."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} is outside 0..{len(self) - 1}")
        shard = int(np.searchsorted(self._starts, i, side="right") - 1)
        return self.shards[shard].read(i - int(self._starts[shard]), skip)
