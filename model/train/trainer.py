"""Training FFB6D from shards: `kpgen train`.

Adam with a triangular cyclic learning rate, mixed precision on CUDA, data parallel through
``torchrun`` (NCCL on GPUs, gloo on CPUs), checkpoints that resume exactly, the best
checkpoint chosen on the validation data, metrics in ``metrics.jsonl`` (and TensorBoard when
installed). The data order of epoch ``e`` is a pure function of (seed, e), and every random
state is checkpointed, so a resumed run continues bit for bit on the CPU.

Ctrl-C (SIGINT) and SIGTERM (what Slurm and Kubernetes send before they preempt a job) save
``last.pt`` as of the last finished step, then stop with `Interrupted`: a step (forward,
backward, update) runs with the signals held back, so a checkpoint never holds part of one and
a resumed run still continues bit for bit. ``skip_bad`` skips samples that cannot be read or
used (damaged shards, frames with too little depth) and names them at the end; without it the
first such sample stops the run with an error naming it.

``max_minutes`` is a wall-clock budget: the step running when it runs out is finished, then the
run validates, saves ``last.pt`` (``best.pt`` on a new best) and stops, with a note saying so;
``--resume`` continues from there as from any checkpoint. ``resolution`` and ``resize`` go into
the network configuration (`network_config`), so that the frames of training, validation and
of every later ``kpgen eval`` or ``predict`` of the checkpoint are brought to the same size
(`kpgen.model.net.config.pipeline_config`); training crops are random (seeded), validation crops
centred on the instances. ``val_frames`` validates on a fixed seeded subset.
"""

import json
import math
import os
import sys
import time
import tomllib
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from kpgen.datasets.store.shards import read_manifest
from kpgen.errors import InputError, Interrupted, KpgenError
from kpgen.model.data.augment import AugmentConfig
from kpgen.model.data.dataset import FFB6DDataset, collate, describe_bad
from kpgen.model.data.pipeline import check_resolution
from kpgen.model.net.config import FFB6DConfig, PRESETS, pipeline_config
from kpgen.model.net.ffb6d import FFB6D
from kpgen.model.net.inputs import FFB6DInputs
from kpgen.model.net.resnet import load_backbone
from kpgen.model.settings import TrainConfig
from kpgen.model.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from kpgen.model.train.losses import ffb6d_loss
from kpgen.objects import check_same_library, records_from_json
from kpgen.signals import raise_pending_stop, signal_of, signals_held


def read_train_config(path) -> TrainConfig:
    if path is None:
        return TrainConfig()
    try:
        values = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise InputError(f"cannot read training config ({error})", path) from None
    values = values.get("train", values)
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise InputError(f"unknown training settings {', '.join(unknown)}; known: {', '.join(sorted(known))}", path)
    config = TrainConfig(**values)
    if config.preset not in PRESETS:
        raise InputError(f"preset {config.preset!r} is not one of {', '.join(PRESETS)}", path)
    try:
        check_resolution(config.resolution, config.resize)
    except ValueError as error:
        raise InputError(str(error), path) from None
    for name in ("max_minutes", "val_frames"):
        if getattr(config, name) < 0:
            raise InputError(f"{name} must be >= 0 (0: no limit), got {getattr(config, name)}", path)
    return config


def config_text(config: TrainConfig = TrainConfig()) -> str:
    """``config`` as a ``[train]`` TOML table that `read_train_config` reads back, each
    setting under a comment line with its meaning."""
    return "[train]\n" + "".join(f"# {f.metadata['help']}\n{f.name} = {json.dumps(getattr(config, f.name))}\n"
                                  for f in fields(config))


def mixture_text(data) -> str:
    """The training data of ``data`` (as `data_mixture` takes it) as TOML comment lines: each
    folder with its weight and share of the frames drawn; "" for no data."""
    if not data:
        return ""
    folders, weights = data_mixture(data)
    if weights is None:
        return "# data: every sample of " + ", ".join(map(str, folders)) + " once per epoch\n"
    total = sum(weights)
    return "# data mixture (--data DS:WEIGHT): each frame drawn from a dataset with probability weight / sum\n" + \
        "".join(f"# {folder}: weight {w:g}, {100 * w / total:.1f} % of the frames\n" for folder, w in zip(folders, weights))


