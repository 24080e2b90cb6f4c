"""Tests for model/network/fusion.py: Bi-FCFM (Eq. 1-10) against independent references, and the baselines."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from echotrack.config import load_config
from model.network.fusion import (
    BiFCFM,
    BiXAttFusion,
    CrossAttentionFusion,
    IdentityFusion,
    SpectralGaussianFilter,
    build_fusion,
    gaussian_kernel,
)

D, HEADS, N, M, B = 16, 2, 23, 9, 2


def _inputs(seed: int = 0, n: int = N, m: int = M):
    g = torch.Generator().manual_seed(seed)
    visual = torch.randn(B, n, D, generator=g)
    audio = torch.randn(B, m, D, generator=g)
    return visual, audio


def _masks(n: int = N, m: int = M):
    visual_mask = torch.zeros(B, n, dtype=torch.bool)
    visual_mask[1, n - 6 :] = True
    visual_mask[0, 3] = True  # a hole, not only a padded tail
    audio_mask = torch.zeros(B, m, dtype=torch.bool)
    audio_mask[1, m - 4 :] = True
    return visual_mask, audio_mask


def _bifcfm(seed: int = 0, **kwargs) -> BiFCFM:
    torch.manual_seed(seed)
    module = BiFCFM(D, HEADS, mlp_hidden=8, **kwargs)
    with torch.no_grad():  # non-trivial omega taps and LayerNorm affine so every path matters
        for filt in (module.visual_filter, module.audio_filter):
            if filt is not None:
                filt.omega.weight.normal_(0.0, 0.3)
        for norm in (module.visual_norm, module.audio_norm):
            norm.weight.normal_(1.0, 0.2)
            norm.bias.normal_(0.0, 0.2)
    return module.eval()


def test_shapes_for_every_module():
    visual, audio = _inputs()
    visual_mask, audio_mask = _masks()
    modules = [_bifcfm(), BiXAttFusion(D, HEADS), CrossAttentionFusion(D, HEADS), IdentityFusion()]
    for module in modules:
        fused_visual, fused_audio = module(visual, audio, visual_mask, audio_mask)
        assert fused_visual.shape == (B, N, D) and fused_audio.shape == (B, M, D)
        assert torch.isfinite(fused_visual).all() and torch.isfinite(fused_audio).all()


def test_backward_reaches_every_parameter():
    module = _bifcfm().train()
    visual, audio = _inputs()
    visual_mask, audio_mask = _masks()
    fused_visual, fused_audio = module(visual, audio, visual_mask, audio_mask)
    (fused_visual.square().mean() + fused_audio.square().mean()).backward()
    for name, param in module.named_parameters():
        assert param.grad is not None, name
        assert param.grad.abs().sum() > 0, name


def test_left_omega_taps_are_dead_in_both_forms():
    """Eq. 9 uses only the token mean of S = Re(IDFT(Y)), i.e. Y[0]; omega's taps 0..r-1 never touch it."""
    visual, _ = _inputs()
    visual_mask, _ = _masks()
    filt = SpectralGaussianFilter(D, 0.0, 0.25, 5, 8)
    for reference in (False, True):
        filt.zero_grad()
        out = filt.frequency_mean_reference(visual, visual_mask) if reference else filt(visual, visual_mask)
        out.sum().backward()
        grad = filt.omega.weight.grad
        assert grad[:, :, 2:].abs().max() > 1e-3
        assert grad[:, :, :2].abs().max() < 1e-6  # exactly 0 up to FFT rounding


def test_gaussian_kernel_closed_form():
    eps = torch.rand(B, 1, D, dtype=torch.float64)
    num_bins, mu, sigma = 17, 0.1, 0.3
    kernel = gaussian_kernel(num_bins, mu, sigma, eps).numpy()
    x = np.arange(num_bins)[None, :, None] / num_bins
    expected = eps.numpy() / (sigma * np.sqrt(2 * np.pi)) * np.exp(-0.5 * ((x - mu) / sigma) ** 2)
    assert kernel.shape == (B, num_bins, D)
    np.testing.assert_allclose(kernel, expected, rtol=1e-12)


