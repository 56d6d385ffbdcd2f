"""`FFB6DDataset`: the FFB6D inputs of the samples of dataset folders (a torch Dataset), and
`collate`, which stacks them into a batch.

Bad samples. A sample that cannot be read (a damaged or truncated shard: `UnreadableSample`) or
used (`UnusableSample`: too few pixels with depth, objects outside the library, ...) is an
`InputError` naming its shard and its place there ("DIR/shard-00000.h5 sample 2"). With
``FFB6DDataset.on_error = "return"`` the dataset returns a `BadItem` instead, plain strings that
cross a DataLoader worker's pipe unchanged (an exception raised in a worker comes back as its
type called with the worker's whole traceback as message), and `collate` gathers those of a
batch under "bad"; the trainer raises or skips them.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from kpgen.datasets.store.shards import Dataset as ShardDataset, UnreadableSample, read_sample, shard_of
from kpgen.errors import InputError
from kpgen.model.data.augment import AugmentConfig, background_files
from kpgen.model.data.pipeline import InputConfig, ObjectTable, build_inputs
from kpgen.timing import StageTimer

class UnusableSample(InputError):
    """A sample that reads but cannot make FFB6D inputs (too few pixels with depth, ...)."""


@dataclass(frozen=True)
class BadItem:
    """Stands for a sample that cannot be read or used (see "Bad samples" in the module
    docstring): its shard's path, its index in the shard, and the one-line message."""

    shard: str
    sample: int
    problem: str


def describe_bad(bad: dict) -> str:
    """"A/shard-00000.h5 sample 2; A/shard-00001.h5 samples 0, 1" for ``bad``, a dict or set
    of (shard path, index in the shard)."""
    by_shard = {}
    for shard, sample in sorted(bad):
        by_shard.setdefault(shard, []).append(sample)
    parts = [f"{shard} sample{'s' if len(samples) > 1 else ''} {', '.join(map(str, samples))}"
             for shard, samples in by_shard.items()]
    return "; ".join(parts)


class FFB6DDataset(torch.utils.data.Dataset):
    """FFB6D inputs of the samples of one or more dataset folders, concatenated in order.

    augment: an `AugmentConfig` (or True for the defaults) for synthetic training data; None or
    False (the default) for real and validation data. Item ``i`` in epoch ``e`` draws from
    generators seeded by ``SeedSequence([seed, e, i])`` (one child for the point choice, one for
    augmentation, so the point choice does not depend on augmentation): the same seed, epoch and
    index give the same bytes, in any worker. HDF5 files open lazily, one handle per process.

    on_error: what an item that cannot be read or used does: "raise" (the default) its
    `UnreadableSample` or `UnusableSample`, "return" a `BadItem` (for DataLoader workers).
    """

    def __init__(self, folders, config: InputConfig | None = None, augment=None, seed: int = 0):
        if isinstance(folders, (str, Path)):
            folders = [folders]
        self.folders = [Path(f) for f in folders]
        if not self.folders:
            raise ValueError("FFB6DDataset needs at least one dataset folder")
        self.config = config or InputConfig()
        self.augment = AugmentConfig() if augment is True else (augment or None)
        if int(seed) < 0:
            raise ValueError("seed must be >= 0")
        self.seed = int(seed)
        self.epoch = 0
        self._datasets = [ShardDataset(f) for f in self.folders]
        self.tables = [ObjectTable(d.objects) for d in self._datasets]
        counts = {t.n_kp for t in self.tables if t.keypoints}
        if len(counts) > 1:
            raise ValueError(f"the datasets have different keypoint counts {sorted(counts)}")
        self._starts = np.cumsum([0] + [len(d) for d in self._datasets])
        self._backgrounds = background_files(self.augment.background_folder) if self.augment else []
        self.timings = None  # set to a StageTimer to add up the seconds of each stage (see STAGES)
        self.on_error = "raise"

    def sizes(self) -> list:
        """The number of samples of each folder, in order."""
        return np.diff(self._starts).tolist()

    @property
    def starts(self) -> np.ndarray:
        """(F+1,) the index of each folder's first sample, then the total."""
        return self._starts

    def set_epoch(self, epoch: int):
        self.epoch = int(epoch)

    def most_instances(self) -> dict:
        """obj_id -> the most instances of that object in one sample, over every shard whose
        obj_id column can be read (a damaged shard's samples fail, or are skipped, when read)."""
        most = {}
        for dataset in self._open():
            for shard in dataset.shards:
                try:
                    obj_id = shard.column("obj_id")
                except InputError:
                    continue
                obj_id = obj_id.reshape(len(obj_id), -1)
                for i in np.unique(obj_id[obj_id >= 0]).tolist():
                    most[i] = max(most.get(i, 0), int((obj_id == i).sum(axis=1).max()))
        return most

    def _open(self) -> list:
        if self._datasets is None:
            self._datasets = [ShardDataset(f) for f in self.folders]
        return self._datasets

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_datasets"] = None  # re-opened per process: no HDF5 handle crosses a pickle
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    def locate(self, index: int) -> tuple:
        """(folder number, index in that folder) of item ``index``."""
        if not 0 <= index < len(self):
            raise IndexError(f"item {index} is outside 0..{len(self) - 1}")
        part = int(np.searchsorted(self._starts, index, side="right") - 1)
        return part, index - int(self._starts[part])

    def generators(self, index: int) -> tuple:
        """(point-choice, augmentation, crop) Generators of item ``index`` this epoch; the first
        two draw as before the crop's was added (a spawned child's key is its place)."""
        children = np.random.SeedSequence([self.seed, self.epoch, int(index)]).spawn(3)
        return tuple(np.random.default_rng(child) for child in children)

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        part, local = self.locate(index)
        shard, in_shard = shard_of(self._open()[part], local)
        name = f"{shard} sample {in_shard}"
        timer = self.timings or StageTimer()
        try:
            with timer("read"):  # the raw sensor depth is not an input
                sample = read_sample(self._datasets[part], local, skip=("depth",))
            choice_rng, aug_rng, crop_rng = self.generators(index)
            out = build_inputs(sample, self.tables[part], self.config, choice_rng, self.augment, aug_rng,
                               self._backgrounds, name=name, timings=timer, crop_rng=crop_rng)
        except UnreadableSample as error:
            return self._bad(shard, in_shard, error)
        except ValueError as error:
            if not str(error).startswith(name):  # not about the sample's content: a bug, let it show
                raise
            return self._bad(shard, in_shard, UnusableSample(str(error)))
        out["index"] = np.int64(index)
        return out

    def _bad(self, shard, in_shard: int, error: InputError):
        if self.on_error == "return":
            return BadItem(str(shard), int(in_shard), str(error))
        raise error


