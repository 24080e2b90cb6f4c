"""Tests of model/network/query_encoder.py: HuBERT loading, padding masks, freezing, text mode."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import transformers

from echotrack.config import load_config
from model.network.query_encoder import (
    AudioEncoder,
    ByteTokenizer,
    TextEncoder,
    build_hubert,
    build_query_encoder,
    normalize_waveform,
    waveform_batch,
)

D_MODEL = 32


def tiny_hubert_config(**overrides) -> transformers.HubertConfig:
    kwargs = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                  conv_dim=[16, 16], conv_kernel=[10, 8], conv_stride=[5, 4], num_conv_pos_embeddings=16,
                  num_conv_pos_embedding_groups=4, apply_spec_augment=False, mask_time_prob=0.0,
                  layerdrop=0.0, hidden_dropout=0.0, attention_dropout=0.0, activation_dropout=0.0)
    kwargs.update(overrides)
    return transformers.HubertConfig(**kwargs)


def expected_frames(num_samples: int) -> int:
    """Closed form for conv_kernel [10, 8], conv_stride [5, 4]."""
    return ((num_samples - 10) // 5 + 1 - 8) // 4 + 1


def test_pretrained_hubert_roundtrip(tmp_path) -> None:
    torch.manual_seed(0)
    original = transformers.HubertModel(tiny_hubert_config(hidden_size=48)).eval()
    original.save_pretrained(tmp_path)
    cfg = load_config("tiny").replace(**{"query_encoder.pretrained_path": str(tmp_path),
                                         "query_encoder.freeze": True})
    loaded = build_hubert(cfg.query_encoder).eval()
    waveform = torch.randn(2, 1600)
    with torch.no_grad():
        torch.testing.assert_close(loaded(waveform).last_hidden_state, original(waveform).last_hidden_state,
                                   rtol=0, atol=0)
    encoder = build_query_encoder(cfg)
    assert isinstance(encoder, AudioEncoder)
    assert encoder.hidden_size == 48  # adopted from the pretrained model, not cfg.hidden_size (32)
    features, padding_mask = encoder(waveform)
    assert features.shape == (2, expected_frames(1600), D_MODEL)
    assert not padding_mask.any()


def test_pretrained_path_missing(tmp_path) -> None:
    cfg = load_config("tiny").replace(**{"query_encoder.pretrained_path": str(tmp_path / "hubert-base")})
    with pytest.raises(FileNotFoundError, match="hubert-base"):
        build_hubert(cfg.query_encoder)


def test_from_scratch_hubert_has_no_masking() -> None:
    hubert = build_hubert(load_config("tiny").query_encoder)
    assert hubert.config.apply_spec_augment is False and hubert.config.mask_time_prob == 0.0
    assert hubert.config.feat_extract_norm == "group"
    assert hubert.config.hidden_size == 32 and len(hubert.encoder.layers) == 1


def test_padding_mask_and_batch_invariance_layer_norm_extractor() -> None:
    """With feat_extract_norm="layer", padding does not change the shorter utterance's features.

    (With HuBERT-Base's "group" extractor it does: its GroupNorm normalises over padded time steps too.)
    """
    torch.manual_seed(0)
    hubert = transformers.HubertModel(tiny_hubert_config(feat_extract_norm="layer"))
    encoder = AudioEncoder(hubert, D_MODEL, freeze=True).eval()
    gen = np.random.default_rng(0)
    short = gen.uniform(-0.5, 0.5, 1200).astype(np.float32)
    long = gen.uniform(-0.5, 0.5, 2000).astype(np.float32)
    waveform, waveform_padding_mask = waveform_batch([short, long])
    features, padding_mask = encoder(waveform, waveform_padding_mask)
    assert features.shape == (2, expected_frames(2000), D_MODEL)
    assert padding_mask.sum(dim=1).tolist() == [expected_frames(2000) - expected_frames(1200), 0]
    alone, alone_mask = encoder(torch.from_numpy(short)[None])
    assert alone.shape[1] == expected_frames(1200) and not alone_mask.any()
    torch.testing.assert_close(features[0, : expected_frames(1200)], alone[0], rtol=0, atol=1e-5)


def test_group_norm_extractor_padding_mask_lengths() -> None:
    encoder = build_query_encoder(load_config("tiny"))
    waveform, waveform_padding_mask = waveform_batch([torch.randn(801), torch.randn(1999), torch.randn(1600)])
    features, padding_mask = encoder(waveform, waveform_padding_mask)
    lengths = (~padding_mask).sum(dim=1).tolist()
    assert lengths == [expected_frames(n) for n in (801, 1999, 1600)]
    assert features.shape == (3, expected_frames(1999), D_MODEL)


def test_normalize_waveform_matches_numpy() -> None:
    gen = np.random.default_rng(1)
    a, b = gen.normal(0.3, 2.0, 500), gen.normal(-1.0, 0.1, 300)
    waveform, padding_mask = waveform_batch([a, b])
    out = normalize_waveform(waveform, ~padding_mask)
    for i, x in enumerate((a, b)):
        reference = (x - x.mean()) / np.sqrt(x.var() + 1e-7)
        np.testing.assert_allclose(out[i, : len(x)].numpy(), reference, rtol=1e-4, atol=1e-4)
        assert torch.all(out[i, len(x):] == 0)


def test_freeze_true_keeps_hubert_frozen_in_eval() -> None:
    hubert = transformers.HubertModel(tiny_hubert_config(hidden_dropout=0.5))
    encoder = AudioEncoder(hubert, D_MODEL, freeze=True)
    encoder.train()
    assert encoder.training and encoder.proj.training
    assert not any(m.training for m in encoder.hubert.modules())
    features, _ = encoder(torch.randn(2, 1600))
    features.square().mean().backward()
    assert all(p.grad is None and not p.requires_grad for p in encoder.hubert.parameters())
    assert encoder.proj.weight.grad is not None


def test_freeze_false_trains_hubert() -> None:
    encoder = build_query_encoder(load_config("tiny"))  # tiny: freeze false
    encoder.train()
    assert encoder.hubert.training
    waveform, mask = waveform_batch([torch.randn(1600), torch.randn(1000)])
    features, padding_mask = encoder(waveform, mask)
    features[~padding_mask].square().mean().backward()
    assert encoder.hubert.encoder.layers[0].attention.q_proj.weight.grad.abs().sum() > 0
    assert encoder.hubert.feature_extractor.conv_layers[0].conv.weight.grad.abs().sum() > 0


def test_waveform_batch_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="empty"):
        waveform_batch([])
    with pytest.raises(ValueError, match=r"waveforms\[1\]"):
        waveform_batch([np.zeros(10), np.zeros((2, 10))])


def test_byte_tokenizer() -> None:
    token_ids, padding_mask = ByteTokenizer().batch_encode(["ab", "héllo"], max_tokens=5)
    assert token_ids.tolist() == [[1, 97 + 3, 98 + 3, 2, 0], [1, 104 + 3, 0xC3 + 3, 0xA9 + 3, 2]]
    assert padding_mask.tolist() == [[False] * 4 + [True], [False] * 5]


def test_text_encoder_shapes_mask_backward() -> None:
    cfg = load_config("tiny").replace(**{"query_encoder.kind": "text", "query_encoder.max_text_tokens": 16})
    encoder = build_query_encoder(cfg)
    assert isinstance(encoder, TextEncoder) and isinstance(encoder.tokenizer, ByteTokenizer)
    token_ids, token_padding_mask = encoder.tokenize(["red cars", "the cars which are turning left"])
    assert token_ids.shape == (2, 16)  # the second sentence is truncated to max_text_tokens
    assert (~token_padding_mask).sum(dim=1).tolist() == [len("red cars") + 2, 16]
    features, padding_mask = encoder(token_ids, token_padding_mask)
    assert features.shape == (2, 16, D_MODEL)
    assert torch.equal(padding_mask, token_padding_mask)
    features.square().mean().backward()
    assert encoder.bert.embeddings.word_embeddings.weight.grad.abs().sum() > 0


def test_text_encoder_pretrained_and_frozen(tmp_path) -> None:
    bert_cfg = transformers.BertConfig(vocab_size=259, hidden_size=32, num_hidden_layers=1,
                                       num_attention_heads=2, intermediate_size=64,
                                       max_position_embeddings=32)
    original = transformers.BertModel(bert_cfg, add_pooling_layer=False).eval()
    original.save_pretrained(tmp_path)
    cfg = load_config("tiny").replace(**{"query_encoder.kind": "text",
                                         "query_encoder.pretrained_path": str(tmp_path),
                                         "query_encoder.freeze": True})
    encoder = build_query_encoder(cfg).train()
    assert not encoder.bert.training
    token_ids, mask = encoder.tokenize(["a car"])
    features, _ = encoder(token_ids, mask)
    features.sum().backward()
    assert all(p.grad is None for p in encoder.bert.parameters())
    with torch.no_grad():
        reference = original(input_ids=token_ids).last_hidden_state
    torch.testing.assert_close(encoder.norm(encoder.proj(reference)), features.detach())


# ---- query_encoder.frontend = "logmel" ---------------------------------------------------------------
LOGMEL = {"query_encoder.frontend": "logmel", "query_encoder.conv_kernel": [64, 8],
          "query_encoder.conv_stride": [32, 4], "query_encoder.n_mels": 16}


def test_mel_filterbank_triangles_rise_with_frequency():
    from model.network.query_encoder import mel_filterbank

    bank = mel_filterbank(16, 64, 16_000)  # [16, 33]
    assert bank.shape == (16, 33) and (bank >= 0).all() and (bank.max(1).values <= 1).all()
    peaks = bank.argmax(1)
    assert (peaks[1:] >= peaks[:-1]).all() and peaks[-1] > peaks[0]  # low bands first
    assert (bank.sum(1) > 0).all()  # no empty band at this resolution


def test_log_mel_layer_is_a_windowed_power_spectrum_on_the_conv_frames():
    """The fixed conv basis equals ``torch.stft`` (Hann, no centring, hop = stride) and the frames are
    those of the conv it replaces, so HuBERT's frame lengths and padding masks stay right."""
    from model.network.query_encoder import LogMelLayer, conv_output_lengths, mel_filterbank

    layer = LogMelLayer(window=64, hop=32, out_channels=16, n_mels=16)
    wave = torch.randn(2, 1000, generator=torch.Generator().manual_seed(0))
    got = layer.log_mel(wave[:, None])  # [2, 16, T]
    spec = torch.stft(wave, n_fft=64, hop_length=32, window=torch.hann_window(64), center=False,
                      return_complex=True).abs().square()  # [2, 33, T]
    want = torch.log(mel_filterbank(16, 64, 16_000) @ spec + 1e-6)
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
    assert got.shape[-1] == int(conv_output_lengths(torch.tensor([1000]), [64], [32]))
    assert layer(wave[:, None]).shape == (2, 16, got.shape[-1])
    assert "dft" not in layer.state_dict() and "mel" not in layer.state_dict()  # rebuilt, never stored


def test_logmel_audio_encoder_masks_padding_and_matches_the_utterance_alone():
    cfg = load_config("tiny").replace(**{**LOGMEL, "query_encoder.feat_extract_norm": "layer"})
    encoder = build_query_encoder(cfg).eval()
    layer = encoder.hubert.feature_extractor.conv_layers[0]
    assert type(layer).__name__ == "LogMelLayer"
    rng = np.random.default_rng(0)
    short, long = rng.standard_normal(3000).astype(np.float32), rng.standard_normal(5000).astype(np.float32)
    waves, mask = waveform_batch([short, long])
    with torch.no_grad():
        features, padding = encoder(waves, mask)
        alone, _ = encoder(torch.from_numpy(short)[None], None)
    valid = int((~padding[0]).sum())
    assert valid == alone.shape[1] == int(encoder.frame_lengths(torch.tensor([3000])))
    torch.testing.assert_close(features[0, :valid], alone[0], atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="query_encoder.frontend"):
        load_config("tiny").replace(**{**LOGMEL, "query_encoder.pretrained_path": "/somewhere"})
    with pytest.raises(ValueError, match="query_encoder.n_mels"):
        load_config("tiny").replace(**{"query_encoder.frontend": "logmel"})  # window 10 < 2 * 64 mel bands
    with pytest.raises(ValueError, match="query_encoder.frontend"):
        load_config("tiny").replace(**{"query_encoder.frontend": "mfcc"})
