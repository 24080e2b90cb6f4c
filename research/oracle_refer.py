"""How much HOTA the tracker loses to referring, and how much to finding and following the objects.

``research/diagnose.py`` reads referring apart from detection on single frames; this script does it on
whole tracks. The model tracks a split once (``model.evaluation.inference.predict_split`` with ``record``: every
frame's live tracks with their class score, refer score and box, before the reporting rule), and the same
live tracks are then reported under several rules and scored with TrackEval:

- ``rule``: the run's own reporting rule (``echotrack.tracking.ReferFilter`` with its tuned thresholds);
  equal to ``echotrack eval``'s torch score;
- ``oracle refer``: the same class-score gate, but the refer decision taken from the ground truth: a live
  track is reported in a frame when it overlaps one of that frame's referred objects (IoU >= 0.5, one
  track per object, Hungarian). The HOTA a perfect refer head would reach with this detector and tracker;
- ``oracle refer, no gate``: the same without the class-score gate (every live track may be reported):
  what the report threshold costs when referring is perfect;
- ``oracle detection``: the run's rule, but only tracks that overlap *some* object of the frame (referred
  or not) may be reported: what the false detections (ghosts, duplicates) cost;
- ``no refer``: every gated track reported, the sentence ignored: the precision floor.

Also printed: the share of referred (frame, object) pairs that no live track overlaps (the detector or the
tracker missed them), and that only an ungated track overlaps; and, on Echo-Synth (its attribute files), which
of the sentence's attributes (class, colour, position, motion) the objects that are wrongly reported fail.

    python research/oracle_refer.py --run echotrack/models/default/model.pt --data data/echosynth-val-20 \
        --out oracle-bundle

The recorded tracks are kept in ``--out/recorded.pkl``; a second call with the same ``--out`` re-scores
them without running the model (``--rescore``).
"""

from __future__ import annotations

import argparse
import json
import pickle
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from echotrack.tracking import ReferFilter, ReferredTrack, TrackObservation, iou_matrix, replay
from model.data.layouts import (
    ATTRIBUTE_COLOURS,
    ATTRIBUTE_MOTIONS,
    ATTRIBUTE_POSITIONS,
    detect_layout,
    labels_to_boxes_cxcywh,
    list_sequences,
    read_attributes,
    read_labels,
)
from model.data.synth import CLASSES, failed_attributes, sentence_motion
from model.evaluation.inference import TorchTracker, predict_split
from model.evaluation.metrics import evaluate_predictions_dir
from model.evaluation.mot import mot_rows, write_mot
from model.training.speech_warmup import roc_auc
from model.training.train import load_trained

IOU_MATCH = 0.5


def assign(tracks: list[TrackObservation] | list[ReferredTrack], gt_boxes: np.ndarray) -> dict[int, int]:
    """``{track id: index of the box it covers}`` for ``tracks`` assigned one-to-one to ``gt_boxes``
    (Hungarian on IoU, IoU >= 0.5)."""
    if not tracks or len(gt_boxes) == 0:
        return {}
    iou = iou_matrix(np.stack([o.box_cxcywh for o in tracks]), gt_boxes)
    rows, cols = linear_sum_assignment(-iou)
    return {tracks[r].track_id: int(c) for r, c in zip(rows, cols) if iou[r, c] >= IOU_MATCH}


def matched(observations: list[TrackObservation], gt_boxes: np.ndarray, return_objects: bool = False) -> set[int]:
    """Track ids of ``observations`` assigned one-to-one to ``gt_boxes`` (:func:`assign`); with
    ``return_objects``, the indices of the boxes they cover instead."""
    pairs = assign(observations, gt_boxes)
    return set(pairs.values()) if return_objects else set(pairs)


