import math

import numpy as np
import pytest
import torch

from model.network.fusion import masked_mean
from model.network.heads import ACTLReferHead, LinearReferHead, build_heads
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