def test_spectral_filter_is_circular_convolution():
    """With omega = identity, IDFT(DFT(f) * K) is the circular convolution of f with IDFT(K) (Eq. 6 text)."""
    torch.manual_seed(1)
    filt = SpectralGaussianFilter(D, 0.0, 0.25, 3, 8).double()
    with torch.no_grad():
        filt.omega.weight.zero_()
        filt.omega.weight[:, :, 1] = torch.eye(D)
    f = torch.randn(B, 11, D, dtype=torch.float64)
    mask = torch.zeros(B, 11, dtype=torch.bool)
    mask[1, 8:] = True
    filtered = filt.spectral_filter_reference(f, mask).detach().numpy()
    eps = filt.epsilon(f, mask).detach()
    for b in range(B):
        tokens = f[b][~mask[b]].numpy()  # [L, d]
        length = tokens.shape[0]
        h = np.fft.ifft(gaussian_kernel(length, 0.0, 0.25, eps[b]).numpy(), axis=0)  # [L, d]
        expected = np.zeros((length, D), dtype=complex)
        for n in range(length):
            for m_ in range(length):
                expected[n] += tokens[m_] * h[(n - m_) % length]
        np.testing.assert_allclose(filtered[b][~mask[b].numpy()], expected.real, atol=1e-12)
        assert np.all(filtered[b][mask[b].numpy()] == 0)


@pytest.mark.parametrize("kernel_size", [1, 3, 5])
def test_cheap_mean_equals_full_fft_reference(kernel_size):
    torch.manual_seed(2)
    filt = SpectralGaussianFilter(D, 0.05, 0.2, kernel_size, 8)
    with torch.no_grad():
        filt.omega.weight.normal_(0.0, 0.5)
    f = torch.randn(B, 31, D)
    mask = torch.zeros(B, 31, dtype=torch.bool)
    mask[0, 5] = True
    mask[0, 20:22] = True
    mask[1, 2:] = True  # only two valid tokens: fewer DFT bins than kernel taps
    for padding_mask in (None, mask):
        cheap = filt(f, padding_mask)
        reference = filt.frequency_mean_reference(f, padding_mask)
        assert cheap.shape == (B, 1, D)
        torch.testing.assert_close(cheap, reference, atol=1e-5, rtol=1e-5)


def test_cheap_forward_equals_fft_reference_forward():
    module = _bifcfm()
    visual, audio = _inputs()
    visual_mask, audio_mask = _masks()
    for masks in ((None, None), (visual_mask, audio_mask)):
        module.use_fft_reference = False
        cheap = module(visual, audio, *masks)
        module.use_fft_reference = True
        reference = module(visual, audio, *masks)
        for a, b in zip(cheap, reference):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_switches_off_reduces_to_bixatt():
    reduced = _bifcfm(use_frequency=False, use_g_a2v=False, use_g_v2a=False)
    bixatt = BiXAttFusion(D, HEADS).eval()
    bixatt.load_state_dict(reduced.state_dict())  # strict: identical parameter names
    visual, audio = _inputs()
    visual_mask, audio_mask = _masks()
    for a, b in zip(
        reduced(visual, audio, visual_mask, audio_mask), bixatt(visual, audio, visual_mask, audio_mask)
    ):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    # Non-vacuous: the full module differs from Bi-XAtt with the same attention weights.
    full = _bifcfm()
    full.load_state_dict(reduced.state_dict(), strict=False)
    assert not torch.allclose(full(visual, audio)[0], bixatt(visual, audio)[0], atol=1e-4)


def test_no_frequency_gate_uses_plain_mean():
    module = _bifcfm(use_frequency=False)
    visual, audio = _inputs()
    visual_mask, audio_mask = _masks()
    f_a2v, f_v2a = module.cross_attention(visual, audio, visual_mask, audio_mask)
    audio_mean = torch.stack([f_v2a[b][~audio_mask[b]].mean(0) for b in range(B)])[:, None]  # [B, 1, d]
    visual_mean = torch.stack([f_a2v[b][~visual_mask[b]].mean(0) for b in range(B)])[:, None]
    fused_visual, fused_audio = module(visual, audio, visual_mask, audio_mask)
    torch.testing.assert_close(fused_visual, audio_mean * f_a2v + f_a2v + module.visual_norm(visual))
    torch.testing.assert_close(fused_audio, visual_mean * f_v2a + f_v2a + module.audio_norm(audio))