def frame_objects(root, split: str) -> dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Per sequence, per frame: ``(object ids [K], class ids [K], boxes [K, 4])``, boxes normalised ``cxcywh``."""
    layout = detect_layout(root)
    cache: dict[tuple[str, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    out = {}
    for seq in list_sequences(root, split):
        for k in range(seq.num_frames):
            if (seq.video, k) not in cache:
                labels = read_labels(layout.label_path(seq.video, k))
                boxes, keep = labels_to_boxes_cxcywh(labels)
                cache[seq.video, k] = (labels[keep, 1].astype(np.int64), labels[keep, 0].astype(np.int64), boxes)
        out[seq.seq_name] = [cache[seq.video, k] for k in range(seq.num_frames)]
    return out


def frame_truth(root, split: str) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """Per sequence, per frame: ``(referred boxes [R, 4], all boxes [K, 4])``, normalised ``cxcywh``."""
    objects = frame_objects(root, split)
    out = {}
    for seq in list_sequences(root, split):
        out[seq.seq_name] = [(boxes[np.isin(ids, seq.referred_ids.get(k, []))], boxes)
                             for k, (ids, _, boxes) in enumerate(objects[seq.seq_name])]
    return out


def report(recorded: dict[str, dict], truth, rule: str, refer_filter_args: tuple[float, ...]):
    """``{sequence: [[ReferredTrack, ...] per frame]}`` under ``rule`` (see the module docstring)."""
    report_threshold = refer_filter_args[0]
    out = {}
    for key, rec in recorded.items():
        frames = rec["frames"]
        truth_frames = truth[key]
        if rule in ("rule", "oracle detection"):
            if rule == "oracle detection":
                frames = [[o for o in obs if o.track_id in matched(obs, all_boxes)]
                          for obs, (_, all_boxes) in zip(frames, truth_frames)]
            out[key] = replay(frames, ReferFilter(*refer_filter_args))
            continue
        per_frame = []
        for obs, (referred_boxes, _) in zip(frames, truth_frames):
            gated = obs if rule == "oracle refer, no gate" else [o for o in obs if o.score > report_threshold]
            if rule == "no refer":
                chosen = {o.track_id for o in gated}
            else:
                chosen = matched(gated, referred_boxes)
            per_frame.append([ReferredTrack(o.track_id, o.box_cxcywh, o.score, o.refer_raw)
                              for o in gated if o.track_id in chosen])
        out[key] = per_frame
    return out


AREA_BINS_PX = (0, 200, 400, 800, float("inf"))  # referred boxes by area in pixels of the frame


def coverage(recorded: dict[str, dict], truth, report_threshold: float) -> dict:
    """Shares of referred (frame, object) pairs overlapped (IoU >= 0.5, one-to-one) by a gated live track, by
    an ungated one only, and by none; and the gated share by the object's box area (:data:`AREA_BINS_PX`)."""
    total = gated = ungated = 0
    bins = len(AREA_BINS_PX) - 1
    per_bin, per_bin_gated = np.zeros(bins), np.zeros(bins)
    for key, rec in recorded.items():
        w, h = rec["image_wh"]
        for obs, (referred_boxes, _) in zip(rec["frames"], truth[key]):
            total += len(referred_boxes)
            live = [o for o in obs if o.score > report_threshold]
            hit = matched(live, referred_boxes, return_objects=True)
            n_all = len(matched(obs, referred_boxes))
            gated += len(hit)
            ungated += n_all - len(hit)
            area = referred_boxes[:, 2] * referred_boxes[:, 3] * w * h
            b = np.clip(np.searchsorted(AREA_BINS_PX, area, side="right") - 1, 0, bins - 1)
            np.add.at(per_bin, b, 1)
            if hit:
                np.add.at(per_bin_gated, b[sorted(hit)], 1)
    total = max(total, 1)
    by_area = {f"{AREA_BINS_PX[i]:g}-{AREA_BINS_PX[i + 1]:g} px": {
        "pairs": int(per_bin[i]), "gated": float(per_bin_gated[i] / per_bin[i]) if per_bin[i] else None}
        for i in range(bins)}
    return {"referred_pairs": total, "gated": gated / total, "ungated_only": ungated / total,
            "missed": 1 - (gated + ungated) / total, "gated_by_area": by_area}


