import math

import numpy as np
import pytest
import torch

from model.network.fusion import masked_mean
from model.network.heads import ACTLReferHead, BoxDescriptor, LinearReferHead, build_heads
from model.network.query_interaction import QueryInteraction


def test_actl_logit_is_the_closed_form_of_eq_12_13():
    torch.manual_seed(0)
    head = ACTLReferHead(8, init_temperature=0.1, prior_prob=0.01)
    queries, audio = torch.randn(2, 5, 8), torch.randn(2, 6, 8)
    mask = torch.zeros(2, 6, dtype=torch.bool)
    mask[1, 4:] = True
    audio[1, 4:] = 1e3  # padded tokens must not matter
    logits = head(queries, audio, mask).detach().numpy()

    w, b = head.audio_proj.weight.detach().numpy(), head.audio_proj.bias.detach().numpy()
    for i, valid in enumerate([6, 4]):
        q_a = audio[i, :valid].numpy().mean(0) @ w.T + b  # Q_a W_q + b_a
        z_a = q_a / np.linalg.norm(q_a)
        z_t = queries[i].numpy() / np.linalg.norm(queries[i].numpy(), axis=1, keepdims=True)
        expected = z_t @ z_a / 0.1 + (-math.log(99))
        np.testing.assert_allclose(logits[i], expected, rtol=1e-5, atol=1e-5)


def test_refer_heads_are_trainable_and_bounded():
    head = ACTLReferHead(8)
    logits = head(torch.randn(1, 3, 8), torch.randn(1, 4, 8))
    # |cosine| <= 1: the logit stays within bias +- 1 / temperature
    assert (logits - head.bias).abs().max() <= 1 / 0.07 + 1e-4
    logits.sum().backward()
    assert head.log_temperature.grad is not None and head.bias.grad is not None
    linear = LinearReferHead(8)
    assert linear(torch.randn(2, 3, 8), None).shape == (2, 3)


def test_masked_mean_and_build_heads(tiny_cfg):
    x = torch.arange(12.0).view(1, 4, 3)
    mask = torch.tensor([[False, False, True, True]])
    assert torch.equal(masked_mean(x, mask), x[:, :2].mean(1, keepdim=True))
    cls, box, refer = build_heads(tiny_cfg, 3)
    assert len(cls) == len(box) == len(refer) == 3
    assert isinstance(refer[0], ACTLReferHead)
    _, _, refer = build_heads(tiny_cfg.replace(**{"heads.refer_head": "linear"}), 2)
    assert isinstance(refer[0], LinearReferHead)


@pytest.mark.parametrize("num_tracks", [1, 4])
def test_query_interaction_is_permutation_equivariant(num_tracks):
    torch.manual_seed(0)
    qim = QueryInteraction(16, 2, 32).eval()
    hs, pos, tgt = (torch.randn(1, num_tracks, 16) for _ in range(3))
    new_tgt, new_pos = qim(hs, pos, tgt)
    assert new_tgt.shape == new_pos.shape == (1, num_tracks, 16)
    perm = torch.randperm(num_tracks)
    p_tgt, p_pos = qim(hs[:, perm], pos[:, perm], tgt[:, perm])
    torch.testing.assert_close(p_tgt, new_tgt[:, perm])
    torch.testing.assert_close(p_pos, new_pos[:, perm])
    # tracks interact: changing one track's embedding changes another's update
    if num_tracks > 1:
        hs2 = hs.clone()
        hs2[:, 1] += 1.0
        assert not torch.allclose(qim(hs2, pos, tgt)[0][:, 0], new_tgt[:, 0])


def test_box_descriptor_averages_the_samples_inside_each_box():
    descriptor = BoxDescriptor(d_model=4, grid=3)
    # an identity MLP read-out: the first layer passes the (non-negative) mean through, the last copies it
    with torch.no_grad():
        for layer in descriptor.mlp.layers:
            layer.weight.copy_(torch.eye(4))
            layer.bias.zero_()
    fmap = torch.zeros(1, 4, 20, 40)
    fmap[0, 0, 0:10, 0:20] = 1.0  # channel 0 lights the top-left quadrant
    fmap[0, 1] = torch.linspace(0, 1, 40)  # channel 1 ramps left to right
    boxes = torch.tensor([[[0.25, 0.25, 0.2, 0.2], [0.75, 0.75, 0.2, 0.2], [0.25, 0.25, 0.5, 0.5]]])
    with torch.no_grad():
        out = descriptor(fmap, boxes)
    assert out.shape == (1, 3, 4)
    assert out[0, 0, 0] == pytest.approx(1.0) and out[0, 1, 0] == pytest.approx(0.0)
    assert out[0, 2, 0] == pytest.approx(1.0)  # samples stay in the central 60 % of the box
    assert out[0, 0, 1] < 0.3 < 0.7 < out[0, 1, 1]  # left box sees the low end of the ramp
    assert torch.equal(out[..., 2:], torch.zeros(1, 3, 2))


