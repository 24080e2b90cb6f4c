"""Deformable DETR encoder and decoder (paper Sec. 3.1, "Audio-visual Feature Decoding").

EchoTrack, like MOTR and TransRMOT, decodes the fused audio-visual features with Deformable DETR
(Zhu et al. 2021) with iterative bounding-box refinement. The EchoTrack paper gives no equations for this
part; the ones implemented here are Zhu et al.'s:

- multi-scale deformable attention, their Eq. (3)::

      MSDeformAttn(z_q, p_q, {x^l}) = sum_m W_m [ sum_l sum_k A_mlqk * W'_m x^l(phi_l(p_q) + Δp_mlqk) ]

  computed in pure PyTorch with ``F.grid_sample`` (bilinear, zero padding, ``align_corners=False``),
  which is also the ONNX path (opset >= 16);
- the encoder (self deformable attention over all levels) and the decoder (query self-attention, then
  deformable cross-attention), both post-norm;
- iterative box refinement (their Sec. 4.1 and App. A.4): ``b_l = sigmoid(Δb_l + sigmoid^-1(b_{l-1}))``.

ONNX notes: ``spatial_shapes`` is a Python list of ``(H, W)`` ints (the image size is fixed by the
config), so level sizes and offsets are static; the number of queries ``Q`` is only ever read from tensor
shapes, so it can be a dynamic dimension. Frames are never padded, so valid ratios are taken as 1.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from echotrack.config import EchoTrackConfig

SpatialShapes = list[tuple[int, int]]


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """``log(x / (1 - x))`` with ``x`` clamped to ``[0, 1]`` and both terms to ``>= eps``."""
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class MLP(nn.Module):
    """DETR's feed-forward head: ``num_layers`` linear layers with ReLU between them."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        hidden = [hidden_dim] * (num_layers - 1)
        self.num_layers = num_layers
        dims = zip([input_dim] + hidden, hidden + [output_dim])
        self.layers = nn.ModuleList(nn.Linear(n, k) for n, k in dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` [..., input_dim] -> [..., output_dim]."""
        for i, layer in enumerate(self.layers):
            x = F.relu(layer(x)) if i < self.num_layers - 1 else layer(x)
        return x


def _feed_forward_modules(d_model: int, d_ffn: int, dropout: float
                          ) -> tuple[nn.Linear, nn.Dropout, nn.Linear, nn.Dropout, nn.LayerNorm]:
    """The post-norm FFN sub-layer of a Deformable DETR layer, in the order it runs (:func:`_feed_forward`):
    ``linear1 [d -> d_ffn]``, its dropout, ``linear2 [d_ffn -> d]``, the residual's dropout and the norm."""
    return (nn.Linear(d_model, d_ffn), nn.Dropout(dropout), nn.Linear(d_ffn, d_model), nn.Dropout(dropout),
            nn.LayerNorm(d_model))


def _feed_forward(x: torch.Tensor, linear1: nn.Linear, dropout: nn.Dropout, linear2: nn.Linear,
                  residual_dropout: nn.Dropout, norm: nn.LayerNorm) -> torch.Tensor:
    """``norm(x + residual_dropout(linear2(dropout(relu(linear1(x))))))``: [B, S, d] -> [B, S, d]."""
    return norm(x + residual_dropout(linear2(dropout(F.relu(linear1(x))))))


def _check_spatial_shapes(spatial_shapes: SpatialShapes, num_tokens: int, name: str) -> None:
    total = sum(h * w for h, w in spatial_shapes)
    if total != num_tokens:
        raise ValueError(f"{name} has {num_tokens} tokens but spatial_shapes {spatial_shapes} sum to {total}")


def ms_deform_attn_core(value: torch.Tensor, spatial_shapes: SpatialShapes, sampling_grids: torch.Tensor,
                        attention_weights: torch.Tensor) -> torch.Tensor:
    """Multi-scale deformable attention without projections (Zhu et al. Eq. 3, inner sums).

    Every argument is already in the layout ``F.grid_sample`` reads, heads and points before queries, so
    that each level's slice is contiguous and no per-level transpose or coordinate arithmetic is left in
    the loop (in ONNX Runtime those copies and broadcasts cost more than the sampling itself). Points come
    before queries so that the weighted sum over them runs along an outer axis, vectorised over the
    queries (summing a last axis of 2 or 4 is what ORT's ``ReduceSum`` does worst).

    Args:
        value: [B, nH, dh, S], the levels flattened row-major and concatenated (``S = sum H_l * W_l``).
        spatial_shapes: ``[(H_l, W_l)]`` for the ``nL`` levels, in the order of ``value``.
        sampling_grids: [B, nH, nL, nP, Q, 2] ``(x, y)`` in grid_sample's coordinates: ``(-1, -1)`` is the
            top-left corner of the map, ``(1, 1)`` the bottom-right one (``align_corners=False``); outside
            samples read zeros.
        attention_weights: [B, nH, nL, nP, Q], normalised over ``(nL, nP)`` by the caller.

    Returns:
        [B, Q, nH * dh], heads concatenated.
    """
    B, nH, dh, _ = value.shape
    Q = sampling_grids.shape[4]
    value_list = value.split([h * w for h, w in spatial_shapes], dim=-1)  # nL x [B, nH, dh, H_l*W_l]
    output = None
    for level, (h, w) in enumerate(spatial_shapes):
        value_l = value_list[level].reshape(B * nH, dh, h, w)
        grid_l = sampling_grids[:, :, level].flatten(0, 1)  # [B*nH, nP, Q, 2]
        sampled = F.grid_sample(value_l, grid_l, mode="bilinear", padding_mode="zeros",
                                align_corners=False)  # [B*nH, dh, nP, Q]
        weights_l = attention_weights[:, :, level].flatten(0, 1).unsqueeze(1)  # [B*nH, 1, nP, Q]
        # Accumulate level by level (no [.., nL*nP] stack: that copy dominated the ONNX graph's time).
        contribution = (sampled * weights_l).sum(2)  # [B*nH, dh, Q]
        output = contribution if output is None else output + contribution
    return output.reshape(B, nH * dh, Q).transpose(1, 2)  # [B, Q, nH*dh]


class MSDeformAttn(nn.Module):
    """Multi-scale deformable attention module (Zhu et al. Eq. 3), with their initialisation.

    Args:
        d_model: feature width ``d``.
        n_levels: number of feature levels ``nL``.
        n_heads: attention heads ``nH`` (must divide ``d_model``).
        n_points: sampling points ``nP`` per head and level.
    """

    def __init__(self, d_model: int, n_levels: int, n_heads: int, n_points: int) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} must be divisible by n_heads {n_heads}")
        self.d_model = d_model
        self.n_levels = n_levels
        self.n_heads = n_heads
        self.n_points = n_points
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        """Zero offset weights; offset biases on a grid: head ``m`` points along direction ``2πm / nH``
        (scaled so that the larger coordinate is 1) at distances ``1..nP``; uniform attention at start."""
        nn.init.constant_(self.sampling_offsets.weight, 0.0)
        thetas = torch.arange(self.n_heads, dtype=torch.float32) * (2.0 * math.pi / self.n_heads)
        grid = torch.stack([thetas.cos(), thetas.sin()], -1)  # [nH, 2]
        grid = grid / grid.abs().max(-1, keepdim=True)[0]
        grid = grid.view(self.n_heads, 1, 1, 2).repeat(1, self.n_levels, self.n_points, 1)  # [nH, nL, nP, 2]
        grid = grid * torch.arange(1, self.n_points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.flatten())
        nn.init.constant_(self.attention_weights.weight, 0.0)
        nn.init.constant_(self.attention_weights.bias, 0.0)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.constant_(self.value_proj.bias, 0.0)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.constant_(self.output_proj.bias, 0.0)

    def _sampling_grids(self, query: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor | None
                        ) -> torch.Tensor:
        """``g = sampling_offsets(query) * scale + shift`` in the sampling layout [B, nH, nL, nP, Q, 2].

        ``scale`` [nL, 2] is folded into the projection's weight and bias, and ``shift`` [B or 1, Q, nL, 2]
        (or None for 0) is added in the projection's own [B, Q, nH*nL*nP*2] layout, so that in ONNX the
        encoder's (whose shift is a constant) becomes one Gemm with no per-sample division or 6-d broadcast.
        """
        B, Q, _ = query.shape
        nH, nL, nP = self.n_heads, self.n_levels, self.n_points
        per_output = scale[None, :, None, :].expand(nH, nL, nP, 2).reshape(-1)  # the rows' (h, l, p, xy) order
        offsets = F.linear(query, self.sampling_offsets.weight * per_output[:, None],
                           self.sampling_offsets.bias * per_output)  # [B, Q, nH*nL*nP*2]
        if shift is not None:
            offsets = offsets + shift[:, :, None, :, None, :].expand(-1, -1, nH, -1, nP, -1).reshape(
                shift.shape[0], Q, -1)
        return offsets.view(B, Q, nH, nL, nP, 2).permute(0, 2, 3, 4, 1, 5)

    def forward(self, query: torch.Tensor, reference_points: torch.Tensor, input_flatten: torch.Tensor,
                spatial_shapes: SpatialShapes, input_padding_mask: torch.Tensor | None = None
                ) -> torch.Tensor:
        """Attend from each query to ``nL * nP`` sampled points per head.

        Args:
            query: [B, Q, d] (position embedding already added).
            reference_points: [B, Q, nL, 2] normalised ``(x, y)``, sampled at ``ref + offset / (W_l, H_l)``
                (offsets in pixels of each level); or [B, Q, nL, 4] normalised ``(cx, cy, w, h)`` boxes,
                sampled at ``ref[:2] + offset / nP * ref[2:] * 0.5``.
            input_flatten: [B, S, d] the flattened levels.
            spatial_shapes: ``[(H_l, W_l)]``, ``sum H_l * W_l == S``.
            input_padding_mask: [B, S] bool, True at padded positions (they contribute zero), or None.

        Returns:
            [B, Q, d].
        """
        B, Q, _ = query.shape
        S = input_flatten.shape[1]
        nH, nL, nP = self.n_heads, self.n_levels, self.n_points
        _check_spatial_shapes(spatial_shapes, S, "input_flatten")
        if len(spatial_shapes) != nL:
            raise ValueError(f"spatial_shapes has {len(spatial_shapes)} levels, the module expects {nL}")
        if reference_points.dim() != 4 or reference_points.shape[2] != nL:
            raise ValueError(f"reference_points must be [B, Q, {nL}, 2 or 4], "
                             f"got {tuple(reference_points.shape)}")

        value = self.value_proj(input_flatten)  # [B, S, d]
        if input_padding_mask is not None:
            value = value.masked_fill(input_padding_mask[..., None], 0.0)
        value = value.view(B, S, nH, self.d_model // nH).permute(0, 2, 3, 1)  # [B, nH, dh, S]
        weights = self.attention_weights(query).view(B, Q, nH, nL * nP).softmax(-1)  # [B, Q, nH, nL*nP]
        weights = weights.view(B, Q, nH, nL, nP).permute(0, 2, 3, 4, 1)  # [B, nH, nL, nP, Q]

        # grid_sample reads g = 2 * loc - 1, affine in the offsets in both cases.
        if reference_points.shape[-1] == 2:
            # loc = ref + offset / (W_l, H_l)  ->  g = offset * 2 / (W_l, H_l) + (2 ref - 1)
            scale = torch.tensor([[2.0 / w, 2.0 / h] for h, w in spatial_shapes], dtype=query.dtype,
                                 device=query.device)  # [nL, 2] as (x, y)
            grids = self._sampling_grids(query, scale, 2 * reference_points - 1)
        elif reference_points.shape[-1] == 4:
            # loc = ref_xy + offset / nP * ref_wh * 0.5  ->  g = (offset / nP) * ref_wh + (2 ref_xy - 1)
            scale = torch.full((nL, 2), 1.0 / nP, dtype=query.dtype, device=query.device)
            ref = reference_points.permute(0, 2, 1, 3)[:, None, :, None, :, :]  # [B, 1, nL, 1, Q, 4]
            grids = self._sampling_grids(query, scale, None) * ref[..., 2:] + (2 * ref[..., :2] - 1)
        else:
            raise ValueError(f"reference_points must end in 2 or 4 coordinates, "
                             f"got {reference_points.shape[-1]}")
        output = ms_deform_attn_core(value, spatial_shapes, grids, weights)  # [B, Q, d]
        return self.output_proj(output)


class DeformableEncoderLayer(nn.Module):
    """Self deformable attention over all levels, then an FFN; post-norm (Deformable DETR)."""

    def __init__(self, d_model: int, d_ffn: int, dropout: float, n_levels: int, n_heads: int,
                 n_points: int) -> None:
        super().__init__()
        self.self_attn = MSDeformAttn(d_model, n_levels, n_heads, n_points)
        self.dropout1 = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.linear1, self.dropout2, self.linear2, self.dropout3, self.norm2 = _feed_forward_modules(
            d_model, d_ffn, dropout)

    def forward(self, src: torch.Tensor, pos: torch.Tensor, reference_points: torch.Tensor,
                spatial_shapes: SpatialShapes, padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``src``, ``pos`` [B, S, d]; ``reference_points`` [B or 1, S, nL, 2] -> [B, S, d]."""
        attended = self.self_attn(src + pos, reference_points, src, spatial_shapes, padding_mask)
        src = self.norm1(src + self.dropout1(attended))
        return _feed_forward(src, self.linear1, self.dropout2, self.linear2, self.dropout3, self.norm2)


class DeformableEncoder(nn.Module):
    """``num_layers`` copies of ``layer``; every token attends around its own pixel centre."""

    def __init__(self, layer: DeformableEncoderLayer, num_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))
        self.num_layers = num_layers

    @staticmethod
    def get_reference_points(spatial_shapes: SpatialShapes, valid_ratios: torch.Tensor | None,
                             device: torch.device | str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Pixel centres of every level, normalised: token ``(i, j)`` of level ``l`` -> ``((j + 0.5) / W_l,
        (i + 0.5) / H_l)``, repeated for each of the ``nL`` levels it samples.

        Args:
            spatial_shapes: ``[(H_l, W_l)]``.
            valid_ratios: [B, nL, 2] fraction ``(w, h)`` of each level that is not padding, or None for
                unpadded inputs (ratio 1; EchoTrack's frames are never padded).
            device, dtype: of the result.

        Returns:
            [B, S, nL, 2] with ``valid_ratios``, else [1, S, nL, 2] (broadcast over the batch).
        """
        refs = []
        for level, (h, w) in enumerate(spatial_shapes):
            ref_y, ref_x = torch.meshgrid(torch.linspace(0.5, h - 0.5, h, dtype=dtype, device=device),
                                          torch.linspace(0.5, w - 0.5, w, dtype=dtype, device=device),
                                          indexing="ij")  # [H, W] each
            ref_y = ref_y.reshape(-1)[None] / h  # [1, H*W]
            ref_x = ref_x.reshape(-1)[None] / w  # [1, H*W]
            if valid_ratios is not None:
                ref_y = ref_y / valid_ratios[:, None, level, 1]  # [B, H*W]
                ref_x = ref_x / valid_ratios[:, None, level, 0]  # [B, H*W]
            refs.append(torch.stack((ref_x, ref_y), -1))  # [B or 1, H*W, 2]
        reference_points = torch.cat(refs, 1)  # [B or 1, S, 2]
        if valid_ratios is None:
            return reference_points[:, :, None].expand(-1, -1, len(spatial_shapes), -1)  # [1, S, nL, 2]
        return reference_points[:, :, None] * valid_ratios[:, None]  # [B, S, nL, 2]

    def forward(self, src: torch.Tensor, pos: torch.Tensor, spatial_shapes: SpatialShapes,
                padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``src``, ``pos`` [B, S, d] (``pos`` includes the level embedding); ``padding_mask`` [B, S]
        bool or None -> memory [B, S, d]. Valid ratios are taken as 1 (no padding in the image)."""
        _check_spatial_shapes(spatial_shapes, src.shape[1], "src")
        reference_points = self.get_reference_points(spatial_shapes, None, src.device, src.dtype)
        output = src
        for layer in self.layers:
            output = layer(output, pos, reference_points, spatial_shapes, padding_mask)
        return output


class DeformableDecoderLayer(nn.Module):
    """Query self-attention, deformable cross-attention to the memory, FFN; post-norm (Deformable DETR).

    The self-attention is where MOTR's frame propagation happens: track queries carried from frame
    ``t-1`` and detect queries attend to each other (paper Sec. 3.1).
    """

    def __init__(self, d_model: int, d_ffn: int, dropout: float, n_levels: int, n_heads: int,
                 n_points: int) -> None:
        super().__init__()
        self.cross_attn = MSDeformAttn(d_model, n_levels, n_heads, n_points)
        self.dropout1 = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.self_attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.dropout2 = nn.Dropout(dropout)
        self.norm2 = nn.LayerNorm(d_model)
        self.linear1, self.dropout3, self.linear2, self.dropout4, self.norm3 = _feed_forward_modules(
            d_model, d_ffn, dropout)

    def forward(self, tgt: torch.Tensor, query_pos: torch.Tensor, reference_points: torch.Tensor,
                memory: torch.Tensor, spatial_shapes: SpatialShapes,
                memory_padding_mask: torch.Tensor | None = None,
                self_attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """One decoder layer.

        Args:
            tgt, query_pos: [B, Q, d].
            reference_points: [B, Q, nL, 2 or 4] (see ``MSDeformAttn.forward``).
            memory: [B, S, d]; ``memory_padding_mask`` [B, S] bool (True = padded) or None.
            self_attn_mask: [Q, Q] bool, True where query ``i`` may NOT attend to key ``j``; or None.

        Returns:
            [B, Q, d].
        """
        q = k = tgt + query_pos
        attended = self.self_attn(q, k, tgt, attn_mask=self_attn_mask, need_weights=False)[0]
        tgt = self.norm2(tgt + self.dropout2(attended))
        attended = self.cross_attn(tgt + query_pos, reference_points, memory, spatial_shapes, memory_padding_mask)
        tgt = self.norm1(tgt + self.dropout1(attended))
        return _feed_forward(tgt, self.linear1, self.dropout3, self.linear2, self.dropout4, self.norm3)


class DeformableDecoder(nn.Module):
    """``num_layers`` copies of ``layer`` with iterative box refinement.

    Args:
        layer: the decoder layer to clone.
        num_layers: ``L``.
        bbox_embed: ``L`` box heads ``[B, Q, d] -> [B, Q, 4]`` (shared with the detection head, which
            owns their initialisation), or None to keep the input references for every layer.
    """

    def __init__(self, layer: DeformableDecoderLayer, num_layers: int,
                 bbox_embed: nn.ModuleList | None = None) -> None:
        super().__init__()
        if bbox_embed is not None and len(bbox_embed) != num_layers:
            raise ValueError(f"bbox_embed has {len(bbox_embed)} heads, expected one per layer ({num_layers})")
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))
        self.num_layers = num_layers
        self.bbox_embed = bbox_embed

    def forward(self, tgt: torch.Tensor, reference_points: torch.Tensor, memory: torch.Tensor,
                spatial_shapes: SpatialShapes, query_pos: torch.Tensor,
                memory_padding_mask: torch.Tensor | None = None,
                self_attn_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode ``Q`` queries (``Q`` may vary between calls).

        Args:
            tgt: [B, Q, d] query content.
            reference_points: [B, Q, 4] sigmoid-space ``cxcywh`` boxes (or [B, Q, 2] points, only without
                ``bbox_embed``).
            memory: [B, S, d] encoder output; ``memory_padding_mask`` [B, S] bool or None.
            spatial_shapes: ``[(H_l, W_l)]`` of the memory.
            query_pos: [B, Q, d] query position embedding.
            self_attn_mask: [Q, Q] bool, True = query ``i`` may not attend to query ``j``; or None.

        Returns:
            ``hs`` [L, B, Q, d], the output of every layer, and ``inter_references`` [L, B, Q, 4]: the
            references each layer was GIVEN, before its refinement, i.e. ``inter_references[0]`` is the
            input ``reference_points`` and ``inter_references[l]`` (``l >= 1``) is layer ``l - 1``'s
            refined box, detached. The detection head therefore computes, for every layer ``l``::

                boxes_l = sigmoid(bbox_embed[l](hs[l]) + inverse_sigmoid(inter_references[l]))

            which equals (with gradient) the refinement the decoder applied after layer ``l``, so
            ``boxes_l == inter_references[l + 1]`` in value. Without ``bbox_embed`` every entry is the
            input reference.
        """
        ref_dim = reference_points.shape[-1]
        if reference_points.dim() != 3 or ref_dim not in (2, 4):
            raise ValueError(f"reference_points must be [B, Q, 2 or 4], got {tuple(reference_points.shape)}")
        if ref_dim == 2 and self.bbox_embed is not None:
            raise ValueError("2-d reference_points are only supported without bbox_embed (no refinement)")
        _check_spatial_shapes(spatial_shapes, memory.shape[1], "memory")
        num_levels = len(spatial_shapes)

        output = tgt
        hs, references = [], []
        for lid, layer in enumerate(self.layers):
            references.append(reference_points)
            # all levels share the reference (valid ratios are 1): [B, Q, 4] -> [B, Q, nL, 4]
            reference_input = reference_points[:, :, None].expand(-1, -1, num_levels, -1)
            output = layer(output, query_pos, reference_input, memory, spatial_shapes, memory_padding_mask,
                           self_attn_mask)
            hs.append(output)
            if self.bbox_embed is not None:
                refined = (self.bbox_embed[lid](output) + inverse_sigmoid(reference_points)).sigmoid()
                reference_points = refined.detach()
        return torch.stack(hs), torch.stack(references)


class DeformableTransformer(nn.Module):
    """Deformable DETR's encoder-decoder with the learned level embedding.

    The steps are separate methods because Bi-FCFM fuses the audio with the flattened visual tokens
    between ``flatten`` and ``encode`` (paper Fig. 2, Sec. 3.2).

    Args:
        encoder, decoder: built modules.
        num_levels: ``nL`` feature levels.
        d_model: ``d``.
    """

    def __init__(self, encoder: DeformableEncoder, decoder: DeformableDecoder, num_levels: int,
                 d_model: int) -> None:
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder
        self.num_levels = num_levels
        self.d_model = d_model
        self.level_embed = nn.Parameter(torch.empty(num_levels, d_model))
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        """Deformable DETR's init: xavier on matrices, MSDeformAttn's own init, normal level embedding.
        ``decoder.bbox_embed`` is left as its owner (the detection head) initialised it."""
        layers = [*self.encoder.layers, *self.decoder.layers]
        for layer in layers:
            for p in layer.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)
        for layer in layers:
            for m in layer.modules():
                if isinstance(m, MSDeformAttn):
                    m._reset_parameters()
        nn.init.normal_(self.level_embed)

    def flatten(self, features: list[torch.Tensor], pos: list[torch.Tensor]
                ) -> tuple[torch.Tensor, torch.Tensor, SpatialShapes]:
        """Concatenate the levels into one token sequence.

        Args:
            features: ``nL`` maps [B, d, H_l, W_l].
            pos: ``nL`` position embeddings [B, d, H_l, W_l].

        Returns:
            ``src_flatten`` [B, S, d], ``pos_flatten`` [B, S, d] (level embedding added) and
            ``spatial_shapes`` ``[(H_l, W_l)]`` as Python ints.
        """
        if len(features) != self.num_levels or len(pos) != self.num_levels:
            raise ValueError(f"expected {self.num_levels} feature levels and position embeddings, "
                             f"got {len(features)} and {len(pos)}")
        src_flatten, pos_flatten, spatial_shapes = [], [], []
        for level, (src, pos_embed) in enumerate(zip(features, pos)):
            if src.dim() != 4 or src.shape[1] != self.d_model:
                raise ValueError(f"features[{level}] must be [B, {self.d_model}, H, W], "
                                 f"got {tuple(src.shape)}")
            h, w = src.shape[-2:]
            spatial_shapes.append((h, w))
            src_flatten.append(src.flatten(2).transpose(1, 2))  # [B, d, H, W] -> [B, H*W, d]
            pos_embed = pos_embed.flatten(2).transpose(1, 2)  # [B, d, H, W] -> [B, H*W, d]
            pos_flatten.append(pos_embed + self.level_embed[level].view(1, 1, -1))
        return torch.cat(src_flatten, 1), torch.cat(pos_flatten, 1), spatial_shapes  # [B, S, d] x 2

    def encode(self, src_flatten: torch.Tensor, pos_flatten: torch.Tensor, spatial_shapes: SpatialShapes,
               padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        """[B, S, d] tokens and position embeddings -> memory [B, S, d]."""
        return self.encoder(src_flatten, pos_flatten, spatial_shapes, padding_mask)

    def decode(self, tgt: torch.Tensor, reference_points: torch.Tensor, query_pos: torch.Tensor,
               memory: torch.Tensor, spatial_shapes: SpatialShapes,
               self_attn_mask: torch.Tensor | None = None, memory_padding_mask: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Queries [B, Q, d] with references [B, Q, 4] -> (``hs`` [L, B, Q, d], ``inter_references``
        [L, B, Q, 4]); see ``DeformableDecoder.forward`` for which references are returned."""
        return self.decoder(tgt, reference_points, memory, spatial_shapes, query_pos, memory_padding_mask,
                            self_attn_mask)


def build_deformable_transformer(cfg: EchoTrackConfig, bbox_embed: nn.ModuleList | None) -> DeformableTransformer:
    """The encoder-decoder from ``cfg.transformer``; ``bbox_embed`` (one per decoder layer) refines boxes."""
    t = cfg.transformer
    encoder_layer = DeformableEncoderLayer(t.d_model, t.dim_feedforward, t.dropout, t.num_feature_levels,
                                           t.num_heads, t.enc_points)
    decoder_layer = DeformableDecoderLayer(t.d_model, t.dim_feedforward, t.dropout, t.num_feature_levels,
                                           t.num_heads, t.dec_points)
    encoder = DeformableEncoder(encoder_layer, t.enc_layers)
    return DeformableTransformer(encoder, DeformableDecoder(decoder_layer, t.dec_layers, bbox_embed),
                                 t.num_feature_levels, t.d_model)
