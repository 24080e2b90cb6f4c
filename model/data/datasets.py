"""Training clips of the referring-tracking datasets (Echo-KITTI, Refer-KITTI, Echo-BDD, Echo-Synth).

The paper trains on clips of consecutive frames with a spoken expression (Sec. 5.2: clips of 2 frames)
and supervises the detections with the referred flag of each object (the targets of the refer loss,
Eq. 13-14). A training clip is ``clip_frames`` consecutive annotated frames of **one** expression
of **one** video (the reference sampler lets a clip straddle two videos; ours cannot).
No augmentation: a horizontal flip would swap "left" and "right" in the spoken expression.

The datasets' files are read by ``model.data.layouts``; its names are importable from here too.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from echotrack.audio import AudioError, check_duration, load_audio
from echotrack.config import EchoTrackConfig
from echotrack.preprocess import ImageError, preprocess_rgb, read_image
from model.data.layouts import (
    ATTRIBUTE_COLOURS,
    ATTRIBUTE_MOTIONS,
    ATTRIBUTE_POSITIONS,
    ATTRIBUTES_TEMPLATE,
    AUDIO_EXTENSIONS,
    ECHO_KITTI_TEST_VIDEOS,
    TRAINING_FRAME_PATTERNS,
    DatasetError,
    DatasetLayout,
    ExpressionSequence,
    detect_layout,
    labels_to_boxes_cxcywh,
    list_sequences,
    read_attributes,
    read_labels,
    training_frames,
)

__all__ = [
    "ATTRIBUTE_COLOURS",
    "ATTRIBUTE_MOTIONS",
    "ATTRIBUTE_POSITIONS",
    "ATTRIBUTES_TEMPLATE",
    "AUDIO_EXTENSIONS",
    "ECHO_KITTI_TEST_VIDEOS",
    "TRAINING_FRAME_PATTERNS",
    "ClipDataset",
    "DatasetError",
    "DatasetLayout",
    "ExpressionSequence",
    "build_clip_dataset",
    "clip_collate",
    "detect_layout",
    "labels_to_boxes_cxcywh",
    "list_sequences",
    "read_attributes",
    "read_labels",
    "training_frames",
]


def _load_image(
    path: str | Path, image_hw: tuple[int, int], mean: Sequence[float], std: Sequence[float]
) -> np.ndarray:
    """An image file as float32 ``[3, H, W]``, pre-processed exactly as the engines do it."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"image file not found: {path}")
    try:
        return preprocess_rgb(read_image(path), image_hw, mean, std)
    except ImageError as exc:
        raise DatasetError(str(exc)) from None


