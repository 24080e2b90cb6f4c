"""MOTR's query interaction module (QIM): the track queries of frame t-1 for frame t (paper Sec. 3.1,
"frame propagation mechanism based on self-attention", following MOTR, Zeng et al. 2022).

A track query is carried as three small arrays per live track:

- ``hs`` -- the decoder's output embedding for it at frame t-1,
- ``query_pos`` -- its positional query,
- ``tgt`` -- its content query (the decoder input at t-1).

QIM lets the carried tracks attend to each other (so two tracks learn not to follow the same object),
then updates the content query from the attended output embedding and, optionally, the positional query:

    q = k = query_pos + hs;    x = Norm(hs + SelfAttn(q, k, hs));    x = Norm(x + FFN(x))
    tgt' = Norm(tgt + FFN_feat(x));    query_pos' = Norm(query_pos + FFN_pos(x))

QIM runs at the *start* of frame t, inside the decoder graph of the ONNX export, so the state between
frames is only these arrays (plus each track's box, the next reference point).
"""

from __future__ import annotations

from torch import Tensor, nn


def _ffn(d_model: int, d_ffn: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_model, d_ffn), nn.ReLU(), nn.Dropout(dropout), nn.Linear(d_ffn, d_model))


class QueryInteraction(nn.Module):
    def __init__(self, d_model: int, num_heads: int, d_ffn: int, dropout: float = 0.0,
                 update_query_pos: bool = True) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout, batch_first=True)
        self.norm_attn = nn.LayerNorm(d_model)
        self.ffn = _ffn(d_model, d_ffn, dropout)
        self.norm_ffn = nn.LayerNorm(d_model)
        self.ffn_feat = _ffn(d_model, d_ffn, dropout)
        self.norm_feat = nn.LayerNorm(d_model)
        self.update_query_pos = update_query_pos
        if update_query_pos:
            self.ffn_pos = _ffn(d_model, d_ffn, dropout)
            self.norm_pos = nn.LayerNorm(d_model)

    def forward(self, hs: Tensor, query_pos: Tensor, tgt: Tensor) -> tuple[Tensor, Tensor]:
        """``hs, query_pos, tgt``: ``[B, T, d]`` -> ``(tgt', query_pos')``, both ``[B, T, d]``.

        ``T`` may be 0 (no live tracks): the outputs are then empty too.
        """
        q = k = query_pos + hs
        attended, _ = self.self_attn(q, k, hs, need_weights=False)  # [B, T, d]
        x = self.norm_attn(hs + attended)
        x = self.norm_ffn(x + self.ffn(x))
        new_tgt = self.norm_feat(tgt + self.ffn_feat(x))
        new_pos = self.norm_pos(query_pos + self.ffn_pos(x)) if self.update_query_pos else query_pos
        return new_tgt, new_pos


def build_query_interaction(cfg) -> QueryInteraction:
    t = cfg.transformer
    return QueryInteraction(t.d_model, t.num_heads, t.dim_feedforward, t.dropout)