PAD_FLOAT = ("pose", "keypoints_cam", "center_cam")


def collate(batch: list) -> dict:
    """Stack per-sample dicts of `build_inputs` into torch tensors with a leading batch axis B.

    Lists of per-stage arrays stay lists (of (B, ...) tensors). The per-instance ground truth
    (obj_id, pose, keypoints_cam, center_cam) is padded to the batch's largest M with -1
    (obj_id) and NaN (the others), as in the shards. `BadItem` entries are left out of the
    stacks and listed under "bad". In a DataLoader worker the tensors are made
    in shared memory (`torch.utils.data.default_collate` does that), so that handing them to the
    main process copies nothing.
    """
    if not batch:
        raise ValueError("collate needs at least one sample")
    bad = [b for b in batch if isinstance(b, BadItem)]
    if bad:  # the good samples stacked, the bad ones under "bad" (see "Bad samples")
        good = [b for b in batch if not isinstance(b, BadItem)]
        return {**(collate(good) if good else {}), "bad": bad}
    out = {}
    m = max(len(b["obj_id"]) for b in batch) if "obj_id" in batch[0] else 0  # frame_inputs has no targets
    for key, first in batch[0].items():
        if isinstance(first, list):
            out[key] = [_stack(key, [b[key][i] for b in batch]) for i in range(len(first))]
        elif key == "obj_id" or key in PAD_FLOAT:
            fill = -1 if key == "obj_id" else np.nan
            arrays = []
            for b in batch:
                a = np.asarray(b[key])
                pad = np.full((m - len(a), *a.shape[1:]), fill, dtype=a.dtype)
                arrays.append(np.concatenate([a, pad]))
            out[key] = _stack(key, arrays)
        else:
            out[key] = _stack(key, [b[key] for b in batch])
    return out


def _stack(key: str, arrays: list) -> torch.Tensor:
    shapes = {np.shape(a) for a in arrays}
    if len(shapes) > 1:
        raise ValueError(f"collate: field {key!r} has different shapes {sorted(shapes)} in one batch")
    return torch.utils.data.default_collate([torch.from_numpy(np.asarray(a)) for a in arrays])
