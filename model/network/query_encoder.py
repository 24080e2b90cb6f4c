"""Encoder of the referring query: HuBERT for a spoken query, BERT for a written one.

Paper Sec. 3.1 ("Audio-video Encoding"): the audio expression is encoded by a frozen HuBERT-Base into
the audio features A = {A_i}, i = 1..m, one token per 20 ms frame of the convolutional feature extractor
(m tokens). :class:`AudioEncoder` runs HuBERT from ``transformers`` on the 16 kHz waveform and projects
its last hidden state to ``d_model`` (Linear + LayerNorm, always trained) for the fusion (Eq. 1-10).

Text mode is EchoTrack_RMOT, the application of EchoTrack to text-based RMOT on Refer-KITTI
(Sec. 5.4, "Generalizability Analysis / Application of EchoTrack to RMOT"): :class:`TextEncoder` swaps
HuBERT for BERT (TransRMOT's text encoder) with the same output contract.

Both return ``(features [B, M, d_model], padding_mask [B, M])`` with the mask True at padded tokens.
Without ``pretrained_path`` the encoders are built from the config's size fields, untrained: no
weights are ever downloaded.

Padding and HuBERT's feature extractor: with ``feat_extract_norm="layer"`` every conv frame and every
transformer token inside the valid length depends on valid samples only, so a padded utterance's
features equal those of the utterance alone. HuBERT-Base (and ``build_hubert``'s from-scratch config)
use ``feat_extract_norm="group"``: the first conv's GroupNorm normalises over all time steps, padding
included, so batching utterances of different lengths changes the shorter one's features slightly.
The ONNX service encodes one query at a time (batch 1, no padding), where this does not arise.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import transformers
from torch import Tensor, nn

from echotrack import text
from echotrack.config import EchoTrackConfig, QueryEncoderConfig

_NORM_EPS = 1e-7  # Wav2Vec2FeatureExtractor's do_normalize epsilon


def _freeze(module: nn.Module) -> None:
    for parameter in module.parameters():
        parameter.requires_grad_(False)
    module.eval()


def normalize_waveform(waveform_16k: Tensor, valid: Tensor) -> Tensor:
    """Zero mean, unit variance over each utterance's valid samples; padded samples set to 0.

    waveform_16k: [B, S] float; valid: [B, S] bool (True = real sample) -> [B, S]. Matches the
    ``do_normalize`` of transformers' ``Wav2Vec2FeatureExtractor`` (population variance, eps 1e-7).
    """
    weight = valid.to(waveform_16k.dtype)  # [B, S]
    count = weight.sum(dim=1, keepdim=True).clamp_min(1.0)  # [B, 1]
    mean = (waveform_16k * weight).sum(dim=1, keepdim=True) / count  # [B, 1]
    var = ((waveform_16k - mean) * weight).square().sum(dim=1, keepdim=True) / count  # [B, 1]
    return (waveform_16k - mean) / torch.sqrt(var + _NORM_EPS) * weight


def conv_output_lengths(input_lengths: Tensor, kernels: Sequence[int], strides: Sequence[int]) -> Tensor:
    """Frames produced by a stack of unpadded 1-D convs: ``floor((L - k) / s) + 1`` per layer."""
    lengths = input_lengths
    for kernel, stride in zip(kernels, strides):
        lengths = torch.div(lengths - kernel, stride, rounding_mode="floor") + 1
    return lengths


def mel_filterbank(n_mels: int, n_fft: int, sample_rate_hz: int, f_min: float = 20.0,
                   f_max: float | None = None) -> Tensor:
    """HTK mel filterbank: ``[n_mels, n_fft // 2 + 1]`` triangles, equally spaced on the mel scale
    ``2595 log10(1 + f / 700)`` between ``f_min`` and ``f_max`` (default: Nyquist), peak 1."""
    f_max = sample_rate_hz / 2 if f_max is None else f_max
    to_mel = lambda f: 2595.0 * np.log10(1.0 + f / 700.0)  # noqa: E731
    edges_mel = np.linspace(to_mel(f_min), to_mel(f_max), n_mels + 2)
    edges_hz = 700.0 * (10.0 ** (edges_mel / 2595.0) - 1.0)  # [n_mels + 2]
    bins_hz = np.linspace(0.0, sample_rate_hz / 2, n_fft // 2 + 1)  # [F]
    lo, mid, hi = edges_hz[:-2, None], edges_hz[1:-1, None], edges_hz[2:, None]
    rising, falling = (bins_hz - lo) / (mid - lo), (hi - bins_hz) / (hi - mid)
    return torch.from_numpy(np.clip(np.minimum(rising, falling), 0.0, None).astype(np.float32))


class LogMelLayer(nn.Module):
    """The first layer of HuBERT's conv feature extractor for ``query_encoder.frontend = "logmel"``:
    ``[B, 1, S] -> [B, out_channels, T]`` on the frames of the conv it replaces (``T = floor((S - window) /
    hop) + 1``, so HuBERT's frame lengths and masks stay right).

    A Hann-windowed DFT of each frame (a fixed ``Conv1d`` of cosines and sines: ONNX ``Conv``, not the slow
    ``DFT`` op), power, a mel filterbank, ``log(. + 1e-6)``, then a learned 1x1 conv, LayerNorm and GELU as
    HuBERT's conv layers have. Not HuBERT's: HuBERT-Base learns this layer from 960 h of speech; our
    from-scratch encoder, trained on a few thousand synthetic sentences, learned it poorly (the colour words
    stayed hard to hear, DEVELOPERS.md). The fixed basis is not stored in checkpoints.
    """

    def __init__(self, window: int, hop: int, out_channels: int, n_mels: int, sample_rate_hz: int = 16_000) -> None:
        super().__init__()
        self.hop = hop
        bins = window // 2 + 1
        n = torch.arange(window, dtype=torch.float64)
        hann = 0.5 - 0.5 * torch.cos(2 * torch.pi * n / window)  # periodic Hann
        angle = 2 * torch.pi * torch.arange(bins, dtype=torch.float64)[:, None] * n[None, :] / window  # [F, W]
        basis = torch.cat([torch.cos(angle) * hann, -torch.sin(angle) * hann]).to(torch.float32)  # [2F, W]
        self.register_buffer("dft", basis.unsqueeze(1), persistent=False)  # [2F, 1, W]
        self.register_buffer("mel", mel_filterbank(n_mels, window, sample_rate_hz), persistent=False)  # [n_mels, F]
        self.conv = nn.Conv1d(n_mels, out_channels, kernel_size=1)
        self.layer_norm = nn.LayerNorm(out_channels)
        self.activation = nn.GELU()

    def log_mel(self, waveform: Tensor) -> Tensor:
        """``[B, 1, S]`` -> log-mel energies ``[B, n_mels, T]``."""
        real, imag = nn.functional.conv1d(waveform, self.dft, stride=self.hop).chunk(2, dim=1)  # [B, F, T] each
        return torch.log(torch.matmul(self.mel, real * real + imag * imag) + 1e-6)

    def forward(self, waveform: Tensor) -> Tensor:
        hidden = self.conv(self.log_mel(waveform))  # [B, C, T]
        return self.activation(self.layer_norm(hidden.transpose(-2, -1)).transpose(-2, -1))


class AudioEncoder(nn.Module):
    """HuBERT + projection: 16 kHz waveform -> m audio tokens of ``d_model`` (paper Sec. 3.1).

    Args:
        hubert: a ``transformers.HubertModel`` (HuBERT-Base loaded with ``from_pretrained`` in the paper).
        d_model: width of the audio tokens handed to the fusion.
        freeze: HuBERT's parameters get no gradient, it runs under ``no_grad`` and stays in eval mode
            (no dropout) even when the parent module is put in train mode. The projection always trains.
        normalize_waveform: normalise each utterance's valid samples to zero mean and unit variance,
            as HuBERT's feature extractor does before the model (HuBERT-Base expects it).
    """

    def __init__(self, hubert: transformers.HubertModel, d_model: int, freeze: bool,
                 normalize_waveform: bool = True) -> None:
        super().__init__()
        self.hubert = hubert
        self.hidden_size: int = hubert.config.hidden_size
        self.d_model = d_model
        self.freeze = freeze
        self.normalize_waveform = normalize_waveform
        self.proj = nn.Linear(self.hidden_size, d_model)
        self.norm = nn.LayerNorm(d_model)
        if freeze:
            _freeze(self.hubert)

    def train(self, mode: bool = True) -> AudioEncoder:
        super().train(mode)
        if self.freeze:
            self.hubert.eval()
        return self

    def frame_lengths(self, sample_lengths: Tensor) -> Tensor:
        """Valid HuBERT frames for ``sample_lengths`` valid samples ([B] long -> [B] long)."""
        if hasattr(self.hubert, "_get_feat_extract_output_lengths"):
            return self.hubert._get_feat_extract_output_lengths(sample_lengths).to(torch.long)
        config = self.hubert.config
        return conv_output_lengths(sample_lengths, config.conv_kernel, config.conv_stride)

    def forward(self, waveform_16k: Tensor,
                waveform_padding_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Encode a batch of spoken queries.

        Args:
            waveform_16k: [B, S] float, 16 kHz mono in [-1, 1], right-padded.
            waveform_padding_mask: [B, S] bool, True at padded samples; None = every sample is valid.

        Returns:
            features: [B, M, d_model], M = HuBERT frames of S samples (S / 320 for HuBERT-Base).
            padding_mask: [B, M] bool, True at frames past the utterance's valid length.
        """
        if waveform_16k.dim() != 2:
            raise ValueError(f"waveform_16k must have shape [B, S], got {tuple(waveform_16k.shape)}")
        if waveform_padding_mask is None:
            waveform_padding_mask = torch.zeros_like(waveform_16k, dtype=torch.bool)
        valid = ~waveform_padding_mask  # [B, S]
        if self.normalize_waveform:
            waveform_16k = normalize_waveform(waveform_16k, valid)
        attention_mask = valid.to(torch.long)  # HuBERT's convention: 1 = valid
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            output = self.hubert(waveform_16k, attention_mask=attention_mask)
        hidden = output.last_hidden_state  # [B, M, hidden_size]
        num_frames = hidden.shape[1]
        frame_lengths = self.frame_lengths(valid.sum(dim=1))  # [B]
        frames = torch.arange(num_frames, device=hidden.device)  # [M]
        padding_mask = frames[None, :] >= frame_lengths[:, None]  # [B, M]
        return self.norm(self.proj(hidden)), padding_mask


def _require_dir(path: str | Path, what: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{what} directory not found: {path} (expected a save_pretrained directory)")
    return path


def build_hubert(cfg: QueryEncoderConfig) -> transformers.HubertModel:
    """HuBERT from ``cfg.pretrained_path`` (a local ``save_pretrained`` dir) or from the size fields.

    A pretrained model keeps its own sizes (its ``config.hidden_size`` may differ from
    ``cfg.hidden_size``). SpecAugment masking is switched off in both cases (``apply_spec_augment``),
    so training never masks frames: the paper uses HuBERT as a fixed feature extractor.
    """
    if cfg.pretrained_path is not None:
        path = _require_dir(cfg.pretrained_path, "query_encoder.pretrained_path (HuBERT)")
        hubert = transformers.HubertModel.from_pretrained(str(path), local_files_only=True)
        hubert.config.apply_spec_augment = False
        if hasattr(hubert, "masked_spec_embed"):  # only used by SpecAugment; would be an unused parameter
            hubert.masked_spec_embed.requires_grad_(False)
        return hubert
    config = transformers.HubertConfig(
        hidden_size=cfg.hidden_size,
        num_hidden_layers=cfg.num_layers,
        num_attention_heads=cfg.num_heads,
        intermediate_size=cfg.intermediate_size,
        conv_dim=list(cfg.conv_dim),
        conv_kernel=list(cfg.conv_kernel),
        conv_stride=list(cfg.conv_stride),
        num_conv_pos_embeddings=cfg.num_conv_pos_embeddings,
        num_conv_pos_embedding_groups=cfg.num_conv_pos_embedding_groups,
        feat_extract_norm=cfg.feat_extract_norm,  # "group" is HuBERT-Base's choice
        do_stable_layer_norm=cfg.stable_layer_norm,
        apply_spec_augment=False,
        mask_time_prob=0.0,
        layerdrop=0.0,
        hidden_dropout=0.0,
        attention_dropout=0.0,
        activation_dropout=0.0,
        feat_proj_dropout=0.0,
    )
    hubert = transformers.HubertModel(config)
    if cfg.frontend == "logmel":
        hubert.feature_extractor.conv_layers[0] = LogMelLayer(cfg.conv_kernel[0], cfg.conv_stride[0], cfg.conv_dim[0],
                                                              cfg.n_mels)
    return hubert


def waveform_batch(waveforms: Sequence[np.ndarray | Tensor]) -> tuple[Tensor, Tensor]:
    """Right-pad 1-D waveforms with zeros: -> (waveform_16k [B, S] float32, padding_mask [B, S] bool)."""
    if len(waveforms) == 0:
        raise ValueError("waveform_batch needs at least one waveform, got an empty list")
    tensors = [torch.as_tensor(w, dtype=torch.float32) for w in waveforms]
    for i, w in enumerate(tensors):
        if w.dim() != 1 or w.numel() == 0:
            raise ValueError(f"waveforms[{i}] must be a non-empty 1-D array, got shape {tuple(w.shape)}")
    max_len = max(w.numel() for w in tensors)
    waveform_16k = torch.zeros(len(tensors), max_len)
    padding_mask = torch.ones(len(tensors), max_len, dtype=torch.bool)
    for i, w in enumerate(tensors):
        waveform_16k[i, : w.numel()] = w
        padding_mask[i, : w.numel()] = False
    return waveform_16k, padding_mask


class ByteTokenizer:
    """Download-free tokenizer: UTF-8 bytes shifted by 3, with 0 = [PAD], 1 = [CLS], 2 = [SEP].

    The byte rule is ``echotrack.text.encode`` (torch-free, also run by the ONNX engine); this class adds
    the batched tensors.
    """

    pad_id, cls_id, sep_id = text.PAD_ID, text.CLS_ID, text.SEP_ID
    vocab_size = text.VOCAB_SIZE

    def encode(self, sentence: str, max_tokens: int) -> list[int]:
        """[CLS] bytes [SEP], the bytes truncated so that the whole fits in ``max_tokens``."""
        return text.encode(sentence, max_tokens)

    def batch_encode(self, sentences: Sequence[str], max_tokens: int) -> tuple[Tensor, Tensor]:
        """-> token_ids [B, T] long, padding_mask [B, T] bool (True = [PAD]); T = longest sentence."""
        encoded = [self.encode(s, max_tokens) for s in sentences]
        length = max(len(ids) for ids in encoded)
        token_ids = torch.full((len(encoded), length), self.pad_id, dtype=torch.long)
        for i, ids in enumerate(encoded):
            token_ids[i, : len(ids)] = torch.tensor(ids)
        return token_ids, token_ids == self.pad_id


class TextEncoder(nn.Module):
    """BERT + projection: token ids -> text tokens of ``d_model`` (EchoTrack_RMOT, Sec. 5.4).

    Args:
        bert: a ``transformers.BertModel`` (without pooler: its output is unused).
        tokenizer: :class:`ByteTokenizer` or a ``transformers`` tokenizer matching ``bert``.
        d_model: width of the tokens handed to the fusion.
        freeze: as in :class:`AudioEncoder`.
        max_tokens: sentences are truncated to this many tokens, [CLS] and [SEP] included.
    """

    def __init__(self, bert: transformers.BertModel, tokenizer, d_model: int, freeze: bool,
                 max_tokens: int) -> None:
        super().__init__()
        if max_tokens < 2:
            raise ValueError(f"max_tokens must be >= 2 ([CLS] and [SEP]), got {max_tokens}")
        self.bert = bert
        self.tokenizer = tokenizer
        self.hidden_size: int = bert.config.hidden_size
        self.d_model = d_model
        self.freeze = freeze
        self.max_tokens = max_tokens
        self.proj = nn.Linear(self.hidden_size, d_model)
        self.norm = nn.LayerNorm(d_model)
        if freeze:
            _freeze(self.bert)

    def train(self, mode: bool = True) -> TextEncoder:
        super().train(mode)
        if self.freeze:
            self.bert.eval()
        return self

    def tokenize(self, sentences: Sequence[str]) -> tuple[Tensor, Tensor]:
        """-> token_ids [B, T] long, token_padding_mask [B, T] bool (True = padding), T <= max_tokens."""
        if len(sentences) == 0:
            raise ValueError("tokenize needs at least one sentence, got an empty list")
        if isinstance(self.tokenizer, ByteTokenizer):
            return self.tokenizer.batch_encode(sentences, self.max_tokens)
        encoded = self.tokenizer(list(sentences), padding=True, truncation=True, max_length=self.max_tokens,
                                 return_tensors="pt")
        return encoded["input_ids"], encoded["attention_mask"] == 0

    def forward(self, token_ids: Tensor, token_padding_mask: Tensor) -> tuple[Tensor, Tensor]:
        """token_ids: [B, T] long; token_padding_mask: [B, T] bool, True at padding.

        Returns features [B, T, d_model] and the padding mask unchanged.
        """
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            attention_mask = (~token_padding_mask).to(torch.long)  # BERT's convention: 1 = valid
            output = self.bert(input_ids=token_ids, attention_mask=attention_mask)
        hidden = output.last_hidden_state  # [B, T, hidden_size]
        return self.norm(self.proj(hidden)), token_padding_mask


_TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "vocab.txt")


def build_text_encoder(cfg: EchoTrackConfig) -> TextEncoder:
    """BERT + tokenizer from ``query_encoder.pretrained_path``, or a from-scratch BERT with ByteTokenizer."""
    qcfg = cfg.query_encoder
    if qcfg.pretrained_path is not None:
        path = _require_dir(qcfg.pretrained_path, "query_encoder.pretrained_path (BERT)")
        bert = transformers.BertModel.from_pretrained(str(path), add_pooling_layer=False,
                                                      local_files_only=True)
        if any((path / name).is_file() for name in _TOKENIZER_FILES):
            tokenizer = transformers.AutoTokenizer.from_pretrained(str(path), local_files_only=True)
        else:
            tokenizer = ByteTokenizer()
            if bert.config.vocab_size < ByteTokenizer.vocab_size:
                raise ValueError(f"query_encoder.pretrained_path {path} has no tokenizer files and a "
                                 f"vocabulary of {bert.config.vocab_size} < {ByteTokenizer.vocab_size} "
                                 "(ByteTokenizer's)")
        if bert.config.max_position_embeddings < qcfg.max_text_tokens:
            raise ValueError(f"query_encoder.max_text_tokens {qcfg.max_text_tokens} exceeds the model's "
                             f"max_position_embeddings {bert.config.max_position_embeddings}")
    else:
        tokenizer = ByteTokenizer()  # no tokenizer files without a pretrained dir; cfg.vocab_size is unused
        config = transformers.BertConfig(
            vocab_size=ByteTokenizer.vocab_size,
            hidden_size=qcfg.hidden_size,
            num_hidden_layers=qcfg.num_layers,
            num_attention_heads=qcfg.num_heads,
            intermediate_size=qcfg.intermediate_size,
            max_position_embeddings=qcfg.max_text_tokens,
            pad_token_id=ByteTokenizer.pad_id,
        )
        bert = transformers.BertModel(config, add_pooling_layer=False)
    return TextEncoder(bert, tokenizer, cfg.transformer.d_model, freeze=qcfg.freeze,
                       max_tokens=qcfg.max_text_tokens)


def build_query_encoder(cfg: EchoTrackConfig) -> AudioEncoder | TextEncoder:
    """AudioEncoder (``query_encoder.kind == "hubert"``) or TextEncoder (``"text"``)."""
    kind = cfg.query_encoder.kind
    if kind == "hubert":
        return AudioEncoder(build_hubert(cfg.query_encoder), cfg.transformer.d_model,
                            freeze=cfg.query_encoder.freeze)
    if kind == "text":
        return build_text_encoder(cfg)
    raise ValueError(f"query_encoder.kind must be 'hubert' or 'text', got {kind!r}")
