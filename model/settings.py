"""What a user sets for training and pose estimation: `TrainConfig`, `LossWeights`,
`EstimatorOptions` and the preset names, each default written here once.

Plain dataclasses without torch, so that the ``kpgen`` command takes its option defaults and
choice lists from them at start-up without importing the network.
"""

from dataclasses import dataclass

PRESET_NAMES = ("ycb", "linemod", "tiny")  # the FFB6DConfig classmethods of the same names


@dataclass(frozen=True)
class LossWeights:
    """Weights of the three terms (FFB6D: 2 / 1 / 1) and the focal loss' gamma."""

    segmentation: float = 2.0
    keypoints: float = 1.0
    center: float = 1.0
    gamma: float = 2.0


@dataclass(frozen=True)
class TrainConfig:
    """Everything `kpgen train` can be told (``--config train.toml`` keys), with defaults."""

    preset: str = "tiny"  # one of PRESET_NAMES
    epochs: int = 10
    max_steps: int = 0  # > 0: stop after this many steps whatever the epochs
    batch_size: int = 4
    workers: int = 2
    lr_min: float = 1e-5
    lr_max: float = 1e-3
    cycle_steps: int = 2000  # steps from lr_min up to lr_max (and as many back)
    weight_segmentation: float = LossWeights.segmentation
    weight_keypoints: float = LossWeights.keypoints
    weight_center: float = LossWeights.center
    checkpoint_every: int = 500
    validate_every: int = 500
    n_points: int = 0  # 0: the preset's
    augment: bool = True
    seed: int = 0
    amp: bool = True  # mixed precision, CUDA only
    skip_bad: bool = False  # skip unreadable or unusable samples (and name them at the end)

    def loss_weights(self) -> LossWeights:
        return LossWeights(self.weight_segmentation, self.weight_keypoints, self.weight_center)


@dataclass(frozen=True)
class EstimatorOptions:
    """What `kpgen.model.estimate.PoseEstimator` keeps and refines; the options of ``kpgen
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
