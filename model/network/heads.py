"""Prediction heads on the decoder's query embeddings: class, box and refer (paper Sec. 3.3).

- ``ACTLReferHead`` -- Audio-visual Contrastive Tracking Learning, Eq. 12-13: the pooled fused audio
  ``Q_a = Avg(F'_a)`` is projected, ``Z_a = Norm(Q_a W_q + b_a)``; the query embedding is normalised,
  ``Z_t = Norm(Q'_t)``; the refer logit is ``chi_sim = Z_t Z_a^T / e^phi + b_rho``. Its loss is Eq. 14
  (``model.training.losses.actl_loss``).
- ``LinearReferHead`` -- the baseline refer head of TransRMOT: a linear layer on the query embedding
  (the query has seen the audio only through the fused encoder memory).
- ``BoxDescriptor`` -- not in the paper, off unless ``heads.refer_box_grid > 0``: what lies inside each
  query's box (a k x k grid of samples of the fused stride-8 map ``F'_v``, or with ``heads.refer_box_source
  = "image"`` of the normalised input frame's pixels with their variance, averaged, through an MLP whose
  last layer starts at zero), added to the unit-norm ``Q'_t``: ``Z_t = Norm(Norm(Q'_t) + D_t)`` in Eq. 13,
  which is the paper's ``Z_t`` while ``D_t = 0``. (Added to ``Q'_t`` itself, whose norm is ~12 in the edge
  model, the descriptor stayed at 2 % of it after 3,000 clips and the losses matched a run without it.)
  The query embedding alone holds little of an object's colour, the map under its box more
  (``research/diagnose.py --probe-data ... --probe-source query --probe-source box``).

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


class BoxDescriptor(nn.Module):
    """``forward(feature_map [B, c, H, W], boxes_cxcywh [B, Q, 4]) -> [B, Q, d]``.

    Samples ``grid x grid`` points spread over the central ``extent`` of each (normalised) box, bilinearly
    as the deformable attention does, averages them and maps the mean through a 2-layer MLP. The MLP's last
    layer is zero at initialisation, so a model fine-tuned with the descriptor starts as the one without.

    ``channels`` is the map's ``c``: ``d_model`` for the fused stride-8 map (``heads.refer_box_source =
    "fused"``), 3 for the normalised input image (``"image"``). ``spread=True`` also gives the MLP each
    channel's variance over the samples (for the image: an object's colour is its mean, a striped or
    occluded box has a large variance).
    """

    def __init__(self, d_model: int, grid: int, extent: float = 0.6, channels: int | None = None,
                 spread: bool = False) -> None:
        super().__init__()
        if grid < 1:
            raise ValueError(f"grid must be >= 1, got {grid}")
        self.grid = grid
        self.spread = spread
        self.register_buffer("offsets", box_offsets(grid, extent), persistent=False)
        channels = d_model if channels is None else channels
        self.mlp = MLP(channels * (2 if spread else 1), d_model, d_model, 2)
        nn.init.zeros_(self.mlp.layers[-1].weight)
        nn.init.zeros_(self.mlp.layers[-1].bias)

    def forward(self, feature_map: Tensor, boxes_cxcywh: Tensor) -> Tensor:
        return self.mlp(pool_boxes(feature_map, boxes_cxcywh, self.offsets, variance=self.spread))


class MotionDescriptor(nn.Module):
    """``forward(boxes_cxcywh [B, Q, 4], previous_cxcywh [B, T, 4]) -> [B, Q, d]``: how each of the first ``T``
    queries' (the track queries') box moved since the previous frame, through a 2-layer MLP.

    The motion of track ``i`` is ``(dcx / w, dcy / h, log(w / w'), log(h / h'))`` of its box now against
    its box ``'`` in the previous frame (the reference box it started from), times ``scale`` so that a few
    pixels count, plus a 1 marking a track; the ``Q - T`` detect queries have no past and get zeros. The
    last layer is zero at initialisation, so a model fine-tuned with it starts as the one without.

    With ``lateral`` (``heads.refer_motion_lateral``), a sixth input is the sideways shift that approaching
    or receding does not explain. Seen from a forward camera, an object at a fixed road offset drifts away
    from the image centre as it grows: ``cx - 1/2 = (cx' - 1/2) w / w'`` (``u = c + f X / Z`` and
    ``w = f W / Z``, the vanishing point in the centre column). An oncoming car in the next lane drifts
    sideways in the image as fast as a turning one, and only its position tells the two apart. The
    residual is ``(dcx - (cx' - 1/2) (w / w' - 1)) / w'``, times ``scale``: zero for an object that keeps
    its road offset.
    It enters the first layer through its own zero-initialised weights (``lateral_weight``), so the
    descriptor of a model trained without it loads unchanged and starts as it was.
    """

    FEATURES = 5

    def __init__(self, d_model: int, scale: float = 10.0, lateral: bool = False) -> None:
        super().__init__()
        self.scale = scale
        self.mlp = MLP(self.FEATURES, d_model, d_model, 2)
        nn.init.zeros_(self.mlp.layers[-1].weight)
        nn.init.zeros_(self.mlp.layers[-1].bias)
        self.lateral_weight = nn.Parameter(torch.zeros(d_model)) if lateral else None

    def forward(self, boxes_cxcywh: Tensor, previous_cxcywh: Tensor) -> Tensor:
        num_tracks = previous_cxcywh.shape[1]
        now = boxes_cxcywh[:, :num_tracks]
        before = previous_cxcywh.clamp(min=1e-4)
        shift = (now[..., :2] - before[..., :2]) / before[..., 2:]
        size = torch.log(now[..., 2:].clamp(min=1e-4) / before[..., 2:])
        track = torch.ones_like(shift[..., :1])
        motion = torch.cat([shift * self.scale, size * self.scale, track], dim=-1)  # [B, T, 5]
        detect = boxes_cxcywh.new_zeros(boxes_cxcywh.shape[0], boxes_cxcywh.shape[1] - num_tracks, self.FEATURES)
        x = torch.cat([motion, detect], dim=1)  # [B, Q, 5]
        if self.lateral_weight is None:
            return self.mlp(x)
        growth = now[..., 2:3].clamp(min=1e-4) / before[..., 2:3] - 1
        expected = (before[..., :1] - 0.5) * growth  # the drift of an object that keeps its road offset
        residual = (now[..., :1] - before[..., :1] - expected) / before[..., 2:3] * self.scale  # [B, T, 1]
        residual = torch.cat([residual, detect[..., :1]], dim=1)  # [B, Q, 1]
        first, second = self.mlp.layers
        return second(F.relu(first(x) + residual * self.lateral_weight))


def box_offsets(grid: int, extent: float = 0.6) -> Tensor:
    """Where :func:`pool_boxes` samples along each box side, as fractions of it around the centre: ``[grid]``."""
    return ((torch.arange(grid) + 0.5) / grid - 0.5) * extent


def pool_boxes(feature_map: Tensor, boxes_cxcywh: Tensor, offsets: Tensor, variance: bool = False) -> Tensor:
    """The mean of ``k x k`` bilinear samples (``k = len(offsets)``) of ``feature_map [B, d, H, W]`` in each
    normalised box of ``boxes_cxcywh [B, Q, 4]``: ``[B, Q, d]`` (:class:`BoxDescriptor` before its MLP);
    with ``variance``, the samples' (biased) variance per channel follows: ``[B, Q, 2d]``."""
    batch_size, num_queries = boxes_cxcywh.shape[:2]
    cx, cy, w, h = boxes_cxcywh.unbind(-1)  # [B, Q] each
    xs = cx.unsqueeze(-1) + w.unsqueeze(-1) * offsets  # [B, Q, k]
    ys = cy.unsqueeze(-1) + h.unsqueeze(-1) * offsets
    k = offsets.shape[0]
    grid = torch.stack([xs.unsqueeze(-2).expand(-1, -1, k, -1), ys.unsqueeze(-1).expand(-1, -1, -1, k)], dim=-1)
    grid = grid.reshape(batch_size, num_queries, k * k, 2) * 2 - 1  # grid_sample's (-1, 1) coordinates
    sampled = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    pooled = sampled.mean(-1)  # [B, d, Q, k*k] -> [B, d, Q]
    if variance:
        pooled = torch.cat([pooled, (sampled - pooled.unsqueeze(-1)).pow(2).mean(-1)], dim=1)  # [B, 2d, Q]
    return pooled.transpose(1, 2)  # [B, Q, d or 2d]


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
