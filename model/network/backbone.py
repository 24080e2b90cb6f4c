"""Visual encoder: ResNet (frozen BatchNorm or GroupNorm) and Deformable DETR's multi-scale input projection.

Paper Sec. 3.1 ("Audio-video Encoding"): each frame is encoded by a ResNet-50 into the visual features
V. As in Deformable DETR (which EchoTrack decodes with), the encoder sees 4 feature levels: the outputs
of ResNet stages 2-4 (``layer2``..``layer4``, strides 8 / 16 / 32) projected to ``d_model`` by a 1x1
conv + GroupNorm, plus one stride-2 3x3 conv on the last stage (stride 64).

The ResNet is written here (no torchvision dependency) with torchvision's exact parameter names
(``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer2.0.downsample.0`` / ``.1``, ...), so a torchvision
ImageNet state dict (``.pth``) loads key for key through :func:`load_torchvision_state_dict`.
``base_width`` scales every channel width (64 is torchvision's), for the small ``edge`` variant.

Normalisation (``backbone.norm``): ``frozen_bn`` is DETR's frozen BatchNorm, right for ImageNet weights;
a network trained from scratch (no weights can reach our machines) needs trainable normalisation that
works at batch size 1, so the ``edge`` preset uses ``group_norm`` (GroupNorm, Wu & He 2018) and trains the
whole ResNet, stem included. The stem (``conv1``, ``bn1``, ``layer1``) is frozen only when pretrained
weights are loaded, as in DETR.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor, nn

from echotrack.config import EchoTrackConfig

NormLayer = Callable[[int], nn.Module]


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters, stored as buffers (DETR's version).

    ``y = (x - running_mean) / sqrt(running_var + eps) * weight + bias``. Torchvision's
    ``num_batches_tracked`` is dropped on load, so BatchNorm2d state dicts load unchanged.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    def forward(self, x: Tensor) -> Tensor:
        """x: [B, C, H, W] -> [B, C, H, W]."""
        scale = self.weight * (self.running_var + self.eps).rsqrt()  # [C]
        shift = self.bias - self.running_mean * scale  # [C]
        return x * scale.reshape(1, -1, 1, 1) + shift.reshape(1, -1, 1, 1)

    def extra_repr(self) -> str:
        return f"{self.weight.shape[0]}, eps={self.eps}"


class AffineBatchNorm2d(FrozenBatchNorm2d):
    """:class:`FrozenBatchNorm2d` whose ``weight`` and ``bias`` train (parameters); the statistics stay fixed.

    The same function and state-dict keys as ``frozen_bn``, so it exports the same way and folds into the
    convolution before it, which GroupNorm cannot (a GroupNorm model's int8 backbone keeps fp32 normalisations
    between its integer convolutions; DEVELOPERS.md, "Performance notes"). ``backbone.norm = "affine_bn"`` is what
    ``research/swap_norm.py`` turns a GroupNorm model into: statistics calibrated on training frames, the
    scale and shift free to adapt while the model is fine-tuned.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__(num_features, eps)
        del self.weight, self.bias
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))


def group_norm(num_channels: int) -> nn.GroupNorm:
    """GroupNorm with up to 32 groups (Wu & He 2018); parameters named ``weight`` / ``bias`` like BatchNorm."""
    return nn.GroupNorm(_num_groups(num_channels), num_channels)


NORM_LAYERS: dict[str, NormLayer] = {"frozen_bn": FrozenBatchNorm2d, "affine_bn": AffineBatchNorm2d,
                                     "group_norm": group_norm}


def _conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False)


