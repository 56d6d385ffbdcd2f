"""ResNet34 (BasicBlock, layers 3-4-6-3) at output stride 8, written here (no torchvision).

The parameter and buffer names are torchvision's ``resnet34`` names (``conv1``, ``bn1``,
``layer1`` .. ``layer4``, each block ``conv1``/``bn1``/``conv2``/``bn2``/``downsample.0``/
``downsample.1``), so an ImageNet state dict saved by torchvision loads with
:func:`load_backbone`; torchvision's ``fc`` head is not built (FFB6D does not use it).

Output stride 8 (as in PSPNet / the dilated ResNet): layer3 and layer4 keep stride 1 and use
dilation 2 and 4 in their 3x3 convolutions (the first convolution of a dilated stage's first
block keeps the previous stage's dilation, 1 and 2, as torchvision's
``replace_stride_with_dilation`` does). The downsample 1x1 convolutions of layer3/layer4 still
exist (the channel count changes) but have stride 1. Weights are identical in shape to
torchvision's, so pretrained ImageNet weights apply unchanged.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with BN + ReLU and an identity (or 1x1 projection) shortcut."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, dilation: int = 1,
                 first_dilation: int | None = None, downsample: nn.Module | None = None,
                 bn_momentum: float = 0.1, bn_eps: float = 1e-5):
        super().__init__()
        d1 = dilation if first_dilation is None else first_dilation
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride=stride, padding=d1, dilation=d1,
                               bias=False)
        self.bn1 = nn.BatchNorm2d(planes, eps=bn_eps, momentum=bn_momentum)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(planes, eps=bn_eps, momentum=bn_momentum)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """Dilated ResNet with BasicBlocks: strides 2 (conv1), 2 (maxpool), 1, 2, 1, 1 -> OS 8.

    ``forward`` returns the four stage outputs (layer1 at H/4, layer2 at H/8, layer3 and
    layer4 at H/8); FFB6D calls the stages one by one instead (see ``kpgen.model.net.ffb6d``).
    """

    def __init__(self, layers=(3, 4, 6, 3), widths=(64, 128, 256, 512),
                 bn_momentum: float = 0.1, bn_eps: float = 1e-5):
        super().__init__()
        self._bn = dict(bn_momentum=bn_momentum, bn_eps=bn_eps)
        self.inplanes = widths[0]
        self.conv1 = nn.Conv2d(3, widths[0], 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(widths[0], eps=bn_eps, momentum=bn_momentum)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(widths[0], layers[0], stride=1, dilation=1)
        self.layer2 = self._make_layer(widths[1], layers[1], stride=2, dilation=1)
        self.layer3 = self._make_layer(widths[2], layers[2], stride=1, dilation=2)
        self.layer4 = self._make_layer(widths[3], layers[3], stride=1, dilation=4)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, planes: int, blocks: int, stride: int, dilation: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * BasicBlock.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes, eps=self._bn["bn_eps"], momentum=self._bn["bn_momentum"]),
            )
        first = max(1, dilation // 2)
        mods = [BasicBlock(self.inplanes, planes, stride, dilation, first, downsample, **self._bn)]
        self.inplanes = planes
        mods += [BasicBlock(planes, planes, 1, dilation, None, None, **self._bn)
                 for _ in range(1, blocks)]
        return nn.Sequential(*mods)

    def stem(self, x: torch.Tensor) -> torch.Tensor:
        """conv1 + bn1 + relu + maxpool: (B, 3, H, W) -> (B, C0, H/4, W/4)."""
        return self.maxpool(self.relu(self.bn1(self.conv1(x))))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.layer1(self.stem(x))
        f1 = x
        x = self.layer2(x)
        f2 = x
        x = self.layer3(x)
        f3 = x
        return [f1, f2, f3, self.layer4(x)]


def resnet34(bn_momentum: float = 0.1, bn_eps: float = 1e-5) -> ResNet:
    """The ResNet34 backbone (21,284,672 parameters: torchvision's minus ``fc``)."""
    return ResNet((3, 4, 6, 3), (64, 128, 256, 512), bn_momentum=bn_momentum, bn_eps=bn_eps)


def _find_resnet(model: nn.Module) -> ResNet:
    if isinstance(model, ResNet):
        return model
    resnet = getattr(model, "resnet", None)
    if isinstance(resnet, ResNet):
        return resnet
    raise TypeError(f"load_backbone: {type(model).__name__} has no ResNet backbone "
                    "(expected a ResNet or a model with a .resnet attribute)")


def load_backbone(model: nn.Module, path) -> nn.Module:
    """Load ImageNet weights saved in torchvision's ``resnet34`` format into ``model``.

    ``model`` is an FFB6D network (its ``.resnet``) or a :class:`ResNet`. The file is read with
    ``torch.load(path, weights_only=True)``; it is a state dict (or a dict holding one under
    ``"state_dict"``/``"model"``). ``fc.*`` keys are ignored; every other key must match the
    backbone exactly (names and shapes) or a ``ValueError`` naming the file says what is
    missing, unexpected or mis-shaped. Nothing is ever downloaded. Returns ``model``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights {path} not found (nothing is downloaded; "
                                "save torchvision's resnet34 state dict there first)")
    resnet = _find_resnet(model)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise ValueError(f"backbone weights {path}: cannot be read as a state dict: {exc}") from exc
    if isinstance(state, dict) and not any(k.startswith("conv1.") for k in state):
        for key in ("state_dict", "model"):
            if isinstance(state.get(key), dict):
                state = state[key]
                break
    if not isinstance(state, dict):
        raise ValueError(f"backbone weights {path}: expected a state dict, got {type(state).__name__}")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    own = resnet.state_dict()
    missing = sorted(k for k in own if k not in state and not k.endswith("num_batches_tracked"))
    unexpected = sorted(k for k in state if k not in own)
    bad_shape = sorted(f"{k}: file {tuple(v.shape)} vs model {tuple(own[k].shape)}"
                       for k, v in state.items()
                       if k in own and tuple(v.shape) != tuple(own[k].shape))
    if missing or unexpected or bad_shape:
        def show(items):
            return ", ".join(items[:8]) + (f" ... ({len(items)} in all)" if len(items) > 8 else "")
        parts = []
        if missing:
            parts.append(f"missing keys: {show(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {show(unexpected)}")
        if bad_shape:
            parts.append(f"shape mismatches: {show(bad_shape)}")
        raise ValueError(f"backbone weights {path} do not fit the torchvision-format ResNet "
                         f"backbone: " + "; ".join(parts))
    resnet.load_state_dict(state, strict=False)  # all keys checked above (num_batches_tracked
    return model                                  # may be absent in old torchvision files)