def refer_by_motion(recorded: dict[str, dict], truth, sentences: dict[str, str], report_threshold: float,
                    refer_threshold: float) -> dict:
    """By the movement each sentence names (``model.data.synth.sentence_motion``): how many referred (frame,
    object) pairs there are, the share a gated live track overlaps, and how the raw (unsmoothed) refer scores
    of the gated tracks on referred objects compare with those on other objects: their means, the shares
    above ``refer_threshold``, and the ROC AUC between the two (is a movement missed because the refer head
    ranks it wrongly, or because its scores sit under the threshold?)."""
    groups: dict[str, dict] = {}
    for key, rec in recorded.items():
        g = groups.setdefault(sentence_motion(sentences[key]), {"pairs": 0, "tracked": 0, "referred": [], "other": []})
        for obs, (referred_boxes, all_boxes) in zip(rec["frames"], truth[key]):
            live = [o for o in obs if o.score > report_threshold]
            g["pairs"] += len(referred_boxes)
            g["tracked"] += len(matched(live, referred_boxes))
            on_object = matched(live, all_boxes)  # track ids, one per object
            on_referred = matched([o for o in live if o.track_id in on_object], referred_boxes)
            for o in live:
                if o.track_id in on_object:
                    g["referred" if o.track_id in on_referred else "other"].append(o.refer_raw)
    out = {}
    for motion, g in sorted(groups.items()):
        pos, neg = np.asarray(g["referred"]), np.asarray(g["other"])
        auc = roc_auc(pos, neg) if len(pos) and len(neg) else None  # None, not NaN: the JSON stays valid
        out[motion] = {"referred_pairs": g["pairs"], "tracked": g["tracked"] / max(g["pairs"], 1),
                       "refer_mean_referred": float(pos.mean()) if len(pos) else None,
                       "refer_mean_other": float(neg.mean()) if len(neg) else None,
                       "above_threshold_referred": float((pos > refer_threshold).mean()) if len(pos) else None,
                       "above_threshold_other": float((neg > refer_threshold).mean()) if len(neg) else None,
                       "auc": auc}
    return out


def false_reports(recorded: dict[str, dict], root, split: str, refer_filter_args: tuple[float, ...],
                  top: int = 8) -> dict | None:
    """Under the run's rule, each reported track is assigned one-to-one to the frame's objects (:func:`assign`).
    Of the reports on an object the sentence does not refer to, which of the sentence's attributes that object
    fails in that frame (``model.data.synth.failed_attributes``; a report can fail several): the share of those
    false reports failing each attribute, the most frequent combinations, and, for the reports that fail one
    attribute only, what was said against what the object is. None without Echo-Synth's attribute files and
    the expression files' ``attributes``."""
    layout = detect_layout(root)
    sequences = {s.seq_name: s for s in list_sequences(root, split)}
    objects = frame_objects(root, split)
    tables: dict[str, tuple] = {}
    counts = Counter()
    combos, confusions = Counter(), Counter()
    for key, rec in recorded.items():
        seq = sequences[key]
        wanted = seq.metadata.get("attributes")
        path = layout.attributes_path(seq.video)
        if not isinstance(wanted, dict) or path is None or not path.is_file():
            return None
        if seq.video not in tables:
            tables[seq.video] = read_attributes(path)
        colours, motions, positions = tables[seq.video]
        for k, referred in enumerate(replay(rec["frames"], ReferFilter(*refer_filter_args))):
            ids, class_ids, boxes = objects[key][k]
            on = assign(referred, boxes)
            counts["reports"] += len(referred)
            counts["on no object"] += len(referred) - len(on)
            for j in on.values():
                obj = int(ids[j])
                if obj in seq.referred_ids.get(k, []):
                    counts["on a referred object"] += 1
                    continue
                have = {"class": CLASSES[int(class_ids[j])], "colour": ATTRIBUTE_COLOURS[colours[obj]],
                        "position": ATTRIBUTE_POSITIONS[positions[obj][k]],
                        "motion": ATTRIBUTE_MOTIONS[motions[obj][k]]}
                failed = failed_attributes(wanted["class"], wanted["colour"], wanted["position"], wanted["motion"],
                                           have["class"], have["colour"], have["position"], have["motion"])
                counts["on another object"] += 1
                combos[" + ".join(failed) or "none (label mismatch)"] += 1
                for name in failed:
                    counts[f"fails {name}"] += 1
                if len(failed) == 1:
                    confusions[f"{failed[0]}: said {wanted[failed[0]]}, is {have[failed[0]]}"] += 1
    wrong = max(counts["on another object"], 1)
    return {"reports": counts["reports"], "on_referred": counts["on a referred object"],
            "on_other_object": counts["on another object"], "on_no_object": counts["on no object"],
            "fails": {name: counts[f"fails {name}"] / wrong for name in ("class", "colour", "position", "motion")},
            "combinations": {k: v / wrong for k, v in combos.most_common(top)},
            "single_attribute_confusions": dict(confusions.most_common(top))}


