"""``transformer.fine_level``: the decoder's gated stride-4 level (model/network/deformable_transformer.py,
``DeformableDecoderLayer``; model/network/echotrack.py, ``encode_frame`` / ``fine_map``).

A model with the level, started from the weights of one without it (``echotrack train --init-from``),
computes exactly that model's outputs (the gate starts at zero), while the gate itself gets a gradient,
so that fine-tuning can open it; once open, the stride-4 map changes the outputs.
"""

from __future__ import annotations

import pytest
import torch

from model.network.echotrack import TrackQueries, build_echotrack
from model.training.train import _load_init, build_optimizer, is_fine_level_parameter


@pytest.fixture
def pair(tiny_cfg, tmp_path):
    """A tiny model without the level, saved as a run's model.pt, and a model with it initialised from it
    the way ``train --init-from`` does."""
    base = build_echotrack(tiny_cfg).eval()
    source = tmp_path / "model.pt"
    torch.save({"config": tiny_cfg.to_dict(), "model": base.state_dict()}, source)
    cfg = tiny_cfg.replace(**{"transformer.fine_level": True})
    fine = build_echotrack(cfg).eval()
    with pytest.warns(UserWarning, match="transformer.fine_level"):
        _load_init(fine, None, source, (), verbose=False, cfg=cfg)
    return base, fine, cfg


def _inputs(cfg):
    generator = torch.Generator().manual_seed(1)
    image = torch.randn(1, 3, cfg.input.image_height, cfg.input.image_width, generator=generator)
    wave = 0.1 * torch.randn(1, 8000, generator=generator)
    d = cfg.transformer.d_model
    tracks = TrackQueries(*(torch.randn(1, 3, d, generator=generator) for _ in range(3)),
                          0.2 + 0.6 * torch.rand(1, 3, 4, generator=generator))
    return image, wave, tracks


def _run(model, image, wave, tracks):
    audio, mask = model.encode_query(wave, None)
    return model(model.encode_frame(image), audio, mask, tracks)


def test_encode_frame_adds_a_stride_4_map_after_the_encoder_levels(pair):
    base, fine, cfg = pair
    image, _, _ = _inputs(cfg)
    levels = base.encode_frame(image)
    features = fine.encode_frame(image)
    assert len(features) == cfg.transformer.num_feature_levels + 1
    for a, b in zip(levels, features):
        assert torch.equal(a, b)  # the encoder's levels are the ones of the model without the level
    h, w = cfg.input.image_height, cfg.input.image_width
    assert fine.fine_map(features).shape == (1, cfg.transformer.d_model, h // 4, w // 4)
    assert base.fine_map(levels) is None
    assert fine.flatten_frame(features)[1] == base.flatten_frame(levels)[1]  # the encoder's tokens only


def test_warm_started_outputs_equal_the_source_model_and_the_gate_learns(pair):
    base, fine, cfg = pair
    image, wave, tracks = _inputs(cfg)
    with torch.no_grad():
        want = _run(base, image, wave, tracks)
    got = _run(fine, image, wave, tracks)
    for name in ("pred_logits", "pred_boxes", "refer_logits", "hs"):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=0, atol=0)
    (got.pred_boxes.sum() + got.pred_logits.sum()).backward()
    layers = fine.transformer.decoder.layers
    assert all(layer.fine_gate.grad.abs().max() > 0 for layer in layers)  # the closed gate gets a gradient
    with torch.no_grad():
        for layer in layers:
            layer.fine_gate.fill_(1.0)
        opened = _run(fine, image, wave, tracks)
    assert (opened.hs - want.hs).abs().max() > 1e-3  # an open gate reads the stride-4 map


