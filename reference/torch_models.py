"""Small PyTorch reference models for the torch-comparison tests.

A ResNet with torchvision's layout and state_dict key names (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer1.0.downsample.0``, …, ``fc``; Bottleneck stride on the 3x3 conv as torchvision and MoCo) and a
head shaped like PoseContrast's BaselineEstimator (``compress.0/1/3/4/6/7``, ``fc_cls_*``, ``fc_reg_*``).
Written independently of the package under test so that comparisons are real cross-checks.

Images are NCHW here (torch); the JAX side takes NHWC.
"""

import math

import torch
from torch import nn

# arch -> (block kind, blocks per stage)
ARCHS = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
    "resnet101": ("bottleneck", (3, 4, 23, 3)),
}
EXPANSION = {"basic": 1, "bottleneck": 4}
HEAD_BINS = {"azi": 24, "ele": 12, "inp": 24}
HEAD_OUTPUTS = ("cls_azi", "cls_ele", "cls_inp", "reg_azi", "reg_ele", "reg_inp")


def _shortcut(in_channels: int, out_channels: int, stride: int):
    """1x1 strided conv + BN when the residual changes shape (torchvision's ``downsample``), else None."""
    if stride == 1 and in_channels == out_channels:
        return None
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
        nn.BatchNorm2d(out_channels),
    )


class BasicBlock(nn.Module):
    """Two 3x3 convs; the first carries the stride."""

    def __init__(self, in_channels: int, width: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, width, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.downsample = _shortcut(in_channels, width, stride)

    def forward(self, x):
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        skip = x if self.downsample is None else self.downsample(x)
        return torch.relu(y + skip)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (strided), 1x1 expand by 4."""

    def __init__(self, in_channels: int, width: int, stride: int):
        super().__init__()
        out_channels = width * EXPANSION["bottleneck"]
        self.conv1 = nn.Conv2d(in_channels, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        self.downsample = _shortcut(in_channels, out_channels, stride)

    def forward(self, x):
        y = torch.relu(self.bn1(self.conv1(x)))
        y = torch.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        skip = x if self.downsample is None else self.downsample(x)
        return torch.relu(y + skip)


class ResNet(nn.Module):
    """torchvision-layout ResNet. ``features(x)``: (N,3,H,W) -> (N, 512·expansion); ``forward`` adds ``fc``."""

    def __init__(self, arch: str = "resnet50", num_classes: int = 1000):
        super().__init__()
        kind, depths = ARCHS[arch]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.arch = arch
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_channels = 64
        for stage, depth in enumerate(depths):
            width = 64 * 2**stage
            blocks = []
            for index in range(depth):
                stride = 2 if stage > 0 and index == 0 else 1
                blocks.append(block(in_channels, width, stride))
                in_channels = width * EXPANSION[kind]
            setattr(self, f"layer{stage + 1}", nn.Sequential(*blocks))
        self.feature_dim = in_channels
        self.fc = nn.Linear(in_channels, num_classes)

    def features(self, x):
        x = self.maxpool(torch.relu(self.bn1(self.conv1(x))))
        for stage in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = stage(x)
        return x.mean(dim=(2, 3))

    def forward(self, x):
        return self.fc(self.features(x))


def resnet18(num_classes: int = 1000):
    return ResNet("resnet18", num_classes)


def resnet34(num_classes: int = 1000):
    return ResNet("resnet34", num_classes)


def resnet50(num_classes: int = 1000):
    return ResNet("resnet50", num_classes)


def resnet101(num_classes: int = 1000):
    return ResNet("resnet101", num_classes)


class BaselineEstimator(nn.Module):
    """PoseContrast's head: MLP in_dim -> 800 -> 400 -> 200 (Linear+BN1d+ReLU), six linear outputs.

    ``forward(feats (N, in_dim))`` returns a dict ``cls_azi, cls_ele, cls_inp`` (bin scores) and
    ``reg_azi, reg_ele, reg_inp`` (in-bin offsets), each (N, bins).
    """

    def __init__(self, in_dim: int = 2048, feat_dim: int = 200):
        super().__init__()
        self.compress = nn.Sequential(
            nn.Linear(in_dim, feat_dim * 4),
            nn.BatchNorm1d(feat_dim * 4),
            nn.ReLU(),
            nn.Linear(feat_dim * 4, feat_dim * 2),
            nn.BatchNorm1d(feat_dim * 2),
            nn.ReLU(),
            nn.Linear(feat_dim * 2, feat_dim),
            nn.BatchNorm1d(feat_dim),
            nn.ReLU(),
        )
        for kind in ("cls", "reg"):
            for angle, bins in HEAD_BINS.items():
                setattr(self, f"fc_{kind}_{angle}", nn.Linear(feat_dim, bins))

    def forward(self, feats):
        hidden = self.compress(feats)
        return {name: getattr(self, f"fc_{name}")(hidden) for name in HEAD_OUTPUTS}


def decode_reference(outputs, bin_size: float = 15.0):
    """The reference prediction rule in bin coordinates: (argmax bin + offset in that bin) · bin_size.

    outputs: dict of torch tensors as returned by ``BaselineEstimator``. Returns (N, 3) degrees in bin
    coordinates (a' = 360 - a, e' = e + 90, i' = i + 180), before the reference's clamp to [0, 360].
    """
    angles = []
    for angle in HEAD_BINS:
        scores, offsets = outputs[f"cls_{angle}"], outputs[f"reg_{angle}"]
        best = scores.argmax(dim=1)
        angles.append((best.to(offsets.dtype) + offsets.gather(1, best[:, None])[:, 0]) * bin_size)
    return torch.stack(angles, dim=1)


@torch.no_grad()
def randomize_(module: nn.Module, seed: int) -> nn.Module:
    """Fill every weight, bias and batch-norm statistic of ``module`` with seeded random values, in place.

    Convs and linears: N(0, 1/fan_in) (deep nets stay well scaled). Batch norm: weight
    U(0.5, 1.5), bias N(0, 0.1), running_mean N(0, 0.1), running_var U(0.5, 1.5), num_batches_tracked a
    random count: never torch's identity defaults, which would hide transposition and naming bugs.
    Returns ``module``.
    """
    generator = torch.Generator().manual_seed(seed)

    def normal(tensor, std):
        tensor.copy_(torch.randn(tensor.shape, generator=generator) * std)

    def uniform(tensor, low, high):
        tensor.copy_(low + (high - low) * torch.rand(tensor.shape, generator=generator))

    for layer in module.modules():
        if isinstance(layer, (nn.Conv2d, nn.Linear)):
            fan_in = layer.weight[0].numel()
            normal(layer.weight, 1.0 / math.sqrt(fan_in))
            if layer.bias is not None:
                normal(layer.bias, 0.1)
        elif isinstance(layer, nn.modules.batchnorm._BatchNorm):
            uniform(layer.weight, 0.5, 1.5)
            normal(layer.bias, 0.1)
            normal(layer.running_mean, 0.1)
            uniform(layer.running_var, 0.5, 1.5)
            layer.num_batches_tracked.fill_(int(torch.randint(1, 100_000, (1,), generator=generator)))
    return module


def random_resnet(arch: str = "resnet18", seed: int = 0, num_classes: int = 1000) -> ResNet:
    """A ResNet with random weights and random BN statistics, in eval mode."""
    return randomize_(ResNet(arch, num_classes), seed).eval()


def random_head(in_dim: int = 2048, seed: int = 1) -> BaselineEstimator:
    """A BaselineEstimator-shaped head with random weights and BN statistics, in eval mode."""
    return randomize_(BaselineEstimator(in_dim), seed).eval()