RULES = ("rule", "oracle refer", "oracle refer, no gate", "oracle detection", "no refer")
KEYS = ("HOTA", "DetA", "AssA", "DetRe", "DetPr", "MOTA", "IDF1")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, help="a run directory or model.pt (not needed with --rescore)")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--out", type=Path, required=True, help="folder for recorded.pkl and oracle.json")
    p.add_argument("--rescore", action="store_true", help="reuse --out/recorded.pkl instead of tracking")
    p.add_argument("--det", type=float, default=None,
                   help="track with this birth threshold (keep threshold det - 0.1, as tune_thresholds.py) instead "
                        "of the run's; the reporting rule keeps the run's refer threshold and momentum, its report "
                        "threshold raised to the keep threshold if below")
    p.add_argument("--input-size", default=None, metavar="HxW",
                   help="feed the model frames resized to this size instead of the run's input size (the boxes are "
                        "normalised, so the scoring is unchanged): does a finer input find the small objects?")
    p.add_argument("--threads", type=int, default=2)
    return p


def _track(args: argparse.Namespace) -> dict:
    """Track the split once, recording every frame's live tracks (``--det``, ``--input-size`` applied): what
    ``recorded.pkl`` holds, with the run and its reporting rule's settings."""
    torch.set_num_threads(args.threads)
    model, cfg = load_trained(args.run)
    if args.input_size is not None:
        height, width = (int(v) for v in args.input_size.lower().split("x"))
        cfg = cfg.replace(**{"input.image_height": height, "input.image_width": width})
    if args.det is not None:
        keep = round(max(args.det - 0.1, 0.0), 3)
        report_at = cfg.tracker.report_threshold
        cfg = cfg.replace(**{"tracker.det_threshold": args.det, "tracker.keep_threshold": keep,
                             "tracker.report_threshold": None if report_at is None else max(report_at, keep)})
    recorded: dict[str, dict] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        predict_split(TorchTracker(model, cfg), args.data, args.split, tmp, record=recorded)
    t = cfg.tracker
    run_label = str(args.run) + (f" at {args.input_size}" if args.input_size else "")
    print(f"tracked {len(recorded)} sequences in {time.perf_counter() - t0:.0f} s")
    return {"run": run_label, "data": args.data, "split": args.split, "recorded": recorded,
            "filter": (t.report_threshold if t.report_threshold is not None else t.det_threshold,
                       t.refer_threshold, t.refer_momentum, t.report_overlap_iou)}


def _recorded(args: argparse.Namespace) -> dict:
    """``--out/recorded.pkl``'s contents: read with ``--rescore``, else tracked (:func:`_track`) and written."""
    cache = args.out / "recorded.pkl"
    if args.rescore:
        if not cache.is_file():
            raise SystemExit(f"--rescore: {cache} not found; run once without --rescore")
        return pickle.loads(cache.read_bytes())
    if args.run is None:
        raise SystemExit("--run is required unless --rescore")
    saved = _track(args)
    cache.write_bytes(pickle.dumps(saved))
    return saved


