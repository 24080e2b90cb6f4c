"""The MOTR clip loss with the refer / ACTL term (Sec. 3.1 "Matching and Loss Optimization", Sec. 3.3
Eq. 14, weights of Sec. 5.2).

Per frame (MOTR's "tracklet-aware label assignment"):

* a **track query** keeps the object it follows: if that object id is in this frame's ground truth it is
  assigned to it without matching; otherwise its target is "no object";
* the remaining (new) objects are Hungarian-matched (``model/training/matcher.py``) to the **detect queries** only.

Losses on the matched pairs, each normalised by ``num_boxes = max(G, 1)`` as in Deformable DETR:
``L_cls`` focal loss over all queries, ``L_l1`` and ``L_giou`` on matched boxes, and the refer term:
``actl`` = Eq. 14 on the matched (trajectory) queries' similarity logits, normalised by
``|P ∪ N|`` = the number of matched queries; ``linear`` = TransRMOT's focal refer loss over all queries.
With ``aux_loss`` every decoder layer is supervised; the track assignment is shared, the detect queries
are re-matched per layer (as MOTR does). The total is ``sum_layers(2 L_cls + 5 L_l1 + 2 L_giou + 2 L_ref)``
with the paper's weights.

Across the frames of a clip, ``clip_loss`` **averages** the per-frame losses (MOTR instead sums them and
normalises by the number of boxes in the whole clip; with 2-frame clips of one video both weigh the
frames alike up to the per-frame box count).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from echotrack.config import EchoTrackConfig
from model.network.box_ops import box_cxcywh_to_xyxy, generalized_box_iou
from model.training.matcher import HungarianMatcher, build_matcher

LOSS_TERMS = ("cls", "l1", "giou", "refer")
REFER_MODES = ("actl", "linear")
_KEY = re.compile(r"^loss_(cls|l1|giou|refer)(?:_(\d+))?$")


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Elementwise (unreduced) focal loss of RetinaNet (Lin et al., 2017), same shape as ``logits``.

    ``FL = -alpha_t (1 - p_t)^gamma log(p_t)``; ``alpha < 0`` disables the alpha weighting, and
    ``gamma = 0, alpha < 0`` is binary cross-entropy with logits.
    """
    targets = targets.to(logits.dtype)
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    return loss