def test_pool_boxes_variance_is_the_variance_of_the_samples():
    from model.network.heads import box_offsets, pool_boxes

    generator = torch.Generator().manual_seed(0)
    fmap = torch.randn(2, 3, 16, 24, generator=generator)
    boxes = torch.tensor([[0.3, 0.4, 0.3, 0.5], [0.7, 0.6, 0.2, 0.2]]).expand(2, 2, 4)
    offsets = box_offsets(3)
    pooled = pool_boxes(fmap, boxes, offsets, variance=True)  # [B, Q, 2 * 3]
    assert pooled.shape == (2, 2, 6)
    torch.testing.assert_close(pooled[..., :3], pool_boxes(fmap, boxes, offsets))
    for q in range(2):  # the 9 samples one by one, each a 1 x 1 "box" at its point
        cx, cy, w, h = boxes[0, q].tolist()
        points = torch.tensor([[[cx + w * ox, cy + h * oy, 1e-6, 1e-6] for oy in offsets for ox in offsets]])
        samples = pool_boxes(fmap, points.expand(2, 9, 4), torch.zeros(1))  # [B, 9, 3]
        torch.testing.assert_close(pooled[:, q, 3:], samples.var(1, unbiased=False), atol=1e-5, rtol=1e-4)
    flat = pool_boxes(torch.ones(1, 3, 16, 24) * 0.7, boxes[:1], offsets, variance=True)
    torch.testing.assert_close(flat, torch.tensor([0.7, 0.7, 0.7, 0.0, 0.0, 0.0]).expand(1, 2, 6))


@pytest.mark.parametrize("source", ["fused", "image"])
def test_box_descriptor_starts_as_the_paper_refer_head_and_then_learns(tiny_cfg, source):
    """With ``heads.refer_box_grid`` (sampling the fused map or the frame's pixels) the model's outputs at
    initialisation are those of the same weights without it (the descriptor's last layer is zero), and the
    refer loss reaches the descriptor."""
    from model.network.echotrack import TrackQueries, build_echotrack

    torch.manual_seed(0)
    paper = build_echotrack(tiny_cfg).eval()
    boxed = build_echotrack(tiny_cfg.replace(**{"heads.refer_box_grid": 2, "heads.refer_box_source": source})).eval()
    assert boxed.needs_image == (source == "image") and not paper.needs_image
    missing, unexpected = boxed.load_state_dict(paper.state_dict(), strict=False)
    assert unexpected == [] and missing and all(k.startswith("box_descriptor.") for k in missing)
    audio, mask = paper.encode_query(torch.randn(1, 8000) * 0.1, None)
    image = torch.randn(1, 3, tiny_cfg.input.image_height, tiny_cfg.input.image_width)
    features = paper.encode_frame(image)
    tracks = TrackQueries.empty(1, tiny_cfg.transformer.d_model)
    with torch.no_grad():
        want = paper(features, audio, mask, tracks)
        got = boxed(features, audio, mask, tracks, image)
    assert torch.equal(got.pred_boxes, want.pred_boxes)
    assert torch.allclose(got.refer_logits, want.refer_logits, atol=1e-5, rtol=0)  # Norm(Norm(x)) = Norm(x)
    if source == "image":
        assert boxed.box_descriptor.mlp.layers[0].in_features == 6  # mean and variance of R, G, B
        with pytest.raises(ValueError, match="refer_box_source"):
            boxed(features, audio, mask, tracks)  # the frame is needed
    boxed.train()
    boxed(features, audio, mask, tracks, image).refer_logits.sum().backward()
    last = boxed.box_descriptor.mlp.layers[-1]
    assert last.weight.grad is not None and last.weight.grad.abs().sum() > 0
    assert boxed.box_descriptor.mlp.layers[0].weight.grad.abs().sum() == 0  # behind the zero layer, first step


