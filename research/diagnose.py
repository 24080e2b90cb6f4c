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

With ``--probe-data`` (an Echo-Synth training set) it also reports **what the query embeddings hold**:
linear probes of each localised object's class, colour and motion from its decoder embedding, fitted on that
set and scored on ``--data``. A low colour accuracy means the refer head cannot match spoken colours,
however well the audio encoder hears them.

    python research/diagnose.py --run RUN --data data/echosynth-test --clips 300 \
        --probe-data data/echosynth-train-v48x3
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from model.data.datasets import build_clip_dataset
from model.data.synth import sentence_attributes
from model.network.box_ops import box_cxcywh_to_xyxy, box_iou
from model.network.echotrack import TrackQueries
from model.training.speech_warmup import roc_auc
from model.training.train import load_trained, query_inputs

PROBE_SOURCES = ("query", "box", "pixels")
PROBE_LABELS = {"query": "query embeddings", "box": "stride-8 map pooled in the box",
                "pixels": "the frame's R, G, B in the box (mean and variance)"}


def box_offsets(grid: int, extent: float = 0.6) -> torch.Tensor:
    """Where :func:`pool_boxes` samples along each box side, as fractions of it around the centre: ``[grid]``."""
    return ((torch.arange(grid) + 0.5) / grid - 0.5) * extent


_BOX_OFFSETS = box_offsets(3)  # 3 x 3 samples in the central 60 % of each box


def pool_boxes(feature_map: torch.Tensor, boxes_cxcywh: torch.Tensor, offsets: torch.Tensor,
               variance: bool = False) -> torch.Tensor:
    """The mean of ``k x k`` bilinear samples (``k = len(offsets)``) of ``feature_map [B, d, H, W]`` in each
    normalised box of ``boxes_cxcywh [B, Q, 4]``: ``[B, Q, d]``; with ``variance``, the samples' (biased)
    variance per channel follows: ``[B, Q, 2d]``."""
    batch_size, num_queries = boxes_cxcywh.shape[:2]
    cx, cy, w, h = boxes_cxcywh.unbind(-1)  # [B, Q] each
    xs = cx.unsqueeze(-1) + w.unsqueeze(-1) * offsets  # [B, Q, k]
    ys = cy.unsqueeze(-1) + h.unsqueeze(-1) * offsets
    k = offsets.shape[0]
    grid = torch.stack([xs.unsqueeze(-2).expand(-1, -1, k, -1), ys.unsqueeze(-1).expand(-1, -1, -1, k)], dim=-1)
    grid = grid.reshape(batch_size, num_queries, k * k, 2) * 2 - 1  # grid_sample's (-1, 1) coordinates
    sampled = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    pooled = sampled.mean(-1)  # [B, d, Q, k*k] -> [B, d, Q]
    if variance:
        pooled = torch.cat([pooled, (sampled - pooled.unsqueeze(-1)).pow(2).mean(-1)], dim=1)  # [B, 2d, Q]
    return pooled.transpose(1, 2)  # [B, Q, d or 2d]


def _stride8_map(fused_visual: torch.Tensor, spatial_shapes: list[tuple[int, int]]) -> torch.Tensor:
    """The first (stride-8) level of the flattened ``F'_v [B, N, d]`` as a map ``[B, d, H_0, W_0]``."""
    h0, w0 = spatial_shapes[0]
    return fused_visual[:, : h0 * w0].transpose(1, 2).reshape(fused_visual.shape[0], -1, h0, w0)


@torch.no_grad()
def _frames(model, dataset, clips: int, seed: int):
    """For ``clips`` sampled one-frame items with objects: ``(item, targets, scores [Q], refer [Q], embeddings,
    best)`` where ``best[g]`` is the detect query that localises object ``g`` (IoU > 0.5, highest class
    score), or None, and ``embeddings`` holds ``[Q, d]`` (``[Q, 6]`` for ``"pixels"``) per :data:`PROBE_SOURCES`:
    ``"pixels"``, the normalised frame's mean and variance in each query's box; ``"query"``, the last
    decoder layer's ``Q'_t``; ``"box"``, the fused stride-8 map pooled in each query's box (:func:`pool_boxes`,
    3 x 3 samples)."""
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed))[:clips].tolist()
    for i in order:
        item = dataset[i]
        targets = item["targets"][0]
        if len(targets["labels"]) == 0:
            continue
        audio, mask = model.encode_query(*query_inputs(model, item))
        image = item["images"][:1]
        features = model.encode_frame(image)
        visual, spatial_shapes = model.flatten_frame(features)
        fused_visual, fused_audio = model.fuse(visual, audio, mask)
        out = model.decode(fused_visual, fused_audio, mask, TrackQueries.empty(1, model.d_model), spatial_shapes)
        box_map = _stride8_map(fused_visual, spatial_shapes)
        embeddings = {"query": out.hs[0], "box": pool_boxes(box_map, out.pred_boxes[-1], _BOX_OFFSETS)[0],
                      "pixels": pool_boxes(image, out.pred_boxes[-1], _BOX_OFFSETS, variance=True)[0]}
        scores = out.pred_logits[-1, 0].sigmoid().max(-1).values  # [Q]
        iou = box_iou(box_cxcywh_to_xyxy(out.pred_boxes[-1, 0]), box_cxcywh_to_xyxy(targets["boxes_cxcywh"]))[0]
        best = []
        for g in range(iou.shape[1]):  # iou: [Q, G]
            candidates = (iou[:, g] > 0.5).nonzero().flatten()
            best.append(int(candidates[scores[candidates].argmax()]) if len(candidates) else None)
        yield item, targets, scores, out.refer_logits[-1, 0].sigmoid(), embeddings, best