def library_of(folders) -> list:
    """The object library (`ObjectRecord` objects) shared by ``folders``; `InputError` naming
    the first dataset whose library differs from the first one's."""
    libraries = [(f, records_from_json(read_manifest(f)["objects"], Path(f) / "manifest.json")) for f in folders]
    for folder, records in libraries[1:]:
        check_same_library(libraries[0][1], records, "dataset", folder)
    return libraries[0][1]


def network_config(config: TrainConfig, records: list) -> FFB6DConfig:
    """The preset sized for this library: classes = largest object id + 1 (0 = background)."""
    keypoints = {len(r.keypoints) for r in records}
    if len(keypoints) != 1:
        raise InputError("the objects of the library have different numbers of keypoints")
    overrides = {"n_classes": max(r.id for r in records) + 1, "n_keypoints": keypoints.pop(),
                 "resolution": config.resolution, "resize": config.resize}
    if config.n_points:
        overrides["n_points"] = config.n_points
    return PRESETS[config.preset](**overrides)


# -- the distributed context ----------------------------------------------------------------


@dataclass
class Context:
    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def start_context() -> Context:
    """Join the process group that ``torchrun`` describes in the environment, if any."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Context(device=torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend)
    rank = dist.get_rank()
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return Context(rank, world, torch.device("cuda", local))
    return Context(rank, world, torch.device("cpu"))


def epoch_order(count: int, seed: int, epoch: int, ctx: Context) -> list:
    """This rank's sample indices for ``epoch``: a permutation drawn from (seed, epoch), dealt
    round-robin to the ranks (padded by wrapping so every rank gets as many)."""
    generator = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    order = torch.randperm(count, generator=generator).tolist()
    per_rank = math.ceil(count / ctx.world)
    order += order[: per_rank * ctx.world - count]
    return order[ctx.rank::ctx.world]


def mixture_order(sizes: list, weights: list, seed: int, epoch: int, ctx: Context) -> list:
    """This rank's sample indices for ``epoch`` of a mixture of datasets of ``sizes`` samples:
    sum(sizes) draws, each from dataset d with probability weights[d] / sum(weights), the draws
    of a dataset taking its samples in a permutation (repeated when it is drawn more often than
    it has samples); all seeded by (seed, epoch); dealt to the ranks as `epoch_order`."""
    generator = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    count = int(sum(sizes))
    which = torch.multinomial(torch.tensor(weights, dtype=torch.float64), count, replacement=True,
                              generator=generator).numpy()
    starts, order = np.cumsum([0, *sizes]), np.zeros(count, dtype=np.int64)
    for d, size in enumerate(sizes):
        slots = np.flatnonzero(which == d)
        rounds = [torch.randperm(size, generator=generator).numpy() for _ in range(-(-len(slots) // size))]
        order[slots] = starts[d] + np.concatenate(rounds or [np.zeros(0, np.int64)])[: len(slots)]
    order = order.tolist()
    per_rank = math.ceil(count / ctx.world)
    order += order[: per_rank * ctx.world - count]
    return order[ctx.rank::ctx.world]


def data_mixture(data) -> tuple:
    """(folders, weights) of ``data``: folders, or (folder, weight) pairs (weight > 0); weights
    None when no folder carries one (every sample once per epoch), else one per folder (1 where
    not given)."""
    pairs = [(Path(d[0]), None if d[1] is None else float(d[1])) if isinstance(d, (tuple, list)) else (Path(d), None)
             for d in data]
    for folder, weight in pairs:
        if weight is not None and not (weight > 0 and math.isfinite(weight)):
            raise InputError(f"the weight of a training dataset must be a number > 0, got {weight:g}", folder)
    folders = [f for f, _ in pairs]
    if all(w is None for _, w in pairs):
        return folders, None
    return folders, [1.0 if w is None else w for _, w in pairs]


def to_device(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


# -- training ---------------------------------------------------------------------------------


class NonFiniteLoss(KpgenError):
    pass


def train(data, val, out_dir, config: TrainConfig = TrainConfig(), resume: bool = False,
          backbone_weights=None, progress: bool = True) -> dict:
    """Train on the datasets ``data`` (folders, or (folder, weight) pairs: a mixture drawn in
    proportion to the weights, `mixture_order`), validate on ``val``; checkpoints in ``out_dir``.

    Returns the last step's figures, under "model" this process's (unwrapped) network and
    under "skipped" the bad samples skipped (``config.skip_bad``): (shard path, index in the
    shard) -> the problem.
    With ``resume`` the run continues from ``out_dir/last.pt`` exactly where it stopped.
    SIGINT or SIGTERM (a KeyboardInterrupt) saves ``last.pt`` and raises `Interrupted`.
    """
    return Trainer(data, val, out_dir, config, resume, backbone_weights, progress).run()


class Trainer:
    """One training run (module docstring): the network, optimiser, data and the loop.

    A checkpoint holds, besides every state a resumed run needs, the object records with
    their model points (so that ``kpgen eval`` and ``kpgen predict`` need no mesh file) and
    ``most_instances``, obj_id -> the most instances of that object in one training sample
    (what `kpgen.model.pose.estimator.PoseEstimator` keeps at most).
    """

    def __init__(self, data, val, out_dir, config: TrainConfig = TrainConfig(), resume: bool = False,
                 backbone_weights=None, progress: bool = True):
        self.ctx = start_context()
        self.config, self.out_dir, self.progress = config, Path(out_dir), progress
        data, self.mix = data_mixture(data)
        self.records = library_of([*data, val])
        self.net_config = network_config(config, self.records)
        # what the checkpoints carry of the library: loads each mesh once, here, so a missing one fails now
        self.objects = [r.with_points().to_json() for r in self.records] if self.ctx.main else []
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        self.model = self._network(backbone_weights)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr_max)
        self.scheduler = torch.optim.lr_scheduler.CyclicLR(
            self.optimizer, base_lr=config.lr_min, max_lr=config.lr_max, step_size_up=config.cycle_steps,
            mode="triangular", cycle_momentum=False)
        self.amp = config.amp and self.ctx.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        self.state = {"step": 0, "epoch": 0, "best_val": math.inf, "frames": [0] * len(data)}
        if resume:
            self._restore(self.out_dir / "last.pt")
        if self.ctx.world > 1:
            self.model = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.ctx.device.index] if self.ctx.device.type == "cuda" else None)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.train_set, self.val_set = self._datasets(data, val)
        self.most_instances = self.train_set.most_instances() if self.ctx.main else {}
        self.skipped, self.figures, self.weights = {}, {}, config.loss_weights()
        self.val_figures, self.note = {}, None  # the last validation's losses; why the run stopped early
        self.steps_per_epoch = math.ceil(len(self._order(0)) / config.batch_size)
        self.total_steps = config.max_steps or config.epochs * self.steps_per_epoch

    def _order(self, epoch: int) -> list:
        """This rank's sample indices of ``epoch``: a permutation, or the mixture's draws."""
        if self.mix is None:
            return epoch_order(len(self.train_set), self.config.seed, epoch, self.ctx)
        return mixture_order(self.train_set.sizes(), self.mix, self.config.seed, epoch, self.ctx)

    def _network(self, backbone_weights) -> FFB6D:
        model = FFB6D(self.net_config).to(self.ctx.device)
        if backbone_weights:
            try:
                load_backbone(model, backbone_weights)
            except (ValueError, OSError) as error:
                raise InputError(str(error)) from None
        return model

    def _restore(self, path: Path):
        """Every state of the checkpoint at ``path``, checked to be this run's."""
        ck = load_checkpoint(path)
        check_compatible(ck, self.net_config, self.records, path)
        self.model.load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.scheduler.load_state_dict(ck["scheduler"])
        self.scaler.load_state_dict(ck["scaler"])
        set_rng_state(ck["rng"])
        self.state = {k: ck.get(k, default) for k, default in self.state.items()}  # frames: new in 2026-12

    def _datasets(self, data, val) -> tuple:
        """(training, validation) `FFB6DDataset`; bad samples come back as `BadItem` (see `_good`)."""
        seed = self.config.seed
        train_set = FFB6DDataset(list(data), pipeline_config(self.net_config, random_crop=True),
                                 augment=AugmentConfig() if self.config.augment else None, seed=seed)
        val_set = FFB6DDataset([val], pipeline_config(self.net_config), augment=None, seed=seed)
        train_set.on_error = val_set.on_error = "return"
        return train_set, val_set

    def run(self) -> dict:
        """Train to the last step; the figures `train` returns."""
        self.log = MetricLog(self.out_dir, self.ctx.main)
        self.boundary_rng = rng_state()  # every random state as of the last finished step
        self.started = time.monotonic()  # max_minutes counts from here
        bar = tqdm(total=self.total_steps, initial=self.state["step"], unit="step",
                   disable=not (self.progress and self.ctx.main), file=sys.stderr)
        try:
            while self.state["step"] < self.total_steps and self.note is None:
                self._epoch(bar)
        except KeyboardInterrupt as stop:
            with signals_held(deliver=False):  # a second Ctrl-C must not cut the save short
                self.save("last.pt", rng=self.boundary_rng)
            raise Interrupted(f"training stopped at step {self.state['step']}; saved {self.out_dir / 'last.pt'}; "
                              f"kpgen train --resume continues", signal_of(stop)) from None
        finally:
            bar.close()
            self.log.close()
            if self.ctx.world > 1 and dist.is_initialized():
                dist.destroy_process_group()
        return {"step": self.state["step"], **self.figures, "val": self.val_figures, "note": self.note,
                "model": _unwrap(self.model), "skipped": self.skipped}

    def _epoch(self, bar):
        """The rest of this epoch (all of it unless a resumed run stopped within it); the epoch
        count moves on once the epoch is through before the last step."""
        epoch = self.state["epoch"]
        self.train_set.set_epoch(epoch)
        order = self._order(epoch)
        while True:
            rest = order[(self.state["step"] - epoch * self.steps_per_epoch) * self.config.batch_size:]
            if not len(rest):
                break
            if self._steps(rest, bar):
                return
        self.state["epoch"] += 1

    def _steps(self, indices, bar) -> bool:
        """Steps over ``indices`` in order up to the next validation, then the validation, once
        the training loader and its workers are gone (the validation's loader starts workers of
        its own: two sets at once held twice their memory). Whether the run is over."""
        self.model.train()
        for batch in _loader(self.train_set, indices, self.config, self.ctx.device):
            raise_pending_stop()
            self._step(_good(batch, self.config.skip_bad, self.skipped))
            bar.update(1)
            if self.figures:
                bar.set_postfix(loss=f"{self.figures['total']:.4f}")
            out_of_time = self._out_of_time()
            over = out_of_time or self.state["step"] >= self.total_steps
            if over or self.state["step"] % self.config.validate_every == 0:
                break
            self._validate_and_save()  # a checkpoint, where one is due
        else:
            return False
        self._validate_and_save(final=out_of_time)
        if out_of_time:
            self.note = (f"stopped at the {self.config.max_minutes:g}-minute budget (max_minutes) after step "
                         f"{self.state['step']} of {self.total_steps}; validated and saved "
                         f"{self.out_dir / 'last.pt'}; kpgen train --resume continues")
            self.log.write({"step": self.state["step"], "split": "stop", "reason": "max_minutes"})
        return over

    def _out_of_time(self) -> bool:
        """Whether the max_minutes budget is spent (on any rank: all stop at the same step)."""
        if not self.config.max_minutes:
            return False
        spent = time.monotonic() - self.started >= 60.0 * self.config.max_minutes
        if self.ctx.world > 1:
            flag = torch.tensor([float(spent)], device=self.ctx.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            spent = bool(flag.item())
        return spent

    def _step(self, batch: dict):
        """One step on the good samples of a batch (an empty ``batch``: no update, the step passes)."""
        # A step changes the network from its forward pass on (batch-norm statistics):
        # it runs whole, with its step count, or not at all.
        with signals_held():
            try:
                self.figures = backward_step(self.model, batch, self.optimizer, self.scaler, self.weights, self.ctx,
                                             self.amp) if batch else {}
            except NonFiniteLoss:
                raise NonFiniteLoss(f"the training loss is not finite at step {self.state['step'] + 1} (lower "
                                    f"lr_max?); stopped, {self.out_dir / 'last.pt'} holds the last good state "
                                    f"(step {_saved_step(self.out_dir)})") from None
            if batch:
                apply_step(self.optimizer, self.scheduler, self.scaler)
            else:  # every sample of the batch was skipped: the step passes without an update
                _step_scheduler_only(self.scheduler)
            self.state["step"] += 1
            self._count_frames(batch)
            self.boundary_rng = rng_state()
            if self.figures:  # logged with its step, so metrics.jsonl matches what last.pt holds
                frames = {str(f): n for f, n in zip(self.train_set.folders, self.state["frames"])}
                self.log.write({"step": self.state["step"], "split": "train", "lr": self.scheduler.get_last_lr()[0],
                                **self.figures, **({"frames": frames} if len(frames) > 1 else {})})

    def _count_frames(self, batch: dict):
        """Add the batch's samples to the count of frames drawn from each training folder."""
        if batch:
            which = np.searchsorted(self.train_set.starts, batch["index"].cpu().numpy(), side="right") - 1
            for d in which.tolist():
                self.state["frames"][d] += 1

    def _validate_and_save(self, final: bool = False):
        """Validate and save as the step count says; both when ``final`` or at the last step."""
        step, config = self.state["step"], self.config
        final = final or step == self.total_steps
        if step % config.validate_every == 0 or final:
            val_loss = validate(self.model, self.val_set, config, self.weights, self.ctx, self.amp, self.skipped)
            self.val_figures = val_loss
            self.log.write({"step": step, "split": "val", **val_loss})
            if val_loss["total"] < self.state["best_val"]:
                with signals_held():  # best_val and best.pt change together
                    self.state["best_val"] = val_loss["total"]
                    self.save("best.pt")
        if step % config.checkpoint_every == 0 or final:
            self.save("last.pt")

    def save(self, name: str, rng=None):
        """Checkpoint ``out_dir/name`` (on the main rank): every state as of now, ``rng`` for the
        random states when given. A failed best.pt says which step last.pt holds."""
        if not self.ctx.main:
            return
        try:
            save_checkpoint(self.out_dir / name, model=_unwrap(self.model).state_dict(),
                            optimizer=self.optimizer.state_dict(), scheduler=self.scheduler.state_dict(),
                            scaler=self.scaler.state_dict(), rng=rng or rng_state(), network=asdict(self.net_config),
                            train=asdict(self.config), objects=self.objects, most_instances=self.most_instances,
                            **self.state)
        except InputError as error:
            if name == "last.pt":
                raise
            raise InputError(f"{error.problem}; {self.out_dir / 'last.pt'} holds step {_saved_step(self.out_dir)}",
                             error.path) from None


def _good(batch: dict, skip_bad: bool, skipped: dict) -> dict:
    """``batch`` without its bad samples (`kpgen.model.data.dataset.BadItem`, under "bad"),
    each recorded in ``skipped``; the first one raised as an error without ``skip_bad``. An
    empty dict when none of the batch is left."""
    bad = batch.pop("bad", [])
    for item in bad:
        if not skip_bad:
            raise InputError(f"{item.problem}; train --skip-bad skips such samples")
        skipped.setdefault((item.shard, item.sample), item.problem)
    return batch if "labels" in batch else {}


def skipped_note(skipped: dict) -> str:
    """"skipped N unreadable or unusable samples: SHARD sample i; ..." for ``skipped``."""
    n = len(skipped)
    return f"skipped {n} unreadable or unusable sample{'s' if n != 1 else ''}: {describe_bad(skipped)}"


def _step_scheduler_only(scheduler):
    with warnings.catch_warnings():  # "lr_scheduler.step() before optimizer.step()": meant so here
        warnings.simplefilter("ignore")
        scheduler.step()


def check_compatible(ck: dict, net_config: FFB6DConfig, records: list, path):
    """`InputError` naming ``path`` unless checkpoint ``ck`` was made for ``net_config`` and the
    library ``records``."""
    ours = asdict(net_config)
    # a setting newer than the checkpoint (resolution, resize) reads as its default
    saved = {**{f.name: f.default for f in fields(FFB6DConfig) if f.name not in ck["network"]}, **ck["network"]}
    if saved != ours:
        differ = sorted(k for k in {*saved, *ours} if saved.get(k) != ours.get(k))
        raise InputError(f"checkpoint was made for another network configuration ({', '.join(differ)} "
                         f"differ)", path)
    check_same_library(records, records_from_json(ck["objects"], path), "checkpoint", path)


def _saved_step(out_dir: Path):
    path = out_dir / "last.pt"
    return load_checkpoint(path)["step"] if path.is_file() else "none yet"


def _unwrap(model):
    return model.module if hasattr(model, "module") else model


def _loader(dataset, indices, config: TrainConfig, device: torch.device):
    """Batches of ``indices`` in order, in pinned memory for a CUDA ``device`` (so that the
    non-blocking copies overlap). The loader gets a generator of its own: a default one
    would draw its workers' seed from the global RNG, which the checkpoints restore, and a
    resumed run would then drift from an uninterrupted one."""
    return torch.utils.data.DataLoader(
        torch.utils.data.Subset(dataset, indices), batch_size=config.batch_size, shuffle=False,
        num_workers=config.workers, collate_fn=collate, drop_last=False, persistent_workers=False,
        pin_memory=device.type == "cuda",
        multiprocessing_context="spawn" if config.workers else None,
        generator=torch.Generator().manual_seed(config.seed))


def _forward(model, batch, device, amp):
    batch = to_device(batch, device)
    with torch.autocast(device_type=device.type, enabled=amp):
        outputs = model(FFB6DInputs.from_batch(batch))
    return batch, outputs


def backward_step(model, batch, optimizer, scaler, weights, ctx, amp) -> dict:
    """Forward and backward: the gradients, nothing else changed; the losses as floats."""
    batch, outputs = _forward(model, batch, ctx.device, amp)
    losses = ffb6d_loss(outputs, batch["labels"], batch["keypoint_offset"], batch["center_offset"], weights)
    if not torch.isfinite(losses["total"]):
        raise NonFiniteLoss("the training loss is not finite")
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(losses["total"]).backward()
    return {k: float(v.detach()) for k, v in losses.items()}


def apply_step(optimizer, scheduler, scaler):
    """The update of the weights, the grad scaler and the learning rate."""
    scaler.step(optimizer)
    scaler.update()
    scheduler.step()


def validation_indices(count: int, frames: int, seed: int) -> list:
    """The validation items: all ``count`` of them, or with ``frames`` > 0 a subset of that
    many drawn from ``seed`` (the same every validation and every run), ascending."""
    if not 0 < frames < count:
        return list(range(count))
    return sorted(np.random.default_rng(seed).choice(count, frames, replace=False).tolist())


@torch.no_grad()
def validate(model, dataset, config: TrainConfig, weights, ctx, amp, skipped=None) -> dict:
    """Mean losses over the validation set, or its ``config.val_frames`` subset
    (`validation_indices`; all ranks see all of it). Bad samples are skipped into ``skipped``
    with ``config.skip_bad``, else the first is raised as an error."""
    model.eval()
    totals, count = {}, 0
    indices = validation_indices(len(dataset), config.val_frames, config.seed)
    for batch in _loader(dataset, indices, config, ctx.device):
        batch = _good(batch, config.skip_bad, {} if skipped is None else skipped)
        if not batch:
            continue
        batch, outputs = _forward(model, batch, ctx.device, amp)
        losses = ffb6d_loss(outputs, batch["labels"], batch["keypoint_offset"], batch["center_offset"], weights)
        n = batch["labels"].shape[0]
        for k, v in losses.items():
            totals[k] = totals.get(k, 0.0) + float(v) * n
        count += n
    model.train()
    if not count:
        raise InputError("no sample of the validation data could be read and used", dataset.folders[0])
    return {k: v / count for k, v in totals.items()}


class MetricLog:
    """metrics.jsonl (one JSON object per line) and TensorBoard scalars when it is installed."""

    def __init__(self, out_dir: Path, enabled: bool):
        self.enabled = enabled
        self._file = open(out_dir / "metrics.jsonl", "a") if enabled else None
        self._board = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._board = SummaryWriter(str(out_dir / "tensorboard"))
            except ImportError:
                pass

    def write(self, record: dict):
        if not self.enabled:
            return
        try:
            self._file.write(json.dumps({"time": round(time.time(), 3), **record}) + "\n")
            self._file.flush()
        except OSError as error:
            raise InputError(f"cannot write the metrics ({error.strerror or error})", self._file.name) from None
        if self._board is not None:
            for key, value in record.items():
                if key not in ("step", "split") and isinstance(value, float):
                    self._board.add_scalar(f"{record['split']}/{key}", value, record["step"])

    def close(self):
        if self._file:
            try:
                self._file.close()
            except OSError:
                pass  # what could not be flushed was reported by write
        if self._board is not None:
            self._board.close()