def test_gate_switches_cut_the_frequency_branch():
    visual, audio = _inputs()
    visual_mask, audio_mask = _masks()

    # All on: the audio-stream filter (omega over F_v2a) feeds the visual output.
    full = _bifcfm()
    before = full(visual, audio, visual_mask, audio_mask)[0]
    with torch.no_grad():
        full.audio_filter.omega.weight.normal_(0.0, 0.3)
    assert not torch.allclose(full(visual, audio, visual_mask, audio_mask)[0], before, atol=1e-4)

    # use_g_a2v off: no audio-stream filter, G_visual = F_a2v; the audio output keeps its gate.
    module = _bifcfm(use_g_a2v=False)
    assert module.audio_filter is None and module.visual_filter is not None
    fused_visual, fused_audio = module(visual, audio, visual_mask, audio_mask)
    f_a2v, f_v2a = module.cross_attention(visual, audio, visual_mask, audio_mask)
    torch.testing.assert_close(fused_visual, f_a2v + module.visual_norm(visual))
    with torch.no_grad():
        module.visual_filter.omega.weight.normal_(0.0, 0.3)
    fused_visual_2, fused_audio_2 = module(visual, audio, visual_mask, audio_mask)
    torch.testing.assert_close(fused_visual_2, fused_visual, atol=0, rtol=0)
    assert not torch.allclose(fused_audio_2, fused_audio, atol=1e-4)

    # use_g_v2a off: symmetric.
    module = _bifcfm(use_g_v2a=False)
    assert module.visual_filter is None and module.audio_filter is not None
    f_a2v, f_v2a = module.cross_attention(visual, audio, visual_mask, audio_mask)
    torch.testing.assert_close(
        module(visual, audio, visual_mask, audio_mask)[1], f_v2a + module.audio_norm(audio)
    )