@torch.no_grad()
def diagnose(run: str, data: str, split: str = "test", clips: int = 150, seed: int = 0) -> dict:
    model, cfg = load_trained(run)
    dataset = build_clip_dataset(cfg.replace(**{"train.clip_frames": 1}), data, split)
    class_on_objects, best_unmatched = [], []
    frames: list[tuple[frozenset[str], list[float], list[float]]] = []  # (attributes, referred, others)
    only: dict[str, list[float]] = {name: [] for name in PAIR_ATTRIBUTES}  # wins of pairs differing in one
    for item, targets, scores, refer, _, best in _frames(model, dataset, clips, seed):
        matched = set()
        frame_pos, frame_neg = [], []
        for g, q in enumerate(best):
            if q is None:
                class_on_objects.append(0.0)
                continue
            matched.add(q)
            class_on_objects.append(float(scores[q]))
            (frame_pos if bool(targets["referred"][g]) else frame_neg).append(float(refer[q]))
        for name, wins in _single_difference_pairs(targets, refer, best).items():
            only[name].extend(wins)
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
        "refer_auc_pairs_differing_only_in": {
            name: (float(np.mean(w)) if w else float("nan"), len(w)) for name, w in only.items()},
    }


PAIR_ATTRIBUTES = {"class": "class_ids", "colour": "colour_ids", "position": "position_ids", "motion": "motion_ids"}


def _single_difference_pairs(targets: dict, refer: torch.Tensor, best: list) -> dict[str, list[float]]:
    """For each (referred, other) pair of localised objects in this frame whose known attributes differ in
    exactly one of ``PAIR_ATTRIBUTES``: 1 if the referred one has the higher refer score, 0.5 on a tie, 0
    if not, keyed by that attribute. Such a pair can only be told apart by that attribute, so its win
    rate is the ROC AUC of the refer head on that attribute alone. Needs the attribute files."""
    table = torch.stack([targets[key] for key in PAIR_ATTRIBUTES.values()], dim=1)  # [G, 4]
    found = [g for g, q in enumerate(best) if q is not None and bool((table[g] >= 0).all())]
    wins: dict[str, list[float]] = {name: [] for name in PAIR_ATTRIBUTES}
    names = list(PAIR_ATTRIBUTES)
    for a in found:
        if not bool(targets["referred"][a]):
            continue
        for b in found:
            if bool(targets["referred"][b]):
                continue
            differs = (table[a] != table[b]).nonzero().flatten().tolist()
            if len(differs) == 1:
                sa, sb = float(refer[best[a]]), float(refer[best[b]])
                wins[names[differs[0]]].append(1.0 if sa > sb else 0.5 if sa == sb else 0.0)
    return wins


