"""The FFB6D network (He et al., CVPR 2021): a ResNet34-PSPNet RGB branch and a RandLA-Net point
branch, fused in both directions (pixel-to-point and point-to-pixel) after every encoder stage
and the first three decoder stages, then segmentation, centre-offset and keypoint-offset heads.
Pure PyTorch, no compiled ops.

The widths, the parameter count (33,857,132 for ``FFB6DConfig.ycb()``) and the eight deliberate
deviations from the official code (RGB normalisation inside the model, BatchNorm momentum in
torch's sense, no LogSoftmax feature, the unshared final 1x1 convolution, ...) are in
docs/training.md, "The network"; the deviations are numbered there as the code cites them.
"""

from __future__ import annotations

import torch
from torch import nn

from kpgen.model.stages import ENCODER_FUSIONS, FUSIONS

from kpgen.model.net.config import FFB6DConfig
from kpgen.model.net.inputs import FFB6DInputs
from kpgen.model.net.psp import PyramidPooling, UpStage
from kpgen.model.net.randla import (DilatedResidualBlock, SharedMLP, gather_neighbors, max_pool_neighbors,
                                    nearest_interpolate)
from kpgen.model.net.resnet import ResNet

OFFICIAL_YCB_PARAMETERS = 33_852_972


class FusionStage(nn.Module):
    """Bidirectional fusion of one stage; either direction may be absent (then identity)."""

    def __init__(self, rgb_channels: int, point_channels: int, r2p: bool, p2r: bool, **bn):
        super().__init__()
        self.r2p_pre = self.r2p_fuse = self.p2r_pre = self.p2r_fuse = None
        if r2p:
            self.r2p_pre = SharedMLP(rgb_channels, point_channels, dim=1, **bn)
            self.r2p_fuse = SharedMLP(2 * point_channels, point_channels, dim=1, **bn)
        if p2r:
            self.p2r_pre = SharedMLP(point_channels, rgb_channels, dim=1, **bn)
            self.p2r_fuse = SharedMLP(2 * rgb_channels, rgb_channels, dim=2, **bn)

    def forward(self, rgb: torch.Tensor, pts: torch.Tensor, r2p_idx, p2r_idx):
        """rgb (B, Cr, h, w), pts (B, Cp, M), r2p_idx (B, M, R), p2r_idx (B, h*w, 1)."""
        b, cr, h, w = rgb.shape
        rgb_out, pts_out = rgb, pts
        if self.p2r_pre is not None:
            to_pix = nearest_interpolate(self.p2r_pre(pts), p2r_idx).view(b, cr, h, w)
            rgb_out = self.p2r_fuse(torch.cat([rgb, to_pix], dim=1))
        if self.r2p_pre is not None:
            to_pts = self.r2p_pre(max_pool_neighbors(rgb.reshape(b, cr, h * w), r2p_idx))
            pts_out = self.r2p_fuse(torch.cat([pts, to_pts], dim=1))
        return rgb_out, pts_out


class PSPDecoder(nn.Module):
    """The PSPNet part of the RGB branch: pyramid pooling, up-sampling stages, 1x1 convs."""

    def __init__(self, cfg: FFB6DConfig, **bn):
        super().__init__()
        up = cfg.up_channels
        self.ppm = PyramidPooling(cfg.resnet_widths[3], cfg.psp_channels, cfg.psp_bins)
        self.drop_psp = nn.Dropout2d(cfg.psp_dropout)
        self.up1 = UpStage(cfg.psp_channels, up[0], **bn)
        self.up2 = UpStage(up[0], up[1], **bn)
        self.drop_up = nn.Dropout2d(cfg.up_dropout)
        self.mid_conv = nn.Conv2d(up[1], cfg.rgb_out_channels, 1)
        self.up3 = UpStage(cfg.rgb_out_channels, up[2], **bn)
        self.final_conv = nn.Conv2d(up[2], cfg.rgb_out_channels, 1)


class Head(nn.Sequential):
    """MLP[C, hidden..., out] on (B, C, N): 1x1 conv + BN + ReLU per hidden layer, linear out."""

    def __init__(self, in_channels: int, hidden, out_channels: int, **bn):
        mods, c = [], in_channels
        for hdim in hidden:
            mods.append(SharedMLP(c, hdim, dim=1, **bn))
            c = hdim
        mods.append(nn.Conv1d(c, out_channels, 1))
        super().__init__(*mods)