@pytest.mark.parametrize("kind", ["bifcfm", "bixatt", "xattn"])
def test_padding_does_not_change_valid_outputs(kind):
    module = _bifcfm() if kind == "bifcfm" else BiXAttFusion(D, HEADS) if kind == "bixatt" else None
    if module is None:
        torch.manual_seed(0)
        module = CrossAttentionFusion(D, HEADS).eval()
    visual, audio = _inputs()
    visual_mask, audio_mask = _masks()
    fused_visual, fused_audio = module(visual, audio, visual_mask, audio_mask)

    extra_audio, extra_visual = 5, 7
    audio_padded = torch.cat([audio, 100 * torch.randn(B, extra_audio, D)], dim=1)
    audio_mask_padded = torch.cat([audio_mask, torch.ones(B, extra_audio, dtype=torch.bool)], dim=1)
    visual_padded = torch.cat([visual, 100 * torch.randn(B, extra_visual, D)], dim=1)
    visual_mask_padded = torch.cat([visual_mask, torch.ones(B, extra_visual, dtype=torch.bool)], dim=1)
    # Arbitrary values at already-padded positions too.
    audio_padded[audio_mask_padded] = 50.0
    visual_padded[visual_mask_padded] = -50.0
    fused_visual_p, fused_audio_p = module(visual_padded, audio_padded, visual_mask_padded, audio_mask_padded)

    valid_v, valid_a = ~visual_mask, ~audio_mask
    torch.testing.assert_close(fused_visual_p[:, :N][valid_v], fused_visual[valid_v], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(fused_audio_p[:, :M][valid_a], fused_audio[valid_a], atol=1e-5, rtol=1e-5)


def test_cross_attention_fusion_matches_formula():
    torch.manual_seed(0)
    module = CrossAttentionFusion(D, HEADS).eval()
    visual, audio = _inputs()
    _, audio_mask = _masks()
    fused_visual, fused_audio = module(visual, audio, None, audio_mask)
    assert fused_audio is audio
    # Manual single-sample attention over the valid audio tokens only.
    for b in range(B):
        keys = audio[b : b + 1, ~audio_mask[b]]
        attended, _ = module.attention(visual[b : b + 1], keys, keys)
        torch.testing.assert_close(fused_visual[b : b + 1], module.norm(visual[b : b + 1] + attended))


def test_identity_fusion_returns_inputs():
    visual, audio = _inputs()
    fused_visual, fused_audio = IdentityFusion()(visual, audio, None, None)
    assert fused_visual is visual and fused_audio is audio


@pytest.mark.parametrize(
    ("fusion_fields", "expected_type"),
    [
        ({"kind": "bifcfm"}, BiFCFM),
        ({"kind": "bixatt", "use_frequency": False, "use_g_a2v": False, "use_g_v2a": False}, BiXAttFusion),
        ({"kind": "bixatt", "use_frequency": False}, BiFCFM),
        (
            {"kind": "xattn", "use_frequency": False, "use_g_a2v": False, "use_g_v2a": False},
            CrossAttentionFusion,
        ),
        ({"kind": "none", "use_frequency": False, "use_g_a2v": False, "use_g_v2a": False}, IdentityFusion),
    ],
)
def test_build_fusion(fusion_fields, expected_type):
    cfg = load_config("tiny")
    cfg = dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, **fusion_fields))
    module = build_fusion(cfg)
    assert type(module) is expected_type
    d_model = cfg.transformer.d_model
    fused_visual, fused_audio = module(torch.randn(B, 20, d_model), torch.randn(B, 7, d_model), None, None)
    assert fused_visual.shape == (B, 20, d_model) and fused_audio.shape == (B, 7, d_model)
    if fusion_fields["kind"] == "bifcfm":
        assert module.visual_filter is not None and module.audio_filter is not None
        assert module.audio_filter.sigma == pytest.approx(cfg.fusion.gaussian_sigma)
    if expected_type is BiFCFM and fusion_fields["kind"] == "bixatt":
        assert module.visual_filter is None and module.audio_filter is None


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError, match="num_heads"):
        BiFCFM(18, 4)
    with pytest.raises(ValueError, match="omega_kernel"):
        BiFCFM(D, HEADS, omega_kernel=2)
    with pytest.raises(ValueError, match="gaussian_sigma"):
        BiFCFM(D, HEADS, gaussian_sigma=0.0)
    visual, audio = _inputs()
    with pytest.raises(ValueError, match="audio_padding_mask"):
        BiFCFM(D, HEADS)(visual, audio, None, torch.zeros(B, M + 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="visual_padding_mask"):
        BiFCFM(D, HEADS)(visual, audio, torch.zeros(B, N), None)


def test_long_sequence_cheap_mean_stays_exact():
    """N ~ 2000 visual tokens: the integer phase reduction keeps float32 within tolerance of the FFT."""
    torch.manual_seed(3)
    filt = SpectralGaussianFilter(D, 0.0, 0.25, 3, 8)
    f = torch.randn(1, 2100, D)
    filt64 = SpectralGaussianFilter(D, 0.0, 0.25, 3, 8).double()
    filt64.load_state_dict(filt.state_dict())
    reference = filt64.frequency_mean_reference(f.double(), None)
    torch.testing.assert_close(filt(f, None).double(), reference, atol=1e-5, rtol=1e-4)


@pytest.mark.slow
def test_onnx_export_has_no_dft_and_matches_onnxruntime(tmp_path):
    """Dynamo export, dynamic N and M: the frequency branch lowers to MatMul (no DFT op) and runs in ORT."""
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    module = _bifcfm()
    visual, audio = _inputs()
    visual_mask, audio_mask = _masks()
    num_visual, num_audio = torch.export.Dim("N", min=2, max=4096), torch.export.Dim("M", min=2, max=1024)
    program = torch.onnx.export(
        module,
        (visual, audio, visual_mask, audio_mask),
        dynamo=True,
        input_names=["visual", "audio", "visual_padding_mask", "audio_padding_mask"],
        dynamic_shapes={
            "visual": {1: num_visual},
            "audio": {1: num_audio},
            "visual_padding_mask": {1: num_visual},
            "audio_padding_mask": {1: num_audio},
        },
        verbose=False,
    )
    path = tmp_path / "fusion.onnx"
    program.save(str(path))
    op_types = {node.op_type for node in onnx.load(str(path)).graph.node}
    assert "DFT" not in op_types and "Einsum" not in op_types and "MatMul" in op_types
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for n, m in ((N, M), (N + 17, M + 5)):
        visual, audio = _inputs(seed=5, n=n, m=m)
        visual_mask, audio_mask = _masks(n=n, m=m)
        feeds = {
            "visual": visual.numpy(),
            "audio": audio.numpy(),
            "visual_padding_mask": visual_mask.numpy(),
            "audio_padding_mask": audio_mask.numpy(),
        }
        for got, expected in zip(session.run(None, feeds), module(visual, audio, visual_mask, audio_mask)):
            np.testing.assert_allclose(got, expected.detach().numpy(), atol=1e-5)
