"""Builds the bundled demo clip (echotrack/models/default/demo/): one Echo-Synth video as PNG frames, one spoken
expression as wav, and its ground truth. Deterministic: `python scripts/make_demo_clip.py` rewrites the
same clip. The video uses a seed and voice never used to train the default model."""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import cv2

from echotrack.models import DEFAULT_DIR
from model.data.datasets import detect_layout, labels_to_boxes_cxcywh, list_sequences, read_labels
from model.data.synth import generate


def _score(seq, layout) -> tuple[int, int]:
    """Prefer expressions referred on many frames that leave distractors unreferred."""
    referred_frames = sum(1 for ids in seq.referred_ids.values() if ids)
    distractors = 0
    for frame, ids in seq.referred_ids.items():
        labels = layout.label_path(seq.video, frame).read_text().splitlines()
        distractors += max(len(labels) - len(ids), 0) > 0
    return min(referred_frames, distractors), referred_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=DEFAULT_DIR / "demo")
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--frames", type=int, default=60)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        generate(tmp, num_videos=1, num_frames=args.frames, seed=args.seed, voices=["en-US+f2"], speeds=[1.0],
                 snr_db=[None], size_hw=(192, 320), progress=False)
        layout = detect_layout(tmp)
        seq = max(list_sequences(tmp, "test"), key=lambda s: _score(s, layout))
        args.out.mkdir(parents=True, exist_ok=True)
        frames_dir = args.out / "frames"
        shutil.rmtree(frames_dir, ignore_errors=True)
        frames_dir.mkdir()
        for frame in range(seq.num_frames):
            shutil.copyfile(layout.image_path(seq.video, frame), frames_dir / f"{frame:06d}.png")
        h, w = cv2.imread(str(frames_dir / "000000.png")).shape[:2]
        boxes = {}  # frame -> {object id: [x0, y0, x1, y1] pixels}: every visible object, referred or not
        for frame in range(seq.num_frames):
            labels = read_labels(layout.label_path(seq.video, frame))
            cxcywh, keep = labels_to_boxes_cxcywh(labels)
            boxes[str(frame)] = {
                str(int(obj_id)): [round(float(v), 2) for v in
                                   ((cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h)]
                for obj_id, (cx, cy, bw, bh) in zip(labels[keep, 1], cxcywh, strict=True)
            }
        shutil.copyfile(seq.audio_path, args.out / "query.wav")
        (args.out / "query.txt").write_text(seq.sentence + "\n")
        (args.out / "expression.json").write_text(json.dumps(
            {"sentence": seq.sentence, "label": {str(k): v for k, v in sorted(seq.referred_ids.items())},
             "boxes_xyxy_px": boxes, "seed": args.seed, "frames": seq.num_frames, "size_hw": [h, w],
             **seq.metadata}, indent=1) + "\n")
    print(f"demo clip: {frames_dir} ({seq.num_frames} frames), query: {seq.sentence!r}")


if __name__ == "__main__":
    main()
