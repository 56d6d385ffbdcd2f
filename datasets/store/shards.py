"""HDF5 shards and the dataset manifest (docs/design.md, "Shards").

A dataset is a folder: ``manifest.json`` plus ``shard-00000.h5``, ``shard-00001.h5``, ...
A shard is complete only when the manifest lists it. Writers write ``NAME.tmp``, flush,
fsync and rename, and only then list the shard, so a killed job leaves nothing half-written.
Writing is deterministic: the same samples give the same bytes.
"""

import fcntl
import hashlib
import json
import os
import re
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from kpgen.errors import InputError
from kpgen.io import fsync_folder, os_reason
from kpgen.objects import ObjectRecord, records_from_json
from kpgen.signals import signals_held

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
    """(H,W) uint16 millimetres -> float32 metres: times 0.001 in float32, the one conversion of
    the whole tree (the network's inputs were always made with it)."""
    return np.asarray(depth_mm).astype(np.float32) * np.float32(0.001)


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.h5"


def sha256_file(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class _ShardFile:
    """The file a `ShardWriter`'s HDF5 library writes through (h5py's "fileobj" driver).

    No error ever reaches the library: a failed write (a full disk, say) leaves its handles
    broken, failing again at every later flush and at interpreter exit (tracebacks, even a
    crash). Instead the first OSError, and an interrupt that lands in a write, are kept for
    the writer to raise once the library call has returned, and the writes after them are
    dropped, so that the library can always close the file.
    """

    def __init__(self, path: Path):
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        self.position = self.end = 0
        self.error = None  # the first OSError
        self.interrupt = None  # a KeyboardInterrupt (or Terminated) raised inside a write

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        if whence == os.SEEK_END:
            offset += self.end
        elif whence == os.SEEK_CUR:
            offset += self.position
        self.position = offset
        return offset

    def tell(self) -> int:
        return self.position

    def read(self, size: int = -1) -> bytes:
        size = self.end - self.position if size < 0 else size
        data = b""
        try:
            if self.error is None and self.interrupt is None:
                data = os.pread(self.fd, size, self.position)
        except OSError as error:
            self.error = error
        except BaseException as stop:  # kept, raised by the writer
            self.interrupt = stop
        data += bytes(size - len(data))  # bytes dropped after an error read as zeros
        self.position += size
        return data

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        try:
            done = 0
            while self.error is None and self.interrupt is None and done < len(view):
                done += os.pwrite(self.fd, view[done:], self.position + done)
        except OSError as error:
            self.error = error
        except BaseException as stop:  # kept, raised by the writer
            self.interrupt = stop
        self.position += len(view)
        self.end = max(self.end, self.position)
        return len(view)

    def truncate(self, size: int | None = None) -> int:
        size = self.position if size is None else size
        if self.error is None:
            try:
                os.ftruncate(self.fd, size)
            except OSError as error:
                self.error = error
        self.end = size
        return size

    def flush(self):
        """Nothing: every write goes straight to the file; `ShardWriter.close` fsyncs."""

    def raise_kept(self):
        """Raise the interrupt or the OSError that a write kept, if any."""
        if self.interrupt is not None:
            raise self.interrupt
        if self.error is not None:
            raise self.error

    def fsync_and_close(self):
        os.fsync(self.fd)
        self.close()

    def close(self):
        fd, self.fd = self.fd, None
        if fd is not None:
            os.close(fd)


class ShardWriter:
    """Streams ``count`` samples into the shard ``path``: written to ``path.tmp`` sample by
    sample (so a shard never has to fit in memory), then flushed, fsynced and renamed by
    `close`, which returns the manifest entry (file, samples, sha256).

    ``max_instances`` is M, the padded instance axis. The bytes depend only on the samples.
    Every dataset is chunked one sample per chunk with a Fletcher-32 checksum per chunk, so
    that a reader notices damaged bytes. A write that fails (a full disk, a folder that is
    not writable) raises `InputError` naming the shard, after removing the temporary file;
    so does an interrupt, re-raised as it came. Either way nothing of the shard is left.
    """

    def __init__(self, path, count: int, height: int, width: int, max_instances: int,
                 compression_level: int = 1):
        self.path = Path(path)
        self.count = count
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.max_instances = max(1, max_instances)
        self._file = self._io = None
        self._guarded(self._create, count, height, width, compression_level)

    def _create(self, count: int, height: int, width: int, compression_level: int):
        self._io = _ShardFile(self.tmp)
        self._file = h5py.File(self._io, "w", libver="earliest")
        self._create_datasets(count, height, width, compression_level)

    def _create_datasets(self, count: int, height: int, width: int, compression_level: int):
        self._file.attrs["format"] = FORMAT
        self._file.attrs["format_version"] = FORMAT_VERSION
        # no timestamps: equal samples give equal bytes
        common = {"fletcher32": True, "track_times": False}
        options = {"compression": "gzip", "compression_opts": compression_level, "shuffle": True, **common}
        n, m = count, self.max_instances
        for name, dtype in IMAGE_FIELDS.items():
            shape = (n, height, width, 3) if name == "rgb" else (n, height, width)
            self._file.create_dataset(name, shape=shape, dtype=dtype, chunks=(1, *shape[1:]), **options)
        self._file.create_dataset("K", shape=(n, 3, 3), dtype=np.float32, chunks=(1, 3, 3), **common)
        self._file.create_dataset("seed", shape=(n,), dtype=np.int64, chunks=(1,), **common)
        for name, (dtype, tail, fill) in INSTANCE_FIELDS.items():
            self._file.create_dataset(name, shape=(n, m, *tail), dtype=dtype, chunks=(1, m, *tail),
                                      fillvalue=fill, **common)

    def _guarded(self, step, *args):
        """Run ``step``; on any failure or interrupt drop the shard, an OSError (also one a
        write kept) raised as `InputError` naming the shard."""
        try:
            with signals_held():  # a signal held back is raised at its end, inside this try
                result = step(*args)
                if self._io is not None:
                    self._io.raise_kept()
            return result
        except BaseException as error:
            kept = self._io.interrupt if self._io is not None else None
            self.abort()
            if kept is not None and kept is not error:
                raise kept from None
            if isinstance(error, OSError):
                raise InputError(f"cannot write shard ({os_reason(error)}); nothing of it was kept",
                                 self.path) from None
            raise

    def write(self, index: int, sample: Sample):
        m = len(sample.obj_id)
        if m > self.max_instances:
            raise ValueError(f"sample has {m} instances; the shard holds at most {self.max_instances}")
        self._guarded(self._write, index, sample, m)

    def _write(self, index: int, sample: Sample, m: int):
        f = self._file
        for name in IMAGE_FIELDS:
            f[name][index] = getattr(sample, name)
        f["K"][index] = sample.K
        f["seed"][index] = sample.seed
        for name, (dtype, tail, fill) in INSTANCE_FIELDS.items():
            padded = np.full((self.max_instances, *tail), fill, dtype=dtype)
            padded[:m] = np.asarray(getattr(sample, name), dtype=dtype).reshape(m, *tail)
            f[name][index] = padded

    def close(self) -> dict:
        return self._guarded(self._close)

    def _close(self) -> dict:
        file, self._file = self._file, None
        file.close()
        self._io.raise_kept()
        self._io.fsync_and_close()
        entry = {"file": self.path.name, "samples": self.count, "sha256": sha256_file(self.tmp)}
        os.replace(self.tmp, self.path)
        fsync_folder(self.path.parent)
        return entry

    def abort(self):
        """Drop the unfinished shard (also when an interrupt or a failed write left the HDF5
        handle unclosable). Safe to call more than once."""
        with signals_held():
            file, self._file = self._file, None
            try:
                if file is not None:
                    try:
                        file.close()
                    except Exception:  # the shard is dropped anyway
                        pass
            finally:
                if self._io is not None:
                    try:
                        self._io.close()
                    except OSError:
                        pass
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


# What h5py raises for damaged files, chunks and headers (a truncated file, a flipped byte).
H5_ERRORS = (OSError, KeyError, ValueError, RuntimeError, TypeError, IndexError, AttributeError)

def _damage(error: BaseException) -> str:
    return f"{type(error).__name__}: {' '.join(str(error).split())[:160]}"


class ShardReader:
    """Reads samples of one shard; opens the HDF5 file lazily (one handle per process).

    ``sha256`` and ``samples``, a manifest entry's, are checked when the file is first opened
    (`Dataset` passes them; a process forked after that trusts the check): a shard whose bytes
    differ from those listed is refused before the HDF5 library parses it, as damaged
    metadata can make that library loop forever. The check reads the whole file once. Every
    failure is an `InputError` naming the shard (an `UnreadableSample` also naming the sample
    where one is read).
    """

    def __init__(self, path, sha256: str | None = None, samples: int | None = None):
        self.path = Path(path)
        self.sha256 = sha256
        self.samples = samples
        self._file = None
        self._pid = None
        self._verified = sha256 is None

    def _verify(self):
        try:
            digest = sha256_file(self.path)
        except FileNotFoundError:
            raise InputError("shard file is missing", self.path) from None
        except OSError as error:
            raise InputError(f"cannot read shard ({os_reason(error)})", self.path) from None
        if digest != self.sha256:
            raise InputError("checksum differs from the one in the manifest: the shard is damaged or was "
                             "changed (kpgen shards verify lists every such shard)", self.path)
        self._verified = True

    def _handle(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            self._file = None
            if not self._verified:
                self._verify()
            try:
                f = h5py.File(self.path, "r")
            except FileNotFoundError:
                raise InputError("shard file is missing", self.path) from None
            except H5_ERRORS as error:
                raise InputError(f"cannot open shard, it is damaged or not HDF5 ({_damage(error)})",
                                 self.path) from None
            try:
                check_format(f, self.path)
                count = len(f["seed"])
            except InputError:
                f.close()
                raise
            except H5_ERRORS as error:
                f.close()
                raise InputError(f"cannot open shard, it is damaged ({_damage(error)})", self.path) from None
            if self.samples is not None and count != self.samples:
                f.close()
                raise InputError(f"shard holds {count} samples, the manifest lists {self.samples}", self.path)
            self._file, self._pid = f, os.getpid()
        return self._file

    def __len__(self) -> int:
        return len(self._handle()["seed"])

    def __getitem__(self, i: int) -> Sample:
        return self.read(i)

    def read(self, i: int, skip=()) -> Sample:
        """Sample ``i``; the image fields named in ``skip`` are not read (None in the Sample).
        `InputError` naming the shard and the sample when its bytes cannot be decoded."""
        f = self._handle()
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} is outside 0..{len(self) - 1} of {self.path}")
        try:
            obj_id = f["obj_id"][i]
            valid = obj_id >= 0
            fields = {name: None if name in skip else f[name][i] for name in IMAGE_FIELDS}
            fields.update({name: f[name][i][valid] for name in INSTANCE_FIELDS})
            sample = Sample(K=f["K"][i], seed=int(f["seed"][i]), **fields)
        except H5_ERRORS as error:
            raise UnreadableSample(f"sample {i} is unreadable ({_damage(error)}); the shard is damaged",
                                   self.path) from None
        problem = _sample_problem(sample)
        if problem:
            raise UnreadableSample(f"sample {i} is unreadable ({problem}); the shard is damaged", self.path)
        return sample

    def column(self, name: str) -> np.ndarray:
        """The whole dataset ``name`` (every sample's), e.g. "obj_id"; `InputError` naming the
        shard when it cannot be decoded."""
        f = self._handle()
        try:
            return f[name][:]
        except H5_ERRORS as error:
            raise InputError(f"{name} is unreadable ({_damage(error)}); the shard is damaged", self.path) from None

    def close(self):
        if self._file is not None:
            self._file.close()
            self._file = None


def _sample_problem(sample: Sample) -> str | None:
    """What makes a decoded sample impossible (a field of the wrong type or shape, as damaged
    metadata can give), or None."""
    sizes = set()
    for name, dtype in IMAGE_FIELDS.items():
        array = getattr(sample, name)
        if array is None:
            continue
        if array.dtype != dtype or array.shape[2:] != ((3,) if name == "rgb" else ()) or array.ndim < 2:
            return f"{name} is {array.dtype} {array.shape}"
        sizes.add(array.shape[:2])
    if len(sizes) > 1:
        return f"its images have different sizes {sorted(sizes)}"
    if np.shape(sample.K) != (3, 3):
        return f"K has shape {np.shape(sample.K)}"
    m = len(sample.obj_id)
    for name, (dtype, tail, _) in INSTANCE_FIELDS.items():
        array = getattr(sample, name)
        if array.dtype != dtype or array.shape != (m, *tail):
            return f"{name} is {array.dtype} {array.shape}, expected {np.dtype(dtype)} {(m, *tail)}"
    return None


def check_format(f: h5py.File, path):
    try:
        name, version = f.attrs.get("format"), f.attrs.get("format_version")
    except H5_ERRORS as error:
        raise InputError(f"cannot read the shard's format attributes, it is damaged ({_damage(error)})",
                         path) from None
    if name != FORMAT:
        raise InputError(f"not a kpgen shard (format {name!r})", path)
    if version != FORMAT_VERSION:
        raise InputError(f"shard format version {version} is not supported (this kpgen reads {FORMAT_VERSION})", path)


# -- the manifest --------------------------------------------------------------------


def read_manifest(folder) -> dict:
    """The dataset's manifest; `InputError` naming it when it is missing, unreadable, of
    another format, or when its shard list or object library is malformed."""
    path = Path(folder) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("not a kpgen dataset (no manifest.json)", folder) from None
    except (OSError, ValueError) as error:  # UnicodeDecodeError is a ValueError
        raise InputError(f"unreadable manifest ({' '.join(str(error).split())[:200]})", path) from None
    if not isinstance(manifest, dict):
        raise InputError(f"not a kpgen dataset manifest (a JSON {type(manifest).__name__}, not an object)", path)
    if manifest.get("format") != FORMAT:
        raise InputError(f"not a kpgen dataset manifest (format {manifest.get('format')!r})", path)
    if manifest.get("format_version") != FORMAT_VERSION:
        raise InputError(f"dataset format version {manifest.get('format_version')!r} is not supported "
                         f"(this kpgen reads {FORMAT_VERSION})", path)
    problem = _manifest_problem(manifest)
    if problem:
        raise InputError(f"malformed manifest: {problem}", path)
    return manifest


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _manifest_problem(manifest: dict) -> str | None:
    shards = manifest.get("shards")
    if not isinstance(shards, list):
        return "'shards' must be a list"
    names = set()
    for k, entry in enumerate(shards):
        if not isinstance(entry, dict):
            return f"shard entry {k} is not an object"
        name = entry.get("file")
        if not isinstance(name, str) or not name or name != Path(name).name or name in (".", ".."):
            return f"shard entry {k}: 'file' must be a file name in the dataset folder, got {name!r}"
        if name in names:
            return f"shard {name} is listed twice"
        names.add(name)
        if not _is_int(entry.get("samples")) or entry["samples"] < 0:
            return f"shard {name}: 'samples' must be a count, got {entry.get('samples')!r}"
        digest = entry.get("sha256")
        if not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
            return f"shard {name}: 'sha256' must be 64 hex digits, got {digest!r}"
    objects = manifest.get("objects", [])
    if not isinstance(objects, list):
        return "'objects' must be a list"
    ids = set()
    for k, entry in enumerate(objects):
        if not isinstance(entry, dict) or not _is_int(entry.get("id")):
            return f"object entry {k} has no integer 'id'"
        if entry["id"] in ids:
            return f"object {entry['id']} is listed twice"
        ids.add(entry["id"])
    return None


def write_manifest(folder, manifest: dict):
    """Write the manifest atomically, shards sorted by file name, so equal content gives equal
    bytes. A failed write (a full disk) raises `InputError` naming the manifest and leaves
    the one there before as it was; nothing of the new one is left."""
    folder = Path(folder)
    manifest = dict(manifest, shards=sorted(manifest.get("shards", []), key=lambda s: s["file"]))
    text = json.dumps(manifest, indent=1, sort_keys=True) + "\n"
    tmp = folder / (MANIFEST + ".tmp")
    try:
        with open(tmp, "w") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, folder / MANIFEST)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        raise InputError(f"cannot write the manifest ({os_reason(error)}); the one there before is "
                         f"unchanged", folder / MANIFEST) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_folder(folder)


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
        self.shards = [ShardReader(self.folder / s["file"], s["sha256"], s["samples"])
                       for s in self.manifest["shards"]]
        counts = [s["samples"] for s in self.manifest["shards"]]
        self._starts = np.cumsum([0] + counts)

    @property
    def objects(self) -> list:
        """The object library: dicts with id, name, mesh_sha256, diameter, keypoints, center, corners."""
        return self.manifest.get("objects", [])

    def records(self) -> list:
        """The object library as `kpgen.objects.ObjectRecord` objects."""
        return records_from_json(self.objects, self.folder / MANIFEST)

    def record(self, obj_id: int) -> ObjectRecord:
        """The library record of ``obj_id``; `InputError` naming the manifest when it has none."""
        for record in self.records():
            if record.id == obj_id:
                return record
        known = ", ".join(f"{o['id']} ({o.get('name')})" for o in self.objects) or "none"
        raise InputError(f"no object {obj_id} in the dataset's library (it has {known})", self.folder / MANIFEST)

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


