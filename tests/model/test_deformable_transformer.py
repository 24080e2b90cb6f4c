"""Deformable DETR encoder/decoder: the sampling core against a brute-force bilinear reference, closed
forms of the attention module, the refinement contract with the detection head, and query isolation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from echotrack.config import load_config
from model.network.deformable_transformer import (
    MLP,
    DeformableDecoder,
    DeformableDecoderLayer,
    DeformableEncoder,
    MSDeformAttn,
    build_deformable_transformer,
    inverse_sigmoid,
    ms_deform_attn_core,
)
from model.network.position_encoding import PositionEmbeddingSine, build_position_encoding

D, HEADS, POINTS = 32, 2, 2
SHAPES_2 = [(8, 12), (4, 6)]
SHAPES_4 = [(8, 12), (4, 6), (2, 3), (1, 2)]


def _num_tokens(shapes):
    return sum(h * w for h, w in shapes)


def _brute_force_core(value, shapes, locations, weights):
    """Bilinear sampling by hand: pixel coordinate = loc * size - 0.5, zeros outside the map."""
    B, _, nH, dh = value.shape
    _, Q, _, nL, nP, _ = locations.shape
    starts = np.cumsum([0] + [h * w for h, w in shapes])
    out = np.zeros((B, Q, nH, dh))
    for b in range(B):
        for q in range(Q):
            for m in range(nH):
                for lvl, (h, w) in enumerate(shapes):
                    for p in range(nP):
                        x = locations[b, q, m, lvl, p, 0] * w - 0.5
                        y = locations[b, q, m, lvl, p, 1] * h - 0.5
                        x0, y0 = math.floor(x), math.floor(y)
                        sample = np.zeros(dh)
                        for yi, xi in ((y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)):
                            if 0 <= xi < w and 0 <= yi < h:
                                corner_weight = (1 - abs(x - xi)) * (1 - abs(y - yi))
                                sample += corner_weight * value[b, starts[lvl] + yi * w + xi, m]
                        out[b, q, m] += weights[b, q, m, lvl, p] * sample
    return out.reshape(B, Q, nH * dh)


@pytest.mark.parametrize("shapes", [SHAPES_2, SHAPES_4])
def test_core_matches_brute_force_bilinear(shapes):
    g = torch.Generator().manual_seed(0)
    B, Q, nH, dh, nP = 2, 5, HEADS, 4, POINTS
    value = torch.randn(B, _num_tokens(shapes), nH, dh, generator=g, dtype=torch.float64)
    # include locations outside [0, 1] to exercise the zero padding
    locations = torch.rand(B, Q, nH, len(shapes), nP, 2, generator=g, dtype=torch.float64) * 1.3 - 0.15
    weights = torch.rand(B, Q, nH, len(shapes), nP, generator=g, dtype=torch.float64)

    # the core reads the sampling layout: heads and points before queries, grid_sample's [-1, 1] coordinates
    got = ms_deform_attn_core(value.permute(0, 2, 3, 1), shapes, (2 * locations - 1).permute(0, 2, 3, 4, 1, 5),
                              weights.permute(0, 2, 3, 4, 1))
    expected = _brute_force_core(value.numpy(), shapes, locations.numpy(), weights.numpy())
    assert got.shape == (B, Q, nH * dh)
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-5)


@pytest.mark.parametrize("coords", [2, 4])
def test_msdeformattn_is_eq3_with_random_offsets(coords):
    """The module (offset scale folded into the projection, sampling layout) equals Zhu et al.'s Eq. 3
    written out: locations ``ref + offset / (W_l, H_l)`` (or ``ref_xy + offset / nP * ref_wh / 2``),
    softmax weights, bilinear sampling by hand."""
    g = torch.Generator().manual_seed(1)
    shapes, nH, nP = SHAPES_4, HEADS, POINTS
    attn = MSDeformAttn(D, len(shapes), nH, nP).double()
    with torch.no_grad():
        attn.sampling_offsets.weight.normal_(std=0.5, generator=g)
        attn.attention_weights.weight.normal_(generator=g)
    B, Q, S = 2, 6, _num_tokens(shapes)
    query = torch.randn(B, Q, D, generator=g, dtype=torch.float64)
    x = torch.randn(B, S, D, generator=g, dtype=torch.float64)
    ref = torch.rand(B, Q, len(shapes), coords, generator=g, dtype=torch.float64)
    got = attn(query, ref, x, shapes)

    with torch.no_grad():
        offsets = attn.sampling_offsets(query).view(B, Q, nH, len(shapes), nP, 2)
        weights = attn.attention_weights(query).view(B, Q, nH, -1).softmax(-1).view(B, Q, nH, len(shapes), nP)
        r = ref[:, :, None, :, None, :]
        if coords == 2:
            size = torch.tensor([[w, h] for h, w in shapes], dtype=torch.float64)[None, None, None, :, None]
            locations = r + offsets / size
        else:
            locations = r[..., :2] + offsets / nP * r[..., 2:] * 0.5
        value = attn.value_proj(x).view(B, S, nH, D // nH)
        sampled = _brute_force_core(value.numpy(), shapes, locations.numpy(), weights.numpy())
        expected = attn.output_proj(torch.from_numpy(sampled))
    torch.testing.assert_close(got, expected, atol=1e-9, rtol=1e-9)


def test_msdeformattn_zero_offsets_read_the_reference_pixel():
    torch.manual_seed(0)
    shapes = [(4, 6)]
    attn = MSDeformAttn(D, n_levels=1, n_heads=HEADS, n_points=POINTS)
    with torch.no_grad():
        attn.sampling_offsets.weight.zero_()
        attn.sampling_offsets.bias.zero_()
        attn.attention_weights.weight.normal_()  # non-uniform weights; they still sum to 1 per head
        attn.output_proj.bias.normal_()
    B, Q = 2, 7
    x = torch.randn(B, _num_tokens(shapes), D)
    rows, cols = torch.randint(0, 4, (B, Q)), torch.randint(0, 6, (B, Q))
    centres = torch.stack(((cols + 0.5) / 6, (rows + 0.5) / 4), -1)  # [B, Q, 2] pixel centres
    query = torch.randn(B, Q, D)

    out = attn(query, centres[:, :, None], x, shapes)
    picked = torch.gather(x, 1, (rows * 6 + cols)[..., None].expand(-1, -1, D))  # [B, Q, D]
    expected = attn.output_proj(attn.value_proj(picked))
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)

    # 4-d references with zero size ignore any offsets: loc = centre + offset / nP * 0 * 0.5
    with torch.no_grad():
        attn.sampling_offsets.weight.normal_()
    boxes = torch.cat((centres, torch.zeros_like(centres)), -1)[:, :, None]  # [B, Q, 1, 4]
    torch.testing.assert_close(attn(query, boxes, x, shapes), expected, atol=1e-5, rtol=1e-5)

    # masking the sampled pixel leaves only the output bias
    mask = torch.zeros(B, _num_tokens(shapes), dtype=torch.bool)
    mask[0, rows[0, 0] * 6 + cols[0, 0]] = True
    masked = attn(query, boxes, x, shapes, mask)
    torch.testing.assert_close(masked[0, 0], attn.output_proj.bias, atol=1e-5, rtol=1e-5)


def test_msdeformattn_initial_offsets_form_the_grid():
    attn = MSDeformAttn(D, n_levels=2, n_heads=4, n_points=3)
    grid = attn.sampling_offsets.bias.view(4, 2, 3, 2)
    # head 0 points along +x, head 1 along +y, head 2 along -x, head 3 along -y, at distances 1..nP
    directions = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    expected = directions[:, None, None, :] * torch.arange(1.0, 4.0).view(1, 1, 3, 1)
    torch.testing.assert_close(grid, expected.expand(4, 2, 3, 2), atol=1e-6, rtol=0)


def test_encoder_reference_points_are_pixel_centres():
    refs = DeformableEncoder.get_reference_points(SHAPES_2, None, "cpu")
    assert refs.shape == (1, _num_tokens(SHAPES_2), 2, 2)
    # token (i=2, j=5) of level 1 (4 x 6) sits after the 96 tokens of level 0
    torch.testing.assert_close(refs[0, 96 + 2 * 6 + 5, 1], torch.tensor([5.5 / 6, 2.5 / 4]))
    torch.testing.assert_close(refs[0, 3 * 12 + 7, 0], torch.tensor([7.5 / 12, 3.5 / 8]))


def _tiny_transformer(zero_last_layer: bool = False):
    cfg = load_config("tiny")
    L = cfg.transformer.dec_layers
    bbox_embed = nn.ModuleList(MLP(D, D, 4, 3) for _ in range(L))
    if zero_last_layer:
        for mlp in bbox_embed:
            nn.init.zeros_(mlp.layers[-1].weight)
            nn.init.zeros_(mlp.layers[-1].bias)
    return build_deformable_transformer(cfg, bbox_embed), bbox_embed


def _inputs(B=2, Q=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    features = [torch.randn(B, D, h, w, generator=g) for h, w in SHAPES_4]
    pos = [torch.randn(B, D, h, w, generator=g) for h, w in SHAPES_4]
    tgt = torch.randn(B, Q, D, generator=g)
    query_pos = torch.randn(B, Q, D, generator=g)
    refs = torch.rand(B, Q, 4, generator=g) * 0.6 + 0.2
    return features, pos, tgt, query_pos, refs


def test_encoder_decoder_shapes_and_every_parameter_gets_a_gradient():
    torch.manual_seed(0)
    transformer, bbox_embed = _tiny_transformer()
    # at initialisation the offset and attention-weight matrices are zero, so the query (and with it the
    # position and level embeddings of the encoder) has no gradient yet; move them as one step would
    with torch.no_grad():
        for m in transformer.modules():
            if isinstance(m, MSDeformAttn):
                m.sampling_offsets.weight.normal_(std=0.01)
                m.attention_weights.weight.normal_(std=0.01)
    features, pos, tgt, query_pos, refs = _inputs()
    refs.requires_grad_(True)
    src, pos_flat, shapes = transformer.flatten(features, pos)
    assert src.shape == pos_flat.shape == (2, _num_tokens(SHAPES_4), D) and shapes == SHAPES_4
    memory = transformer.encode(src, pos_flat, shapes)
    assert memory.shape == src.shape
    hs, inter_refs = transformer.decode(tgt, refs, query_pos, memory, shapes)
    assert hs.shape == (2, 2, 5, D) and inter_refs.shape == (2, 2, 5, 4)

    # the detection head's boxes, as documented in DeformableDecoder.forward
    boxes = torch.stack([(bbox_embed[l](hs[l]) + inverse_sigmoid(inter_refs[l])).sigmoid() for l in range(2)])
    (hs.square().mean() + boxes.sum()).backward()
    for name, p in transformer.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    # the first layer's references are not detached
    assert refs.grad is not None and refs.grad.abs().sum() > 0


def test_returned_references_are_the_ones_each_layer_refines():
    torch.manual_seed(0)
    transformer, bbox_embed = _tiny_transformer()
    features, pos, tgt, query_pos, refs = _inputs()
    src, pos_flat, shapes = transformer.flatten(features, pos)
    memory = transformer.encode(src, pos_flat, shapes)
    hs, inter_refs = transformer.decode(tgt, refs, query_pos, memory, shapes)
    torch.testing.assert_close(inter_refs[0], refs)
    boxes_0 = (bbox_embed[0](hs[0]) + inverse_sigmoid(inter_refs[0])).sigmoid()
    torch.testing.assert_close(inter_refs[1], boxes_0)
    assert not torch.allclose(inter_refs[1], refs, atol=1e-3)  # the refinement did move the boxes


def test_zero_initialised_bbox_embed_keeps_the_references():
    torch.manual_seed(0)
    transformer, _ = _tiny_transformer(zero_last_layer=True)
    features, pos, tgt, query_pos, refs = _inputs()
    src, pos_flat, shapes = transformer.flatten(features, pos)
    memory = transformer.encode(src, pos_flat, shapes)
    _, inter_refs = transformer.decode(tgt, refs, query_pos, memory, shapes)
    for l in range(inter_refs.shape[0]):
        torch.testing.assert_close(inter_refs[l], refs, atol=1e-6, rtol=0)


def _decoder(num_layers=2):
    layer = DeformableDecoderLayer(D, 64, 0.0, len(SHAPES_2), HEADS, POINTS)
    bbox_embed = nn.ModuleList(MLP(D, D, 4, 3) for _ in range(num_layers))
    return DeformableDecoder(layer, num_layers, bbox_embed).eval()


def _decoder_inputs(Q, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    memory = torch.randn(B, _num_tokens(SHAPES_2), D, generator=g)
    tgt = torch.randn(B, Q, D, generator=g)
    query_pos = torch.randn(B, Q, D, generator=g)
    refs = torch.rand(B, Q, 4, generator=g) * 0.6 + 0.2
    return tgt, refs, memory, query_pos


def test_varying_number_of_queries_with_isolated_queries():
    torch.manual_seed(0)
    decoder = _decoder()
    tgt, refs, memory, query_pos = _decoder_inputs(Q=11)
    hs_11, refs_11 = decoder(tgt, refs, memory, SHAPES_2, query_pos,
                             self_attn_mask=~torch.eye(11, dtype=torch.bool))
    hs_3, refs_3 = decoder(tgt[:, :3], refs[:, :3], memory, SHAPES_2, query_pos[:, :3],
                           self_attn_mask=~torch.eye(3, dtype=torch.bool))
    assert hs_11.shape == (2, 2, 11, D) and hs_3.shape == (2, 2, 3, D) and refs_3.shape == (2, 2, 3, 4)
    # without interaction, the first 3 of 11 queries decode as if alone
    torch.testing.assert_close(hs_3, hs_11[:, :, :3], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(refs_3, refs_11[:, :, :3], atol=1e-5, rtol=1e-5)


def test_self_attn_mask_blocks_cross_query_influence():
    torch.manual_seed(0)
    decoder = _decoder()
    Q = 6
    tgt, refs, memory, query_pos = _decoder_inputs(Q)
    perturbed = tgt.clone()
    perturbed[:, 4] += 3.0 * torch.randn(2, D)
    block_all = ~torch.eye(Q, dtype=torch.bool)

    hs, _ = decoder(tgt, refs, memory, SHAPES_2, query_pos, self_attn_mask=block_all)
    hs_p, _ = decoder(perturbed, refs, memory, SHAPES_2, query_pos, self_attn_mask=block_all)
    others = [0, 1, 2, 3, 5]
    torch.testing.assert_close(hs_p[:, :, others], hs[:, :, others], atol=1e-6, rtol=0)
    assert not torch.allclose(hs_p[:, :, 4], hs[:, :, 4], atol=1e-3)

    # control: without the mask the perturbation reaches the other queries
    hs_free, _ = decoder(tgt, refs, memory, SHAPES_2, query_pos)
    hs_free_p, _ = decoder(perturbed, refs, memory, SHAPES_2, query_pos)
    assert not torch.allclose(hs_free_p[:, :, others], hs_free[:, :, others], atol=1e-4)

    # blocking only key 4 for query 0 in a one-layer decoder isolates 0 from 4 but not from the others
    one_layer = _decoder(num_layers=1)
    mask = torch.zeros(Q, Q, dtype=torch.bool)
    mask[0, 4] = True
    out = one_layer(tgt, refs, memory, SHAPES_2, query_pos, self_attn_mask=mask)[0]
    out_p = one_layer(perturbed, refs, memory, SHAPES_2, query_pos, self_attn_mask=mask)[0]
    torch.testing.assert_close(out_p[:, :, 0], out[:, :, 0], atol=1e-6, rtol=0)
    assert not torch.allclose(out_p[:, :, 1], out[:, :, 1], atol=1e-4)


def test_decoder_without_refinement_accepts_points():
    layer = DeformableDecoderLayer(D, 64, 0.0, len(SHAPES_2), HEADS, POINTS)
    decoder = DeformableDecoder(layer, 2, bbox_embed=None)
    tgt, refs, memory, query_pos = _decoder_inputs(Q=4)
    hs, inter_refs = decoder(tgt, refs[..., :2], memory, SHAPES_2, query_pos)
    assert hs.shape == (2, 2, 4, D)
    torch.testing.assert_close(inter_refs, refs[..., :2].expand(2, -1, -1, -1))
    with pytest.raises(ValueError, match="reference_points"):
        _decoder()(tgt, refs[..., :2], memory, SHAPES_2, query_pos)


def test_bad_inputs_raise_value_errors():
    attn = MSDeformAttn(D, 2, HEADS, POINTS)
    query, x = torch.randn(1, 3, D), torch.randn(1, _num_tokens(SHAPES_2) + 1, D)
    with pytest.raises(ValueError, match="input_flatten"):
        attn(query, torch.rand(1, 3, 2, 2), x, SHAPES_2)
    with pytest.raises(ValueError, match="n_heads"):
        MSDeformAttn(30, 2, 4, 2)
    with pytest.raises(ValueError, match="bbox_embed"):
        layer = DeformableDecoderLayer(D, 64, 0.0, 2, HEADS, POINTS)
        DeformableDecoder(layer, 3, nn.ModuleList([MLP(D, D, 4, 2)]))
    transformer, _ = _tiny_transformer()
    features, pos, *_ = _inputs()
    with pytest.raises(ValueError, match="feature levels"):
        transformer.flatten(features[:2], pos[:2])


def test_inverse_sigmoid_and_mlp():
    x = torch.linspace(0.01, 0.99, 50)
    torch.testing.assert_close(inverse_sigmoid(x).sigmoid(), x)
    assert torch.isfinite(inverse_sigmoid(torch.tensor([0.0, 1.0]))).all()
    mlp = MLP(D, 16, 4, 3)
    assert mlp(torch.randn(2, 5, D)).shape == (2, 5, 4) and len(mlp.layers) == 3


def test_flatten_adds_the_level_embedding():
    transformer, _ = _tiny_transformer()
    features, pos, *_ = _inputs()
    src, pos_flat, _ = transformer.flatten(features, pos)
    # token (i=1, j=2) of level 2 (2 x 3) comes after 96 + 24 tokens
    index = 96 + 24 + 1 * 3 + 2
    torch.testing.assert_close(src[:, index], features[2][:, :, 1, 2])
    torch.testing.assert_close(pos_flat[:, index], pos[2][:, :, 1, 2] + transformer.level_embed[2])


def test_position_embedding_sine_closed_form():
    F_, T = 8, 10000
    module = PositionEmbeddingSine(F_, temperature=T)
    H, W = 4, 6
    pos = module(torch.zeros(2, 3, H, W))
    assert pos.shape == (2, 2 * F_, H, W)
    for i, j in [(0, 0), (2, 5), (3, 1)]:
        y = (i + 0.5) / (H + 1e-6) * 2 * math.pi
        x = (j + 0.5) / (W + 1e-6) * 2 * math.pi
        for k in range(F_):
            trig = math.sin if k % 2 == 0 else math.cos
            freq = T ** (2 * (k // 2) / F_)
            assert pos[1, k, i, j].item() == pytest.approx(trig(y / freq), abs=1e-6)
            assert pos[1, F_ + k, i, j].item() == pytest.approx(trig(x / freq), abs=1e-6)
    raw = PositionEmbeddingSine(F_, normalize=False)(torch.zeros(1, 1, H, W))
    assert raw[0, 0, 2, 3].item() == pytest.approx(math.sin(3.0), abs=1e-6)  # y = i + 1
    assert raw[0, F_ + 1, 2, 3].item() == pytest.approx(math.cos(4.0), abs=1e-6)  # x = j + 1
    with pytest.raises(ValueError, match="num_pos_feats"):
        PositionEmbeddingSine(7)


def test_build_position_encoding_matches_d_model():
    cfg = load_config("tiny")
    pos = build_position_encoding(cfg)(torch.zeros(1, 3, 2, 3))
    assert pos.shape == (1, cfg.transformer.d_model, 2, 3)


class _DecoderGraph(nn.Module):
    """The decoder with its static spatial shapes bound, as the export wraps it."""

    def __init__(self, decoder: DeformableDecoder) -> None:
        super().__init__()
        self.decoder = decoder

    def forward(self, tgt, refs, memory, query_pos, mask):
        return self.decoder(tgt, refs, memory, SHAPES_2, query_pos, self_attn_mask=mask)


@pytest.mark.slow
def test_decoder_exports_to_onnx_with_a_dynamic_number_of_queries(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    torch.manual_seed(0)
    graph = _DecoderGraph(_decoder()).eval()

    def inputs(Q, seed):
        tgt, refs, memory, query_pos = _decoder_inputs(Q, B=1, seed=seed)
        return tgt, refs, memory, query_pos, ~torch.eye(Q, dtype=torch.bool)

    q = torch.export.Dim("Q", min=1, max=512)
    dynamic = {"tgt": {1: q}, "refs": {1: q}, "memory": None, "query_pos": {1: q}, "mask": {0: q, 1: q}}
    program = torch.onnx.export(graph, inputs(5, 0), dynamic_shapes=dynamic, dynamo=True, opset_version=18)
    program.save(str(tmp_path / "decoder.onnx"))
    session = ort.InferenceSession(str(tmp_path / "decoder.onnx"), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    for Q in (3, 11):
        args = inputs(Q, seed=Q)
        with torch.no_grad():
            expected = graph(*args)
        got = session.run(None, {n: a.numpy() for n, a in zip(names, args)})
        for g, e in zip(got, expected):
            np.testing.assert_allclose(g, e.numpy(), atol=1e-4)
