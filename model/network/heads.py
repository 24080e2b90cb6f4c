"""Prediction heads on the decoder's query embeddings: class, box and refer (paper Sec. 3.3).

- ``ACTLReferHead`` -- Audio-visual Contrastive Tracking Learning, Eq. 12-13: the pooled fused audio
  ``Q_a = Avg(F'_a)`` is projected, ``Z_a = Norm(Q_a W_q + b_a)``; the query embedding is normalised,
  ``Z_t = Norm(Q'_t)``; the refer logit is ``chi_sim = Z_t Z_a^T / e^phi + b_rho``. Its loss is Eq. 14
  (``model.training.losses.actl_loss``).
- ``LinearReferHead`` -- the baseline refer head of TransRMOT: a linear layer on the query embedding
  (the query has seen the audio only through the fused encoder memory).
- ``MotionDescriptor`` -- not in the paper, off unless ``heads.refer_motion``: how each track query's box
  moved since the previous frame, through an MLP whose last layer starts at zero, added to the unit-norm
  ``Q'_t``: ``Z_t = Norm(Norm(Q'_t) + D_t)`` in Eq. 13, which is the paper's ``Z_t`` while ``D_t = 0``.

One refer head per decoder layer, so the auxiliary losses train every layer (as the class and box
heads). The decoder sees audio only through the refer head and the fused memory (ARCHITECTURE.md).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.network.deformable_transformer import MLP
from model.network.fusion import masked_mean


class ACTLReferHead(nn.Module):
    """Eq. 12-13. ``forward(queries [B, Q, d], audio [B, M, d], audio_padding_mask) -> logits [B, Q]``."""

    def __init__(self, d_model: int, init_temperature: float = 0.07, prior_prob: float = 0.01) -> None:
        super().__init__()
        self.audio_proj = nn.Linear(d_model, d_model)  # W_q and b_a of Eq. 12
        # e^phi of Eq. 13, phi learnable; initialised so that e^phi = init_temperature.
        self.log_temperature = nn.Parameter(torch.tensor(math.log(init_temperature)))
        # b_rho of Eq. 13; initialised to the focal-loss prior so training starts with few positives.
        self.bias = nn.Parameter(torch.tensor(-math.log((1 - prior_prob) / prior_prob)))

    def audio_embedding(self, audio: Tensor, audio_padding_mask: Tensor | None) -> Tensor:
        """``Z_a`` of Eq. 12: ``[B, M, d] -> [B, d]``, unit norm."""
        pooled = masked_mean(audio, audio_padding_mask).squeeze(1)  # Q_a = Avg(F'_a), [B, d]
        return F.normalize(self.audio_proj(pooled), dim=-1)

    def forward(self, queries: Tensor, audio: Tensor, audio_padding_mask: Tensor | None = None) -> Tensor:
        z_audio = self.audio_embedding(audio, audio_padding_mask)  # [B, d]
        z_track = F.normalize(queries, dim=-1)  # Z_t, [B, Q, d]
        similarity = torch.einsum("bqd,bd->bq", z_track, z_audio)  # Z_t Z_a^T, [B, Q]
        return similarity / self.log_temperature.exp() + self.bias


class LinearReferHead(nn.Module):
    """TransRMOT's refer head. ``forward(queries [B, Q, d], audio, audio_padding_mask) -> [B, Q]``."""

    def __init__(self, d_model: int, prior_prob: float = 0.01) -> None:
        super().__init__()
        self.linear = nn.Linear(d_model, 1)
        nn.init.constant_(self.linear.bias, -math.log((1 - prior_prob) / prior_prob))

    def forward(self, queries: Tensor, audio: Tensor, audio_padding_mask: Tensor | None = None) -> Tensor:
        return self.linear(queries).squeeze(-1)


class MotionDescriptor(nn.Module):
    """``forward(boxes_cxcywh [B, Q, 4], previous_cxcywh [B, T, 4]) -> [B, Q, d]``: how each of the first ``T``
    queries' (the track queries') box moved since the previous frame, through a 2-layer MLP.

    The motion of track ``i`` is ``(dcx / w, dcy / h, log(w / w'), log(h / h'))`` of its box now against
    its box ``'`` in the previous frame (the reference box it started from), times ``scale`` so that a few
    pixels count, plus a 1 marking a track; the ``Q - T`` detect queries have no past and get zeros. The
    last layer is zero at initialisation, so a model fine-tuned with it starts as the one without.
    """

    FEATURES = 5

    def __init__(self, d_model: int, scale: float = 10.0) -> None:
        super().__init__()
        self.scale = scale
        self.mlp = MLP(self.FEATURES, d_model, d_model, 2)
        nn.init.zeros_(self.mlp.layers[-1].weight)
        nn.init.zeros_(self.mlp.layers[-1].bias)

    def forward(self, boxes_cxcywh: Tensor, previous_cxcywh: Tensor) -> Tensor:
        num_tracks = previous_cxcywh.shape[1]
        now = boxes_cxcywh[:, :num_tracks]
        before = previous_cxcywh.clamp(min=1e-4)
        shift = (now[..., :2] - before[..., :2]) / before[..., 2:]
        size = torch.log(now[..., 2:].clamp(min=1e-4) / before[..., 2:])
        track = torch.ones_like(shift[..., :1])
        motion = torch.cat([shift * self.scale, size * self.scale, track], dim=-1)  # [B, T, 5]
        detect = boxes_cxcywh.new_zeros(boxes_cxcywh.shape[0], boxes_cxcywh.shape[1] - num_tracks, self.FEATURES)
        return self.mlp(torch.cat([motion, detect], dim=1))  # [B, Q, 5] -> [B, Q, d]


def make_class_embed(d_model: int, num_classes: int, prior_prob: float) -> nn.Linear:
    """Deformable DETR's class head with the focal-loss prior bias."""
    layer = nn.Linear(d_model, num_classes)
    nn.init.constant_(layer.bias, -math.log((1 - prior_prob) / prior_prob))
    return layer


def make_bbox_embed(d_model: int) -> MLP:
    """Deformable DETR's 3-layer box MLP, last layer zeroed so refinement starts from the reference."""
    mlp = MLP(d_model, d_model, 4, 3)
    nn.init.zeros_(mlp.layers[-1].weight)
    nn.init.zeros_(mlp.layers[-1].bias)
    return mlp


def build_heads(cfg, num_layers: int) -> tuple[nn.ModuleList, nn.ModuleList, nn.ModuleList]:
    """Class, box and refer heads, one of each per decoder layer (not shared, as with box refinement)."""
    d_model = cfg.transformer.d_model
    heads = cfg.heads
    class_embed = nn.ModuleList(
        make_class_embed(d_model, heads.num_classes, heads.prior_prob) for _ in range(num_layers)
    )
    bbox_embed = nn.ModuleList(make_bbox_embed(d_model) for _ in range(num_layers))
    if heads.refer_head == "actl":
        refer = [ACTLReferHead(d_model, heads.actl_init_temperature, heads.prior_prob) for _ in range(num_layers)]
    else:
        refer = [LinearReferHead(d_model, heads.prior_prob) for _ in range(num_layers)]
    return class_embed, bbox_embed, nn.ModuleList(refer)
