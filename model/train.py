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
"""

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from kpgen.errors import InputError, Interrupted, KpgenError, signal_of
from kpgen.datasets.ffb6d_input import FFB6DDataset, collate, describe_bad
from kpgen.datasets.shards import read_manifest
from kpgen.model.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state, signals_held
from kpgen.model.config import FFB6DConfig
from kpgen.model.inputs import FFB6DInputs, pipeline_config
from kpgen.model.losses import LossWeights, ffb6d_loss

PRESETS = {"ycb": FFB6DConfig.ycb, "linemod": FFB6DConfig.linemod, "tiny": FFB6DConfig.tiny}


@dataclass(frozen=True)
class TrainConfig:
    """Everything `kpgen train` can be told (``--config train.toml`` keys), with defaults."""

    preset: str = "tiny"
    epochs: int = 10
    max_steps: int = 0  # > 0: stop after this many steps whatever the epochs
    batch_size: int = 4
    workers: int = 2
    lr_min: float = 1e-5
    lr_max: float = 1e-3
    cycle_steps: int = 2000  # steps from lr_min up to lr_max (and as many back)
    weight_segmentation: float = 2.0
    weight_keypoints: float = 1.0
    weight_center: float = 1.0
    checkpoint_every: int = 500
    validate_every: int = 500
    n_points: int = 0  # 0: the preset's
    augment: bool = True
    seed: int = 0
    amp: bool = True  # mixed precision, CUDA only
    skip_bad: bool = False  # skip unreadable or unusable samples (and name them at the end)

    def loss_weights(self) -> LossWeights:
        return LossWeights(self.weight_segmentation, self.weight_keypoints, self.weight_center)


def read_train_config(path) -> TrainConfig:
    import tomllib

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
    return config


def library_of(folders) -> list:
    """The object library shared by ``folders``; `InputError` when they disagree."""
    libraries = [(f, read_manifest(f)["objects"]) for f in folders]
    ids = [[(o["id"], o["mesh_sha256"]) for o in objects] for _, objects in libraries]
    for (folder, _), other in zip(libraries[1:], ids[1:]):
        if other != ids[0]:
            raise InputError("dataset has another object library than the first --data", folder)
    return libraries[0][1]


def network_config(config: TrainConfig, objects: list) -> FFB6DConfig:
    """The preset sized for this library: classes = largest object id + 1 (0 = background)."""
    keypoints = {len(o["keypoints"]) for o in objects}
    if len(keypoints) != 1:
        raise InputError("the objects of the library have different numbers of keypoints")
    overrides = {"n_classes": max(o["id"] for o in objects) + 1, "n_keypoints": keypoints.pop()}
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
    """Train on the datasets ``data`` (folders), validate on ``val``; checkpoints in ``out_dir``.

    Returns the last step's figures, under "model" this process's (unwrapped) network and
    under "skipped" the bad samples skipped (``config.skip_bad``): (shard path, index in the
    shard) -> the problem.
    With ``resume`` the run continues from ``out_dir/last.pt`` exactly where it stopped.
    SIGINT or SIGTERM (a KeyboardInterrupt) saves ``last.pt`` and raises `Interrupted`.
    """
    from kpgen.model.ffb6d import FFB6D
    from kpgen.model.resnet import load_backbone

    ctx = start_context()
    out_dir = Path(out_dir)
    objects = library_of([*data, val])
    net_config = network_config(config, objects)
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    model = FFB6D(net_config).to(ctx.device)
    if backbone_weights:
        try:
            load_backbone(model, backbone_weights)
        except (ValueError, OSError) as error:
            raise InputError(str(error)) from None
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr_max)
    scheduler = torch.optim.lr_scheduler.CyclicLR(
        optimizer, base_lr=config.lr_min, max_lr=config.lr_max, step_size_up=config.cycle_steps,
        mode="triangular", cycle_momentum=False)
    amp = config.amp and ctx.device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    state = {"step": 0, "epoch": 0, "best_val": math.inf}
    if resume:
        ck = load_checkpoint(out_dir / "last.pt")
        check_compatible(ck, net_config, objects, out_dir / "last.pt")
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        scheduler.load_state_dict(ck["scheduler"])
        scaler.load_state_dict(ck["scaler"])
        set_rng_state(ck["rng"])
        state = {k: ck[k] for k in state}
    if ctx.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    out_dir.mkdir(parents=True, exist_ok=True)
    train_set = FFB6DDataset(list(data), pipeline_config(net_config),
                             augment=_augment() if config.augment else None, seed=config.seed)
    val_set = FFB6DDataset([val], pipeline_config(net_config), augment=None, seed=config.seed)
    train_set.on_error = val_set.on_error = "return"  # bad samples come back as BadItem, see _good
    skipped = {}
    log = MetricLog(out_dir, ctx.main)
    weights = config.loss_weights()
    steps_per_epoch = math.ceil(len(epoch_order(len(train_set), 0, 0, ctx)) / config.batch_size)
    total_steps = config.max_steps or config.epochs * steps_per_epoch

    def checkpoint(name, rng=None):
        if not ctx.main:
            return
        try:
            save_checkpoint(out_dir / name, model=_unwrap(model).state_dict(), optimizer=optimizer.state_dict(),
                            scheduler=scheduler.state_dict(), scaler=scaler.state_dict(),
                            rng=rng or rng_state(), network=asdict(net_config), train=asdict(config),
                            objects=objects, **state)
        except InputError as error:
            if name == "last.pt":
                raise
            raise InputError(f"{error.problem}; {out_dir / 'last.pt'} holds step {_saved_step(out_dir)}",
                             error.path) from None

    boundary_rng = rng_state()  # every random state as of the last finished step

    from tqdm import tqdm

    bar = tqdm(total=total_steps, initial=state["step"], unit="step", disable=not (progress and ctx.main),
               file=sys.stderr)
    figures = {}
    try:
        while state["step"] < total_steps:
            epoch = state["epoch"]
            train_set.set_epoch(epoch)
            order = epoch_order(len(train_set), config.seed, epoch, ctx)
            done_in_epoch = state["step"] - epoch * steps_per_epoch
            loader = _loader(train_set, order[done_in_epoch * config.batch_size:], config, ctx.device)
            model.train()
            for batch in loader:
                batch = _good(batch, config.skip_bad, skipped)
                # A step changes the network from its forward pass on (batch-norm statistics):
                # it runs whole, with its step count, or not at all.
                with signals_held():
                    try:
                        figures = backward_step(model, batch, optimizer, scaler, weights, ctx, amp) if batch else {}
                    except NonFiniteLoss:
                        raise NonFiniteLoss(f"the training loss is not finite at step {state['step'] + 1} (lower "
                                            f"lr_max?); stopped, {out_dir / 'last.pt'} holds the last good state "
                                            f"(step {_saved_step(out_dir)})") from None
                    if batch:
                        apply_step(optimizer, scheduler, scaler)
                    else:  # every sample of the batch was skipped: the step passes without an update
                        _step_scheduler_only(scheduler)
                    state["step"] += 1
                    boundary_rng = rng_state()
                    if figures:  # logged with its step, so metrics.jsonl matches what last.pt holds
                        log.write({"step": state["step"], "split": "train", "lr": scheduler.get_last_lr()[0],
                                   **figures})
                bar.update(1)
                if figures:
                    bar.set_postfix(loss=f"{figures['total']:.4f}")
                if state["step"] % config.validate_every == 0 or state["step"] == total_steps:
                    val_loss = validate(model, val_set, config, weights, ctx, amp, skipped)
                    log.write({"step": state["step"], "split": "val", **val_loss})
                    if val_loss["total"] < state["best_val"]:
                        with signals_held():  # best_val and best.pt change together
                            state["best_val"] = val_loss["total"]
                            checkpoint("best.pt")
                if state["step"] % config.checkpoint_every == 0 or state["step"] == total_steps:
                    checkpoint("last.pt")
                if state["step"] >= total_steps:
                    break
            else:
                state["epoch"] += 1
    except KeyboardInterrupt as stop:
        with signals_held(deliver=False):  # a second Ctrl-C must not cut the save short
            checkpoint("last.pt", rng=boundary_rng)
        raise Interrupted(f"training stopped at step {state['step']}; saved {out_dir / 'last.pt'}; "
                          f"kpgen train --resume continues", signal_of(stop)) from None
    finally:
        bar.close()
        log.close()
        if ctx.world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    return {"step": state["step"], **figures, "model": _unwrap(model), "skipped": skipped}


def _good(batch: dict, skip_bad: bool, skipped: dict) -> dict:
    """``batch`` without its bad samples (`kpgen.datasets.ffb6d_input.BadItem`, under "bad"),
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
    import warnings

    with warnings.catch_warnings():  # "lr_scheduler.step() before optimizer.step()": meant so here
        warnings.simplefilter("ignore")
        scheduler.step()


