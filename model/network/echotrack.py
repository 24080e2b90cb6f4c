"""EchoTrack: the whole network for one frame, composed from its parts (paper Sec. 3, Fig. 2).

    spoken query --AudioEncoder (HuBERT + projection)--> A  [B, M, d]                  once per query
    frame --Backbone (ResNet) + MultiScaleProjection--> V_t (4 levels)                 once per frame
    (V_t, A) --fusion (Bi-FCFM, Eq. 1-10)--> F'_v, F'_a
    F'_v --deformable encoder--> memory
    [QIM(track queries of t-1) ; detect queries] x memory --deformable decoder--> hs  (L layers)
    hs --heads--> class logits, boxes (iterative refinement), refer logits (ACTL, Eq. 12-13)

The stages are separate methods, the same split as the ONNX graphs: ``encode_query`` (audio encoder),
``encode_frame`` + ``flatten_frame`` (backbone), ``fuse`` (Bi-FCFM) and ``decode`` (deformable encoder,
query interaction, decoder, heads); ``forward`` chains the last three.
Losses live in ``model.training.losses``, the MOTR clip loop in ``model.training.clip``, the track lifecycle in
``echotrack.tracking``; none of them is in ``forward``.

Where the code differs from the paper's figure: the figure draws the fusion as a dual stream running
beside the decoder; as in the reference code, fusion runs once, after the input projection and before
the first encoder layer, and the decoder sees the audio through the fused memory and the refer head.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.network.deformable_transformer import DeformableTransformer, inverse_sigmoid


@dataclass
class TrackQueries:
    """The state carried from frame t-1 to frame t: one row per live track (``T`` rows, may be 0)."""

    hs: Tensor  # [B, T, d] decoder output embedding at t-1
    query_pos: Tensor  # [B, T, d] positional query
    tgt: Tensor  # [B, T, d] content query
    boxes_cxcywh: Tensor  # [B, T, 4] predicted box at t-1 (the reference box at t), detached

    @classmethod
    def empty(cls, batch_size: int, d_model: int, device: torch.device | str = "cpu") -> TrackQueries:
        z = torch.zeros(batch_size, 0, d_model, device=device)
        return cls(z, z.clone(), z.clone(), torch.zeros(batch_size, 0, 4, device=device))

    def __len__(self) -> int:
        return self.hs.shape[1]

    def cat(self, other: TrackQueries) -> TrackQueries:
        return TrackQueries(*(torch.cat([a, b], dim=1) for a, b in zip(self._fields(), other._fields())))

    def _fields(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.hs, self.query_pos, self.tgt, self.boxes_cxcywh


@dataclass
class FrameOutput:
    """Outputs for one frame. ``Q = T + D``: the ``T`` track queries first, then ``D`` detect queries.

    Attributes:
        pred_logits: ``[L, B, Q, C]`` class logits of every decoder layer (last = ``[-1]``).
        pred_boxes: ``[L, B, Q, 4]`` normalised ``cxcywh`` boxes of every decoder layer.
        refer_logits: ``[L, B, Q]`` refer logits of every decoder layer.
        hs: ``[B, Q, d]`` last decoder layer's query embeddings.
        query_pos, tgt: ``[B, Q, d]`` the decoder's positional and content queries (after QIM).
        num_track_queries: ``T``.
    """

    pred_logits: Tensor
    pred_boxes: Tensor
    refer_logits: Tensor
    hs: Tensor
    query_pos: Tensor
    tgt: Tensor
    num_track_queries: int

    def carry(self, query_idx: Tensor) -> TrackQueries:
        """The rows ``query_idx`` (``[T_next]``) as the next frame's track queries."""
        return TrackQueries(
            hs=self.hs[:, query_idx],
            query_pos=self.query_pos[:, query_idx],
            tgt=self.tgt[:, query_idx],
            boxes_cxcywh=self.pred_boxes[-1][:, query_idx].detach(),
        )


