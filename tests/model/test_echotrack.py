import json

import pytest
import torch

from echotrack.cli import main
from model.network.echotrack import TrackQueries, build_echotrack, parameter_counts
from model.training.clip import clip_loss
from model.training.losses import build_criterion


def _query(seconds=0.5, batch=1):
    samples = int(16000 * seconds)
    return torch.randn(batch, samples) * 0.1, torch.zeros(batch, samples, dtype=torch.bool)


def test_frame_shapes_and_track_carry(tiny_cfg):
    model = build_echotrack(tiny_cfg).eval()
    d, q, layers = tiny_cfg.transformer.d_model, tiny_cfg.transformer.num_queries, tiny_cfg.transformer.dec_layers
    audio, audio_mask = model.encode_query(*_query(batch=2))
    features = model.encode_frame(torch.randn(2, 3, tiny_cfg.input.image_height, tiny_cfg.input.image_width))
    assert len(features) == tiny_cfg.transformer.num_feature_levels
    out = model(features, audio, audio_mask, TrackQueries.empty(2, d))
    assert out.pred_logits.shape == (layers, 2, q, 1)
    assert out.pred_boxes.shape == (layers, 2, q, 4)
    assert out.refer_logits.shape == (layers, 2, q)
    assert out.hs.shape == (2, q, d) and out.num_track_queries == 0
    assert ((out.pred_boxes > 0) & (out.pred_boxes < 1)).all()
    tracks = out.carry(torch.tensor([4, 1, 6]))
    assert len(tracks) == 3 and torch.equal(tracks.boxes_cxcywh, out.pred_boxes[-1][:, [4, 1, 6]])
    out2 = model(features, audio, audio_mask, tracks)
    assert out2.pred_logits.shape == (layers, 2, q + 3, 1) and out2.num_track_queries == 3


def test_gradients_reach_every_trainable_parameter_and_no_frozen_one(tiny_cfg, make_targets):
    cfg = tiny_cfg.replace(**{"loss.refer_weight": 2.0})
    model = build_echotrack(cfg).train()
    criterion = build_criterion(cfg)
    images = torch.rand(2, 3, cfg.input.image_height, cfg.input.image_width)
    targets = [make_targets([[0.3, 0.4, 0.2, 0.3], [0.7, 0.6, 0.1, 0.2]], [1, 2], [True, False])] * 2
    query = _query()
    # Deformable DETR zero-initialises the sampling offsets, attention weights and the last box layer,
    # which blocks some gradients on the very first step only: take one step, then check.
    optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    for _ in range(2):
        optimizer.zero_grad()
        clip_loss(model, criterion, images, query, targets)["loss"].backward()
        optimizer.step()
    frozen = {n for n, p in model.named_parameters() if not p.requires_grad}
    assert frozen == set(), "a from-scratch model trains everything, the ResNet stem included"
    missing = [n for n, p in model.named_parameters()
               if p.requires_grad and (p.grad is None or not p.grad.abs().sum() > 0)]
    assert missing == []
    assert all(p.grad is None for n, p in model.named_parameters() if n in frozen)


@pytest.mark.parametrize(
    "override",
    [
        {"fusion.kind": "xattn", "fusion.use_frequency": False, "fusion.use_g_a2v": False,
         "fusion.use_g_v2a": False, "heads.refer_head": "linear"},
        {"fusion.kind": "bixatt", "fusion.use_frequency": False},
        {"fusion.kind": "none", "fusion.use_frequency": False, "fusion.use_g_a2v": False, "fusion.use_g_v2a": False},
        {"query_encoder.kind": "text", "query_encoder.vocab_size": 259},
    ],
)
def test_ablation_and_text_variants_build_and_run(tiny_cfg, override, make_targets):
    cfg = tiny_cfg.replace(**override)
    model = build_echotrack(cfg)
    if cfg.query_encoder.kind == "text":
        query = model.query_encoder.tokenize(["the red cars on the left"])
    else:
        query = _query()
    images = torch.rand(2, 3, cfg.input.image_height, cfg.input.image_width)
    targets = [make_targets([[0.5, 0.5, 0.2, 0.2]], [3], [True])] * 2
    losses = clip_loss(model, build_criterion(cfg), images, query, targets)
    assert torch.isfinite(losses["loss"])
    losses["loss"].backward()


def test_learning_signal_on_a_fixed_clip(tiny_cfg, make_targets):
    """200 AdamW steps on one 2-frame clip bring the loss below half its start (matcher + criterion wired)."""
    torch.manual_seed(0)
    cfg = tiny_cfg
    model = build_echotrack(cfg).train()
    criterion = build_criterion(cfg)
    images = torch.rand(2, 3, cfg.input.image_height, cfg.input.image_width)
    query = _query(0.3)
    targets = [
        make_targets([[0.3, 0.4, 0.2, 0.3], [0.7, 0.6, 0.15, 0.2]], [1, 2], [True, False]),
        make_targets([[0.32, 0.4, 0.2, 0.3], [0.68, 0.62, 0.15, 0.2], [0.5, 0.2, 0.1, 0.1]], [1, 2, 5],
                     [True, False, True]),
    ]
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    history = []
    for _ in range(200):
        loss = clip_loss(model, criterion, images, query, targets)["loss"]
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
        optimizer.step()
        history.append(loss.item())
    start, end = history[0], sum(history[-10:]) / 10
    assert end < 0.5 * start, (start, end)


def test_parameter_counts_and_info_command(tiny_cfg, capsys):
    counts = parameter_counts(build_echotrack(tiny_cfg))
    parts = ["backbone", "audio_encoder", "fusion", "transformer", "heads"]
    assert sum(counts[p] for p in parts) == counts["total"] > 0
    assert main(["info", "--config", "tiny"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["total"] == counts["total"] and report["config"] == "tiny"