def network_from_checkpoint(ck: dict, path=None):
    """(FFB6D with the checkpoint's weights, its FFB6DConfig); `InputError` naming ``path``
    when the weights, the network configuration and the object library do not fit together."""
    from kpgen.model.ffb6d import FFB6D

    names = {f.name for f in fields(FFB6DConfig) if f.init}
    try:
        config = FFB6DConfig(**{k: tuple(v) if isinstance(v, list) else v
                                for k, v in ck["network"].items() if k in names})
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(f"checkpoint holds an unusable network configuration ({type(error).__name__}: "
                         f"{str(error)[:200]})", path) from None
    objects = ck.get("objects") or []
    counts = sorted({len(o["keypoints"]) for o in objects})
    if not objects or counts != [config.n_keypoints] or max(int(o["id"]) for o in objects) >= config.n_classes:
        raise InputError(f"checkpoint's object library ({len(objects)} objects, ids "
                         f"{sorted(int(o['id']) for o in objects)}, keypoints {counts}) does not fit its network "
                         f"({config.n_classes} classes, {config.n_keypoints} keypoints)", path)
    try:
        net = FFB6D(config)
    except (TypeError, ValueError) as error:
        raise InputError(f"checkpoint holds an unusable network configuration ({type(error).__name__}: "
                         f"{str(error)[:200]})", path) from None
    try:
        net.load_state_dict(ck["model"])
    except RuntimeError as error:
        first = " ".join(line.strip() for line in str(error).splitlines())[:240]
        raise InputError(f"checkpoint's weights do not fit its network configuration ({first})", path) from None
    return net, config