class ClipDataset(Dataset):
    """Clips of ``clip_frames`` consecutive annotated frames of one expression of one video.

    An item is a dict:

    * ``"images"``: float32 ``[T, 3, H, W]``, normalised RGB;
    * ``"targets"``: T dicts with ``"boxes_cxcywh"`` ``[G, 4]`` (normalised), ``"labels"`` ``[G]`` long
      (all 0: one "object" class), ``"class_ids"`` ``[G]`` long (the dataset's class), ``"obj_ids"``
      ``[G]`` long and ``"referred"`` ``[G]`` bool (the object is referred in that frame), and
      ``"colour_ids"`` / ``"motion_ids"`` / ``"position_ids"`` ``[G]`` long, indices into
      ``ATTRIBUTE_COLOURS`` / ``ATTRIBUTE_MOTIONS`` / ``ATTRIBUTE_POSITIONS``, -1 where the dataset has no
      attribute file (only Echo-Synth has them);
    * ``"waveform_16k"``: float32 ``[S]`` (``query_mode="audio"``) or ``"sentence"``: str (``"text"``);
    * ``"sentence_text"``: the transcript in both modes;
    * ``"video"``, ``"expression"``, ``"frames"`` (the 0-based frame indices).
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        clip_frames: int = 2,
        image_hw: tuple[int, int] = (384, 640),
        pixel_mean: Sequence[float] = (0.485, 0.456, 0.406),
        pixel_std: Sequence[float] = (0.229, 0.224, 0.225),
        query_mode: str = "audio",
        sample_rate: int = 16000,
        min_audio_s: float | None = None,
        max_audio_s: float | None = None,
    ) -> None:
        if not isinstance(clip_frames, int) or clip_frames < 1:
            raise ValueError(f"clip_frames must be a positive integer, got {clip_frames!r}")
        if query_mode not in ("audio", "text"):
            raise ValueError(f"query_mode must be 'audio' or 'text', got {query_mode!r}")
        if len(image_hw) != 2 or min(image_hw) <= 0:
            raise ValueError(f"image_hw must be (height, width) > 0, got {image_hw!r}")
        self.layout = detect_layout(root)
        self.sequences = list_sequences(root, split)
        self.clip_frames = clip_frames
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.pixel_mean = tuple(pixel_mean)
        self.pixel_std = tuple(pixel_std)
        self.query_mode = query_mode
        self.sample_rate = sample_rate
        self.min_audio_s = min_audio_s
        self.max_audio_s = max_audio_s
        self._audio_cache: dict[Path, np.ndarray] = {}
        self._attribute_cache: dict[str, tuple[dict, dict, dict]] = {}
        if query_mode == "audio":
            if self.layout.audio_dir_template is None:
                raise DatasetError(
                    f"{self.layout.name} dataset at {self.layout.root} has no audio-expression folder; "
                    "use query_mode='text'"
                )
            for seq in self.sequences:
                if seq.audio_path is None:
                    expected = self.layout.audio_path(seq.video, seq.name)
                    raise DatasetError(
                        f"audio of expression {seq.seq_name} not found: {expected} "
                        f"(or {', '.join(AUDIO_EXTENSIONS[1:])})"
                    )
        # (sequence index, first frame) of every clip whose frames are all annotated and consecutive.
        self.items: list[tuple[int, int]] = []
        for index, seq in enumerate(self.sequences):
            annotated = set(seq.frame_indices)
            for start in seq.frame_indices:
                if all(start + t in annotated for t in range(clip_frames)):
                    self.items.append((index, start))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        seq_index, start = self.items[index]
        seq = self.sequences[seq_index]
        frames = list(range(start, start + self.clip_frames))
        images = np.stack(
            [
                _load_image(
                    self.layout.image_path(seq.video, f), self.image_hw, self.pixel_mean, self.pixel_std
                )
                for f in frames
            ]
        )  # [T, 3, H, W]
        item: dict[str, Any] = {
            "images": torch.from_numpy(images),
            "targets": [self._target(seq, f) for f in frames],
            "video": seq.video,
            "expression": seq.name,
            "frames": frames,
        }
        item["sentence_text"] = seq.sentence  # the transcript, in both modes (speech auxiliary loss)
        if self.query_mode == "audio":
            item["waveform_16k"] = torch.from_numpy(self._waveform(seq).copy())
        else:
            item["sentence"] = seq.sentence
        return item

    def utterances(self) -> list[tuple[np.ndarray, str]]:
        """``(waveform_16k, sentence)`` of every distinct audio file of the split (audio mode)."""
        if self.query_mode != "audio":
            raise ValueError("utterances() needs query_mode='audio'")
        seen: dict[Path, tuple[np.ndarray, str]] = {}
        for seq in self.sequences:
            if seq.audio_path not in seen:
                seen[seq.audio_path] = (self._waveform(seq), seq.sentence)
        return list(seen.values())

    def _target(self, seq: ExpressionSequence, frame: int) -> dict[str, torch.Tensor]:
        labels = read_labels(self.layout.label_path(seq.video, frame))  # [K, 6]
        boxes, keep = labels_to_boxes_cxcywh(labels)
        kept = labels[keep]  # [G, 6]
        obj_ids = kept[:, 1].astype(np.int64)
        referred = np.isin(obj_ids, np.asarray(seq.referred_ids.get(frame, []), dtype=np.int64))
        colours, motions, positions = self._attributes(seq.video)

        def per_frame(table: dict[int, list[int]]) -> torch.Tensor:
            return torch.tensor([v[frame] if (v := table.get(int(i))) is not None and frame < len(v) else -1
                                 for i in obj_ids], dtype=torch.long)

        return {
            "boxes_cxcywh": torch.from_numpy(boxes.astype(np.float32)),
            "labels": torch.zeros(len(kept), dtype=torch.long),
            "class_ids": torch.from_numpy(kept[:, 0].astype(np.int64)),
            "obj_ids": torch.from_numpy(obj_ids),
            "referred": torch.from_numpy(referred),
            "colour_ids": torch.tensor([colours.get(int(i), -1) for i in obj_ids], dtype=torch.long),
            "motion_ids": per_frame(motions),
            "position_ids": per_frame(positions),
        }

    def _attributes(self, video: str) -> tuple[dict[int, int], dict[int, list[int]], dict[int, list[int]]]:
        """``read_attributes`` of the video's attribute file; empty tables without a file."""
        if video not in self._attribute_cache:
            path = self.layout.attributes_path(video)
            found = path is not None and path.is_file()
            self._attribute_cache[video] = read_attributes(path) if found else ({}, {}, {})
        return self._attribute_cache[video]

    def _waveform(self, seq: ExpressionSequence) -> np.ndarray:
        path = seq.audio_path
        if path not in self._audio_cache:
            try:
                wave = load_audio(path, self.sample_rate)
                check_duration(wave, self.sample_rate, self.min_audio_s, self.max_audio_s)
            except AudioError as exc:
                raise DatasetError(f"audio of expression {seq.seq_name} ({path}): {exc}") from exc
            self._audio_cache[path] = wave
        return self._audio_cache[path]


def clip_collate(batch: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Clips stay a list (a batch of one clip is the norm; clips differ in audio length and boxes)."""
    return list(batch)


def build_clip_dataset(cfg: EchoTrackConfig, root: str | Path, split: str) -> ClipDataset:
    """A :class:`ClipDataset` with the clip length, image size, normalisation and query mode of ``cfg``."""
    return ClipDataset(
        root,
        split,
        clip_frames=cfg.train.clip_frames,
        image_hw=(cfg.input.image_height, cfg.input.image_width),
        pixel_mean=cfg.input.pixel_mean,
        pixel_std=cfg.input.pixel_std,
        query_mode="text" if cfg.query_encoder.kind == "text" else "audio",
        sample_rate=cfg.input.sample_rate_hz,
        min_audio_s=cfg.input.min_audio_s,
        max_audio_s=cfg.input.max_audio_s,
    )

