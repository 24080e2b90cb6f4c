"""research/diagnose.py: the ROC AUC against closed forms, and a run on a tiny untrained model."""

import numpy as np
import pytest
import torch

import diagnose as diagnose_mod
from echotrack.config import load_config
from model.network.echotrack import build_echotrack


def test_roc_auc_closed_forms():
    assert diagnose_mod.roc_auc(np.array([0.9, 0.8]), np.array([0.1, 0.2])) == 1.0
    assert diagnose_mod.roc_auc(np.array([0.1]), np.array([0.9])) == 0.0
    assert diagnose_mod.roc_auc(np.array([0.5]), np.array([0.5])) == 0.5  # a tie counts half
    assert diagnose_mod.roc_auc(np.array([0.6, 0.2]), np.array([0.4])) == 0.5
    assert np.isnan(diagnose_mod.roc_auc(np.array([]), np.array([0.4])))


def test_diagnose_an_untrained_model(synth_data, tmp_path):
    cfg = load_config("tiny")
    torch.save({"model": build_echotrack(cfg).state_dict(), "config": cfg.to_dict(), "epoch": 0},
               tmp_path / "model.pt")
    r = diagnose_mod.diagnose(str(tmp_path / "model.pt"), str(synth_data), clips=4)
    assert r["objects"] > 0 and 0.0 <= r["localised"] <= 1.0
    # untrained: the class head sits at its 0.01 focal prior, on objects and elsewhere alike
    assert r["class_median"] < 0.05 and r["best_unmatched_class_median"] < 0.05
    assert r["referred"] + r["others"] <= r["objects"]
    assert r["refer_auc"] != r["refer_auc"] or 0.0 <= r["refer_auc"] <= 1.0  # nan when nothing matched
    assert set(r["refer_auc_within_frames_by_attribute"]) == {"class only", "colour", "position", "motion"}


def test_within_frame_auc_counts_only_pairs_in_the_same_frame():
    a = frozenset()
    # frame 1 ranks its pair right, frame 2 wrong; across frames 0.9 > 0.2 would also count as right
    frames = [(a, [0.9], [0.8]), (a, [0.1], [0.2]), (a, [0.5], []), (a, [], [0.3])]
    assert diagnose_mod.within_frame_auc(frames) == (0.5, 2)
    # pairs weight the frames: 2x1 right, 1x1 wrong
    assert diagnose_mod.within_frame_auc([(a, [0.9, 0.7], [0.1]), (a, [0.1], [0.2])]) == (2 / 3, 3)
    auc, pairs = diagnose_mod.within_frame_auc([(a, [0.5], [])])
    assert pairs == 0 and auc != auc


def test_linear_probe_reads_a_linearly_coded_label_and_not_noise():
    g = torch.Generator().manual_seed(0)
    y = torch.randint(0, 3, (300,), generator=g)
    coded = torch.randn(300, 8, generator=g) + 3.0 * torch.nn.functional.one_hot(y, 8).float()
    r = diagnose_mod.linear_probe(coded[:200], y[:200], coded[200:], y[200:], 3)
    assert r["test"] > 0.9 and r["n_train"] == 200 and r["n_test"] == 100
    noise = torch.randn(300, 8, generator=g)
    assert diagnose_mod.linear_probe(noise[:200], y[:200], noise[200:], y[200:], 3)["test"] < 0.6
    unknown = torch.full((300,), -1)  # rows of unknown attribute are left out
    assert diagnose_mod.linear_probe(coded[:200], unknown[:200], coded[200:], y[200:], 3)["n_train"] == 0