def test_decode_names_a_missing_or_unexpected_stride_4_map(pair):
    base, fine, cfg = pair
    image, wave, tracks = _inputs(cfg)
    with torch.no_grad():
        audio, mask = fine.encode_query(wave, None)
        features = fine.encode_frame(image)
        visual, shapes = fine.flatten_frame(features)
        fused_visual, fused_audio = fine.fuse(visual, audio, mask)
        with pytest.raises(ValueError, match="fine_level"):
            fine.decode(fused_visual, fused_audio, mask, tracks, shapes)
        with pytest.raises(ValueError, match="no stride-4 level"):
            base.decode(fused_visual, fused_audio, mask, tracks, shapes, None, fine.fine_map(features))
        with pytest.raises(ValueError, match="stride-4 map"):
            fine.fine_map(features[:-1])


def test_the_config_field_takes_only_a_boolean(tiny_cfg):
    with pytest.raises(ValueError, match="transformer.fine_level"):
        tiny_cfg.replace(**{"transformer.fine_level": 1})
    assert not tiny_cfg.transformer.fine_level  # off in the presets: the paper's decoder


def test_a_gate_that_starts_open_reads_the_map_from_the_first_step(tiny_cfg, tmp_path):
    """``transformer.fine_gate_init``: the gates of a level that ``--init-from`` adds start at that value
    (every channel, every layer), so the warm-started model no longer equals its source; 0 keeps it equal."""
    base = build_echotrack(tiny_cfg).eval()
    source = tmp_path / "model.pt"
    torch.save({"config": tiny_cfg.to_dict(), "model": base.state_dict()}, source)
    cfg = tiny_cfg.replace(**{"transformer.fine_level": True, "transformer.fine_gate_init": 0.25})
    opened = build_echotrack(cfg).eval()
    with pytest.warns(UserWarning, match="transformer.fine_level") as warned:
        _load_init(opened, None, source, (), verbose=False, cfg=cfg)
    assert "fine_gate_init" not in str(warned[0].message)  # an initial value, not an architecture field
    gates = torch.stack([layer.fine_gate.detach() for layer in opened.transformer.decoder.layers])
    assert gates.shape == (cfg.transformer.dec_layers, cfg.transformer.d_model)
    assert torch.equal(gates, torch.full_like(gates, 0.25))  # the loaded weights did not reset the new gates
    image, wave, tracks = _inputs(cfg)
    with torch.no_grad():
        want, got = _run(base, image, wave, tracks), _run(opened, image, wave, tracks)
    assert (got.hs - want.hs).abs().max() > 1e-3
    for bad in (-0.1, 1.5, True, "0.1"):
        with pytest.raises(ValueError, match="transformer.fine_gate_init"):
            cfg.replace(**{"transformer.fine_gate_init": bad})
    with pytest.raises(ValueError, match="fine_level is false"):
        tiny_cfg.replace(**{"transformer.fine_gate_init": 0.1})


def test_the_level_parameters_get_their_own_learning_rate(pair):
    """``train.fine_level_lr_multiplier`` applies to exactly the parameters that the model without the level
    lacks (the ones ``--init-from`` leaves fresh)."""
    base, fine, cfg = pair
    new = set(fine.state_dict()) - set(base.state_dict())
    assert new and {name for name, _ in fine.named_parameters() if is_fine_level_parameter(name)} == new
    cfg = cfg.replace(**{"train.fine_level_lr_multiplier": 10.0})
    optimizer = build_optimizer(fine, cfg)
    by_id = {id(p): name for name, p in fine.named_parameters()}
    fine_groups = [g for g in optimizer.param_groups if any(by_id[id(p)] in new for p in g["params"])]
    assert len(fine_groups) == 1 and {by_id[id(p)] for p in fine_groups[0]["params"]} == new
    assert fine_groups[0]["lr"] == pytest.approx(10 * cfg.train.lr)
    assert len(build_optimizer(base, cfg).param_groups) == 2  # rest and backbone: no empty group
    with pytest.raises(ValueError, match="fine_level_lr_multiplier"):
        cfg.replace(**{"train.fine_level_lr_multiplier": 0})
