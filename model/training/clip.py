"""The MOTR training step over one clip (2 consecutive frames of one video, one spoken expression).

Frame by frame: the model sees the track queries carried from the previous frame plus its detect
queries; ``ClipCriterion.frame_loss`` keeps every tracked object on its query and Hungarian-matches the
new objects to detect queries; the matched queries become the next frame's track queries. As in MOTR,
training perturbs that hand-over so the model learns the inference-time lifecycle: a carried track is
dropped with probability ``track_drop_prob`` (its object must be re-detected) and, with probability
``track_fp_prob``, the highest-scoring unmatched detect query is carried as a false-positive track that
follows no object (it must learn to let it die).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from model.network.echotrack import EchoTrack, TrackQueries
from model.training.losses import ClipCriterion, FrameTargets

NO_OBJECT_ID = -1  # obj id of a false-positive track query: it follows no ground-truth object


def clip_loss(
    model: EchoTrack,
    criterion: ClipCriterion,
    images: Tensor,
    query_inputs: tuple[Tensor, ...],
    targets: list[FrameTargets],
    track_drop_prob: float = 0.0,
    track_fp_prob: float = 0.0,
    generator: torch.Generator | None = None,
    query_loss: Callable[[Tensor, Tensor], Tensor] | None = None,
) -> dict[str, Tensor]:
    """Loss of one clip.

    Args:
        images: ``[T, 3, H, W]`` the clip's frames, normalised.
        query_inputs: what ``model.encode_query`` takes, batch 1 (``waveform_16k [1, S]``, mask).
        targets: one ``FrameTargets`` per frame.
        query_loss: optional auxiliary loss on the encoded query, ``(features, padding_mask) -> scalar``
            (already weighted; the speech bag-of-words term of ``model.training.speech_warmup``), returned as
            ``"loss_words"`` and added to ``"loss"``.
    Returns:
        the criterion's loss dict averaged over frames; ``"loss"`` is the weighted total to minimise.
    """
    if images.shape[0] != len(targets):
        raise ValueError(f"clip has {images.shape[0]} frames but {len(targets)} targets")
    audio, audio_mask = model.encode_query(*query_inputs)
    tracks = TrackQueries.empty(1, model.d_model, images.device)
    track_obj_ids = torch.zeros(0, dtype=torch.long, device=images.device)
    frame_losses = []
    for t in range(images.shape[0]):
        features = model.encode_frame(images[t : t + 1])
        out = model(features, audio, audio_mask, tracks)
        losses, assignment = criterion.frame_loss(
            out.pred_logits[:, 0], out.pred_boxes[:, 0], out.refer_logits[:, 0],
            out.num_track_queries, track_obj_ids, targets[t],
        )
        frame_losses.append(losses)
        if t + 1 == images.shape[0]:
            break
        keep_idx, keep_ids = assignment.query_idx, assignment.track_obj_ids
        if track_drop_prob > 0 and len(keep_idx) > 0:
            kept = torch.rand(len(keep_idx), generator=generator) >= track_drop_prob
            keep_idx, keep_ids = keep_idx[kept], keep_ids[kept]
        if track_fp_prob > 0 and float(torch.rand((), generator=generator)) < track_fp_prob:
            fp = _best_unmatched_detect_query(out.pred_logits[-1, 0], out.num_track_queries, assignment.query_idx)
            if fp is not None:
                keep_idx = torch.cat([keep_idx, fp.view(1)])
                keep_ids = torch.cat([keep_ids, keep_ids.new_full((1,), NO_OBJECT_ID)])
        tracks = out.carry(keep_idx)
        track_obj_ids = keep_ids
    losses = criterion.clip_loss(frame_losses)
    if query_loss is not None:
        losses["loss_words"] = query_loss(audio, audio_mask)
        losses["loss"] = losses["loss"] + losses["loss_words"]
    return losses


def _best_unmatched_detect_query(logits: Tensor, num_tracks: int, matched: Tensor) -> Tensor | None:
    scores = logits.detach().sigmoid().max(dim=-1).values  # [Q]
    scores[:num_tracks] = -1.0
    scores[matched] = -1.0
    best = scores.argmax()
    return best if scores[best] >= 0 else None
