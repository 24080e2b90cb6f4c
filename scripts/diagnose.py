"""Which half of referring tracking a trained model gets wrong: finding the objects, or choosing the referred.

HOTA mixes the two. This script separates them on single frames of a split (no track queries, so no
tracker effect): for every ground-truth object it takes the detect query that overlaps it best (IoU > 0.5,
highest class score) and reports

- **detection**: the share of objects some query localises, and how confident the class head is on them
  against the best query that matches no object (a detector is usable when the first is high and the
  two confidences are well apart);
- **referring**: the refer scores of the matched queries of referred and of other objects, and the ROC AUC
  between them (0.5: the sentence makes no difference; 1: the refer head ranks every referred object
  above every other one). The same AUC is also taken *within frames* (only pairs of a referred and another
  object seen together, which is the choice the tracker has to make), in total and by what the sentence
  names besides the class (colour, position, motion; ``class only`` when nothing else).

    python scripts/diagnose.py --run runs/edge-3 --data data/echosynth-test --clips 300
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from model.box_ops import box_cxcywh_to_xyxy, box_iou
from model.data.datasets import build_clip_dataset
from model.data.synth import sentence_attributes
from model.echotrack import TrackQueries
from model.speech_warmup import roc_auc
from model.train import load_trained, query_inputs


@torch.no_grad()
def diagnose(run: str, data: str, split: str = "test", clips: int = 150, seed: int = 0) -> dict:
    model, cfg = load_trained(run)
    dataset = build_clip_dataset(cfg.replace(**{"train.clip_frames": 1}), data, split)
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed))[:clips].tolist()
    class_on_objects, best_unmatched = [], []
    frames: list[tuple[frozenset[str], list[float], list[float]]] = []  # (attributes, referred, others)
    for i in order:
        item = dataset[i]
        targets = item["targets"][0]
        if len(targets["labels"]) == 0:
            continue
        audio, mask = model.encode_query(*query_inputs(model, item))
        out = model(model.encode_frame(item["images"][:1]), audio, mask, TrackQueries.empty(1, model.d_model))
        scores = out.pred_logits[-1, 0].sigmoid().max(-1).values  # [Q]
        refer = out.refer_logits[-1, 0].sigmoid()  # [Q]
        iou = box_iou(box_cxcywh_to_xyxy(out.pred_boxes[-1, 0]), box_cxcywh_to_xyxy(targets["boxes_cxcywh"]))[0]
        matched = set()
        frame_pos, frame_neg = [], []
        for g in range(iou.shape[1]):  # iou: [Q, G]
            candidates = (iou[:, g] > 0.5).nonzero().flatten()
            if len(candidates) == 0:
                class_on_objects.append(0.0)
                continue
            q = int(candidates[scores[candidates].argmax()])
            matched.add(q)
            class_on_objects.append(float(scores[q]))
            (frame_pos if bool(targets["referred"][g]) else frame_neg).append(float(refer[q]))
        frames.append((sentence_attributes(item["sentence_text"]), frame_pos, frame_neg))
        unmatched = [float(scores[q]) for q in range(len(scores)) if q not in matched]
        best_unmatched.append(max(unmatched, default=0.0))
    cls = np.asarray(class_on_objects)
    pos = np.asarray([s for _, p, _ in frames for s in p])  # refer scores of all matched referred objects
    neg = np.asarray([s for _, _, n in frames for s in n])
    return {
        "objects": len(cls), "localised": float(np.mean(cls > 0)), "class_median": float(np.median(cls)),
        "class_over_0.5": float(np.mean(cls > 0.5)), "best_unmatched_class_median": float(np.median(best_unmatched)),
        "referred": len(pos), "others": len(neg), "refer_median_referred": float(np.median(pos)) if len(pos) else 0.0,
        "refer_median_others": float(np.median(neg)) if len(neg) else 0.0, "refer_auc": roc_auc(pos, neg),
        "refer_auc_within_frames": within_frame_auc(frames),
        "refer_auc_within_frames_by_attribute": {
            name: within_frame_auc([f for f in frames if wanted(f[0])]) for name, wanted in (
                ("class only", lambda a: not a), ("colour", lambda a: "colour" in a),
                ("position", lambda a: "position" in a), ("motion", lambda a: "motion" in a))},
    }


def within_frame_auc(frames: list[tuple[frozenset[str], list[float], list[float]]]) -> tuple[float, int]:
    """ROC AUC over the (referred, other) pairs of objects in the same frame, and the number of such pairs."""
    wins, pairs = 0.0, 0
    for _, pos, neg in frames:
        if pos and neg:
            wins += roc_auc(np.asarray(pos), np.asarray(neg)) * len(pos) * len(neg)
            pairs += len(pos) * len(neg)
    return (wins / pairs if pairs else float("nan")), pairs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="run directory or model.pt (e.g. echotrack/models/default/model.pt)")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--clips", type=int, default=150, help="frames sampled (one expression each)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    r = diagnose(args.run, args.data, args.split, args.clips)
    print(f"detection: {r['objects']} objects, {r['localised']:.0%} localised (IoU > 0.5); class score on them: "
          f"median {r['class_median']:.2f}, > 0.5 for {r['class_over_0.5']:.0%}; best query on no object: median "
          f"{r['best_unmatched_class_median']:.2f}")
    print(f"referring: refer score median {r['refer_median_referred']:.2f} on {r['referred']} referred objects, "
          f"{r['refer_median_others']:.2f} on {r['others']} others; ROC AUC {r['refer_auc']:.3f}")
    auc, pairs = r["refer_auc_within_frames"]
    print(f"within frames: ROC AUC {auc:.3f} over {pairs} (referred, other) pairs; by what the sentence names: "
          + ", ".join(f"{k} {a:.3f} ({n})" for k, (a, n) in r["refer_auc_within_frames_by_attribute"].items()))


if __name__ == "__main__":
    main()
