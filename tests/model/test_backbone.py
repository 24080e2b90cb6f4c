"""Tests of model/network/backbone.py: ResNet shapes, torchvision key compatibility, freezing, input projection."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from echotrack.config import load_config
from model.network.backbone import (
    Backbone,
    FrozenBatchNorm2d,
    MultiScaleProjection,
    ResNet,
    build_backbone,
    build_input_projection,
    load_torchvision_state_dict,
)


def torchvision_resnet_shapes(depth: int, width: int = 64) -> dict[str, tuple[int, ...]]:
    """Key -> shape of torchvision's ``resnet{depth}().state_dict()``, written from its architecture.

    Independent of model.backbone: stem conv 7x7 -> 64, four stages of [2,2,2,2] / [3,4,6,3] blocks with
    planes 64/128/256/512; BasicBlock = conv3x3+bn, conv3x3+bn; Bottleneck = conv1x1, conv3x3, conv1x1
    (x4 expansion); the first block of a stage has ``downsample.0`` (1x1 conv) + ``downsample.1`` (bn)
    when the stride or channel count changes; fc 1000 classes on 512 * expansion features.
    """
    bottleneck = depth == 50
    blocks = {18: [2, 2, 2, 2], 34: [3, 4, 6, 3], 50: [3, 4, 6, 3]}[depth]
    expansion = 4 if bottleneck else 1
    shapes: dict[str, tuple[int, ...]] = {}

    def bn(prefix: str, c: int) -> None:
        for name in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{prefix}.{name}"] = (c,)
        shapes[f"{prefix}.num_batches_tracked"] = ()

    shapes["conv1.weight"] = (width, 3, 7, 7)
    bn("bn1", width)
    inplanes = width
    for stage, n in enumerate(blocks):
        planes = width * 2**stage
        for i in range(n):
            p = f"layer{stage + 1}.{i}"
            if bottleneck:
                convs = [(planes, inplanes, 1), (planes, planes, 3), (planes * 4, planes, 1)]
            else:
                convs = [(planes, inplanes, 3), (planes, planes, 3)]
            for j, (cout, cin, k) in enumerate(convs, start=1):
                shapes[f"{p}.conv{j}.weight"] = (cout, cin, k, k)
                bn(f"{p}.bn{j}", cout)
            if i == 0 and (stage > 0 or inplanes != planes * expansion):
                shapes[f"{p}.downsample.0.weight"] = (planes * expansion, inplanes, 1, 1)
                bn(f"{p}.downsample.1", planes * expansion)
            inplanes = planes * expansion
    shapes["fc.weight"] = (1000, 512 * expansion)
    shapes["fc.bias"] = (1000,)
    return shapes


def random_state_dict(shapes: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for key, shape in shapes.items():
        if key.endswith("num_batches_tracked"):
            out[key] = torch.tensor(7, dtype=torch.long)
        elif key.endswith("running_var"):
            out[key] = torch.rand(shape, generator=gen) + 0.5
        else:
            out[key] = torch.randn(shape, generator=gen)
    return out


@pytest.mark.parametrize(("depth", "expansion"), [(18, 1), (34, 1), (50, 4)])
def test_backbone_shapes_and_backward(depth: int, expansion: int) -> None:
    width = 8
    backbone = Backbone(ResNet(depth, base_width=width), train_backbone=True)
    images = torch.randn(2, 3, 64, 96)
    features = backbone(images)
    assert backbone.strides == [8, 16, 32]
    assert backbone.num_channels == [width * 2 * expansion, width * 4 * expansion, width * 8 * expansion]
    for feature, channels, stride in zip(features, backbone.num_channels, backbone.strides):
        assert feature.shape == (2, channels, 64 // stride, 96 // stride)
    sum(f.square().mean() for f in features).backward()
    assert backbone.body.layer4[0].conv1.weight.grad is not None
    assert backbone.body.layer2[0].conv1.weight.grad.abs().sum() > 0


def test_key_names_match_torchvision_description() -> None:
    for depth in (18, 34, 50):
        ours = {k: tuple(v.shape) for k, v in ResNet(depth).state_dict().items()}
        theirs = {k: v for k, v in torchvision_resnet_shapes(depth).items()
                  if not k.startswith("fc.") and not k.endswith("num_batches_tracked")}
        assert ours == theirs


def test_load_torchvision_state_dict(tmp_path) -> None:
    state = random_state_dict(torchvision_resnet_shapes(18))
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    resnet = ResNet(18)
    load_torchvision_state_dict(resnet, path)
    loaded = resnet.state_dict()
    for key in ("conv1.weight", "bn1.running_var", "layer2.0.downsample.0.weight",
                "layer2.0.downsample.1.bias", "layer4.1.conv2.weight", "layer3.1.bn2.running_mean"):
        torch.testing.assert_close(loaded[key], state[key], rtol=0, atol=0)


def test_load_through_build_backbone(tmp_path) -> None:
    state = random_state_dict(torchvision_resnet_shapes(18, width=8), seed=1)
    path = tmp_path / "w.pth"
    torch.save(state, path)
    cfg = load_config("tiny").replace(**{"backbone.weights_path": str(path)})
    backbone = build_backbone(cfg)
    torch.testing.assert_close(backbone.body.layer1[0].conv1.weight, state["layer1.0.conv1.weight"])


@pytest.mark.parametrize("corruption", ["missing", "extra", "shape"])
def test_load_rejects_corrupted_state_dict(tmp_path, corruption: str) -> None:
    state = random_state_dict(torchvision_resnet_shapes(18))
    if corruption == "missing":
        key = "layer3.1.bn1.running_mean"
        del state[key]
    elif corruption == "extra":
        key = "layer5.0.conv1.weight"
        state[key] = torch.zeros(1)
    else:
        key = "layer2.1.conv2.weight"
        state[key] = torch.zeros(128, 128, 1, 1)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        load_torchvision_state_dict(ResNet(18), path)


def test_load_missing_file(tmp_path) -> None:
    path = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        load_torchvision_state_dict(ResNet(18, base_width=8), path)


def test_frozen_batchnorm_matches_batchnorm_eval() -> None:
    torch.manual_seed(0)
    channels = 6
    reference = nn.BatchNorm2d(channels, eps=1e-5).eval()
    with torch.no_grad():
        reference.weight.normal_()
        reference.bias.normal_()
        reference.running_mean.normal_()
        reference.running_var.uniform_(0.5, 2.0)
    frozen = FrozenBatchNorm2d(channels)
    frozen.load_state_dict(reference.state_dict())  # includes num_batches_tracked, which is dropped
    x = torch.randn(3, channels, 5, 7)
    torch.testing.assert_close(frozen(x), reference(x))
    assert list(frozen.parameters()) == []


def test_train_backbone_flag() -> None:
    frozen = Backbone(ResNet(18, base_width=8), train_backbone=False)
    assert not any(p.requires_grad for p in frozen.parameters())
    trainable = Backbone(ResNet(18, base_width=8), train_backbone=True)
    for name, p in trainable.body.named_parameters():
        assert p.requires_grad == name.startswith(("layer2", "layer3", "layer4")), name
    assert not trainable.body.conv1.weight.requires_grad


def test_multiscale_projection_levels() -> None:
    in_channels = [16, 32, 64]
    features = [torch.randn(2, c, 8 // 2**i, 12 // 2**i) for i, c in enumerate(in_channels)]
    proj = MultiScaleProjection(in_channels, d_model=32, num_levels=4)
    outputs = proj(features)
    assert [tuple(o.shape) for o in outputs] == [(2, 32, 8, 12), (2, 32, 4, 6), (2, 32, 2, 3), (2, 32, 1, 2)]
    assert all(p[1].num_groups == 32 for p in proj.projections)
    assert all(torch.count_nonzero(p[0].bias) == 0 for p in proj.projections)
    # the extra level is computed from the raw last backbone map, not from its projection
    assert proj.projections[3][0].in_channels == 64

    two = MultiScaleProjection(in_channels, d_model=24, num_levels=2)
    outputs = two(features)
    assert [tuple(o.shape) for o in outputs] == [(2, 24, 4, 6), (2, 24, 2, 3)]
    assert two.projections[0][1].num_groups == 24 and two.projections[0][0].in_channels == 32

    with pytest.raises(ValueError, match="backbone maps"):
        proj(features[:2])


def test_build_from_tiny_config() -> None:
    cfg = load_config("tiny")
    backbone = build_backbone(cfg)
    proj = build_input_projection(cfg, backbone)
    images = torch.randn(1, 3, cfg.input.image_height, cfg.input.image_width)
    outputs = proj(backbone(images))
    assert len(outputs) == cfg.transformer.num_feature_levels
    assert outputs[-1].shape[-2:] == (1, 2)  # 64x96 / 64, rounded up


def test_stem_trains_from_scratch_and_is_frozen_on_pretrained_weights(tmp_path) -> None:
    cfg = load_config("tiny")
    scratch = build_backbone(cfg)
    assert all(p.requires_grad for p in scratch.parameters())
    path = tmp_path / "resnet18.pth"
    torch.save(ResNet(18, base_width=cfg.backbone.base_width).state_dict(), path)
    pretrained = build_backbone(cfg.replace(**{"backbone.weights_path": str(path)}))
    for name, p in pretrained.body.named_parameters():
        assert p.requires_grad == name.startswith(("layer2", "layer3", "layer4")), name


def test_group_norm_backbone_trains_every_norm_and_keeps_the_shapes() -> None:
    cfg = load_config("tiny")
    images = torch.randn(1, 3, 64, 96)
    frozen_bn = build_backbone(cfg)
    group = build_backbone(cfg.replace(**{"backbone.norm": "group_norm"}))
    assert not any(isinstance(m, FrozenBatchNorm2d) for m in group.modules())
    norms = [m for m in group.modules() if isinstance(m, nn.GroupNorm)]
    assert len(norms) == 1 + 2 * 8 + 3  # stem, two per BasicBlock, three downsample branches
    assert all(m.weight.requires_grad and m.bias.requires_grad for m in norms)
    assert [o.shape for o in group(images)] == [o.shape for o in frozen_bn(images)]
    # GroupNorm normalises per sample: a frame's features do not depend on the rest of the batch
    both = group(torch.cat([images, torch.randn(1, 3, 64, 96)]))
    torch.testing.assert_close(both[-1][:1], group(images)[-1], rtol=1e-4, atol=1e-4)


def test_group_norm_cannot_load_torchvision_weights() -> None:
    with pytest.raises(ValueError, match="backbone.norm"):
        load_config("tiny").replace(**{"backbone.norm": "group_norm", "backbone.weights_path": "r18.pth"})
    with pytest.raises(ValueError, match="backbone.norm"):
        load_config("tiny").replace(**{"backbone.norm": "batch_norm"})