def _conv1x1(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual (ResNet-18/34); torchvision's ``BasicBlock``."""

    expansion = 1

    def __init__(self, in_channels: int, planes: int, stride: int, downsample: nn.Module | None,
                 norm_layer: NormLayer) -> None:
        super().__init__()
        self.conv1 = _conv3x3(in_channels, planes, stride)
        self.bn1 = norm_layer(planes)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = norm_layer(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (strided) -> 1x1 with a residual (ResNet-50); torchvision's ``Bottleneck`` (v1.5)."""

    expansion = 4

    def __init__(self, in_channels: int, planes: int, stride: int, downsample: nn.Module | None,
                 norm_layer: NormLayer) -> None:
        super().__init__()
        self.conv1 = _conv1x1(in_channels, planes)
        self.bn1 = norm_layer(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = norm_layer(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = norm_layer(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


# depth -> (block, blocks per stage), as in torchvision's resnet18 / resnet34 / resnet50.
_ARCHS: dict[int, tuple[type[BasicBlock] | type[Bottleneck], tuple[int, int, int, int]]] = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
}


class ResNet(nn.Module):
    """Torchvision-named ResNet trunk without ``avgpool`` / ``fc``.

    Args:
        depth: 18, 34 or 50.
        base_width: channels of ``conv1`` and ``layer1``'s planes; stage k has ``base_width * 2**(k-1)``
            planes. 64 reproduces torchvision (and loads its weights).
        norm_layer: called with a channel count; ``FrozenBatchNorm2d`` as in DETR / Deformable DETR.
    """

    def __init__(self, depth: int, base_width: int = 64, norm_layer: NormLayer = FrozenBatchNorm2d) -> None:
        super().__init__()
        if depth not in _ARCHS:
            raise ValueError(f"ResNet depth must be one of {sorted(_ARCHS)}, got {depth!r}")
        if base_width <= 0:
            raise ValueError(f"ResNet base_width must be positive, got {base_width!r}")
        block, blocks_per_stage = _ARCHS[depth]
        self.depth = depth
        self.conv1 = nn.Conv2d(3, base_width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = norm_layer(base_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        in_channels = base_width
        self.stage_channels: list[int] = []  # output channels of layer1..layer4
        for stage, num_blocks in enumerate(blocks_per_stage):
            planes = base_width * 2**stage
            stride = 1 if stage == 0 else 2
            downsample = None
            if stride != 1 or in_channels != planes * block.expansion:
                downsample = nn.Sequential(_conv1x1(in_channels, planes * block.expansion, stride),
                                           norm_layer(planes * block.expansion))
            blocks = [block(in_channels, planes, stride, downsample, norm_layer)]
            in_channels = planes * block.expansion
            blocks += [block(in_channels, planes, 1, None, norm_layer) for _ in range(num_blocks - 1)]
            self.add_module(f"layer{stage + 1}", nn.Sequential(*blocks))
            self.stage_channels.append(in_channels)
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, images: Tensor) -> list[Tensor]:
        """images: [B, 3, H, W] -> outputs of layer1..layer4, [B, C_k, H / 2**(k+1), W / 2**(k+1)]."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(images))))  # [B, base_width, H/4, W/4]
        outputs = []
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = layer(x)
            outputs.append(x)
        return outputs


_IGNORED_TORCHVISION_KEYS = ("fc.weight", "fc.bias")


def load_torchvision_state_dict(resnet: ResNet, path: str | Path) -> None:
    """Load a torchvision ResNet state dict file (``torch.save(model.state_dict(), path)``) into ``resnet``.

    ``fc.weight`` / ``fc.bias`` (the ImageNet classifier) and BatchNorm's ``num_batches_tracked`` are
    dropped; any other missing or unexpected key, or a shape mismatch, raises ``ValueError`` naming it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights file not found: {path}")
    state_dict = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state_dict, dict) or not all(isinstance(v, Tensor) for v in state_dict.values()):
        raise ValueError(f"backbone weights file {path} does not hold a state dict (name -> tensor)")
    expected = resnet.state_dict()
    state_dict = {k: v for k, v in state_dict.items() if k not in _IGNORED_TORCHVISION_KEYS
                  and (not k.endswith("num_batches_tracked") or k in expected)}
    missing = sorted(k for k in expected if k not in state_dict and not k.endswith("num_batches_tracked"))
    unexpected = sorted(k for k in state_dict if k not in expected)
    mismatched = [f"{k}: file {tuple(v.shape)} vs model {tuple(expected[k].shape)}"
                  for k, v in state_dict.items() if k in expected and v.shape != expected[k].shape]
    problems = []
    if missing:
        problems.append(f"missing keys {missing}")
    if unexpected:
        problems.append(f"unexpected keys {unexpected}")
    if mismatched:
        problems.append(f"shape mismatches {mismatched}")
    if problems:
        raise ValueError(f"backbone weights file {path} does not fit ResNet-{resnet.depth}: "
                         + "; ".join(problems))
    resnet.load_state_dict(state_dict, strict=False)  # every key was checked above


class Backbone(nn.Module):
    """ResNet returning stages 2-4 (strides 8, 16, 32) for the multi-scale deformable encoder.

    ``train_backbone=False`` freezes every parameter. With ``train_backbone=True`` and ``freeze_stem``
    the stem (``conv1``, ``bn1``) and ``layer1`` stay frozen, as in DETR / Deformable DETR: low-level
    filters transfer from ImageNet and training them costs memory for no gain. A backbone trained from
    scratch must train its stem too (``freeze_stem=False``): random frozen filters are a handicap.
    """

    def __init__(self, resnet: ResNet, train_backbone: bool, freeze_stem: bool = True) -> None:
        super().__init__()
        self.body = resnet
        self.strides: list[int] = [8, 16, 32]
        self.num_channels: list[int] = resnet.stage_channels[1:]
        self.train_backbone = train_backbone
        self.freeze_stem = freeze_stem
        for name, parameter in resnet.named_parameters():
            trainable = train_backbone and (not freeze_stem or name.startswith(("layer2.", "layer3.", "layer4.")))
            parameter.requires_grad_(trainable)

    def forward(self, images: Tensor) -> list[Tensor]:
        """images: [B, 3, H, W] -> [B, C_l, H / s_l, W / s_l] for (C_l, s_l) in zip(num_channels, strides)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must have shape [B, 3, H, W], got {tuple(images.shape)}")
        return self.body(images)[1:]  # layer1 (stride 4) is not a level of the encoder


def _num_groups(channels: int, max_groups: int = 32) -> int:
    """The largest group count <= max_groups that divides ``channels`` (32 for every d_model % 32 == 0)."""
    return max(g for g in range(1, min(max_groups, channels) + 1) if channels % g == 0)


class MultiScaleProjection(nn.Module):
    """Deformable DETR's ``input_proj``: backbone maps -> ``num_levels`` maps of ``d_model`` channels.

    Level l < len(in_channels) is a 1x1 conv + GroupNorm of a backbone map (the last ``num_levels``
    maps when there are fewer levels than maps). Each extra level is a 3x3 stride-2 conv + GroupNorm,
    the first on the last backbone map, the next ones on the previous extra level.
    """

    def __init__(self, in_channels: list[int], d_model: int, num_levels: int) -> None:
        super().__init__()
        if not in_channels:
            raise ValueError("MultiScaleProjection needs at least one backbone map (in_channels is empty)")
        if num_levels <= 0:
            raise ValueError(f"num_levels must be positive, got {num_levels}")
        self.in_channels = list(in_channels)
        self.num_levels = num_levels
        self.num_backbone_levels = min(num_levels, len(in_channels))
        groups = _num_groups(d_model)
        projections = [nn.Sequential(nn.Conv2d(c, d_model, kernel_size=1), nn.GroupNorm(groups, d_model))
                       for c in self.in_channels[len(in_channels) - self.num_backbone_levels:]]
        channels = self.in_channels[-1]
        for _ in range(num_levels - self.num_backbone_levels):
            projections.append(nn.Sequential(nn.Conv2d(channels, d_model, kernel_size=3, stride=2, padding=1),
                                             nn.GroupNorm(groups, d_model)))
            channels = d_model
        self.projections = nn.ModuleList(projections)
        for projection in self.projections:
            nn.init.xavier_uniform_(projection[0].weight, gain=1.0)
            nn.init.zeros_(projection[0].bias)

    def forward(self, features: list[Tensor]) -> list[Tensor]:
        """features: backbone maps [B, C_i, H_i, W_i] -> ``num_levels`` maps [B, d_model, H_l, W_l]."""
        if len(features) != len(self.in_channels):
            raise ValueError(f"expected {len(self.in_channels)} backbone maps, got {len(features)}")
        used = features[len(features) - self.num_backbone_levels:]
        outputs = [proj(x) for proj, x in zip(self.projections, used)]
        source = features[-1]
        for proj in self.projections[self.num_backbone_levels:]:
            source = proj(source)  # [B, d_model, ceil(H/2), ceil(W/2)]
            outputs.append(source)
        return outputs


def build_backbone(cfg: EchoTrackConfig) -> Backbone:
    """ResNet from ``cfg.backbone``, with torchvision weights from ``weights_path`` when set.

    The stem is frozen only on top of pretrained weights (module docstring)."""
    resnet = ResNet(cfg.backbone.depth, cfg.backbone.base_width, NORM_LAYERS[cfg.backbone.norm])
    pretrained = cfg.backbone.weights_path is not None
    if pretrained:
        load_torchvision_state_dict(resnet, cfg.backbone.weights_path)
    return Backbone(resnet, train_backbone=cfg.backbone.train_backbone, freeze_stem=pretrained)


def build_input_projection(cfg: EchoTrackConfig, backbone: Backbone) -> MultiScaleProjection:
    """``input_proj`` from the backbone's channels to ``transformer.num_feature_levels`` levels."""
    return MultiScaleProjection(backbone.num_channels, cfg.transformer.d_model,
                                cfg.transformer.num_feature_levels)


__all__ = [
    "NORM_LAYERS", "AffineBatchNorm2d", "Backbone", "BasicBlock", "Bottleneck", "FrozenBatchNorm2d",
    "MultiScaleProjection", "ResNet",
    "build_backbone", "build_input_projection", "group_norm", "load_torchvision_state_dict",
]
