"""What a user sets for training and pose estimation: `TrainConfig`, `LossWeights`,
`EstimatorOptions` and the preset names, each default written here once.

Plain dataclasses without torch, so that the ``kpgen`` command takes its option defaults and
choice lists from them at start-up without importing the network.
"""

from dataclasses import dataclass, field, fields

PRESET_NAMES = ("ycb", "linemod", "tiny")  # the FFB6DConfig classmethods of the same names


@dataclass(frozen=True)
class LossWeights:
    """Weights of the three terms (FFB6D: 2 / 1 / 1) and the focal loss' gamma."""

    segmentation: float = 2.0
    keypoints: float = 1.0
    center: float = 1.0
    gamma: float = 2.0


def _setting(default, meaning: str):
    """A dataclass field with its one-line meaning (what ``kpgen train --print-config`` prints)."""
    return field(default=default, metadata={"help": meaning})


@dataclass(frozen=True)
class TrainConfig:
    """Everything `kpgen train` can be told (``--config train.toml`` keys), with defaults; each
    field's one-line meaning is in its metadata["help"] (`setting_help`)."""

    preset: str = _setting("tiny", f"network preset: {', '.join(PRESET_NAMES)}")
    epochs: int = _setting(10, "passes over the training data")
    max_steps: int = _setting(0, "> 0: stop after this many steps whatever the epochs")
    max_minutes: float = _setting(0.0, "> 0: wall-clock budget of this run (a resumed run gets a new one): stop "
                                       "at the first step boundary past it, validate, save last.pt")
    batch_size: int = _setting(4, "samples per step (per process under torchrun)")
    workers: int = _setting(2, "DataLoader worker processes preparing samples (0: in the training process)")
    lr_min: float = _setting(1e-5, "lowest learning rate of the triangular cycle")
    lr_max: float = _setting(1e-3, "highest learning rate of the triangular cycle")
    cycle_steps: int = _setting(2000, "steps from lr_min up to lr_max (and as many back)")
    weight_segmentation: float = _setting(LossWeights.segmentation, "weight of the segmentation (focal) loss")
    weight_keypoints: float = _setting(LossWeights.keypoints, "weight of the keypoint offset loss")
    weight_center: float = _setting(LossWeights.center, "weight of the centre offset loss")
    checkpoint_every: int = _setting(500, "steps between saves of last.pt (and at the last step)")
    validate_every: int = _setting(500, "steps between validations, best.pt on a new best (and at the last step)")
    val_frames: int = _setting(0, "> 0: validate on this many frames, a fixed subset drawn from seed; 0: all")
    resolution: tuple[int, int] = _setting((0, 0), "[H, W], multiples of 8, the network trains and evaluates "
                                                   "at; [0, 0]: the frames' own size")
    resize: str = _setting("downscale", 'how frames reach resolution: "downscale" (the whole frame; eval and '
                                        'predict too) or "crop" (a window at full resolution)')
    n_points: int = _setting(0, "points sampled per frame; 0: the preset's")
    augment: bool = _setting(True, "photometric and depth augmentation of the training data")
    seed: int = _setting(0, "seed of the weights, the data order, augmentation and the validation subset")
    amp: bool = _setting(True, "mixed precision (CUDA only)")
    skip_bad: bool = _setting(False, "skip unreadable or unusable samples (and name them at the end)")

    def __post_init__(self):
        object.__setattr__(self, "resolution", tuple(self.resolution))  # a TOML array is a list

    def loss_weights(self) -> LossWeights:
        return LossWeights(self.weight_segmentation, self.weight_keypoints, self.weight_center)


def setting_help(settings_class, name: str) -> str:
    """The one-line meaning of field ``name`` of a settings dataclass (TrainConfig)."""
    return next(f.metadata["help"] for f in fields(settings_class) if f.name == name)


@dataclass(frozen=True)
class EstimatorOptions:
    """What `kpgen.model.pose.estimator.PoseEstimator` keeps and refines; the options of ``kpgen
    eval`` and ``kpgen predict``.

    min_score: instances holding a smaller share of the frame's points are dropped.
    max_instances: most instances kept per object; None: as many as the training data held in
        one frame (the checkpoint's record; no limit for a checkpoint without it); 0: no limit.
    icp: refine each pose with point-to-plane ICP on the instance's points.
    seed: the point choice of every frame (so that one frame always gives the same poses).
    """

    min_score: float = 0.0
    max_instances: int | None = None
    icp: bool = False
    seed: int = 0
