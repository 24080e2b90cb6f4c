"""Evaluation of referring tracks with TrackEval: HOTA, CLEAR (MOTA) and Identity (IDF1).

The paper reports HOTA with DetA / AssA, DetRe / DetPr, AssRe / AssPr and LocA (Sec. 5.1, Tables 1-3);
we add MOTA and IDF1. As in Refer-KITTI's protocol each (video, expression) pair is one TrackEval
sequence, and the headline numbers are TrackEval's COMBINED over all of them. The HOTA family is an
array over the 19 localisation thresholds alpha = 0.05 ... 0.95; like TrackEval's summaries we report
its mean. Every number is on a 0-100 scale.

Predictions and ground truth are MOT rows (``model.evaluation.mot``): float64 ``[R, 6]``, ``frame, id, x, y,
w, h`` in pixels with 1-based frames. ``echotrack eval`` (tracking a split, then scoring it) is
``model.evaluation.run``.

The metric classes are fed the data dict ``MotChallenge2DBox.get_preprocessed_seq_data`` would build
(ids relabelled 0..n-1 per sequence, IoU of ``xywh`` boxes per timestep), without its MOT17-specific
distractor filtering, which does not apply here.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from model.data.layouts import DatasetError, ExpressionSequence, detect_layout, list_sequences, read_labels
from model.data.synth import sentence_motion
from model.evaluation.mot import as_rows, read_mot


def _numpy2_aliases_for_old_trackeval() -> None:
    """Upstream TrackEval code uses ``np.float`` / ``np.int`` / ``np.bool``, removed in numpy 1.24.
    trackeval 1.3 (the maintained fork now on PyPI; the installed 1.3.0 was checked, and the tests run
    it on numpy 2) no longer does, and then numpy is left untouched; for older releases the aliases
    are restored so that their metrics import and run."""
    try:
        major, minor = (int(p) for p in version("trackeval").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return
    if (major, minor) >= (1, 3):
        return
    for name, alias in (("float", float), ("int", int), ("bool", bool)):
        if name not in np.__dict__:
            setattr(np, name, alias)


_numpy2_aliases_for_old_trackeval()
from trackeval.datasets._base_dataset import _BaseDataset  # noqa: E402
from trackeval.metrics import CLEAR, HOTA, Identity  # noqa: E402

__all__ = [
    "METRIC_NAMES",
    "breakdown",
    "combine",
    "evaluate",
    "evaluate_predictions_dir",
    "format_table",
    "ground_truth_rows",
    "paired_bootstrap",
    "sequence_metrics",
    "summarise",
]

METRIC_NAMES = ("HOTA", "DetA", "AssA", "MOTA", "IDF1", "DetRe", "DetPr", "AssRe", "AssPr", "LocA")
_HOTA_FIELDS = ("HOTA", "DetA", "AssA", "DetRe", "DetPr", "AssRe", "AssPr", "LocA")
BREAKDOWN_KEYS = ("gender", "speed", "snr_db", "condition", "length", "motion", "engine", "voice")


def _metrics() -> dict[str, Any]:
    quiet = {"PRINT_CONFIG": False}
    return {"HOTA": HOTA(), "CLEAR": CLEAR(dict(quiet)), "Identity": Identity(dict(quiet))}


# ---- ground truth ------------------------------------------------------------------------------
def ground_truth_rows(
    sequence: ExpressionSequence, root: str | Path, image_wh: tuple[int, int]
) -> np.ndarray:
    """GT rows ``[R, 6]`` in pixels of one expression: the referred objects of every annotated frame.

    For expression frame key ``k`` (0-based) the boxes come from label file ``k``, written as MOT frame
    ``k + 1``. The reference GT writer (TransRMOT ``inference.py``, ``Detector.write_gt``, reused by
    EchoTrack) reads label file ``k + 1`` for key ``k`` while the tracker's frame ``k + 1`` is image
    ``k``: its ground truth is one frame late, which lowered the published HOTA by about 8 points.
    """
    layout = detect_layout(root)
    width, height = image_wh
    scale = np.array([width, height, width, height], dtype=np.float64)
    rows = []
    missing = []
    for k in sequence.frame_indices:
        labels = read_labels(layout.label_path(sequence.video, k))  # [K, 6], file k for key k
        wanted = sequence.referred_ids[k]
        chosen = labels[np.isin(labels[:, 1].astype(np.int64), wanted)]  # [R_k, 6]
        missing += [(k, i) for i in set(wanted) - set(chosen[:, 1].astype(np.int64).tolist())]
        for row in chosen:
            rows.append([k + 1, row[1], *(row[2:6] * scale)])
    if missing:
        warnings.warn(
            f"{sequence.seq_name}: {len(missing)} referred (frame, id) pairs have no box in their label "
            f"file, e.g. {missing[:3]}; they are left out of the ground truth",
            stacklevel=2,
        )
    return np.asarray(rows, dtype=np.float64).reshape(-1, 6)


# ---- metrics -----------------------------------------------------------------------------------
def _by_frame(rows: np.ndarray, num_timesteps: int, label: str, name: str) -> list[np.ndarray]:
    """Rows ``[R, 6]`` split into ``num_timesteps`` per-frame arrays, after checking frames and ids."""
    frames = rows[:, 0]
    if len(rows) and (frames.min() < 1 or frames.max() > num_timesteps or (frames % 1).any()):
        raise ValueError(
            f"sequence {name}: {label} frames must be integers in 1..{num_timesteps}, "
            f"got {frames.min():g}..{frames.max():g}"
        )
    pairs, counts = np.unique(rows[:, :2], axis=0, return_counts=True)  # (frame, id) pairs
    if (counts > 1).any():
        frame = int(pairs[np.argmax(counts > 1), 0])
        raise ValueError(f"sequence {name}: {label} repeat an id in frame {frame}")
    rows = rows[np.argsort(frames, kind="stable")]
    bounds = np.searchsorted(rows[:, 0], np.arange(1, num_timesteps + 2))  # [T + 1]
    return [rows[bounds[t] : bounds[t + 1]] for t in range(num_timesteps)]


def _seq_data(gt: np.ndarray, pred: np.ndarray, num_timesteps: int, name: str) -> dict[str, Any]:
    """The data dict of TrackEval's ``get_preprocessed_seq_data`` for one sequence."""
    gt_frames = _by_frame(gt, num_timesteps, "ground truth", name)
    pred_frames = _by_frame(pred, num_timesteps, "predictions", name)
    gt_ids, tr_ids = np.unique(gt[:, 1]), np.unique(pred[:, 1])  # relabelled to 0 .. n-1
    data: dict[str, Any] = {
        "num_timesteps": num_timesteps,
        "num_gt_ids": len(gt_ids),
        "num_tracker_ids": len(tr_ids),
        "num_gt_dets": len(gt),
        "num_tracker_dets": len(pred),
        "gt_ids": [np.searchsorted(gt_ids, g[:, 1]).astype(int) for g in gt_frames],
        "tracker_ids": [np.searchsorted(tr_ids, p[:, 1]).astype(int) for p in pred_frames],
        "gt_dets": [g[:, 2:6] for g in gt_frames],
        "tracker_dets": [p[:, 2:6] for p in pred_frames],
        "similarity_scores": [
            _BaseDataset._calculate_box_ious(g[:, 2:6], p[:, 2:6], box_format="xywh")
            for g, p in zip(gt_frames, pred_frames)
        ],
        "seq": name,
    }
    return data


