"""``FFB6DConfig``: every width and count of the FFB6D network in one dataclass.

Presets:

- ``FFB6DConfig.ycb()``: the official YCB-Video network (22 classes, 8 keypoints): 33,857,132
  trainable parameters, the official implementation's 33,852,972 plus 4,160 for one 1x1
  convolution that the official code shares between two stages and kpgen does not (the
  reason is deviation 4 in docs/training.md, "The network").
- ``FFB6DConfig.linemod()``: the same network for one LineMOD object (2 classes, 8 keypoints).
- ``FFB6DConfig.tiny()``: small widths and one block per ResNet stage, for CPU tests and demos;
  it runs exactly the same code.

Stage geometry (what the input pipeline must produce, see ``kpgen.model.net.inputs``) is returned by
:meth:`FFB6DConfig.fusion_stages` and :meth:`FFB6DConfig.point_counts`, both read from the one
stage table of ``kpgen.model.stages`` (`FUSIONS`, `point_pyramid`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from kpgen.model.data.pipeline import InputConfig, check_resolution
from kpgen.model.stages import ENCODER_FUSIONS, FUSIONS, POINT_STAGES, map_size, point_pyramid

from kpgen.model.settings import PRESET_NAMES


def _bools(value, n: int, name: str) -> tuple[bool, ...]:
    if isinstance(value, bool):
        return (value,) * n
    value = tuple(bool(v) for v in value)
    if len(value) != n:
        raise ValueError(f"{name} needs {n} flags (or one bool), got {len(value)}")
    return value


@dataclass(frozen=True)
class FFB6DConfig:
    """Widths, counts and switches of the FFB6D network.

    Task
        n_classes: semantic classes including background (YCB-Video: 22, LineMOD: 2).
        n_keypoints: 3D keypoints per object (the centre is predicted separately).
        n_points: N, points per sample the pipeline samples (default for demos/benchmarks;
            the network itself accepts any N with ``N // 4**3 >= k_neighbors``).
        image_size: (H, W) the pipeline produces by default; H and W must be multiples of 8.

    Input frames (what the pipeline brings every frame to, `kpgen.model.data.pipeline.fit_frame`;
    kept here so that a checkpoint carries it to ``kpgen eval`` and ``kpgen predict``)
        resolution: (H, W), multiples of 8, the network is trained at; (0, 0): the frames' own.
        resize: "downscale" (the whole frame, at eval and predict too) or "crop" (a window at
            full resolution; eval and predict read whole frames at that same pixel scale).

    RGB branch (ResNet34 at output stride 8 + PSPNet)
        resnet_layers: BasicBlocks per ResNet stage (ResNet34: 3, 4, 6, 3).
        resnet_widths: channels of layer1..layer4 (64, 128, 256, 512); the stem has
            ``resnet_widths[0]`` channels.
        psp_bins: pyramid pooling bin sizes on the layer4 output.
        psp_channels: channels of the PSP bottleneck (1024).
        up_channels: outputs of the three PSPNet up-sampling stages up_1, up_2, up_3
            (x2 bilinear + 3x3 conv + BN + PReLU).
        rgb_out_channels: channels of the 1x1 convolutions that end decoder fusion stage 2
            (at H/2) and the RGB branch (at H); the dense per-pixel feature width.
        psp_dropout, up_dropout: Dropout2d after the PSP module and after up_1 / up_2.

    Point branch (RandLA-Net)
        in_channels: per-point input channels (xyz, rgb, normal = 9).
        point_stem_channels: width of the fully connected stem (8).
        randla_d_out: d_out of the four dilated residual blocks; a stage outputs 2 * d_out
            channels (32, 64, 128, 256 -> 64, 128, 256, 512).
        k_neighbors: K of the point KNN (local spatial encoding, pooling).
        sub_sampling: random sub-sampling ratio per encoder stage (N_{i+1} = N_i // ratio).

    Fusion
        r2p_neighbors: pixels gathered (max-pooled) per point in pixel-to-point fusion (16).
        fuse_encoder: per encoder stage (4 flags, or one bool) whether that stage fuses.
        fuse_decoder: per fused decoder stage (3 flags, or one bool).
        fuse_r2p: pixel-to-point direction on/off (all stages).
        fuse_p2r: point-to-pixel direction on/off (all stages).
        A switched-off fusion creates no layers: the features pass through unchanged.

    Heads and normalisation
        head_channels: hidden widths of the three heads (MLP[C, 128, 128, 128, out]).
        bn_momentum: BatchNorm momentum in PyTorch's sense (weight of the new batch statistic).
        bn_eps: BatchNorm epsilon.
        normalize_rgb: subtract the ImageNet mean / divide by the std inside the model
            (the input RGB is in [0, 1]).
        rgb_mean, rgb_std: the statistics used for that.
    """

    n_classes: int = 22
    n_keypoints: int = 8
    n_points: int = 12288
    image_size: tuple[int, int] = (480, 640)
    resolution: tuple[int, int] = (0, 0)
    resize: str = "downscale"

    resnet_layers: tuple[int, int, int, int] = (3, 4, 6, 3)
    resnet_widths: tuple[int, int, int, int] = (64, 128, 256, 512)
    psp_bins: tuple[int, ...] = (1, 2, 3, 6)
    psp_channels: int = 1024
    up_channels: tuple[int, int, int] = (256, 64, 64)
    rgb_out_channels: int = 64
    psp_dropout: float = 0.3
    up_dropout: float = 0.15

    in_channels: int = 9
    point_stem_channels: int = 8
    randla_d_out: tuple[int, int, int, int] = (32, 64, 128, 256)
    k_neighbors: int = 16
    sub_sampling: int = 4

    r2p_neighbors: int = 16
    fuse_encoder: tuple[bool, ...] = (True, True, True, True)
    fuse_decoder: tuple[bool, ...] = (True, True, True)
    fuse_r2p: bool = True
    fuse_p2r: bool = True

    head_channels: tuple[int, ...] = (128, 128, 128)
    bn_momentum: float = 0.01
    bn_eps: float = 1e-5
    normalize_rgb: bool = True
    rgb_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    rgb_std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    n_encoder_stages: int = field(default=ENCODER_FUSIONS, init=False)
    n_decoder_fusions: int = field(default=len(FUSIONS) - ENCODER_FUSIONS, init=False)

    def __post_init__(self):
        object.__setattr__(self, "fuse_encoder", _bools(self.fuse_encoder, self.n_encoder_stages, "fuse_encoder"))
        object.__setattr__(self, "fuse_decoder", _bools(self.fuse_decoder, self.n_decoder_fusions, "fuse_decoder"))
        for name, n in (("resnet_layers", 4), ("resnet_widths", 4), ("randla_d_out", 4),
                        ("up_channels", 3)):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} needs {n} entries, got {getattr(self, name)}")
        h, w = self.image_size
        if h % 8 or w % 8:
            raise ValueError(f"image_size {self.image_size}: H and W must be multiples of 8")
        object.__setattr__(self, "resolution", tuple(int(v) for v in self.resolution))
        check_resolution(self.resolution, self.resize)

    # ------------------------------------------------------------------ presets
    @classmethod
    def ycb(cls, **overrides) -> "FFB6DConfig":
        """The official YCB-Video network: 22 classes (21 objects + background), 8 keypoints."""
        return cls(**{"n_classes": 22, "n_keypoints": 8, **overrides})

    @classmethod
    def linemod(cls, **overrides) -> "FFB6DConfig":
        """The official LineMOD network (one object + background), 8 keypoints."""
        return cls(**{"n_classes": 2, "n_keypoints": 8, **overrides})

    @classmethod
    def tiny(cls, **overrides) -> "FFB6DConfig":
        """Small widths for CPU tests and demos (same code, a few 10k parameters)."""
        base = dict(
            n_classes=3, n_keypoints=4, n_points=1024, image_size=(64, 80),
            resnet_layers=(1, 1, 1, 1), resnet_widths=(8, 16, 24, 32),
            psp_channels=32, up_channels=(16, 8, 8), rgb_out_channels=8,
            point_stem_channels=8, randla_d_out=(4, 8, 12, 16), head_channels=(16, 16, 16),
        )
        base.update(overrides)
        return cls(**base)

    def replace(self, **changes) -> "FFB6DConfig":
        """A copy with ``changes`` applied (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def without_fusion(self) -> "FFB6DConfig":
        """The no-fusion ablation: both branches run independently up to the dense feature."""
        return self.replace(fuse_encoder=False, fuse_decoder=False)

    # ------------------------------------------------------------------ derived widths
    @property
    def point_channels(self) -> tuple[int, int, int, int]:
        """Output channels of the four RandLA-Net encoder stages (2 * d_out)."""
        return tuple(2 * d for d in self.randla_d_out)

    @property
    def rgb_encoder_channels(self) -> tuple[int, int, int, int]:
        """Channels of the CNN feature maps at the four encoder fusion stages."""
        w = self.resnet_widths
        return (w[0], w[1], w[3], self.psp_channels)

    @property
    def decoder_point_channels(self) -> tuple[int, int, int, int]:
        """Outputs of the four RandLA-Net decoder stages."""
        c = self.point_channels
        return (c[2], c[1], c[0], c[0])

    @property
    def rgb_decoder_channels(self) -> tuple[int, int, int]:
        """Channels of the CNN feature maps at the three decoder fusion stages."""
        return (self.up_channels[0], self.up_channels[1], self.rgb_out_channels)

    @property
    def dense_channels(self) -> int:
        """Width of the dense RGB-D feature the heads read (pixel + point)."""
        return self.rgb_out_channels + self.decoder_point_channels[-1]

    def point_counts(self, n_points: int | None = None) -> list[int]:
        """[N_0, ..., N_4]: N_0 = N, N_{i+1} = N_i // sub_sampling (`point_pyramid`)."""
        return point_pyramid(self.n_points if n_points is None else n_points, self.sub_sampling, POINT_STAGES)

    def fusion_stages(self, height: int | None = None, width: int | None = None) -> list[dict]:
        """The seven fusion stages s = 0..6 of `FUSIONS` and the geometry the pipeline must index.

        Each entry: ``name``; ``stride`` S of the CNN map (H_s = H / S, W_s = W / S);
        ``map_size`` (H_s, W_s); ``point_level`` i, meaning the stage's points are the stage-i
        points ``xyz[i]`` (N_i of them); ``r2p``, ``p2r``: whether that direction is on.
        """
        h, w = self.image_size if height is None else (height, width)
        if h % 8 or w % 8:
            raise ValueError(f"image {h}x{w}: H and W must be multiples of 8")
        flags = self.fuse_encoder + self.fuse_decoder
        return [dict(name=f.name, stride=f.stride, map_size=map_size(h, w, f.stride), point_level=f.point_level,
                     r2p=on and self.fuse_r2p, p2r=on and self.fuse_p2r) for f, on in zip(FUSIONS, flags)]


PRESETS = {name: getattr(FFB6DConfig, name) for name in PRESET_NAMES}  # name -> the preset's classmethod


def pipeline_config(config: FFB6DConfig, **overrides) -> InputConfig:
    """The `kpgen.model.data.pipeline.InputConfig` whose indices this network reads (the
    fusions are the table's, `InputConfig`'s defaults), at the network's input resolution:
    the one setting training, validation, eval and predict all bring their frames to."""
    return InputConfig(n_points=config.n_points, n_stages=POINT_STAGES, sub_sampling=config.sub_sampling,
                       knn=config.k_neighbors, resolution=config.resolution, resize=config.resize, **overrides)
