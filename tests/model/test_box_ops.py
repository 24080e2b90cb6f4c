"""Box conversions and (G)IoU against hand-computed values and an independent numpy implementation."""

import numpy as np
import pytest
import torch

from model.network.box_ops import (
    box_area,
    box_cxcywh_to_xyxy,
    box_iou,
    box_xyxy_to_cxcywh,
    generalized_box_iou,
)


def _giou_numpy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Plain-loop GIoU of xyxy boxes, [N, 4] x [M, 4] -> [N, M]."""
    out = np.zeros((len(a), len(b)))
    for i, (ax0, ay0, ax1, ay1) in enumerate(a):
        for j, (bx0, by0, bx1, by1) in enumerate(b):
            iw = max(0.0, min(ax1, bx1) - max(ax0, bx0))
            ih = max(0.0, min(ay1, by1) - max(ay0, by0))
            inter = iw * ih
            union = (ax1 - ax0) * (ay1 - ay0) + (bx1 - bx0) * (by1 - by0) - inter
            hull = (max(ax1, bx1) - min(ax0, bx0)) * (max(ay1, by1) - min(ay0, by0))
            out[i, j] = inter / union - (hull - union) / hull
    return out


def test_conversions_hand_computed():
    cxcywh = torch.tensor([[0.5, 0.5, 0.2, 0.4], [0.1, 0.3, 0.2, 0.2]])
    expected = torch.tensor([[0.4, 0.3, 0.6, 0.7], [0.0, 0.2, 0.2, 0.4]])
    torch.testing.assert_close(box_cxcywh_to_xyxy(cxcywh), expected)
    torch.testing.assert_close(box_xyxy_to_cxcywh(expected), cxcywh)
    torch.testing.assert_close(box_area(expected), torch.tensor([0.08, 0.04]))


def test_iou_hand_computed():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[1.0, 1.0, 3.0, 3.0], [2.0, 0.0, 4.0, 2.0]])
    iou, union = box_iou(a, b)
    torch.testing.assert_close(iou, torch.tensor([[1.0 / 7.0, 0.0]]))
    torch.testing.assert_close(union, torch.tensor([[7.0, 8.0]]))
    # hull of a and b[0] is 3x3 = 9: GIoU = 1/7 - 2/9; touching boxes: 0 - 0/8 = 0
    giou = generalized_box_iou(a, b)
    torch.testing.assert_close(giou, torch.tensor([[1.0 / 7.0 - 2.0 / 9.0, 0.0]]))


def test_giou_identical_is_one_and_far_approaches_minus_one():
    boxes = torch.tensor([[0.1, 0.1, 0.3, 0.4], [0.5, 0.2, 0.9, 0.8]])
    torch.testing.assert_close(torch.diag(generalized_box_iou(boxes, boxes)), torch.ones(2))
    far = generalized_box_iou(
        torch.tensor([[0.0, 0.0, 0.01, 0.01]]), torch.tensor([[100.0, 100.0, 100.01, 100.01]])
    )
    assert -1.0 <= far.item() < -0.999


def test_giou_matches_numpy_on_random_boxes():
    gen = torch.Generator().manual_seed(0)
    a = box_cxcywh_to_xyxy(torch.rand(7, 4, generator=gen, dtype=torch.float64))
    b = box_cxcywh_to_xyxy(torch.rand(5, 4, generator=gen, dtype=torch.float64))
    np.testing.assert_allclose(
        generalized_box_iou(a, b).numpy(), _giou_numpy(a.numpy(), b.numpy()), atol=1e-12
    )


def test_giou_rejects_degenerate_boxes():
    good = torch.tensor([[0.0, 0.0, 1.0, 1.0]])
    bad = torch.tensor([[0.5, 0.0, 0.2, 1.0]])
    with pytest.raises(ValueError, match="boxes2_xyxy"):
        generalized_box_iou(good, bad)
