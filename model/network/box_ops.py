"""Box conversions and (generalised) IoU, as in DETR's ``util/box_ops.py``.

Used by the Hungarian matcher and the box losses of Sec. 3.1 ("Matching and Loss Optimization"):
L1 on normalised ``cxcywh`` boxes and the GIoU loss (Rezatofighi et al., 2019) on ``xyxy`` boxes.
All functions are pairwise where they take two box sets: ``[N, 4]`` and ``[M, 4]`` give ``[N, M]``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def box_cxcywh_to_xyxy(boxes_cxcywh: Tensor) -> Tensor:
    """``[..., 4]`` (cx, cy, w, h) -> ``[..., 4]`` (x0, y0, x1, y1)."""
    cx, cy, w, h = boxes_cxcywh.unbind(-1)
    return torch.stack((cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h), dim=-1)


def box_xyxy_to_cxcywh(boxes_xyxy: Tensor) -> Tensor:
    """``[..., 4]`` (x0, y0, x1, y1) -> ``[..., 4]`` (cx, cy, w, h)."""
    x0, y0, x1, y1 = boxes_xyxy.unbind(-1)
    return torch.stack(((x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0), dim=-1)


def box_area(boxes_xyxy: Tensor) -> Tensor:
    """``[N, 4]`` xyxy -> ``[N]`` areas."""
    return (boxes_xyxy[:, 2] - boxes_xyxy[:, 0]) * (boxes_xyxy[:, 3] - boxes_xyxy[:, 1])


def box_iou(boxes1_xyxy: Tensor, boxes2_xyxy: Tensor) -> tuple[Tensor, Tensor]:
    """Pairwise IoU and union of ``[N, 4]`` and ``[M, 4]`` xyxy boxes -> (``[N, M]``, ``[N, M]``)."""
    area1 = box_area(boxes1_xyxy)  # [N]
    area2 = box_area(boxes2_xyxy)  # [M]
    lt = torch.max(boxes1_xyxy[:, None, :2], boxes2_xyxy[None, :, :2])  # [N, M, 2]
    rb = torch.min(boxes1_xyxy[:, None, 2:], boxes2_xyxy[None, :, 2:])  # [N, M, 2]
    wh = (rb - lt).clamp(min=0)  # [N, M, 2]
    inter = wh[..., 0] * wh[..., 1]  # [N, M]
    union = area1[:, None] + area2[None, :] - inter
    return inter / union, union


def _check_not_degenerate(boxes_xyxy: Tensor, name: str) -> None:
    if boxes_xyxy.ndim != 2 or boxes_xyxy.shape[-1] != 4:
        raise ValueError(f"{name}: expected xyxy boxes of shape [N, 4], got {tuple(boxes_xyxy.shape)}")
    if not bool((boxes_xyxy[:, 2:] >= boxes_xyxy[:, :2]).all()):
        raise ValueError(f"{name}: degenerate xyxy boxes (x1 < x0 or y1 < y0); did you pass cxcywh boxes?")


def generalized_box_iou(boxes1_xyxy: Tensor, boxes2_xyxy: Tensor) -> Tensor:
    """Pairwise generalised IoU of ``[N, 4]`` and ``[M, 4]`` xyxy boxes -> ``[N, M]`` in ``[-1, 1]``.

    GIoU = IoU - (|C| - |A ∪ B|) / |C|, with C the smallest box enclosing A and B.
    Raises ``ValueError`` if a box has x1 < x0 or y1 < y0 (degenerate boxes give inf / nan).
    """
    _check_not_degenerate(boxes1_xyxy, "boxes1_xyxy")
    _check_not_degenerate(boxes2_xyxy, "boxes2_xyxy")
    iou, union = box_iou(boxes1_xyxy, boxes2_xyxy)  # [N, M] each
    lt = torch.min(boxes1_xyxy[:, None, :2], boxes2_xyxy[None, :, :2])  # [N, M, 2]
    rb = torch.max(boxes1_xyxy[:, None, 2:], boxes2_xyxy[None, :, 2:])  # [N, M, 2]
    wh = (rb - lt).clamp(min=0)  # [N, M, 2]
    enclosing = wh[..., 0] * wh[..., 1]  # [N, M]
    return iou - (enclosing - union) / enclosing