def _rule_scores(recorded: dict[str, dict], truth, data, split: str, filter_args: tuple[float, ...]) -> dict:
    """``{rule: {metric: value}}``: TrackEval's COMBINED :data:`KEYS` of the tracks reported under each rule."""
    scores = {}
    for rule in RULES:
        with tempfile.TemporaryDirectory() as tmp:
            for key, frames in report(recorded, truth, rule, filter_args).items():
                rows = []
                for frame, referred in enumerate(frames):
                    rows += mot_rows(frame + 1, referred, recorded[key]["image_wh"])
                write_mot(Path(tmp) / f"{key}.txt", rows)
            combined = evaluate_predictions_dir(data, split, tmp)["combined"]
        scores[rule] = {k: float(combined[k]) for k in KEYS}
    return scores


def _print_results(results: dict) -> None:
    """The summary of ``oracle.json``: coverage, the breakdown by movement, the false reports, the rules' table."""
    c = results["coverage"]
    print(f"{results['run']} on {results['data']} ({results['split']}); report > {results['report_threshold']}, "
          f"refer > {results['refer_threshold']}, momentum {results['refer_momentum']}")
    print(f"referred (frame, object) pairs: {c['referred_pairs']}; overlapped by a reported-class track "
          f"{c['gated']:.1%}, only by a lower-scored live track {c['ungated_only']:.1%}, by none {c['missed']:.1%}")
    print("  by box area: " + ", ".join(f"{k} {v['gated']:.0%} of {v['pairs']}" for k, v in c["gated_by_area"].items()
                                        if v["pairs"]))
    print("by the movement the sentence names: referred pairs tracked; raw refer score of the tracks on referred "
          "objects and on others (mean, share above the threshold); AUC between them")
    for motion, m in results["by_motion"].items():
        if m["auc"] is None:
            print(f"  {motion:15s} {m['referred_pairs']:5d} pairs, {m['tracked']:.0%} tracked")
            continue
        print(f"  {motion:15s} {m['referred_pairs']:5d} pairs, {m['tracked']:.0%} tracked; referred "
              f"{m['refer_mean_referred']:.3f} ({m['above_threshold_referred']:.0%}), "
              f"other {m['refer_mean_other']:.3f} ({m['above_threshold_other']:.0%}); AUC {m['auc']:.3f}")
    f = results["false_reports"]
    if f is not None:
        print(f"reports under the rule: {f['reports']}; on a referred object {f['on_referred']}, on another object "
              f"{f['on_other_object']}, on no object {f['on_no_object']}")
        print("  of those on another object, failing the sentence's " + ", ".join(
            f"{k} {v:.0%}" for k, v in f["fails"].items()) + "; most frequent: " + ", ".join(
            f"{k} {v:.0%}" for k, v in f["combinations"].items()))
        print("  one attribute wrong: " + ", ".join(f"{k} ({v})" for k, v in f["single_attribute_confusions"].items()))
    print("| rule | " + " | ".join(KEYS) + " |")
    print("|---|" + "---:|" * len(KEYS))
    for rule, m in results["rules"].items():
        print(f"| {rule} | " + " | ".join(f"{m[k]:.2f}" for k in KEYS) + " |")


def main() -> None:
    args = _parser().parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    saved = _recorded(args)
    recorded, filter_args = saved["recorded"], tuple(saved["filter"])
    truth = frame_truth(args.data, args.split)
    sentences = {s.seq_name: s.sentence for s in list_sequences(args.data, args.split)}
    results = {"run": saved["run"], "data": args.data, "split": args.split,
               "report_threshold": filter_args[0], "refer_threshold": filter_args[1],
               "refer_momentum": filter_args[2],
               "report_overlap_iou": filter_args[3] if len(filter_args) > 3 else 1.0,
               "coverage": coverage(recorded, truth, filter_args[0]),
               "by_motion": refer_by_motion(recorded, truth, sentences, filter_args[0], filter_args[1]),
               "false_reports": false_reports(recorded, args.data, args.split, filter_args),
               "rules": _rule_scores(recorded, truth, args.data, args.split, filter_args)}
    (args.out / "oracle.json").write_text(json.dumps(results, indent=2))
    _print_results(results)

if __name__ == "__main__":
    main()