def check_compatible(ck: dict, net_config: FFB6DConfig, objects: list, path):
    if ck["network"] != asdict(net_config):
        raise InputError("checkpoint was made for another network configuration", path)
    if [(o["id"], o["mesh_sha256"]) for o in ck["objects"]] != [(o["id"], o["mesh_sha256"]) for o in objects]:
        raise InputError("checkpoint was trained for another object library", path)


def _saved_step(out_dir: Path):
    path = out_dir / "last.pt"
    return load_checkpoint(path)["step"] if path.is_file() else "none yet"


def _unwrap(model):
    return model.module if hasattr(model, "module") else model


def _augment():
    from kpgen.datasets.augment import AugmentConfig

    return AugmentConfig()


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


def train_step(model, batch, optimizer, scheduler, scaler, weights, ctx, amp) -> dict:
    """One whole training step: `backward_step` then `apply_step`; the losses as floats."""
    figures = backward_step(model, batch, optimizer, scaler, weights, ctx, amp)
    apply_step(optimizer, scheduler, scaler)
    return figures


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


@torch.no_grad()
def validate(model, dataset, config: TrainConfig, weights, ctx, amp, skipped=None) -> dict:
    """Mean losses over the validation set (all ranks see all of it). Bad samples are skipped
    into ``skipped`` with ``config.skip_bad``, else the first is raised as an error."""
    model.eval()
    totals, count = {}, 0
    for batch in _loader(dataset, list(range(len(dataset))), config, ctx.device):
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
