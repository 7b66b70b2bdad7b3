"""ResNet encoders (18/34/50 layers) with torchvision's parameter names.

Names match torchvision (``conv1``, ``bn1``, ``layer1.0.conv1``, ... ``layer4.1.bn2``), so
ImageNet state dicts and the reference's ``encoder.pth`` load without renaming. There is no
``fc`` layer: the encoders are used as feature pyramids only (ImageNet loaders drop ``fc.*``).

``width`` scales every channel count (for small CPU test/demo models); 1.0 is the standard
network. ``num_input_images`` stacks that many RGB frames along channels (PoseNet, AFNet and
OFNet take 2).
"""

from __future__ import annotations

import torch
from torch import nn

# layers -> (block type, blocks per stage)
RESNET_SPECS: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
}


def scaled(channels: int, width: float) -> int:
    """Channel count ``channels`` scaled by the width multiplier (at least 1)."""
    return max(1, int(round(channels * width)))


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or in_ch != planes:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_ch: int, planes: int, stride: int = 1):
        super().__init__()
        out_ch = planes * self.expansion
        self.conv1 = nn.Conv2d(in_ch, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        # stride on the 3x3 conv, as torchvision (ResNet v1.5)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNetEncoder(nn.Module):
    """ResNet feature pyramid.

    forward(x: (B, 3 * num_input_images, H, W)) -> 5 features at strides 2, 4, 8, 16, 32 with
    ``num_ch_enc`` channels (64, 64, 128, 256, 512 for ResNet-18 at width 1; 64, 256, 512,
    1024, 2048 for ResNet-50). H and W must be multiples of 32. Inputs are used as given
    (RGB in [0, 1] for AF-SfMLearner weights; no mean/std normalisation inside).
    """

    def __init__(self, num_layers: int = 18, num_input_images: int = 1, width: float = 1.0):
        super().__init__()
        if num_layers not in RESNET_SPECS:
            raise ValueError(f"num_layers must be one of {sorted(RESNET_SPECS)}, got {num_layers}")
        kind, blocks = RESNET_SPECS[num_layers]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.num_layers = num_layers
        self.num_input_images = num_input_images
        stem = scaled(64, width)
        self.conv1 = nn.Conv2d(3 * num_input_images, stem, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch = stem
        stage_out = []
        for i, (planes, n) in enumerate(zip((64, 128, 256, 512), blocks)):
            planes = scaled(planes, width)
            layers = []
            for j in range(n):
                layers.append(block(in_ch, planes, stride=(1 if i == 0 or j > 0 else 2)))
                in_ch = planes * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
            stage_out.append(in_ch)
        self.num_ch_enc: list[int] = [stem, *stage_out]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if x.dim() != 4 or x.shape[1] != self.conv1.in_channels:
            raise ValueError(f"expected (B, {self.conv1.in_channels}, H, W) input, got {tuple(x.shape)}")
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]