def _embeddings(model, dataset, clips: int, seed: int, source: str = "query"
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``source`` embeddings ``[N, d]`` of the localised objects, and their attribute ids ``{name: [N]}``
    (-1 unknown)."""
    rows, labels = [], {"class": [], "colour": [], "motion": []}
    for _, targets, _, _, embeddings, best in _frames(model, dataset, clips, seed):
        for g, q in enumerate(best):
            if q is not None:
                rows.append(embeddings[source][q])
                for name in labels:
                    labels[name].append(int(targets[f"{name}_ids"][g]))
    if not rows:
        width = 6 if source == "pixels" else model.d_model
        return torch.zeros(0, width), {k: torch.zeros(0, dtype=torch.long) for k in labels}
    return torch.stack(rows), {k: torch.tensor(v) for k, v in labels.items()}


def linear_probe(train_x: torch.Tensor, train_y: torch.Tensor, test_x: torch.Tensor, test_y: torch.Tensor,
                 num_classes: int, l2: float = 1e-3) -> dict[str, float]:
    """Multinomial logistic regression (standardised inputs, L2 ``l2``, L-BFGS) fitted on the train rows.
    Returns accuracy on the train and test rows and the test accuracy of always answering the most
    frequent test label. Rows labelled -1 (unknown) are left out."""
    train_x, train_y = train_x[train_y >= 0], train_y[train_y >= 0]
    test_x, test_y = test_x[test_y >= 0], test_y[test_y >= 0]
    if len(train_y) == 0:
        return {"train": float("nan"), "test": float("nan"), "majority": float("nan"), "n_train": 0,
                "n_test": len(test_y)}
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    a, b = (train_x - mean) / std, (test_x - mean) / std
    with torch.enable_grad():
        weight = torch.zeros(a.shape[1], num_classes, requires_grad=True)
        bias = torch.zeros(num_classes, requires_grad=True)
        optimizer = torch.optim.LBFGS([weight, bias], max_iter=300)

        def closure():
            optimizer.zero_grad()
            loss = torch.nn.functional.cross_entropy(a @ weight + bias, train_y) + l2 * weight.pow(2).sum()
            loss.backward()
            return loss

        optimizer.step(closure)
    with torch.no_grad():
        train_acc = float(((a @ weight + bias).argmax(1) == train_y).float().mean())
        test_acc = float(((b @ weight + bias).argmax(1) == test_y).float().mean()) if len(test_y) else float("nan")
    majority = float(torch.bincount(test_y, minlength=num_classes).max()) / len(test_y) if len(test_y) else float("nan")
    return {"train": train_acc, "test": test_acc, "majority": majority, "n_train": len(train_y), "n_test": len(test_y)}


@torch.no_grad()
def probe_embeddings(run: str, probe_data: str, data: str, split: str = "test", probe_clips: int = 700,
                     clips: int = 300, seed: int = 0, source: str = "query") -> dict[str, dict[str, float]]:
    """What the decoder's query embeddings ``Q'_t`` (the ``Z_t`` of Eq. 13 before normalising) hold: linear
    probes of each localised object's class, colour and motion, fitted on ``probe_data``'s training split and
    scored on ``data``'s ``split``. Both need Echo-Synth's object attribute files. The cosine refer score
    can only match a spoken attribute that the embedding carries. ``source="box"`` and ``"pixels"`` probe
    instead what lies in each object's box (:func:`_frames`)."""
    if source not in PROBE_SOURCES:
        raise ValueError(f"source must be one of {PROBE_SOURCES}, got {source!r}")
    from model.data.datasets import ATTRIBUTE_COLOURS, ATTRIBUTE_MOTIONS
    from model.data.synth import CLASSES

    model, cfg = load_trained(run)
    one_frame = cfg.replace(**{"train.clip_frames": 1})
    train_x, train_y = _embeddings(model, build_clip_dataset(one_frame, probe_data, "train"), probe_clips, seed,
                                   source)
    test_x, test_y = _embeddings(model, build_clip_dataset(one_frame, data, split), clips, seed, source)
    widths = {"class": len(CLASSES), "colour": len(ATTRIBUTE_COLOURS), "motion": len(ATTRIBUTE_MOTIONS)}
    return {name: linear_probe(train_x, train_y[name], test_x, test_y[name], widths[name]) for name in widths}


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
    p.add_argument("--probe-data", default=None,
                   help="also fit linear probes of class, colour and motion on the query embeddings of this dataset's "
                        "training split (Echo-Synth, with its attribute files) and score them on --data")
    p.add_argument("--probe-clips", type=int, default=700, help="training frames for the probes")
    p.add_argument("--probe-source", choices=PROBE_SOURCES, action="append", default=None,
                   help="what to probe: query (the decoder's query embeddings, default) or box (the fused "
                        "stride-8 map pooled in each query's box); repeatable")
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
    if any(n for _, n in r["refer_auc_pairs_differing_only_in"].values()):
        print("pairs that differ in one attribute only (attribute files): ROC AUC " + ", ".join(
            f"{k} {a:.3f} ({n})" for k, (a, n) in r["refer_auc_pairs_differing_only_in"].items()))
    for source in (args.probe_source or ["query"]) if args.probe_data else []:
        probes = probe_embeddings(args.run, args.probe_data, args.data, args.split, args.probe_clips, args.clips,
                                  source=source)
        print(f"{PROBE_LABELS[source]}, linear probe accuracy (test / train; majority): " + ", ".join(
            f"{k} {v['test']:.3f} / {v['train']:.3f} ({v['majority']:.3f})" for k, v in probes.items())
            + f"; {probes['colour']['n_train']} training and {probes['colour']['n_test']} test objects")


if __name__ == "__main__":
    main()