def sequence_metrics(
    gt: np.ndarray, pred: np.ndarray, num_timesteps: int, name: str = "seq"
) -> dict[str, Any]:
    """TrackEval's raw per-sequence results ``{"HOTA": ..., "CLEAR": ..., "Identity": ...}``."""
    data = _seq_data(as_rows(gt, name), as_rows(pred, name), num_timesteps, name)
    return {metric_name: metric.eval_sequence(data) for metric_name, metric in _metrics().items()}


def combine(raw: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """TrackEval's ``combine_sequences`` over raw per-sequence results (``{seq: sequence_metrics(...)}``)."""
    if not raw:
        raise ValueError("combine needs at least one sequence")
    return {
        metric_name: metric.combine_sequences({seq: res[metric_name] for seq, res in raw.items()})
        for metric_name, metric in _metrics().items()
    }


def summarise(res: Mapping[str, Any]) -> dict[str, float]:
    """The reported numbers (0-100) of one raw result: HOTA family averaged over alpha, MOTA, IDF1."""
    summary = {name: 100.0 * float(np.mean(res["HOTA"][name])) for name in _HOTA_FIELDS}
    summary["MOTA"] = 100.0 * float(res["CLEAR"]["MOTA"])
    summary["IDF1"] = 100.0 * float(res["Identity"]["IDF1"])
    return {name: summary[name] for name in METRIC_NAMES}


def evaluate(
    gt: Mapping[str, np.ndarray],
    pred: Mapping[str, np.ndarray],
    num_frames: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """HOTA / CLEAR / Identity of every sequence of ``gt`` and COMBINED over them.

    ``gt`` and ``pred`` map a sequence name to rows ``[R, 6]`` (a sequence absent from ``pred`` has no
    predictions). ``num_frames[seq]`` is its number of timesteps, by default its largest frame number.
    Returns ``{"combined": {metric: value}, "per_sequence": {seq: {metric: value}}, "raw": {seq: ...}}``
    with TrackEval's raw results under ``"raw"`` (input of :func:`combine` and :func:`breakdown`).
    """
    unknown = sorted(set(pred) - set(gt))
    if unknown:
        raise ValueError(f"predictions for sequences without ground truth: {unknown[:5]}")
    raw = {}
    for seq, gt_rows in gt.items():
        gt_rows = as_rows(gt_rows, seq)
        pred_rows = as_rows(pred.get(seq, np.zeros((0, 6))), seq)
        if num_frames is not None and seq in num_frames:
            steps = int(num_frames[seq])
        else:
            steps = int(max(gt_rows[:, 0].max(initial=0), pred_rows[:, 0].max(initial=0)))
        raw[seq] = sequence_metrics(gt_rows, pred_rows, steps, seq)
    return {
        "combined": summarise(combine(raw)),
        "per_sequence": {seq: summarise(res) for seq, res in raw.items()},
        "raw": raw,
    }


def breakdown(
    per_sequence_data: Mapping[str, Mapping[str, Any]],
    metadata: Mapping[str, Mapping[str, Any]],
    keys: Iterable[str] = BREAKDOWN_KEYS,
) -> dict[str, dict[str, dict[str, float]]]:
    """Combined metrics per metadata value: ``{key: {str(value): {"num_sequences": n, metric: value}}}``.

    ``per_sequence_data`` are raw results (``evaluate(...)["raw"]``), ``metadata[seq]`` the expression's
    metadata (e.g. ``gender``, ``speed``, ``snr_db``); sequences without a key are left out of it.
    """
    result: dict[str, dict[str, dict[str, float]]] = {}
    for key in keys:
        groups: dict[str, dict[str, Any]] = {}
        for seq, res in per_sequence_data.items():
            if key in metadata.get(seq, {}):
                groups.setdefault(str(metadata[seq][key]), {})[seq] = res
        if groups:
            result[key] = {
                value: {"num_sequences": len(subset), **summarise(combine(subset))}
                for value, subset in sorted(groups.items())
            }
    return result


def paired_bootstrap(raw_a: Mapping[str, Mapping[str, Any]], raw_b: Mapping[str, Mapping[str, Any]],
                     resamples: int = 1000, seed: int = 0) -> dict[str, float]:
    """How sure a HOTA difference between two trackers on the same sequences is.

    Resamples the sequences with replacement ``resamples`` times, the same draw for both, and recomputes
    TrackEval's COMBINED HOTA of each (``raw_*`` from ``evaluate(...)["raw"]``). Returns the full-set ``a``,
    ``b`` and ``diff`` (b - a), the 2.5 / 97.5 % percentiles of the resampled differences and the share
    of resamples in which b scores higher.
    """
    seqs = sorted(raw_a)
    if sorted(raw_b) != seqs or not seqs:
        raise ValueError("paired_bootstrap needs results for the same, non-empty set of sequences")
    hota = _metrics()["HOTA"]

    def combined(raw: Mapping[str, Mapping[str, Any]], draw: Iterable[int]) -> float:
        res = hota.combine_sequences({f"{i}:{seqs[j]}": raw[seqs[j]]["HOTA"] for i, j in enumerate(draw)})
        return 100.0 * float(np.mean(res["HOTA"]))

    everything = range(len(seqs))
    a, b = combined(raw_a, everything), combined(raw_b, everything)
    rng = np.random.default_rng(seed)
    diffs = np.array([combined(raw_b, d) - combined(raw_a, d)
                      for d in (rng.integers(0, len(seqs), len(seqs)) for _ in range(resamples))])
    return {"a": a, "b": b, "diff": b - a, "ci_low": float(np.percentile(diffs, 2.5)),
            "ci_high": float(np.percentile(diffs, 97.5)), "p_b_better": float(np.mean(diffs > 0)),
            "num_sequences": len(seqs), "resamples": resamples}


def evaluate_predictions_dir(root: str | Path, split: str, pred_dir: str | Path,
                             include_raw: bool = False) -> dict[str, Any]:
    """Evaluate ``<pred_dir>/<video>+<expression>.txt`` MOT files against the ground truth of ``split``.

    A missing prediction file counts as no predictions (with a warning listing them); a folder with none of
    them is an error (``FileNotFoundError``: most often an ``echotrack eval --out`` folder, whose predictions
    are in its ``predictions`` subfolder). Returns
    ``{"combined", "per_sequence", "breakdown", "num_sequences"}``, and TrackEval's raw per-sequence results
    under ``"raw"`` with ``include_raw`` (for :func:`paired_bootstrap`).
    """
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise FileNotFoundError(f"prediction folder not found: {pred_dir}")
    layout = detect_layout(root)
    sequences = list_sequences(root, split)
    if not sequences:
        raise DatasetError(f"no expression sequences in split {split!r} of {root}")
    image_wh: dict[str, tuple[int, int]] = {}
    gt, pred, num_frames, missing = {}, {}, {}, []
    for seq in sequences:
        if seq.video not in image_wh:
            image_wh[seq.video] = _image_wh(layout.image_path(seq.video, 0))
        gt[seq.seq_name] = ground_truth_rows(seq, root, image_wh[seq.video])
        num_frames[seq.seq_name] = seq.num_frames
        path = pred_dir / f"{seq.seq_name}.txt"
        if path.is_file():
            pred[seq.seq_name] = read_mot(path)
        else:
            missing.append(path.name)
    if missing and not pred:
        hint = (f"; {pred_dir / 'predictions'} holds them (echotrack eval --out DIR writes DIR/predictions)"
                if (pred_dir / "predictions").is_dir() else "")
        raise FileNotFoundError(f"none of the {len(sequences)} prediction files of split {split!r} of {root} "
                                f"is in {pred_dir} (e.g. {missing[0]}){hint}")
    if missing:
        warnings.warn(
            f"{len(missing)} prediction files missing in {pred_dir}, scored as empty: {missing}", stacklevel=2
        )
    results = evaluate(gt, pred, num_frames)
    out = {
        "combined": results["combined"],
        "per_sequence": results["per_sequence"],
        "breakdown": breakdown(results["raw"], {s.seq_name: _breakdown_metadata(s) for s in sequences}),
        "num_sequences": len(sequences),
    }
    if include_raw:
        out["raw"] = results["raw"]
    return out


def _breakdown_metadata(sequence: ExpressionSequence) -> dict[str, Any]:
    """The expression's metadata plus ``motion``, the movement its sentence names (``sentence_motion``), and
    ``engine`` and ``voice``, the speech engine and voice of its ``tts`` entry (Echo-Synth), unless the
    expression file has its own."""
    tts = sequence.metadata.get("tts")
    spoken = {k: tts[k] for k in ("engine", "voice") if k in tts} if isinstance(tts, dict) else {}
    return {"motion": sentence_motion(sequence.sentence), **spoken, **sequence.metadata}


def _image_wh(path: Path) -> tuple[int, int]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"image file not found or unreadable: {path}")
    return int(image.shape[1]), int(image.shape[0])


def format_table(results: Mapping[str, Any], per_sequence: bool = False) -> str:
    """A markdown table of ``evaluate_predictions_dir`` (or ``evaluate``) results: COMBINED, then the
    breakdown rows (``key=value``), then every sequence if ``per_sequence``."""
    header = "| rows | n | " + " | ".join(METRIC_NAMES) + " |"
    lines = [header, "|" + "---|" * (len(METRIC_NAMES) + 2)]

    def row(label: str, n: Any, metrics: Mapping[str, float]) -> str:
        return f"| {label} | {n} | " + " | ".join(f"{metrics[m]:.2f}" for m in METRIC_NAMES) + " |"

    lines.append(
        row(
            "COMBINED",
            results.get("num_sequences", len(results.get("per_sequence", {}))),
            results["combined"],
        )
    )
    for key, groups in results.get("breakdown", {}).items():
        for value, metrics in groups.items():
            lines.append(row(f"{key}={value}", metrics["num_sequences"], metrics))
    if per_sequence:
        for seq, metrics in results.get("per_sequence", {}).items():
            lines.append(row(seq, 1, metrics))
    return "\n".join(lines) + "\n"

