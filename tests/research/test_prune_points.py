"""research/prune_points.py: pruning points that carry no attention leaves the model's output unchanged."""

import pytest
import torch

import prune_points as prune
from echotrack.config import load_config
from model.data.datasets import build_clip_dataset
from model.network.echotrack import TrackQueries, build_echotrack
from model.training.train import query_inputs


def _outputs(model, item):
    with torch.no_grad():
        audio, mask = model.encode_query(*query_inputs(model, item))
        out = model(model.encode_frame(item["images"][:1]), audio, mask, TrackQueries.empty(1, model.d_model))
    return out.pred_logits, out.pred_boxes, out.refer_logits


def test_pruning_unattended_points_keeps_the_output(synth_data):
    cfg = load_config("tiny").replace(**{"transformer.enc_points": 3})
    model = build_echotrack(cfg).eval()
    nH, nL, nP = cfg.transformer.num_heads, cfg.transformer.num_feature_levels, 3
    dropped = torch.tensor([1, 0])  # per head: the point that gets no attention
    with torch.no_grad():
        for layer in model.transformer.encoder.layers:
            attn = layer.self_attn
            attn.sampling_offsets.weight.normal_(std=0.3)  # the points sample different places
            bias = attn.attention_weights.bias.view(nH, nL, nP)
            bias.normal_()
            for h in range(nH):
                bias[h, :, dropped[h]] = -60.0  # softmax weight ~1e-26
    dataset = build_clip_dataset(cfg.replace(**{"train.clip_frames": 1}), str(synth_data), "train")
    state, pruned_cfg, shares = prune.prune_encoder_points(model, cfg, dataset, points=2, frames=3)

    assert pruned_cfg.transformer.enc_points == 2
    assert all(share > 0.999 for share in shares)
    pruned = build_echotrack(pruned_cfg).eval()
    pruned.load_state_dict(state)
    # the kept rows are the original rows of the other points, in order
    kept_bias = state["transformer.encoder.layers.0.self_attn.attention_weights.bias"].view(nH, nL, 2)
    original = model.transformer.encoder.layers[0].self_attn.attention_weights.bias.view(nH, nL, nP)
    for h in range(nH):
        keep = [p for p in range(nP) if p != dropped[h]]
        torch.testing.assert_close(kept_bias[h], original[h][:, keep])
    item = dataset[0]
    for got, want in zip(_outputs(pruned, item), _outputs(model, item)):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_pruning_to_as_many_points_is_refused(synth_data):
    cfg = load_config("tiny")
    dataset = build_clip_dataset(cfg.replace(**{"train.clip_frames": 1}), str(synth_data), "train")
    with pytest.raises(ValueError, match="between 1 and 1"):
        prune.prune_encoder_points(build_echotrack(cfg), cfg, dataset, points=2, frames=1)


def test_the_script_keeps_the_speech_head_of_a_run(synth_data, tmp_path, monkeypatch):
    cfg = load_config("tiny").replace(**{"transformer.enc_points": 3})
    run = tmp_path / "run"
    run.mkdir()
    speech = {"vocab": ["red", "car"], "head": {"weight": torch.ones(2, 32)}}
    torch.save({"model": build_echotrack(cfg).state_dict(), "config": cfg.to_dict(), "epoch": 4,
                "speech": speech}, run / "checkpoint.pt")
    monkeypatch.setattr("sys.argv", ["prune_points.py", "--run", str(run), "--data", str(synth_data),
                                     "--points", "1", "--frames", "2", "--out", str(tmp_path / "out")])
    prune.main()
    saved = torch.load(tmp_path / "out" / "model.pt", weights_only=False)
    assert saved["config"]["transformer"]["enc_points"] == 1 and saved["epoch"] == 4
    assert saved["speech"]["vocab"] == ["red", "car"]
    build_echotrack(load_config("tiny").replace(**{"transformer.enc_points": 1})).load_state_dict(saved["model"])