class EchoTrack(nn.Module):
    """The network. Constructed from built parts; ``build_echotrack(cfg)`` builds it from a config."""

    def __init__(
        self,
        backbone: nn.Module,
        input_proj: nn.Module,
        position_encoding: nn.Module,
        query_encoder: nn.Module,
        fusion: nn.Module,
        transformer: DeformableTransformer,
        class_embed: nn.ModuleList,
        bbox_embed: nn.ModuleList,
        refer_embed: nn.ModuleList,
        query_interaction: nn.Module,
        num_queries: int,
        d_model: int,
        motion_descriptor: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.backbone = backbone
        self.input_proj = input_proj
        self.position_encoding = position_encoding
        self.query_encoder = query_encoder
        self.fusion = fusion
        self.transformer = transformer
        self.class_embed = class_embed
        self.bbox_embed = bbox_embed
        self.refer_embed = refer_embed
        self.query_interaction = query_interaction
        self.motion_descriptor = motion_descriptor  # heads.refer_motion; None: the paper's refer head
        self.num_queries = num_queries
        self.d_model = d_model
        # Detect queries (Deformable DETR): a positional and a content half per query.
        self.query_embed = nn.Embedding(num_queries, 2 * d_model)
        # Reference boxes of detect queries: centre from the positional query, a learned size.
        self.reference_xy = nn.Linear(d_model, 2)
        nn.init.xavier_uniform_(self.reference_xy.weight)
        nn.init.zeros_(self.reference_xy.bias)
        self.reference_wh_logit = nn.Parameter(torch.full((num_queries, 2), float(inverse_sigmoid(torch.tensor(0.1)))))

    # ---- stage 1: the referring query, once per query ------------------------------------------
    def encode_query(self, *inputs: Tensor) -> tuple[Tensor, Tensor]:
        """Audio: ``(waveform_16k [B, S], waveform_padding_mask [B, S])``; text: ``(token_ids, mask)``.

        Returns ``(features [B, M, d], padding_mask [B, M])``.
        """
        return self.query_encoder(*inputs)

    # ---- stage 2: the frame, once per frame ------------------------------------------------------
    def encode_frame(self, images: Tensor) -> list[Tensor]:
        """``images [B, 3, H, W]`` (normalised) -> the ``transformer.num_feature_levels`` projected multi-scale
        maps of the encoder, each ``[B, d, H_l, W_l]``."""
        return self.input_proj(self.backbone(images))

    def flatten_frame(self, features: list[Tensor]) -> tuple[Tensor, list[tuple[int, int]]]:
        """Projected maps -> visual tokens ``[B, N, d]`` (the encoder's levels concatenated) and their
        ``(H_l, W_l)``."""
        src, _, spatial_shapes = self.transformer.flatten(features, features)
        return src, spatial_shapes

    # ---- stage 3: fusion, transformer, heads, once per (frame, query) ----------------------------
    def forward(
        self,
        features: list[Tensor],
        audio: Tensor,
        audio_padding_mask: Tensor | None,
        tracks: TrackQueries,
    ) -> FrameOutput:
        """One frame. ``features`` from ``encode_frame``; ``audio`` from ``encode_query``."""
        src, spatial_shapes = self.flatten_frame(features)  # [B, N, d]
        fused_visual, fused_audio = self.fuse(src, audio, audio_padding_mask)
        return self.decode(fused_visual, fused_audio, audio_padding_mask, tracks, spatial_shapes)

    def fuse(self, visual: Tensor, audio: Tensor, audio_padding_mask: Tensor | None) -> tuple[Tensor, Tensor]:
        """Audio-visual fusion, Eq. 1-10: ``[B, N, d]``, ``[B, M, d]`` -> ``F'_v [B, N, d]``, ``F'_a [B, M, d]``."""
        return self.fusion(visual, audio, None, audio_padding_mask)

    def positions(self, spatial_shapes: list[tuple[int, int]], batch_size: int, device) -> Tensor:
        """Sine position embeddings of the flattened levels plus the level embedding: ``[B, N, d]``."""
        dummies = [torch.zeros(batch_size, 1, h, w, device=device) for h, w in spatial_shapes]
        pos = [self.position_encoding(x) for x in dummies]
        _, pos_flat, _ = self.transformer.flatten(pos, pos)
        return pos_flat

    def decode(
        self,
        fused_visual: Tensor,
        fused_audio: Tensor,
        audio_padding_mask: Tensor | None,
        tracks: TrackQueries,
        spatial_shapes: list[tuple[int, int]],
    ) -> FrameOutput:
        """Deformable encoder, QIM on the carried tracks, decoder and heads (Eq. 12-13)."""
        batch_size = fused_visual.shape[0]
        pos_flat = self.positions(spatial_shapes, batch_size, fused_visual.device)
        memory = self.transformer.encode(fused_visual, pos_flat, spatial_shapes)  # [B, N, d]

        query_pos, tgt, reference_boxes = self._detect_queries(batch_size)  # [B, D, d] x2, [B, D, 4]
        num_tracks = tracks.hs.shape[1]  # T; len() would turn a dynamic T into a constant while exporting
        # QIM and the concatenation are exact no-ops for T = 0; eager mode skips them. While exporting
        # they always run: a branch on the shape would fix T in the decoder graph (T is dynamic there).
        if torch.compiler.is_exporting() or num_tracks > 0:
            track_tgt, track_pos = self.query_interaction(tracks.hs, tracks.query_pos, tracks.tgt)
            track_ref = tracks.boxes_cxcywh.clamp(1e-4, 1 - 1e-4)
            query_pos = torch.cat([track_pos, query_pos], dim=1)  # [B, T + D, d]
            tgt = torch.cat([track_tgt, tgt], dim=1)
            reference_boxes = torch.cat([track_ref, reference_boxes], dim=1)  # [B, T + D, 4]

        hs, references = self.transformer.decode(tgt, reference_boxes, query_pos, memory, spatial_shapes)
        # hs, references: [L, B, Q, d], [L, B, Q, 4] (references before each layer's refinement)
        logits, boxes, refer = [], [], []
        for layer, (h, ref) in enumerate(zip(hs, references)):
            logits.append(self.class_embed[layer](h))  # [B, Q, C]
            boxes.append((self.bbox_embed[layer](h) + inverse_sigmoid(ref)).sigmoid())  # [B, Q, 4]
            if self.motion_descriptor is not None:  # Norm(Q'_t) plus how a track's box moved since the last frame
                h = F.normalize(h, dim=-1) + self.motion_descriptor(boxes[-1].detach(), tracks.boxes_cxcywh)
            refer.append(self.refer_embed[layer](h, fused_audio, audio_padding_mask))  # [B, Q]
        return FrameOutput(
            pred_logits=torch.stack(logits),
            pred_boxes=torch.stack(boxes),
            refer_logits=torch.stack(refer),
            hs=hs[-1],
            query_pos=query_pos,
            tgt=tgt,
            num_track_queries=num_tracks,
        )

    def _detect_queries(self, batch_size: int) -> tuple[Tensor, Tensor, Tensor]:
        query_pos, tgt = self.query_embed.weight.split(self.d_model, dim=1)  # [D, d] each
        xy = self.reference_xy(query_pos)  # [D, 2] (logits)
        reference = torch.cat([xy, self.reference_wh_logit], dim=1).sigmoid()  # [D, 4] cxcywh
        expand = lambda t: t.unsqueeze(0).expand(batch_size, -1, -1)  # noqa: E731
        return expand(query_pos), expand(tgt), expand(reference)


def build_echotrack(cfg) -> EchoTrack:
    """The model for an ``EchoTrackConfig``. Reads the config; the parts' constructors do not."""
    from model.network.backbone import build_backbone, build_input_projection
    from model.network.deformable_transformer import build_deformable_transformer
    from model.network.fusion import build_fusion
    from model.network.heads import MotionDescriptor, build_heads
    from model.network.position_encoding import build_position_encoding
    from model.network.query_encoder import build_query_encoder
    from model.network.query_interaction import build_query_interaction

    backbone = build_backbone(cfg)
    class_embed, bbox_embed, refer_embed = build_heads(cfg, cfg.transformer.dec_layers)
    return EchoTrack(
        backbone=backbone,
        input_proj=build_input_projection(cfg, backbone),
        position_encoding=build_position_encoding(cfg),
        query_encoder=build_query_encoder(cfg),
        fusion=build_fusion(cfg),
        transformer=build_deformable_transformer(cfg, bbox_embed),
        class_embed=class_embed,
        bbox_embed=bbox_embed,
        refer_embed=refer_embed,
        query_interaction=build_query_interaction(cfg),
        num_queries=cfg.transformer.num_queries,
        d_model=cfg.transformer.d_model,
        motion_descriptor=MotionDescriptor(cfg.transformer.d_model) if cfg.heads.refer_motion else None,
    )


def parameter_counts(model: EchoTrack) -> dict[str, int]:
    """Parameters per component (``echotrack info``): backbone, audio encoder, fusion, transformer, heads."""
    groups = {
        "backbone": [model.backbone, model.input_proj],
        "audio_encoder": [model.query_encoder],
        "fusion": [model.fusion],
        "transformer": [model.transformer, model.query_interaction],
        "heads": [model.class_embed, model.refer_embed],
    }
    counted: set[int] = set()
    counts: dict[str, int] = {}
    for name, modules in groups.items():
        n = 0
        for module in modules:
            for p in module.parameters():
                if id(p) not in counted:
                    counted.add(id(p))
                    n += p.numel()
        counts[name] = n
    # Parameters owned by EchoTrack itself (detect queries, reference boxes) and box heads shared
    # with the decoder's refinement are counted once: box heads with the transformer.
    rest = sum(p.numel() for p in model.parameters() if id(p) not in counted)
    counts["heads"] += rest
    counts["total"] = sum(p.numel() for p in model.parameters())
    counts["trainable"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return counts