def shard_of(dataset: Dataset, index: int) -> tuple:
    """(shard path, index within that shard) of sample ``index`` of ``dataset``."""
    counts = [s["samples"] for s in dataset.manifest["shards"]]
    shard = int(np.searchsorted(np.cumsum(counts), index, side="right"))
    return dataset.shards[shard].path, index - int(sum(counts[:shard]))


def read_sample(dataset: Dataset, index: int, skip=()):
    """Sample ``index`` of ``dataset`` (``skip``: image fields not read). `UnreadableSample`
    naming the shard and the sample's place in it when the sample cannot be decoded or its
    shard not even opened (a truncated file, say)."""
    try:
        return dataset.read(index, skip)
    except UnreadableSample:
        raise
    except InputError as error:  # from opening the shard: every sample of it is lost
        path, local = shard_of(dataset, index)
        raise UnreadableSample(f"sample {local} is unreadable: {error.problem}", error.path or path) from None


def frame_ids(dataset: Dataset) -> list:
    """(scene_id, im_id) int pairs of every sample: the shard entry's recorded "frames" when it
    has them, else (shard index, position in the shard). `InputError` naming the manifest when
    a "frames" list is malformed or names a frame twice."""
    ids, manifest = [], dataset.folder / MANIFEST
    for k, shard in enumerate(dataset.manifest["shards"]):
        recorded = shard.get("frames")
        if recorded is None:
            ids += [(k, i) for i in range(shard["samples"])]
            continue
        if not (isinstance(recorded, list) and len(recorded) == shard["samples"]
                and all(isinstance(f, list) and len(f) == 2 and all(type(v) is int for v in f) for f in recorded)):
            raise InputError(f"malformed manifest: shard {shard['file']}: 'frames' must list {shard['samples']} "
                             f"[scene_id, im_id] integer pairs", manifest)
        ids += [tuple(f) for f in recorded]
    twice = [f for f, count in Counter(ids).items() if count > 1]
    if twice:
        twice = twice[0]
        raise InputError(f"malformed manifest: frame {list(twice)} is listed twice in the shards' 'frames'", manifest)
    return ids