class FFB6D(nn.Module):
    """FFB6D; ``forward(FFB6DInputs) -> dict`` with

    seg: (B, n_classes, N) logits; center_offset: (B, N, 3) offset from each point to its
    object's centre (m); keypoint_offset: (B, n_keypoints, N, 3) offsets to each keypoint (m).
    """

    def __init__(self, config: FFB6DConfig | None = None):
        super().__init__()
        cfg = self.config = config or FFB6DConfig.ycb()
        bn = dict(bn_momentum=cfg.bn_momentum, bn_eps=cfg.bn_eps)
        self.register_buffer("rgb_mean", torch.tensor(cfg.rgb_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(cfg.rgb_std).view(1, 3, 1, 1), persistent=False)

        self.resnet = ResNet(cfg.resnet_layers, cfg.resnet_widths, **bn)
        self.psp = PSPDecoder(cfg, **bn)

        self.point_stem = SharedMLP(cfg.in_channels, cfg.point_stem_channels, dim=1, **bn)
        blocks, d_in = [], cfg.point_stem_channels
        for d in cfg.randla_d_out:
            blocks.append(DilatedResidualBlock(d_in, d, **bn))
            d_in = 2 * d
        self.encoder = nn.ModuleList(blocks)
        pc, dec = cfg.point_channels, cfg.decoder_point_channels
        skip = (pc[2], pc[1], pc[0], pc[0])  # level 3, 2, 1 fused outputs; stage-0 block output
        dec_blocks, c = [], pc[3]
        for j in range(4):
            dec_blocks.append(SharedMLP(skip[j] + c, dec[j], dim=1, **bn))
            c = dec[j]
        self.decoder = nn.ModuleList(dec_blocks)

        # One fusion per row of FUSIONS (the stage table), pixel width x point width of its stage.
        pixel = cfg.rgb_encoder_channels + cfg.rgb_decoder_channels
        flags = cfg.fuse_encoder + cfg.fuse_decoder
        stages = [FusionStage(cr, cp, f and cfg.fuse_r2p, f and cfg.fuse_p2r, **bn)
                  for cr, cp, f in zip(pixel, pc + dec[:3], flags, strict=True)]
        self.fusion = nn.ModuleDict(dict(encoder=nn.ModuleList(stages[:ENCODER_FUSIONS]),
                                         decoder=nn.ModuleList(stages[ENCODER_FUSIONS:])))
        self.rgb_stages = self._rgb_stages()

        c = cfg.dense_channels
        self.heads = nn.ModuleDict(dict(
            seg=Head(c, cfg.head_channels, cfg.n_classes, **bn),
            center=Head(c, cfg.head_channels, 3, **bn),
            keypoints=Head(c, cfg.head_channels, 3 * cfg.n_keypoints, **bn),
        ))

    # ------------------------------------------------------------------ RGB stages
    def normalize(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> ImageNet-normalised (identity if switched off)."""
        if not self.config.normalize_rgb:
            return rgb
        return (rgb - self.rgb_mean) / self.rgb_std

    def _rgb_stages(self) -> tuple:
        """The CNN side of each fusion stage, in the order of FUSIONS: the modules (of
        ``resnet`` and ``psp``, not registered a second time) that take the previous stage's
        map to this stage's. Shapes of ``FFB6DConfig.ycb()`` for a (B, 3, H, W) image; the
        stem before them gives (B, 64, H/4, W/4)."""
        r, p = self.resnet, self.psp
        by_name = {
            "enc0/layer1": (r.layer1,),  # stride 4, (B, 64, H/4, W/4)
            "enc1/layer2": (r.layer2,),  # stride 8, (B, 128, H/8, W/8)
            "enc2/layer3+4": (r.layer3, r.layer4),  # stride 8 (dilated), (B, 512, H/8, W/8)
            "enc3/psp": (p.ppm, p.drop_psp),  # stride 8, (B, 1024, H/8, W/8)
            "dec0/up_1": (p.up1, p.drop_up),  # stride 4, (B, 256, H/4, W/4)
            "dec1/up_2": (p.up2, p.drop_up),  # stride 2, (B, 64, H/2, W/2)
            "dec2/conv": (p.mid_conv,),  # stride 2, (B, 64, H/2, W/2)
        }  # after them up_3 + final_conv: stride 1, (B, 64, H, W)
        return tuple(by_name[f.name] for f in FUSIONS)

    def rgb_stage(self, s: int, x: torch.Tensor) -> torch.Tensor:
        """The CNN map of fusion stage ``s`` (FUSIONS[s]) from the previous stage's."""
        for module in self.rgb_stages[s]:
            x = module(x)
        return x

    def rgb_branch(self, rgb: torch.Tensor) -> torch.Tensor:
        """The RGB branch alone, without fusion: (B, 3, H, W) in [0, 1] -> (B, C, H, W)."""
        x = self.resnet.stem(self.normalize(rgb))
        for s in range(len(FUSIONS)):
            x = self.rgb_stage(s, x)
        return self.psp.final_conv(self.psp.up3(x))

    # ------------------------------------------------------------------ forward
    def forward(self, inputs: FFB6DInputs) -> dict:
        cfg = self.config
        inputs.check(cfg)  # shapes only (cheap); index ranges: inputs.check(cfg, True)
        b, _, h, w = inputs.rgb.shape
        n = inputs.points.shape[1]
        enc_fuse, dec_fuse = self.fusion["encoder"], self.fusion["decoder"]

        rgb = self.resnet.stem(self.normalize(inputs.rgb))
        pts = self.point_stem(inputs.points.transpose(1, 2))  # (B, C, N)

        skips = []  # point features per level: the stage-0 block output, then each fused level
        for i in range(ENCODER_FUSIONS):  # encoder stage i ends at point level i + 1
            rgb0 = self.rgb_stage(i, rgb)
            feat = self.encoder[i](pts, inputs.xyz[i], inputs.neighbors[i])
            if i == 0:
                skips.append(feat)
            pts0 = max_pool_neighbors(feat, inputs.pool[i])
            rgb, pts = enc_fuse[i](rgb0, pts0, inputs.r2p[i], inputs.p2r[i])
            skips.append(pts)

        for j, s in enumerate(range(ENCODER_FUSIONS, len(FUSIONS))):  # up to the stage's level
            level = FUSIONS[s].point_level
            rgb0 = self.rgb_stage(s, rgb)
            up = nearest_interpolate(pts, inputs.up[level])
            pts0 = self.decoder[j](torch.cat([skips[level], up], dim=1))
            rgb, pts = dec_fuse[j](rgb0, pts0, inputs.r2p[s], inputs.p2r[s])

        rgb = self.psp.final_conv(self.psp.up3(rgb))  # (B, C, H, W)
        up = nearest_interpolate(pts, inputs.up[0])
        pts = self.decoder[3](torch.cat([skips[0], up], dim=1))  # (B, C, N)

        c = rgb.shape[1]
        rgb_at_pts = gather_neighbors(rgb.reshape(b, c, h * w), inputs.choose.unsqueeze(2)).squeeze(3)
        dense = torch.cat([rgb_at_pts, pts], dim=1)

        seg = self.heads["seg"](dense)
        center = self.heads["center"](dense).transpose(1, 2)  # (B, N, 3)
        kp = self.heads["keypoints"](dense).view(b, cfg.n_keypoints, 3, n).transpose(2, 3)
        return dict(seg=seg, center_offset=center.contiguous(), keypoint_offset=kp.contiguous())


# ---------------------------------------------------------------------- reporting
COMPONENTS = ("resnet", "psp", "randla_encoder", "randla_decoder", "fusion", "heads")
_PREFIX = {"resnet": ("resnet.",), "psp": ("psp.",),
           "randla_encoder": ("point_stem.", "encoder."), "randla_decoder": ("decoder.",),
           "fusion": ("fusion.",), "heads": ("heads.",)}


def parameter_counts(model: FFB6D) -> dict:
    """Trainable parameters per component: resnet, psp (pyramid pooling, up-sampling stages and
    1x1 convs), randla_encoder (stem + 4 dilated residual stages), randla_decoder, fusion,
    heads, and total."""
    counts = dict.fromkeys(COMPONENTS, 0)
    total = 0
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        total += p.numel()
        for comp, prefixes in _PREFIX.items():
            if name.startswith(prefixes):
                counts[comp] += p.numel()
                break
        else:
            raise RuntimeError(f"parameter {name} belongs to no component")
    counts["total"] = total
    return counts


def describe(config: FFB6DConfig) -> str:
    """A table of the per-component parameter counts of ``FFB6D(config)`` and its stages."""
    model = FFB6D(config)
    counts = parameter_counts(model)
    total = counts["total"]
    lines = [f"FFB6D  classes={config.n_classes} keypoints={config.n_keypoints} "
             f"points={config.n_points} image={config.image_size[0]}x{config.image_size[1]}",
             f"{'component':<16}{'parameters':>14}{'share':>9}"]
    for comp in COMPONENTS:
        lines.append(f"{comp:<16}{counts[comp]:>14,}{100 * counts[comp] / max(total, 1):>8.1f}%")
    lines.append(f"{'total':<16}{total:>14,}")
    if config.replace(n_classes=22, n_keypoints=8) == FFB6DConfig.ycb():
        ref = FFB6DConfig.ycb()
        ycb_total = total if config == ref else parameter_counts(FFB6D(ref))["total"]
        lines.append(f"(YCB configuration {ycb_total:,} vs official {OFFICIAL_YCB_PARAMETERS:,}: "
                     f"{100 * (ycb_total - OFFICIAL_YCB_PARAMETERS) / OFFICIAL_YCB_PARAMETERS:+.3f} %)")
    h, w = config.image_size
    n = config.point_counts()
    lines.append("fusion stages (CNN map, points, directions):")
    for s, st in enumerate(config.fusion_stages(h, w)):
        hs, ws = st["map_size"]
        dirs = "+".join(d for d in ("r2p", "p2r") if st[d]) or "off"
        size = f"{hs}x{ws}"
        pts = f"N_{st['point_level']}={n[st['point_level']]}"
        lines.append(f"  {s} {st['name']:<14} {size:<9} {pts:<9} {dirs}")
    return "\n".join(lines)