def actl_loss(sim_logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """ACTL, Eq. 14: focal loss over the similarity logits of the matched trajectory queries.

    Args:
        sim_logits: ``[K]`` similarity logits ``chi_sim`` (Eq. 13) of the matched queries.
        targets: ``[K]`` float, 1 for referred objects (``P``), 0 for the others (``N``).

    Returns:
        Scalar, the sum normalised by the cardinality ``|P ∪ N| = K``; a zero that keeps the graph when
        ``K == 0``.
    """
    if sim_logits.ndim != 1 or targets.shape != sim_logits.shape:
        raise ValueError(
            f"actl_loss: expected sim_logits and targets of shape [K], got "
            f"{tuple(sim_logits.shape)} and {tuple(targets.shape)}"
        )
    if sim_logits.numel() == 0:
        return sim_logits.sum() * 0.0
    return sigmoid_focal_loss(sim_logits, targets, alpha, gamma).mean()


@dataclass
class FrameTargets:
    """Ground truth of one frame.

    Attributes:
        boxes_cxcywh: ``[G, 4]`` normalised boxes.
        labels: ``[G]`` long class indices.
        obj_ids: ``[G]`` long track identities, unique within the frame.
        referred: ``[G]`` bool, True for the objects the expression refers to.
    """

    boxes_cxcywh: Tensor
    labels: Tensor
    obj_ids: Tensor
    referred: Tensor

    def __post_init__(self) -> None:
        num_gt = self.labels.shape[0] if self.labels.ndim == 1 else -1
        if num_gt < 0 or self.labels.dtype != torch.long:
            raise ValueError(
                f"FrameTargets.labels: expected a [G] long tensor, got {tuple(self.labels.shape)}"
            )
        if self.boxes_cxcywh.shape != (num_gt, 4):
            raise ValueError(
                f"FrameTargets.boxes_cxcywh: expected [{num_gt}, 4], got {tuple(self.boxes_cxcywh.shape)}"
            )
        if self.obj_ids.shape != (num_gt,) or self.obj_ids.dtype != torch.long:
            raise ValueError(f"FrameTargets.obj_ids: expected a [{num_gt}] long tensor")
        if self.referred.shape != (num_gt,) or self.referred.dtype != torch.bool:
            raise ValueError(f"FrameTargets.referred: expected a [{num_gt}] bool tensor")
        if torch.unique(self.obj_ids).numel() != num_gt:
            raise ValueError(
                f"FrameTargets.obj_ids: ids must be unique within a frame, got {self.obj_ids.tolist()}"
            )


@dataclass
class FrameAssignment:
    """Query-to-object pairs of the last decoder layer (tracked and newly matched), sorted by query.

    Attributes:
        query_idx: ``[K]`` long query indices in ``[0, Q)``.
        gt_idx: ``[K]`` long indices into the frame's ``FrameTargets``.
        track_obj_ids: ``[K]`` long, the GT obj id of each matched query: the model carries these
            queries into the next frame as track queries following these ids.
    """

    query_idx: Tensor
    gt_idx: Tensor
    track_obj_ids: Tensor


class ClipCriterion(nn.Module):
    """MOTR's per-frame loss with the refer / ACTL term (module docstring).

    Args:
        matcher: Hungarian matcher of detect queries to new objects.
        num_classes: ``C``, the width of the class logits.
        weights: loss weights with keys ``"cls"``, ``"l1"``, ``"giou"``, ``"refer"``.
        refer_mode: ``"actl"`` (Eq. 14 on matched queries) or ``"linear"`` (TransRMOT, all queries).
        focal_alpha: alpha of every focal loss (class, refer).
        focal_gamma: gamma of every focal loss.
        aux_loss: supervise every decoder layer, not only the last one.
    """

    def __init__(
        self,
        matcher: HungarianMatcher,
        num_classes: int,
        weights: dict[str, float],
        refer_mode: str = "actl",
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        aux_loss: bool = True,
    ) -> None:
        super().__init__()
        if set(weights) != set(LOSS_TERMS):
            raise ValueError(f"weights: expected keys {list(LOSS_TERMS)}, got {sorted(weights)}")
        if refer_mode not in REFER_MODES:
            raise ValueError(f"refer_mode: expected one of {list(REFER_MODES)}, got {refer_mode!r}")
        if num_classes <= 0:
            raise ValueError(f"num_classes: must be positive, got {num_classes}")
        self.matcher = matcher
        self.num_classes = num_classes
        self.weights = dict(weights)
        self.refer_mode = refer_mode
        self.focal_alpha = focal_alpha
        self.focal_gamma = focal_gamma
        self.aux_loss = aux_loss

    # ---- assignment ---------------------------------------------------------------------------
    def _track_assignment(self, track_obj_ids: Tensor, targets: FrameTargets) -> tuple[Tensor, Tensor]:
        """Track queries whose object is present -> (query_idx ``[K_t]``, gt_idx ``[K_t]``)."""
        same = track_obj_ids[:, None] == targets.obj_ids[None, :]  # [T, G]
        if bool((same.sum(0) > 1).any()):
            raise ValueError(
                f"track_obj_ids: several track queries follow the same object ({track_obj_ids.tolist()})"
            )
        query_idx, gt_idx = same.nonzero(as_tuple=True)  # row-major: sorted by query
        return query_idx, gt_idx

    def _detect_assignment(
        self, logits: Tensor, boxes: Tensor, num_track: int, new_gt: Tensor, targets: FrameTargets
    ) -> tuple[Tensor, Tensor]:
        """Hungarian matching of detect queries ``[T, Q)`` to the new objects ``new_gt`` (``[G_new]``)."""
        det_idx, new_idx = self.matcher(
            logits[num_track:], boxes[num_track:], targets.labels[new_gt], targets.boxes_cxcywh[new_gt]
        )
        return det_idx + num_track, new_gt[new_idx]

    # ---- losses -------------------------------------------------------------------------------
    def _layer_losses(
        self,
        logits: Tensor,
        boxes: Tensor,
        refer: Tensor,
        query_idx: Tensor,
        gt_idx: Tensor,
        targets: FrameTargets,
        num_boxes: float,
    ) -> dict[str, Tensor]:
        """Losses of one decoder layer; ``logits [Q, C]``, ``boxes [Q, 4]``, ``refer [Q]``."""
        # Class: Deformable DETR's loss_labels computes sigmoid_focal_loss(...) * Q, where the focal
        # loss on [B, Q, C] is loss.mean(1).sum() / num_boxes; the mean over Q and the factor Q cancel,
        # leaving the sum over all queries and classes divided by num_boxes.
        cls_target = torch.zeros_like(logits)  # [Q, C]
        cls_target[query_idx, targets.labels[gt_idx]] = 1.0
        loss_cls = (
            sigmoid_focal_loss(logits, cls_target, self.focal_alpha, self.focal_gamma).sum() / num_boxes
        )

        src_boxes = boxes[query_idx]  # [K, 4]
        tgt_boxes = targets.boxes_cxcywh[gt_idx].to(boxes.dtype)  # [K, 4]
        loss_l1 = F.l1_loss(src_boxes, tgt_boxes, reduction="none").sum() / num_boxes
        if query_idx.numel():
            giou = torch.diag(
                generalized_box_iou(box_cxcywh_to_xyxy(src_boxes), box_cxcywh_to_xyxy(tgt_boxes))
            )
            loss_giou = (1 - giou).sum() / num_boxes
        else:
            loss_giou = boxes.sum() * 0.0

        referred = targets.referred[gt_idx].to(refer.dtype)  # [K]
        if self.refer_mode == "actl":
            loss_refer = actl_loss(refer[query_idx], referred, self.focal_alpha, self.focal_gamma)
        else:
            refer_target = torch.zeros_like(refer)  # [Q]
            refer_target[query_idx] = referred
            loss_refer = sigmoid_focal_loss(refer, refer_target, self.focal_alpha, self.focal_gamma).sum()
            loss_refer = loss_refer / num_boxes
        return {"loss_cls": loss_cls, "loss_l1": loss_l1, "loss_giou": loss_giou, "loss_refer": loss_refer}

    def frame_loss(
        self,
        pred_logits: Tensor,
        pred_boxes: Tensor,
        refer_logits: Tensor,
        num_track_queries: int,
        track_obj_ids: Tensor,
        targets: FrameTargets,
    ) -> tuple[dict[str, Tensor], FrameAssignment]:
        """Loss of one frame.

        Args:
            pred_logits: ``[L, Q, C]`` class logits of every decoder layer; queries ``[0, T)`` are track
                queries, ``[T, Q)`` detect queries.
            pred_boxes: ``[L, Q, 4]`` normalised ``cxcywh`` boxes.
            refer_logits: ``[L, Q]`` refer logits (ACTL similarity logits in ``actl`` mode).
            num_track_queries: ``T``.
            track_obj_ids: ``[T]`` long, the GT obj id each track query follows (an id absent from
                ``targets`` means "no object", e.g. for a left object or a false-positive track).
            targets: this frame's ground truth.

        Returns:
            ``(losses, assignment)``: ``loss_cls``, ``loss_l1``, ``loss_giou``, ``loss_refer`` of the last
            layer, the same suffixed ``_0`` .. ``_{L-2}`` for the aux layers when ``aux_loss``, and
            ``loss`` = the weighted total; the assignment of the last layer.
        """
        self._check_inputs(pred_logits, pred_boxes, refer_logits, num_track_queries, track_obj_ids)
        num_layers = pred_logits.shape[0]
        device = pred_logits.device
        targets = FrameTargets(
            *(t.to(device) for t in (targets.boxes_cxcywh, targets.labels, targets.obj_ids, targets.referred))
        )
        num_gt = targets.labels.shape[0]
        num_boxes = float(max(num_gt, 1))

        track_q, track_gt = self._track_assignment(track_obj_ids.to(device), targets)
        is_new = torch.ones(num_gt, dtype=torch.bool, device=device)
        is_new[track_gt] = False
        new_gt = is_new.nonzero(as_tuple=True)[0]  # [G_new]

        layers = range(num_layers) if self.aux_loss else range(num_layers - 1, num_layers)
        losses: dict[str, Tensor] = {}
        for layer in layers:
            det_q, det_gt = self._detect_assignment(
                pred_logits[layer].detach(), pred_boxes[layer].detach(), num_track_queries, new_gt, targets
            )
            query_idx = torch.cat([track_q, det_q])  # [K]
            gt_idx = torch.cat([track_gt, det_gt])  # [K]
            order = torch.argsort(query_idx)
            query_idx, gt_idx = query_idx[order], gt_idx[order]
            layer_losses = self._layer_losses(
                pred_logits[layer],
                pred_boxes[layer],
                refer_logits[layer],
                query_idx,
                gt_idx,
                targets,
                num_boxes,
            )
            suffix = "" if layer == num_layers - 1 else f"_{layer}"
            losses.update({f"{key}{suffix}": value for key, value in layer_losses.items()})
        losses["loss"] = self.weighted_total(losses)
        assignment = FrameAssignment(
            query_idx=query_idx, gt_idx=gt_idx, track_obj_ids=targets.obj_ids[gt_idx]
        )
        return losses, assignment

    def weighted_total(self, loss_dict: dict[str, Tensor]) -> Tensor:
        """``sum_k weights[term(k)] * loss_dict[k]`` over every ``loss_<term>[_<layer>]`` key."""
        total = None
        for key, value in loss_dict.items():
            match = _KEY.match(key)
            if match is None:
                continue
            term = self.weights[match.group(1)] * value
            total = term if total is None else total + term
        if total is None:
            raise ValueError(f"loss_dict: no loss_<term> keys among {sorted(loss_dict)}")
        return total

    def clip_loss(self, frame_losses: list[dict[str, Tensor]]) -> dict[str, Tensor]:
        """Average each key of the per-frame loss dicts over the frames of a clip (module docstring)."""
        if not frame_losses:
            raise ValueError("frame_losses: expected at least one frame")
        keys = set(frame_losses[0])
        for i, frame in enumerate(frame_losses):
            if set(frame) != keys:
                raise ValueError(
                    f"frame_losses[{i}]: keys {sorted(frame)} differ from frame 0's {sorted(keys)}"
                )
        num_frames = len(frame_losses)
        return {key: sum(frame[key] for frame in frame_losses) / num_frames for key in frame_losses[0]}

    def _check_inputs(
        self,
        pred_logits: Tensor,
        pred_boxes: Tensor,
        refer_logits: Tensor,
        num_track: int,
        track_obj_ids: Tensor,
    ) -> None:
        if pred_logits.ndim != 3 or pred_logits.shape[-1] != self.num_classes:
            raise ValueError(
                f"pred_logits: expected [L, Q, {self.num_classes}], got {tuple(pred_logits.shape)}"
            )
        num_layers, num_queries, _ = pred_logits.shape
        if pred_boxes.shape != (num_layers, num_queries, 4):
            raise ValueError(
                f"pred_boxes: expected [{num_layers}, {num_queries}, 4], got {tuple(pred_boxes.shape)}"
            )
        if refer_logits.shape != (num_layers, num_queries):
            raise ValueError(
                f"refer_logits: expected [{num_layers}, {num_queries}], got {tuple(refer_logits.shape)}"
            )
        if not 0 <= num_track <= num_queries:
            raise ValueError(f"num_track_queries: expected 0..{num_queries}, got {num_track}")
        if track_obj_ids.shape != (num_track,) or track_obj_ids.dtype != torch.long:
            raise ValueError(
                f"track_obj_ids: expected a [{num_track}] long tensor, got "
                f"{tuple(track_obj_ids.shape)} {track_obj_ids.dtype}"
            )


def build_criterion(cfg: EchoTrackConfig) -> ClipCriterion:
    """The clip criterion of ``cfg.loss`` / ``cfg.heads`` (paper: 2 / 5 / 2 / 2, ACTL refer head)."""
    refer_mode = cfg.heads.refer_head
    weights = {
        "cls": cfg.loss.cls_weight,
        "l1": cfg.loss.l1_weight,
        "giou": cfg.loss.giou_weight,
        "refer": cfg.loss.refer_weight if refer_mode == "linear" else cfg.loss.act_weight,
    }
    return ClipCriterion(
        matcher=build_matcher(cfg),
        num_classes=cfg.heads.num_classes,
        weights=weights,
        refer_mode=refer_mode,
        focal_alpha=cfg.loss.focal_alpha,
        focal_gamma=cfg.loss.focal_gamma,
        aux_loss=cfg.loss.aux_loss,
    )
