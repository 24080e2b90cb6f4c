"""Hungarian matching of detect queries to new ground-truth objects (Sec. 3.1, "Matching and Loss
Optimization"; MOTR / Deformable DETR's bipartite matching).

The cost of assigning query ``i`` to object ``j`` is

    C[i, j] = cost_class * (focal_pos(p_ij) - focal_neg(p_ij)) + cost_bbox * ||b_i - b_j||_1
              - cost_giou * GIoU(b_i, b_j),

with ``p_ij`` the sigmoid probability of object ``j``'s class at query ``i`` and the focal terms of
Deformable DETR's matcher. The paper's (TransRMOT's) costs are 2 / 5 / 2. Tracked objects never reach
this matcher: they keep their track query (see ``model/training/losses.py``).
"""

from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn

from echotrack.config import EchoTrackConfig
from model.network.box_ops import box_cxcywh_to_xyxy, generalized_box_iou


class HungarianMatcher(nn.Module):
    """One-to-one assignment of ``Q`` predictions to ``G`` ground-truth boxes of a single frame.

    Args:
        cost_class: weight of the focal classification cost.
        cost_bbox: weight of the L1 cost between normalised ``cxcywh`` boxes.
        cost_giou: weight of the (negated) generalised-IoU cost.
        focal_alpha: focal-loss alpha used inside the class cost.
        focal_gamma: focal-loss gamma used inside the class cost.
    """

    def __init__(
        self,
        cost_class: float = 2.0,
        cost_bbox: float = 5.0,
        cost_giou: float = 2.0,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
    ) -> None:
        super().__init__()
        if cost_class == 0 and cost_bbox == 0 and cost_giou == 0:
            raise ValueError("HungarianMatcher: cost_class, cost_bbox and cost_giou cannot all be 0")
        self.cost_class = cost_class
        self.cost_bbox = cost_bbox
        self.cost_giou = cost_giou
        self.focal_alpha = focal_alpha
        self.focal_gamma = focal_gamma

    def cost_matrix(
        self, pred_logits: Tensor, pred_boxes: Tensor, gt_labels: Tensor, gt_boxes: Tensor
    ) -> Tensor:
        """The ``[Q, G]`` assignment cost (see the module docstring)."""
        prob = pred_logits.sigmoid()  # [Q, C]
        alpha, gamma = self.focal_alpha, self.focal_gamma
        neg_cost = (1 - alpha) * prob**gamma * -(1 - prob + 1e-8).log()  # [Q, C]
        pos_cost = alpha * (1 - prob) ** gamma * -(prob + 1e-8).log()  # [Q, C]
        cost_class = pos_cost[:, gt_labels] - neg_cost[:, gt_labels]  # [Q, G]
        cost_bbox = torch.cdist(pred_boxes, gt_boxes.to(pred_boxes.dtype), p=1)  # [Q, G]
        cost_giou = -generalized_box_iou(box_cxcywh_to_xyxy(pred_boxes), box_cxcywh_to_xyxy(gt_boxes))
        return self.cost_bbox * cost_bbox + self.cost_class * cost_class + self.cost_giou * cost_giou

    @torch.no_grad()
    def forward(
        self, pred_logits: Tensor, pred_boxes: Tensor, gt_labels: Tensor, gt_boxes: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Match one frame.

        Args:
            pred_logits: ``[Q, C]`` class logits.
            pred_boxes: ``[Q, 4]`` normalised ``cxcywh`` boxes.
            gt_labels: ``[G]`` long class indices in ``[0, C)``.
            gt_boxes: ``[G, 4]`` normalised ``cxcywh`` boxes.

        Returns:
            ``(pred_idx, gt_idx)``, two ``[min(Q, G)]`` long tensors on ``pred_logits.device``, sorted by
            ``pred_idx``; empty when ``Q == 0`` or ``G == 0``.
        """
        _check_shapes(pred_logits, pred_boxes, gt_labels, gt_boxes)
        device = pred_logits.device
        num_queries, num_gt = pred_logits.shape[0], gt_labels.shape[0]
        if num_queries == 0 or num_gt == 0:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, empty.clone()
        cost = self.cost_matrix(pred_logits, pred_boxes, gt_labels, gt_boxes)  # [Q, G]
        if not bool(torch.isfinite(cost).all()):
            raise ValueError("HungarianMatcher: the cost matrix is not finite (nan/inf in pred_boxes?)")
        pred_idx, gt_idx = linear_sum_assignment(cost.cpu().float().numpy())  # sorted by pred_idx
        return (
            torch.as_tensor(pred_idx, dtype=torch.long, device=device),
            torch.as_tensor(gt_idx, dtype=torch.long, device=device),
        )


def _check_shapes(pred_logits: Tensor, pred_boxes: Tensor, gt_labels: Tensor, gt_boxes: Tensor) -> None:
    if pred_logits.ndim != 2:
        raise ValueError(f"pred_logits: expected [Q, C], got {tuple(pred_logits.shape)}")
    if pred_boxes.shape != (pred_logits.shape[0], 4):
        raise ValueError(f"pred_boxes: expected [{pred_logits.shape[0]}, 4], got {tuple(pred_boxes.shape)}")
    if gt_labels.ndim != 1 or gt_labels.dtype != torch.long:
        raise ValueError(
            f"gt_labels: expected a [G] long tensor, got {tuple(gt_labels.shape)} {gt_labels.dtype}"
        )
    if gt_boxes.shape != (gt_labels.shape[0], 4):
        raise ValueError(f"gt_boxes: expected [{gt_labels.shape[0]}, 4], got {tuple(gt_boxes.shape)}")
    num_classes = pred_logits.shape[1]
    if gt_labels.numel() and (int(gt_labels.min()) < 0 or int(gt_labels.max()) >= num_classes):
        raise ValueError(f"gt_labels: class indices must lie in [0, {num_classes}), got {gt_labels.tolist()}")


def build_matcher(cfg: EchoTrackConfig) -> HungarianMatcher:
    """The matcher with the costs of ``cfg.loss`` (paper: class 2, L1 5, GIoU 2)."""
    return HungarianMatcher(
        cost_class=cfg.loss.cost_class,
        cost_bbox=cfg.loss.cost_bbox,
        cost_giou=cfg.loss.cost_giou,
        focal_alpha=cfg.loss.focal_alpha,
        focal_gamma=cfg.loss.focal_gamma,
    )
