"""Audio-visual fusion: Bi-FCFM (Sec. 3.2, Eq. 1-10) and the baselines of the fusion ablation.

Where it sits: once, after ``input_proj`` and before the first deformable encoder layer, on the
flattened multi-scale visual tokens ``[B, N, d]`` and the projected HuBERT tokens ``[B, M, d]``. The
paper's figure draws a dual stream intertwined at every layer; the reference code (and this module)
fuses once, following the equations.

Every fusion module has the same contract::

    forward(visual [B, N, d], audio [B, M, d], visual_padding_mask [B, N] | None,
            audio_padding_mask [B, M] | None) -> (fused_visual [B, N, d], fused_audio [B, M, d])

with padding masks True at padded positions.

Naming. The paper swaps ``a2v`` / ``v2a`` between equations; here, throughout:

- ``F_a2v`` = visual tokens attending to audio (audio-guided visual features), ``[B, N, d]``;
- ``F_v2a`` = audio tokens attending to visual (visual-guided audio features), ``[B, M, d]``;
- ``G_visual`` (the paper's ``G_a2v``) gates ``F_a2v`` with the frequency-filtered *audio* stream,
  ``G_audio`` (the paper's ``G_v2a``) gates ``F_v2a`` with the frequency-filtered *visual* stream.

Frequency branch (Eq. 3-8) per stream, on the attention output ``f`` of that stream, per channel, along
the token axis. Padding: the spectrum of a sample is the DFT of its *valid tokens only* (length
``L_valid``, in their original order), so a sample's outputs do not depend on how much padding the
batch adds; the normalised frequency of Eq. 5 is ``x = k / L_valid``. (Taking the FFT over the padded
length instead would make every bin but the DC one depend on the amount of padding.) ``eps`` of Eq. 5
is ``sigmoid(MLP(mean over valid tokens of f))``, ``[B, 1, d]``.

Eq. 9 uses the filtered features only through their mean over tokens, and by the convolution theorem
``sum_n ifft(Y)[n] = Y[0]``; ``Y[0] = omega(P * K)[0]`` needs only the bins ``0..r`` (``r =
omega_kernel // 2``, zero-padded convolution). ``SpectralGaussianFilter.forward`` therefore computes
the real part of those few DFT bins as a matrix product with cos (no ``torch.fft``: ONNX Runtime's ``DFT`` is
100-700x slower, this exports as MatMul) and is exact; ``frequency_mean_reference`` is the literal
Eq. 3-8 with ``torch.fft`` and the tests prove the two equal. A consequence of the mean: the kernel
taps ``0..r-1`` of ``omega`` never influence the output (their gradient is exactly zero, in both forms).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from echotrack.config import EchoTrackConfig

__all__ = [
    "BiFCFM",
    "BiXAttFusion",
    "BidirectionalCrossAttention",
    "CrossAttentionFusion",
    "IdentityFusion",
    "SpectralGaussianFilter",
    "build_fusion",
    "gaussian_kernel",
]


def _check_heads(d_model: int, num_heads: int) -> None:
    if d_model <= 0 or num_heads <= 0 or d_model % num_heads:
        raise ValueError(f"d_model ({d_model}) must be a positive multiple of num_heads ({num_heads})")


def _check_mask(name: str, mask: Tensor | None, tokens: Tensor) -> None:
    if mask is None:
        return
    if mask.dtype != torch.bool or mask.dim() != 2:
        raise ValueError(
            f"{name} must be a bool tensor [B, T] (True = padded), got {mask.dtype} {tuple(mask.shape)}"
        )
    if not torch.compiler.is_compiling() and mask.shape != tokens.shape[:2]:
        raise ValueError(f"{name} has shape {tuple(mask.shape)}, expected {tuple(tokens.shape[:2])}")


def _valid_weights(tokens: Tensor, padding_mask: Tensor | None) -> Tensor:
    """1.0 at valid tokens, 0.0 at padded ones: ``[B, T, 1]``, dtype of ``tokens``."""
    if padding_mask is None:
        return torch.ones_like(tokens[..., :1])
    return (~padding_mask).to(tokens.dtype).unsqueeze(-1)  # [B, T, 1]


def masked_mean(tokens: Tensor, padding_mask: Tensor | None) -> Tensor:
    """Mean over the valid tokens: ``[B, T, d] -> [B, 1, d]`` (0 for a sample with no valid token)."""
    valid = _valid_weights(tokens, padding_mask)  # [B, T, 1]
    num_valid = valid.sum(dim=1, keepdim=True).clamp(min=1.0)  # [B, 1, 1]
    return (tokens * valid).sum(dim=1, keepdim=True) / num_valid


def _gaussian(x: Tensor, mu: float, sigma: float, eps: Tensor) -> Tensor:
    return eps / (sigma * math.sqrt(2.0 * math.pi)) * torch.exp(-0.5 * ((x - mu) / sigma) ** 2)


def gaussian_kernel(num_bins: int, mu: float, sigma: float, eps: Tensor) -> Tensor:
    """Adaptive Gaussian filter of Eq. 5 over the normalised frequency index ``x = k / num_bins``.

    ``K[k] = eps / (sigma sqrt(2 pi)) exp(-(x - mu)^2 / (2 sigma^2))`` for ``k = 0..num_bins-1``.

    Args:
        num_bins: number of frequency bins (the DFT length).
        mu, sigma: centre and width of the Gaussian, in units of the normalised index.
        eps: sample-adaptive amplitude, ``[B, 1, d]`` (any shape broadcasting against ``[num_bins, 1]``).

    Returns:
        ``[B, num_bins, d]`` for ``eps`` of shape ``[B, 1, d]``.
    """
    x = torch.arange(num_bins, device=eps.device, dtype=eps.dtype).unsqueeze(-1) / num_bins  # [K, 1]
    return _gaussian(x, mu, sigma, eps)


class SpectralGaussianFilter(nn.Module):
    """Frequency-domain representation of one stream (Eq. 3-8), reduced to its mean over tokens.

    ``P = DFT(f)`` (Eq. 3), ``K`` the adaptive Gaussian (Eq. 5) with ``eps = sigmoid(M(mean f))``,
    ``P' = omega(P * K)`` (Eq. 6, a real ``Conv1d`` over the frequency axis applied to the real and
    imaginary parts alike), ``S = Re(IDFT(P'))`` (Eq. 7), ``F' = S + f`` (Eq. 8). Each DFT runs over the
    valid tokens of the sample (see the module docstring).
    """

    def __init__(self, d_model: int, mu: float, sigma: float, omega_kernel: int, mlp_hidden: int) -> None:
        super().__init__()
        if omega_kernel <= 0 or omega_kernel % 2 == 0:
            raise ValueError(f"omega_kernel must be a positive odd integer, got {omega_kernel}")
        if sigma <= 0:
            raise ValueError(f"gaussian_sigma must be > 0, got {sigma}")
        self.mu = float(mu)
        self.sigma = float(sigma)
        self.mlp = nn.Sequential(nn.Linear(d_model, mlp_hidden), nn.ReLU(), nn.Linear(mlp_hidden, d_model))
        self.omega = nn.Conv1d(d_model, d_model, omega_kernel, padding=omega_kernel // 2, bias=False)

    def epsilon(self, f: Tensor, padding_mask: Tensor | None) -> Tensor:
        """Eq. 5's ``eps = sigmoid(M(mean over valid tokens of f))``: ``[B, T, d] -> [B, 1, d]``."""
        return torch.sigmoid(self.mlp(masked_mean(f, padding_mask)))

    def forward(self, f: Tensor, padding_mask: Tensor | None) -> Tensor:
        """Exact ``mean over valid tokens of F'`` from the DFT bins ``0..r`` only (MatMul, no FFT).

        Args:
            f: attention output of the stream, ``[B, T, d]``.
            padding_mask: ``[B, T]`` bool, True = padded, or None.

        Returns:
            ``[B, 1, d]``.
        """
        radius = self.omega.kernel_size[0] // 2
        valid = _valid_weights(f, padding_mask)  # [B, T, 1]
        f = f * valid
        valid_long = valid.squeeze(-1).long()  # [B, T]
        num_valid = valid_long.sum(dim=1, keepdim=True).clamp(min=1)  # [B, 1]
        position = valid_long.cumsum(dim=1) - 1  # [B, T] index among the valid tokens
        bins = torch.arange(radius + 1, device=f.device)  # [R]
        # k * n mod L in integers keeps the angle in [0, 2 pi) and exact for long sequences.
        phase = (bins[None, :, None] * position[:, None, :]) % num_valid[:, :, None]  # [B, R, T]
        angle = (2.0 * math.pi) * phase.to(f.dtype) / num_valid[:, :, None].to(f.dtype)  # [B, R, T]
        # Eq. 3, real part only: omega's kernel is real, and only Re(Y[0]) survives Re(IDFT) summed over
        # tokens, so the imaginary part -sum f sin(angle) is never needed.
        spectrum_re = torch.matmul(torch.cos(angle), f)  # [B, R, T] @ [B, T, d] -> [B, R, d]

        length = num_valid.to(f.dtype).unsqueeze(-1)  # [B, 1, 1]
        x = bins.to(f.dtype)[None, :, None] / length  # [B, R, 1]
        eps = self.epsilon(f, padding_mask)  # [B, 1, d]
        # Bins k >= L_valid do not exist in a length-L_valid spectrum: they are omega's zero padding.
        in_range = (bins[None, :, None] < num_valid[:, :, None]).to(f.dtype)  # [B, R, 1]
        filtered_bins = spectrum_re * _gaussian(x, self.mu, self.sigma, eps) * in_range  # [B, R, d], Eq. 5-6

        # Eq. 6 at output bin 0: Conv1d (cross-correlation, padding r) applies taps r..2r to bins 0..r.
        _, num_bins, d_model = filtered_bins.shape
        taps = self.omega.weight[:, :, radius:].permute(2, 1, 0)  # [d_out, d_in, R] -> [R, d_in, d_out]
        taps = taps.reshape(num_bins * d_model, d_model)  # [R * d_in, d_out]
        dc_re = torch.matmul(filtered_bins.flatten(1).unsqueeze(1), taps)  # [B, 1, R * d_in] -> [B, 1, d]
        mean_filtered = dc_re / length  # [B, 1, d]: Re(Y[0]) / L_valid, the mean of S (Eq. 7)
        return mean_filtered + f.sum(dim=1, keepdim=True) / length  # Eq. 8, then mean over tokens

    def spectral_filter_reference(self, f: Tensor, padding_mask: Tensor | None) -> Tensor:
        """Literal Eq. 3-7 with ``torch.fft`` per sample over its valid tokens: ``S``, ``[B, T, d]``.

        Padded positions of the result are 0. Python loop over the batch: a reference, not for export.
        """
        eps = self.epsilon(f, padding_mask)  # [B, 1, d]
        filtered = torch.zeros_like(f)
        for b in range(f.shape[0]):
            keep = torch.ones_like(f[b, :, 0], dtype=torch.bool) if padding_mask is None else ~padding_mask[b]
            tokens = f[b][keep]  # [L, d]
            spectrum = torch.fft.fft(tokens, dim=0)  # [L, d], Eq. 3
            kernel = gaussian_kernel(tokens.shape[0], self.mu, self.sigma, eps[b])  # [L, d], Eq. 5
            product = (spectrum * kernel).transpose(0, 1).unsqueeze(0)  # [1, d, L]
            convolved = torch.complex(self.omega(product.real), self.omega(product.imag))  # [1, d, L], Eq. 6
            filtered[b, keep] = torch.fft.ifft(convolved[0].transpose(0, 1), dim=0).real  # [L, d], Eq. 7
        return filtered

    def frequency_mean_reference(self, f: Tensor, padding_mask: Tensor | None) -> Tensor:
        """Mean over valid tokens of ``F' = S + f`` (Eq. 8) via the full FFT: ``[B, T, d] -> [B, 1, d]``."""
        filtered = self.spectral_filter_reference(f, padding_mask)
        return masked_mean(filtered + f, padding_mask)


class BidirectionalCrossAttention(nn.Module):
    """Bi-XAtt (Eq. 1, Yan et al. 2023): linear projections ``F_v``, ``F_a``, then cross-attention both ways.

    Returns ``F_a2v`` (visual queries attending to audio, ``[B, N, d]``) and ``F_v2a`` (audio queries
    attending to visual, ``[B, M, d]``); key padding masks are respected.
    """

    def __init__(self, d_model: int, num_heads: int) -> None:
        super().__init__()
        _check_heads(d_model, num_heads)
        self.visual_proj = nn.Linear(d_model, d_model)
        self.audio_proj = nn.Linear(d_model, d_model)
        self.a2v_attention = nn.MultiheadAttention(d_model, num_heads, batch_first=True)
        self.v2a_attention = nn.MultiheadAttention(d_model, num_heads, batch_first=True)

    def forward(self, visual: Tensor, audio: Tensor, visual_padding_mask: Tensor | None,
                audio_padding_mask: Tensor | None) -> tuple[Tensor, Tensor]:
        """``[B, N, d]``, ``[B, M, d]`` -> ``F_a2v [B, N, d]``, ``F_v2a [B, M, d]``."""
        f_v = self.visual_proj(visual)
        f_a = self.audio_proj(audio)
        f_a2v, _ = self.a2v_attention(f_v, f_a, f_a, key_padding_mask=audio_padding_mask, need_weights=False)
        f_v2a, _ = self.v2a_attention(f_a, f_v, f_v, key_padding_mask=visual_padding_mask, need_weights=False)
        return f_a2v, f_v2a


class BiFCFM(nn.Module):
    """Bidirectional Frequency-domain Cross-attention Fusion Module (Sec. 3.2, Eq. 1-10).

    - Eq. 1: ``F_a2v, F_v2a = BidirectionalCrossAttention(visual, audio)``.
    - Eq. 3-8 per stream: ``mean F'_visual = visual_filter(F_a2v)``, ``mean F'_audio = audio_filter(F_v2a)``
      (means over valid tokens, ``[B, 1, d]``; see ``SpectralGaussianFilter``).
    - Eq. 9: ``G_visual = mean F'_audio * F_a2v + F_a2v``, ``G_audio = mean F'_visual * F_v2a + F_v2a``.
    - Eq. 10: ``fused_visual = G_visual + LayerNorm(visual)``, ``fused_audio = G_audio + LayerNorm(audio)``.

    Switches: ``use_g_a2v=False`` gives ``G_visual = F_a2v`` (and no audio filter is built, since it feeds
    only ``G_visual``); ``use_g_v2a=False`` gives ``G_audio = F_v2a`` (no visual filter);
    ``use_frequency=False`` gives ``F' = F``, i.e. the gates use the plain mean of the attention output.
    With all three off, BiFCFM is exactly ``BiXAttFusion`` (same submodule names and state dict).

    ``use_fft_reference=True`` switches the frequency branch to the literal full-FFT form (tests only).
    """

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        use_frequency: bool = True,
        use_g_a2v: bool = True,
        use_g_v2a: bool = True,
        gaussian_mu: float = 0.0,
        gaussian_sigma: float = 0.25,
        omega_kernel: int = 3,
        mlp_hidden: int = 64,
        use_fft_reference: bool = False,
    ) -> None:
        super().__init__()
        self.use_frequency = use_frequency
        self.use_g_a2v = use_g_a2v
        self.use_g_v2a = use_g_v2a
        self.use_fft_reference = use_fft_reference
        self.cross_attention = BidirectionalCrossAttention(d_model, num_heads)
        self.visual_norm = nn.LayerNorm(d_model)
        self.audio_norm = nn.LayerNorm(d_model)

        def make_filter(needed: bool) -> SpectralGaussianFilter | None:
            if not (needed and use_frequency):
                return None
            return SpectralGaussianFilter(d_model, gaussian_mu, gaussian_sigma, omega_kernel, mlp_hidden)

        self.visual_filter = make_filter(use_g_v2a)  # filters F_a2v, gates the audio stream
        self.audio_filter = make_filter(use_g_a2v)  # filters F_v2a, gates the visual stream

    def _stream_mean(
        self, filt: SpectralGaussianFilter | None, f: Tensor, padding_mask: Tensor | None
    ) -> Tensor:
        if filt is None:
            return masked_mean(f, padding_mask)  # use_frequency off: F' = F
        if self.use_fft_reference:
            return filt.frequency_mean_reference(f, padding_mask)
        return filt(f, padding_mask)

    def forward(self, visual: Tensor, audio: Tensor, visual_padding_mask: Tensor | None = None,
                audio_padding_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``visual [B, N, d]``, ``audio [B, M, d]``, masks ``[B, N]`` / ``[B, M]`` (True = padded) or None.

        Returns ``fused_visual [B, N, d]``, ``fused_audio [B, M, d]``.
        """
        _check_mask("visual_padding_mask", visual_padding_mask, visual)
        _check_mask("audio_padding_mask", audio_padding_mask, audio)
        f_a2v, f_v2a = self.cross_attention(visual, audio, visual_padding_mask, audio_padding_mask)
        g_visual, g_audio = f_a2v, f_v2a
        if self.use_g_a2v:
            audio_mean = self._stream_mean(self.audio_filter, f_v2a, audio_padding_mask)  # [B, 1, d]
            g_visual = audio_mean * f_a2v + f_a2v  # Eq. 9
        if self.use_g_v2a:
            visual_mean = self._stream_mean(self.visual_filter, f_a2v, visual_padding_mask)  # [B, 1, d]
            g_audio = visual_mean * f_v2a + f_v2a  # Eq. 9
        return g_visual + self.visual_norm(visual), g_audio + self.audio_norm(audio)  # Eq. 10


class BiXAttFusion(BiFCFM):
    """Bi-XAtt baseline (Eq. 1 + Eq. 10 residual, no frequency branch, no gating).

    ``fused_visual = F_a2v + LayerNorm(visual)``, ``fused_audio = F_v2a + LayerNorm(audio)``: a ``BiFCFM`` with
    every switch off (the same submodules and state-dict keys).
    """

    def __init__(self, d_model: int, num_heads: int) -> None:
        super().__init__(d_model, num_heads, use_frequency=False, use_g_a2v=False, use_g_v2a=False)


class CrossAttentionFusion(nn.Module):
    """TransRMOT's one-way fusion ("vanilla cross-attention"): visual tokens attend to audio.

    ``fused_visual = LayerNorm(visual + attn(visual, audio))``; the audio is returned unchanged.
    """

    def __init__(self, d_model: int, num_heads: int) -> None:
        super().__init__()
        _check_heads(d_model, num_heads)
        self.attention = nn.MultiheadAttention(d_model, num_heads, batch_first=True)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, visual: Tensor, audio: Tensor, visual_padding_mask: Tensor | None = None,
                audio_padding_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``[B, N, d]``, ``[B, M, d]`` -> ``fused_visual [B, N, d]``, ``audio [B, M, d]`` (unchanged)."""
        _check_mask("audio_padding_mask", audio_padding_mask, audio)
        attended, _ = self.attention(
            visual, audio, audio, key_padding_mask=audio_padding_mask, need_weights=False
        )
        return self.norm(visual + attended), audio


class IdentityFusion(nn.Module):
    """No fusion (``fusion.kind = "none"``): returns both inputs unchanged."""

    def forward(self, visual: Tensor, audio: Tensor, visual_padding_mask: Tensor | None = None,
                audio_padding_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``[B, N, d]``, ``[B, M, d]`` -> the same tensors."""
        return visual, audio


def build_fusion(cfg: EchoTrackConfig) -> nn.Module:
    """Fusion module from ``cfg.fusion`` and ``cfg.transformer.d_model``.

    ``kind = "bixatt"`` with a gate switched on (the config allows it) is Bi-XAtt plus the Eq. 9 gating
    without the frequency branch, i.e. ``BiFCFM(use_frequency=False, ...)``; with both gates off it is
    ``BiXAttFusion``.
    """
    fusion, d_model = cfg.fusion, cfg.transformer.d_model
    if fusion.kind == "none":
        return IdentityFusion()
    if fusion.kind == "xattn":
        return CrossAttentionFusion(d_model, fusion.num_heads)
    if fusion.kind == "bixatt" and not (fusion.use_g_a2v or fusion.use_g_v2a):
        return BiXAttFusion(d_model, fusion.num_heads)
    if fusion.kind in ("bifcfm", "bixatt"):
        return BiFCFM(
            d_model,
            fusion.num_heads,
            use_frequency=fusion.use_frequency and fusion.kind == "bifcfm",
            use_g_a2v=fusion.use_g_a2v,
            use_g_v2a=fusion.use_g_v2a,
            gaussian_mu=fusion.gaussian_mu,
            gaussian_sigma=fusion.gaussian_sigma,
            omega_kernel=fusion.omega_kernel,
            mlp_hidden=fusion.mlp_hidden,
        )
    raise ValueError(
        f"config field 'fusion.kind': must be one of bifcfm|xattn|bixatt|none, got {fusion.kind!r}"
    )
