"""Focal / ACTL losses against closed forms, and MOTR's track-aware assignment of ClipCriterion."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from echotrack.config import load_config
from model.training.losses import (
    ClipCriterion,
    FrameTargets,
    actl_loss,
    build_criterion,
    sigmoid_focal_loss,
)
from model.training.matcher import HungarianMatcher

WEIGHTS = {"cls": 2.0, "l1": 5.0, "giou": 2.0, "refer": 2.0}


def _focal_numpy(x: np.ndarray, t: np.ndarray, alpha: float, gamma: float) -> np.ndarray:
    """torchvision.ops.sigmoid_focal_loss, written out in numpy."""
    p = 1.0 / (1.0 + np.exp(-x))
    ce = -(t * np.log(p) + (1 - t) * np.log(1 - p))
    p_t = p * t + (1 - p) * (1 - t)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * t + (1 - alpha) * (1 - t)) * loss
    return loss


@pytest.mark.parametrize(("alpha", "gamma"), [(0.25, 2.0), (0.5, 1.0), (-1.0, 2.0)])
def test_sigmoid_focal_loss_matches_numpy(alpha, gamma):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(6, 3, generator=gen, dtype=torch.float64) * 3
    t = (torch.rand(6, 3, generator=gen) > 0.5).double()
    ours = sigmoid_focal_loss(x, t, alpha, gamma)
    assert ours.shape == x.shape
    np.testing.assert_allclose(ours.numpy(), _focal_numpy(x.numpy(), t.numpy(), alpha, gamma), rtol=1e-10)


def test_sigmoid_focal_loss_reduces_to_bce():
    x = torch.randn(10)
    t = (torch.rand(10) > 0.5).float()
    torch.testing.assert_close(
        sigmoid_focal_loss(x, t, alpha=-1.0, gamma=0.0),
        F.binary_cross_entropy_with_logits(x, t, reduction="none"),
    )


def test_actl_loss_is_mean_focal_and_zero_when_empty():
    x = torch.tensor([2.0, -1.0, 0.5], dtype=torch.float64)
    t = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    expected = _focal_numpy(x.numpy(), t.numpy(), 0.25, 2.0).sum() / 3  # Eq. 14: / |P ∪ N|
    np.testing.assert_allclose(actl_loss(x, t).item(), expected, rtol=1e-10)
    empty = torch.zeros(0, requires_grad=True)
    loss = actl_loss(empty, torch.zeros(0))
    assert loss.item() == 0.0
    loss.backward()


def _criterion(refer_mode="actl", aux_loss=True, num_classes=1):
    return ClipCriterion(HungarianMatcher(), num_classes, WEIGHTS, refer_mode, 0.25, 2.0, aux_loss)


def _targets(boxes, obj_ids, referred, labels=None):
    boxes = torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4)
    labels = torch.zeros(len(obj_ids), dtype=torch.long) if labels is None else torch.tensor(labels)
    return FrameTargets(
        boxes, labels, torch.tensor(obj_ids, dtype=torch.long), torch.tensor(referred, dtype=torch.bool)
    )


def _random_preds(num_layers, num_queries, num_classes=1, seed=0):
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(num_layers, num_queries, num_classes, generator=gen)
    boxes = torch.cat(
        [
            torch.rand(num_layers, num_queries, 2, generator=gen) * 0.6 + 0.2,
            torch.rand(num_layers, num_queries, 2, generator=gen) * 0.2 + 0.05,
        ],
        -1,
    )
    refer = torch.randn(num_layers, num_queries, generator=gen)
    return logits, boxes, refer


def test_track_query_keeps_its_object_even_if_a_detect_query_fits_better():
    gt_box = [0.5, 0.5, 0.2, 0.2]
    targets = _targets([gt_box], [7], [True])
    logits, boxes, refer = _random_preds(1, 4)
    boxes[0, 0] = torch.tensor([0.2, 0.2, 0.1, 0.1])  # track query 0 (follows id 7): poor box
    boxes[0, 2] = torch.tensor(gt_box)  # detect query 2: exact box, would win the Hungarian matching
    logits[0, 2] = 10.0
    _, assignment = _criterion().frame_loss(logits, boxes, refer, 1, torch.tensor([7]), targets)
    assert assignment.query_idx.tolist() == [0]
    assert assignment.gt_idx.tolist() == [0]
    assert assignment.track_obj_ids.tolist() == [7]


def test_track_query_of_a_left_object_gets_no_object_target():
    targets = _targets([[0.5, 0.5, 0.2, 0.2]], [3], [False])
    logits, boxes, refer = _random_preds(1, 4)
    crit = _criterion()
    losses, assignment = crit.frame_loss(logits, boxes, refer, 2, torch.tensor([3, 9]), targets)
    assert 1 not in assignment.query_idx.tolist()  # track query 1 follows id 9, absent
    # class target 0 at query 1: its focal term is the negative one, so raising its logit raises loss_cls
    raised = logits.clone()
    raised[0, 1] += 5.0
    losses_raised, _ = crit.frame_loss(raised, boxes, refer, 2, torch.tensor([3, 9]), targets)
    expected_increase = (
        sigmoid_focal_loss(raised[0, 1], torch.zeros(1)) - sigmoid_focal_loss(logits[0, 1], torch.zeros(1))
    ).sum()
    torch.testing.assert_close(losses_raised["loss_cls"] - losses["loss_cls"], expected_increase)


def test_new_objects_are_matched_to_detect_queries_only():
    # two new objects; the track queries (0, 1) follow absent ids and sit exactly on the new boxes
    gt = [[0.3, 0.3, 0.1, 0.1], [0.7, 0.7, 0.2, 0.2]]
    targets = _targets(gt, [1, 2], [True, False])
    logits, boxes, refer = _random_preds(2, 6)
    boxes[:, 0] = torch.tensor(gt[0])
    boxes[:, 1] = torch.tensor(gt[1])
    boxes[:, 4] = torch.tensor(gt[1])
    losses, assignment = _criterion().frame_loss(logits, boxes, refer, 2, torch.tensor([5, 6]), targets)
    assert sorted(assignment.gt_idx.tolist()) == [0, 1]
    assert all(q >= 2 for q in assignment.query_idx.tolist())
    assert assignment.query_idx.tolist() == sorted(assignment.query_idx.tolist())
    assert 4 in assignment.query_idx.tolist()  # the detect query with the exact box took object 2
    assert dict(zip(assignment.query_idx.tolist(), assignment.track_obj_ids.tolist()))[4] == 2


def test_perfect_predictions_beat_random_ones():
    gt = [[0.3, 0.3, 0.1, 0.1], [0.7, 0.6, 0.2, 0.3]]
    targets = _targets(gt, [4, 8], [True, False])
    track_ids = torch.tensor([4])  # query 0 follows object 4; object 8 is new
    crit = _criterion()
    logits, boxes, refer = _random_preds(2, 5)
    random_losses, _ = crit.frame_loss(logits, boxes, refer, 1, track_ids, targets)

    perfect_logits = torch.full((2, 5, 1), -20.0)
    perfect_refer = torch.full((2, 5), -20.0)
    perfect_boxes = boxes.clone()
    perfect_logits[:, [0, 3]] = 20.0
    perfect_boxes[:, 0] = torch.tensor(gt[0])
    perfect_boxes[:, 3] = torch.tensor(gt[1])
    perfect_refer[:, 0] = 20.0  # object 4 is referred
    losses, assignment = crit.frame_loss(perfect_logits, perfect_boxes, perfect_refer, 1, track_ids, targets)
    assert assignment.query_idx.tolist() == [0, 3]
    for key in ("loss_l1", "loss_giou", "loss_l1_0", "loss_giou_0", "loss_cls", "loss_refer"):
        assert losses[key].item() < 1e-5, key
    assert losses["loss"].item() < random_losses["loss"].item()


def test_keys_with_aux_layers_and_weighted_total():
    targets = _targets([[0.5, 0.5, 0.2, 0.2]], [1], [True])
    logits, boxes, refer = _random_preds(3, 4)
    crit = _criterion(aux_loss=True)
    losses, _ = crit.frame_loss(logits, boxes, refer, 0, torch.zeros(0, dtype=torch.long), targets)
    terms = ("loss_cls", "loss_l1", "loss_giou", "loss_refer")
    expected = {"loss", *terms, *(f"{t}_{i}" for t in terms for i in (0, 1))}
    assert set(losses) == expected
    manual = sum(WEIGHTS[k.split("_")[1]] * v for k, v in losses.items() if k != "loss")
    torch.testing.assert_close(losses["loss"], manual)
    no_aux, _ = _criterion(aux_loss=False).frame_loss(
        logits, boxes, refer, 0, torch.zeros(0, dtype=torch.long), targets
    )
    assert set(no_aux) == {"loss", *terms}
    torch.testing.assert_close(no_aux["loss_cls"], losses["loss_cls"])


@pytest.mark.parametrize("refer_mode", ["actl", "linear"])
def test_backward_and_refer_modes(refer_mode):
    targets = _targets(
        [[0.5, 0.5, 0.2, 0.2], [0.2, 0.3, 0.1, 0.2], [0.8, 0.8, 0.1, 0.1]], [1, 2, 3], [True, False, True]
    )
    logits, boxes, refer = _random_preds(2, 6)
    logits.requires_grad_()
    refer.requires_grad_()
    raw_boxes = torch.logit(boxes).requires_grad_()
    crit = _criterion(refer_mode)
    frames = [
        crit.frame_loss(logits, raw_boxes.sigmoid(), refer, 2, torch.tensor([2, 10]), targets)[0]
        for _ in range(2)
    ]
    clip = crit.clip_loss(frames)
    torch.testing.assert_close(clip["loss"], frames[0]["loss"])
    clip["loss"].backward()
    for tensor in (logits, raw_boxes, refer):
        assert tensor.grad is not None and torch.isfinite(tensor.grad).all() and tensor.grad.abs().sum() > 0


def test_linear_refer_supervises_unmatched_queries_actl_does_not():
    targets = _targets([[0.5, 0.5, 0.2, 0.2]], [1], [True])
    logits, boxes, refer = _random_preds(1, 4)
    refer.requires_grad_()
    track_ids = torch.tensor([1])  # query 0 is matched; detect queries 1..3 (one is matched too)
    for mode, unmatched_has_grad in (("actl", False), ("linear", True)):
        refer.grad = None
        losses, assignment = _criterion(mode).frame_loss(logits, boxes, refer, 1, track_ids, targets)
        losses["loss_refer"].backward()
        unmatched = [q for q in range(4) if q not in assignment.query_idx.tolist()]
        assert bool(refer.grad[0, unmatched].abs().sum() > 0) == unmatched_has_grad


def test_no_ground_truth_frame():
    targets = _targets([], [], [])
    logits, boxes, refer = _random_preds(2, 4)
    logits.requires_grad_()
    losses, assignment = _criterion().frame_loss(logits, boxes, refer, 1, torch.tensor([3]), targets)
    assert assignment.query_idx.numel() == 0
    assert losses["loss_l1"].item() == 0.0 and losses["loss_giou"].item() == 0.0
    losses["loss"].backward()


def test_bad_inputs_raise_value_error():
    targets = _targets([[0.5, 0.5, 0.2, 0.2]], [1], [True])
    logits, boxes, refer = _random_preds(1, 4)
    crit = _criterion()
    with pytest.raises(ValueError, match="track_obj_ids"):
        crit.frame_loss(logits, boxes, refer, 2, torch.tensor([1]), targets)
    with pytest.raises(ValueError, match="several track queries"):
        crit.frame_loss(logits, boxes, refer, 2, torch.tensor([1, 1]), targets)
    with pytest.raises(ValueError, match="refer_logits"):
        crit.frame_loss(logits, boxes, refer[:, :3], 0, torch.zeros(0, dtype=torch.long), targets)
    with pytest.raises(ValueError, match="obj_ids"):
        _targets([[0.5, 0.5, 0.2, 0.2]] * 2, [1, 1], [True, True])


@pytest.mark.parametrize(
    ("refer_head", "weight_field"), [("actl", "loss.act_weight"), ("linear", "loss.refer_weight")]
)
def test_build_criterion_reads_config(refer_head, weight_field):
    cfg = load_config("tiny").replace(**{"heads.refer_head": refer_head, weight_field: 3.5})
    crit = build_criterion(cfg)
    assert crit.refer_mode == refer_head
    assert crit.weights == {"cls": 2.0, "l1": 5.0, "giou": 2.0, "refer": 3.5}
    assert crit.num_classes == cfg.heads.num_classes
