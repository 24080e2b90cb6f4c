"""Sine positional encoding of the visual feature maps (paper Sec. 3.1, "Audio-visual Feature Decoding").

EchoTrack decodes with Deformable DETR, whose encoder adds DETR's 2-D sine embedding to every feature
level (Carion et al. 2020, Sec. 3.2 and App. A.4; Zhu et al. 2021). For a pixel ``(i, j)`` of an
``H x W`` map and ``F = num_pos_feats``, with the normalised coordinates used by Deformable DETR
(``normalize=True``; note the ``- 0.5``, which centres the coordinate on the pixel)::

    y = (i + 0.5) / (H + eps) * scale,   x = (j + 0.5) / (W + eps) * scale,   eps = 1e-6
    w_k = temperature ** (2 * (k // 2) / F)
    pos[k]     = sin(y / w_k) if k is even else cos(y / w_k)        for k in [0, F)
    pos[F + k] = sin(x / w_k) if k is even else cos(x / w_k)

(``normalize=False`` uses ``y = i + 1`` and ``x = j + 1``.) Our frames are resized to a fixed size and
never padded, so there is no mask argument: every position is valid.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from echotrack.config import EchoTrackConfig

_EPS = 1e-6


class PositionEmbeddingSine(nn.Module):
    """DETR's sine embedding, ``num_pos_feats`` channels for y followed by ``num_pos_feats`` for x.

    Args:
        num_pos_feats: channels per axis ``F`` (even); the output has ``2 * F`` channels, i.e.
            ``num_pos_feats = d_model // 2``.
        temperature: base of the geometric frequency progression.
        normalize: scale the coordinates to ``[0, scale]`` (Deformable DETR's choice) instead of using
            raw pixel indices.
        scale: range of the normalised coordinates.
    """

    def __init__(self, num_pos_feats: int, temperature: int = 10000, normalize: bool = True,
                 scale: float = 2 * math.pi) -> None:
        super().__init__()
        if num_pos_feats <= 0 or num_pos_feats % 2:
            raise ValueError(f"num_pos_feats must be a positive even number, got {num_pos_feats}")
        self.num_pos_feats = num_pos_feats
        self.temperature = temperature
        self.normalize = normalize
        self.scale = scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` [B, C, H, W] (only its shape, device and dtype are used) -> pos [B, 2F, H, W]."""
        if x.dim() != 4:
            raise ValueError(f"x must be [B, C, H, W], got shape {tuple(x.shape)}")
        B, _, H, W = x.shape
        y_embed = torch.arange(1, H + 1, device=x.device, dtype=torch.float32)  # [H]
        x_embed = torch.arange(1, W + 1, device=x.device, dtype=torch.float32)  # [W]
        if self.normalize:
            y_embed = (y_embed - 0.5) / (H + _EPS) * self.scale
            x_embed = (x_embed - 0.5) / (W + _EPS) * self.scale

        dim_t = torch.arange(self.num_pos_feats, device=x.device, dtype=torch.float32)  # [F]
        dim_t = self.temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / self.num_pos_feats)

        pos_y = y_embed[:, None] / dim_t  # [H, F]
        pos_x = x_embed[:, None] / dim_t  # [W, F]
        # interleave sin (even channels) and cos (odd channels): [H, F/2, 2] -> [H, F]
        pos_y = torch.stack((pos_y[:, 0::2].sin(), pos_y[:, 1::2].cos()), dim=2).flatten(1)
        pos_x = torch.stack((pos_x[:, 0::2].sin(), pos_x[:, 1::2].cos()), dim=2).flatten(1)
        pos = torch.cat(
            (pos_y[:, None, :].expand(H, W, self.num_pos_feats),  # [H, W, F]
             pos_x[None, :, :].expand(H, W, self.num_pos_feats)),  # [H, W, F]
            dim=2,
        )  # [H, W, 2F]
        pos = pos.permute(2, 0, 1)[None].expand(B, -1, -1, -1)  # [B, 2F, H, W]
        return pos.to(x.dtype)


def build_position_encoding(cfg: EchoTrackConfig) -> PositionEmbeddingSine:
    """The sine embedding with ``2 * num_pos_feats == transformer.d_model`` channels."""
    d_model = cfg.transformer.d_model
    if d_model % 2:
        raise ValueError(f"transformer.d_model must be even for the sine position encoding, got {d_model}")
    return PositionEmbeddingSine(num_pos_feats=d_model // 2, normalize=True)