def test_probe_embeddings_of_an_untrained_model(synth_data, tmp_path):
    cfg = load_config("tiny")
    torch.save({"model": build_echotrack(cfg).state_dict(), "config": cfg.to_dict(), "epoch": 0},
               tmp_path / "model.pt")
    for source in diagnose_mod.PROBE_SOURCES:
        r = diagnose_mod.probe_embeddings(str(tmp_path / "model.pt"), str(synth_data), str(synth_data),
                                          probe_clips=4, clips=4, source=source)
        assert set(r) == {"class", "colour", "motion"}
        for v in r.values():  # nan when an untrained model localises nothing
            assert v["test"] != v["test"] or 0.0 <= v["test"] <= 1.0
    with pytest.raises(ValueError, match="source"):
        diagnose_mod.probe_embeddings(str(tmp_path / "model.pt"), str(synth_data), str(synth_data), source="colours")


def test_pairs_differing_in_one_attribute_only():
    t = lambda *v: torch.tensor(v)  # noqa: E731
    targets = {  # objects: 0 referred red car; 1 the same but blue; 2 blue truck on the right; 3 attributes unknown
        "referred": t(True, False, False, False), "class_ids": t(0, 0, 1, 0), "colour_ids": t(0, 2, 2, -1),
        "position_ids": t(0, 0, 2, 0), "motion_ids": t(4, 4, 4, 4),
    }
    refer = torch.tensor([0.2, 0.9, 0.7, 0.1, 0.6])  # per query
    wins = diagnose_mod._single_difference_pairs(targets, refer, best=[4, 0, 1, 3])
    assert wins == {"class": [], "colour": [1.0], "position": [], "motion": []}  # 0.6 > 0.2; 2 and 3 excluded
    wins = diagnose_mod._single_difference_pairs(targets, refer, best=[0, 1, None, None])
    assert wins["colour"] == [0.0]  # 0.2 < 0.9


def test_pool_boxes_averages_the_samples_inside_each_box_and_their_variance():
    fmap = torch.zeros(1, 2, 20, 40)
    fmap[0, 0, 0:10, 0:20] = 1.0  # channel 0 lights the top-left quadrant
    fmap[0, 1] = torch.linspace(0, 1, 40)  # channel 1 ramps left to right
    boxes = torch.tensor([[[0.25, 0.25, 0.2, 0.2], [0.75, 0.75, 0.2, 0.2], [0.25, 0.25, 0.5, 0.5]]])
    pooled = diagnose_mod.pool_boxes(fmap, boxes, diagnose_mod.box_offsets(3))  # [B, Q, 2]
    assert pooled[0, 0, 0] == pytest.approx(1.0) and pooled[0, 1, 0] == pytest.approx(0.0)
    assert pooled[0, 2, 0] == pytest.approx(1.0)  # samples stay in the central 60 % of the box
    assert pooled[0, 0, 1] < 0.3 < 0.7 < pooled[0, 1, 1]  # the left box sees the low end of the ramp

    generator = torch.Generator().manual_seed(0)
    fmap = torch.randn(2, 3, 16, 24, generator=generator)
    boxes = torch.tensor([[0.3, 0.4, 0.3, 0.5], [0.7, 0.6, 0.2, 0.2]]).expand(2, 2, 4)
    offsets = diagnose_mod.box_offsets(3)
    pooled = diagnose_mod.pool_boxes(fmap, boxes, offsets, variance=True)  # [B, Q, 2 * 3]
    assert pooled.shape == (2, 2, 6)
    torch.testing.assert_close(pooled[..., :3], diagnose_mod.pool_boxes(fmap, boxes, offsets))
    for q in range(2):  # the 9 samples one by one, each a 1 x 1 "box" at its point
        cx, cy, w, h = boxes[0, q].tolist()
        points = torch.tensor([[[cx + w * ox, cy + h * oy, 1e-6, 1e-6] for oy in offsets for ox in offsets]])
        samples = diagnose_mod.pool_boxes(fmap, points.expand(2, 9, 4), torch.zeros(1))  # [B, 9, 3]
        torch.testing.assert_close(pooled[:, q, 3:], samples.var(1, unbiased=False), atol=1e-5, rtol=1e-4)
