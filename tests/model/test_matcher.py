"""HungarianMatcher against brute-force enumeration with an independent numpy cost."""

import itertools

import numpy as np
import pytest
import torch

from echotrack.config import load_config
from model.training.matcher import HungarianMatcher, build_matcher


def _giou_numpy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((len(a), len(b)))
    for i, (ax0, ay0, ax1, ay1) in enumerate(a):
        for j, (bx0, by0, bx1, by1) in enumerate(b):
            inter = max(0.0, min(ax1, bx1) - max(ax0, bx0)) * max(0.0, min(ay1, by1) - max(ay0, by0))
            union = (ax1 - ax0) * (ay1 - ay0) + (bx1 - bx0) * (by1 - by0) - inter
            hull = (max(ax1, bx1) - min(ax0, bx0)) * (max(ay1, by1) - min(ay0, by0))
            out[i, j] = inter / union - (hull - union) / hull
    return out


def _to_xyxy(b: np.ndarray) -> np.ndarray:
    return np.stack(
        [b[:, 0] - b[:, 2] / 2, b[:, 1] - b[:, 3] / 2, b[:, 0] + b[:, 2] / 2, b[:, 1] + b[:, 3] / 2], 1
    )


def _cost_numpy(logits, boxes, labels, gt_boxes, w_cls=2.0, w_l1=5.0, w_giou=2.0, alpha=0.25, gamma=2.0):
    p = 1.0 / (1.0 + np.exp(-logits[:, labels]))  # [Q, G]
    pos = alpha * (1 - p) ** gamma * -np.log(p + 1e-8)
    neg = (1 - alpha) * p**gamma * -np.log(1 - p + 1e-8)
    l1 = np.abs(boxes[:, None, :] - gt_boxes[None, :, :]).sum(-1)
    giou = _giou_numpy(_to_xyxy(boxes), _to_xyxy(gt_boxes))
    return w_cls * (pos - neg) + w_l1 * l1 - w_giou * giou


def _brute_force_min(cost: np.ndarray) -> float:
    num_q, num_g = cost.shape
    if num_q >= num_g:
        return min(
            sum(cost[q, g] for g, q in enumerate(perm))
            for perm in itertools.permutations(range(num_q), num_g)
        )
    return min(
        sum(cost[q, g] for q, g in enumerate(perm)) for perm in itertools.permutations(range(num_g), num_q)
    )


@pytest.mark.parametrize("seed", range(12))
def test_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    num_q, num_g, num_c = int(rng.integers(1, 6)), int(rng.integers(1, 5)), int(rng.integers(1, 4))
    logits = rng.normal(size=(num_q, num_c)) * 2
    boxes = np.concatenate([rng.uniform(0.2, 0.8, (num_q, 2)), rng.uniform(0.05, 0.4, (num_q, 2))], 1)
    labels = rng.integers(0, num_c, num_g)
    gt_boxes = np.concatenate([rng.uniform(0.2, 0.8, (num_g, 2)), rng.uniform(0.05, 0.4, (num_g, 2))], 1)

    matcher = HungarianMatcher()
    pred_idx, gt_idx = matcher(
        torch.tensor(logits), torch.tensor(boxes), torch.tensor(labels), torch.tensor(gt_boxes)
    )
    cost = _cost_numpy(logits, boxes, labels, gt_boxes)
    assert len(pred_idx) == min(num_q, num_g)
    assert len(set(pred_idx.tolist())) == len(pred_idx) and len(set(gt_idx.tolist())) == len(gt_idx)
    assert pred_idx.tolist() == sorted(pred_idx.tolist())
    ours = cost[pred_idx.numpy(), gt_idx.numpy()].sum()
    np.testing.assert_allclose(ours, _brute_force_min(cost), atol=1e-5)


def test_empty_ground_truth_or_queries():
    matcher = HungarianMatcher()
    pred_idx, gt_idx = matcher(
        torch.zeros(3, 1), torch.full((3, 4), 0.5), torch.zeros(0, dtype=torch.long), torch.zeros(0, 4)
    )
    assert pred_idx.numel() == 0 and gt_idx.numel() == 0 and pred_idx.dtype == torch.long
    pred_idx, gt_idx = matcher(
        torch.zeros(0, 1), torch.zeros(0, 4), torch.zeros(2, dtype=torch.long), torch.full((2, 4), 0.5)
    )
    assert pred_idx.numel() == 0 and gt_idx.numel() == 0


def test_bad_inputs_raise_value_error():
    matcher = HungarianMatcher()
    with pytest.raises(ValueError, match="gt_labels"):
        matcher(torch.zeros(3, 1), torch.full((3, 4), 0.5), torch.tensor([1]), torch.full((1, 4), 0.5))
    with pytest.raises(ValueError, match="pred_boxes"):
        matcher(torch.zeros(3, 1), torch.full((2, 4), 0.5), torch.tensor([0]), torch.full((1, 4), 0.5))


def test_build_matcher_reads_config():
    cfg = load_config("tiny").replace(**{"loss.cost_bbox": 3.0})
    matcher = build_matcher(cfg)
    assert (matcher.cost_class, matcher.cost_bbox, matcher.cost_giou) == (2.0, 3.0, 2.0)