def test_motion_descriptor_sees_how_track_boxes_moved(tiny_cfg):
    """``heads.refer_motion``: zero at initialisation (the paper's refer logits), each track's box shift and
    scale change since the last frame (zero for detect queries), and the refer loss reaches it."""
    from model.network.echotrack import TrackQueries, build_echotrack
    from model.network.heads import MotionDescriptor

    descriptor = MotionDescriptor(8)
    torch.nn.init.normal_(descriptor.mlp.layers[-1].weight)
    boxes = torch.tensor([[[0.52, 0.5, 0.1, 0.2], [0.3, 0.3, 0.2, 0.2], [0.7, 0.7, 0.1, 0.1]]])
    before = torch.tensor([[[0.5, 0.5, 0.1, 0.2], [0.3, 0.3, 0.2, 0.2]]])  # the first track moved right
    still = before.clone()
    still[0, 0, 0] = 0.52  # now neither moved
    with torch.no_grad():
        out = descriptor(boxes, before)
        unmoved = descriptor(boxes, still)
    assert out.shape == (1, 3, 8)
    assert torch.equal(out[0, 1], unmoved[0, 1]) and torch.allclose(unmoved[0, 0], unmoved[0, 1])  # both still
    assert not torch.allclose(out[0, 0], unmoved[0, 0])  # the move is seen
    with torch.no_grad():
        assert torch.allclose(out[0, 2], descriptor.mlp(torch.zeros(5)))  # a detect query has no past
    torch.manual_seed(0)
    paper = build_echotrack(tiny_cfg).eval()
    moving = build_echotrack(tiny_cfg.replace(**{"heads.refer_motion": True})).eval()
    missing, unexpected = moving.load_state_dict(paper.state_dict(), strict=False)
    assert unexpected == [] and missing and all(k.startswith("motion_descriptor.") for k in missing)
    audio, mask = paper.encode_query(torch.randn(1, 8000) * 0.1, None)
    features = paper.encode_frame(torch.randn(1, 3, tiny_cfg.input.image_height, tiny_cfg.input.image_width))
    d = tiny_cfg.transformer.d_model
    tracks = TrackQueries(torch.randn(1, 2, d), torch.randn(1, 2, d), torch.randn(1, 2, d), before)
    with torch.no_grad():
        want = paper(features, audio, mask, tracks)
        got = moving(features, audio, mask, tracks)
    assert torch.equal(got.pred_boxes, want.pred_boxes)
    assert torch.allclose(got.refer_logits, want.refer_logits, atol=1e-5, rtol=0)
    moving.train()
    moving(features, audio, mask, tracks).refer_logits.sum().backward()
    assert moving.motion_descriptor.mlp.layers[-1].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="heads.refer_motion"):
        tiny_cfg.replace(**{"heads.refer_motion": 1})


def test_lateral_motion_is_the_sideways_shift_that_perspective_does_not_explain(tiny_cfg):
    """``heads.refer_motion_lateral``: an object that keeps its road offset drifts from the image centre as it
    grows, and that drift gives no lateral signal; the same growth with a sideways move does. The lateral
    weights start at zero, so a descriptor trained without them loads and starts unchanged."""
    from model.network.echotrack import build_echotrack
    from model.network.heads import MotionDescriptor

    torch.manual_seed(0)
    plain, lateral = MotionDescriptor(8), MotionDescriptor(8, lateral=True)
    torch.nn.init.normal_(plain.mlp.layers[-1].weight)
    missing, unexpected = lateral.load_state_dict(plain.state_dict(), strict=False)
    assert missing == ["lateral_weight"] and unexpected == []
    before = torch.tensor([[[0.7, 0.6, 0.1, 0.2], [0.3, 0.6, 0.1, 0.2]]])
    # both grow by 10 %: the first keeps its road offset (0.2 right of centre -> 0.22), the second turns
    boxes = torch.tensor([[[0.72, 0.6, 0.11, 0.22], [0.33, 0.6, 0.11, 0.22], [0.5, 0.5, 0.1, 0.1]]])
    with torch.no_grad():
        assert torch.equal(lateral(boxes, before), plain(boxes, before))  # zero lateral weights
        lateral.lateral_weight.normal_()
        out, want = lateral(boxes, before), plain(boxes, before)
    assert torch.allclose(out[0, 0], want[0, 0], atol=1e-5)  # perspective drift: no lateral signal
    assert not torch.allclose(out[0, 1], want[0, 1], atol=1e-3)  # the sideways move is seen
    assert torch.equal(out[0, 2], want[0, 2])  # a detect query has no past
    moving = build_echotrack(tiny_cfg.replace(**{"heads.refer_motion": True, "heads.refer_motion_lateral": True}))
    assert moving.motion_descriptor.lateral_weight is not None
    with pytest.raises(ValueError, match="heads.refer_motion_lateral"):
        tiny_cfg.replace(**{"heads.refer_motion_lateral": True})  # needs refer_motion
    with pytest.raises(ValueError, match="heads.refer_motion_lateral"):
        tiny_cfg.replace(**{"heads.refer_motion": True, "heads.refer_motion_lateral": 1})


def test_refer_box_grid_is_validated(tiny_cfg):
    for bad in (-1, 9, 2.5, True):
        with pytest.raises(ValueError, match="heads.refer_box_grid"):
            tiny_cfg.replace(**{"heads.refer_box_grid": bad})
    with pytest.raises(ValueError, match="heads.refer_box_source"):
        tiny_cfg.replace(**{"heads.refer_box_source": "pixels"})
    assert not tiny_cfg.replace(**{"heads.refer_box_source": "image"}).heads.needs_image  # grid 0: no descriptor
    assert tiny_cfg.replace(**{"heads.refer_box_grid": 3, "heads.refer_box_source": "image"}).heads.needs_image
