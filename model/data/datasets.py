"""Loaders for the referring-tracking datasets: Echo-KITTI, Refer-KITTI, Echo-BDD and Echo-Synth.

The paper trains on clips of consecutive frames with a spoken expression (Sec. 5.2: clips of 2 frames)
and supervises the detections with the referred flag of each object (the targets of the refer loss,
Eq. 13-14). Layouts (ARCHITECTURE.md, "Dataset layout"):

* Echo-KITTI (and our synthetic Echo-Synth, which copies it exactly)::

      KITTI/training/image_02/<video>/000000.png          6 digits, frame index 0-based
      KITTI/labels_with_ids/image_02/<video>/000000.txt   "class id x y w h", normalised, (x, y) top-left
      expression/<video>/<name>.json                      {"label": {"<frame>": [ids]}, "sentence": ...}
      audio-expression/<video>/<name>.mp3                 (or .wav / .flac / .ogg, same stem)
      seqmap-<split>.txt                                  optional: "name" header, "<video>+<name>" rows
      KITTI/attributes/image_02/<video>.json              optional (Echo-Synth writes it): each object's
                                                          colour, per-frame motion and position

  Without a seqmap the test videos are 0005, 0011 and 0013 and every other video is training.
* Refer-KITTI: the same paths without ``audio-expression/`` (written queries only).
* Echo-BDD::

      bdd100k/images/track/<split>/<vid>/<vid>-0000001.jpg  7 digits, file number = frame index + 1
      bdd100k/labels_with_ids/<vid>/<vid>-0000001.txt
      bdd100k/expressions/<vid>/<name>.json
      bdd100k/audio-expressions/<name>.mp3

  Expression frame keys are taken as 0-based frame indices, as in Echo-KITTI (file number = key + 1).

Frames are always addressed by their 0-based index; only :class:`DatasetLayout` knows how an index
maps to a file. A training clip is ``clip_frames`` consecutive annotated frames of **one** expression
of **one** video (the reference sampler lets a clip straddle two videos; ours cannot).
No augmentation: a horizontal flip would swap "left" and "right" in the spoken expression.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from echotrack.audio import AudioError, check_duration, load_audio
from echotrack.config import EchoTrackConfig
from echotrack.preprocess import ImageError, preprocess_rgb, read_image

__all__ = [
    "DatasetError",
    "DatasetLayout",
    "ExpressionSequence",
    "ClipDataset",
    "build_clip_dataset",
    "clip_collate",
    "detect_layout",
    "labels_to_boxes_cxcywh",
    "list_sequences",
    "read_labels",
]

AUDIO_EXTENSIONS = (".mp3", ".wav", ".flac", ".ogg")
ECHO_KITTI_TEST_VIDEOS = ("0005", "0011", "0013")
# Echo-Synth's object attribute file of a video, relative to the dataset root (``model.data.synth`` writes it).
ATTRIBUTES_TEMPLATE = "KITTI/attributes/image_02/{video}.json"
# JSON keys of an expression file that are not free-form metadata.
_EXPRESSION_KEYS = ("label", "ignore", "video_name", "sentence")


class DatasetError(ValueError):
    """A dataset file is missing or malformed; the message names the file."""


@dataclass
class DatasetLayout:
    """Where the files of one dataset live. Templates are relative to ``root``.

    Templates may use ``{video}``, ``{number}`` (the file number: frame index + ``first_frame_number``)
    and ``{split}`` (Echo-BDD's image folders are grouped by split; the split of a video is found on
    disk). ``audio_dir_template`` is None for datasets without spoken expressions.
    """

    name: str
    root: Path
    image_template: str
    label_template: str
    expression_dir_template: str
    audio_dir_template: str | None
    first_frame_number: int = 0
    default_test_videos: tuple[str, ...] = ()
    attributes_template: str | None = None  # per-video object attributes (Echo-Synth); optional
    _video_splits: dict[str, str] = field(default_factory=dict, repr=False, compare=False)

    # ---- per-frame files ---------------------------------------------------------------------
    def image_path(self, video: str, frame: int) -> Path:
        """Image of 0-based ``frame`` of ``video``."""
        return self.root / self.image_template.format(
            video=video, number=frame + self.first_frame_number, split=self._split_of(video)
        )

    def label_path(self, video: str, frame: int) -> Path:
        """``labels_with_ids`` file of 0-based ``frame`` of ``video``."""
        return self.root / self.label_template.format(
            video=video, number=frame + self.first_frame_number, split=self._split_of(video)
        )

    def num_frames(self, video: str) -> int:
        """Number of frames of ``video``: one more than the largest frame index of its image files (a
        missing image in between is reported when it is loaded)."""
        directory = self.image_path(video, 0).parent
        if not directory.is_dir():
            raise DatasetError(f"image folder of video {video!r} not found: {directory}")
        before, _, after = Path(self.image_template).name.partition("{number")
        after = after.partition("}")[2]
        pattern = re.compile(
            re.escape(before.format(video=video)) + r"(\d+)" + re.escape(after.format(video=video))
        )
        numbers = [int(m.group(1)) for p in directory.iterdir() if (m := pattern.fullmatch(p.name))]
        return max(numbers) - self.first_frame_number + 1 if numbers else 0

    # ---- per-expression files ----------------------------------------------------------------
    def expression_root(self) -> Path:
        return (self.root / self.expression_dir_template.format(video="_")).parent

    def expression_path(self, video: str, name: str) -> Path:
        return self.root / self.expression_dir_template.format(video=video) / f"{name}.json"

    def expression_files(self, video: str) -> list[Path]:
        directory = self.root / self.expression_dir_template.format(video=video)
        if not directory.is_dir():
            raise DatasetError(f"expression folder of video {video!r} not found: {directory}")
        return sorted(directory.glob("*.json"))

    def attributes_path(self, video: str) -> Path | None:
        """The object attribute file of ``video`` (``echotrack synth`` writes one), or None if the layout
        has none. The file may be absent: then the attributes are unknown."""
        if self.attributes_template is None:
            return None
        return self.root / self.attributes_template.format(video=video)

    def audio_path(self, video: str, name: str) -> Path | None:
        """The audio file of an expression: the first existing of ``<name>.{mp3,wav,flac,ogg}``, else
        the expected ``.mp3`` path (which does not exist). None if the dataset has no audio."""
        if self.audio_dir_template is None:
            return None
        directory = self.root / self.audio_dir_template.format(video=video)
        for ext in AUDIO_EXTENSIONS:
            if (directory / f"{name}{ext}").is_file():
                return directory / f"{name}{ext}"
        return directory / f"{name}{AUDIO_EXTENSIONS[0]}"

    # ---- videos and splits -------------------------------------------------------------------
    def videos(self) -> list[str]:
        """Videos that have an expression folder."""
        root = self.expression_root()
        if not root.is_dir():
            raise DatasetError(f"expression folder not found: {root}")
        return sorted(p.name for p in root.iterdir() if p.is_dir())

    def split_videos(self, split: str) -> list[str]:
        """Videos of ``split`` when there is no seqmap file."""
        videos = self.videos()
        if "{split}" in self.image_template:  # Echo-BDD: the split is the image folder a video sits in
            return [v for v in videos if self._split_of(v, required=False) == split]
        if split == "test":
            return [v for v in videos if v in self.default_test_videos]
        if split == "train":
            return [v for v in videos if v not in self.default_test_videos]
        raise DatasetError(
            f"unknown split {split!r} for {self.name} at {self.root}: expected 'train' or 'test' "
            f"(or a seqmap-{split}.txt file)"
        )

    def _split_of(self, video: str, required: bool = True) -> str:
        if "{split}" not in self.image_template:
            return ""
        if video not in self._video_splits:
            pattern = self.image_template.split("{split}")[0]
            found = sorted((self.root / pattern).glob(f"*/{video}"))
            if not found:
                if not required:
                    return ""
                raise DatasetError(
                    f"image folder of video {video!r} not found: {self.root / pattern}*/{video}"
                )
            self._video_splits[video] = found[0].parent.name
        return self._video_splits[video]


def detect_layout(root: str | Path) -> DatasetLayout:
    """The :class:`DatasetLayout` of the dataset at ``root`` (Echo-KITTI, Refer-KITTI or Echo-BDD)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset root not found: {root}")
    if (root / "bdd100k").is_dir():
        return DatasetLayout(
            name="echo-bdd",
            root=root,
            image_template="bdd100k/images/track/{split}/{video}/{video}-{number:07d}.jpg",
            label_template="bdd100k/labels_with_ids/{video}/{video}-{number:07d}.txt",
            expression_dir_template="bdd100k/expressions/{video}",
            audio_dir_template="bdd100k/audio-expressions",
            first_frame_number=1,
        )
    if (root / "KITTI").is_dir() and (root / "expression").is_dir():
        has_audio = (root / "audio-expression").is_dir()
        return DatasetLayout(
            name="echo-kitti" if has_audio else "refer-kitti",
            root=root,
            image_template="KITTI/training/image_02/{video}/{number:06d}.png",
            label_template="KITTI/labels_with_ids/image_02/{video}/{number:06d}.txt",
            expression_dir_template="expression/{video}",
            audio_dir_template="audio-expression/{video}" if has_audio else None,
            first_frame_number=0,
            default_test_videos=ECHO_KITTI_TEST_VIDEOS,
            attributes_template=ATTRIBUTES_TEMPLATE,
        )
    raise DatasetError(
        f"{root} is not a dataset root: expected KITTI/ and expression/ (Echo-KITTI, Refer-KITTI, "
        "Echo-Synth) or bdd100k/ (Echo-BDD)"
    )


@dataclass
class ExpressionSequence:
    """One (video, expression) pair: the unit of training clips and of evaluation (a TrackEval sequence).

    ``frame_indices`` are the 0-based frames the expression is annotated on (sorted keys of its
    ``label``); ``referred_ids[k]`` are the object ids it refers to in frame ``k``.
    """

    video: str
    name: str
    sentence: str
    audio_path: Path | None
    num_frames: int
    frame_indices: list[int]
    referred_ids: dict[int, list[int]]
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def seq_name(self) -> str:
        """``<video>+<name>``, the row of a seqmap and the stem of a prediction file."""
        return f"{self.video}+{self.name}"


def list_sequences(root: str | Path, split: str) -> list[ExpressionSequence]:
    """Every expression sequence of ``split``: the rows of ``seqmap-<split>.txt`` if present, otherwise
    every expression of the split's videos (sorted by video, then name)."""
    layout = detect_layout(root)
    pairs = _seqmap_pairs(layout.root / f"seqmap-{split}.txt")
    if pairs is None:
        pairs = [(v, p.stem) for v in layout.split_videos(split) for p in layout.expression_files(v)]
    frames_of: dict[str, int] = {}
    sequences = []
    for video, name in pairs:
        if video not in frames_of:
            frames_of[video] = layout.num_frames(video)
        sequences.append(_read_expression(layout, video, name, frames_of[video]))
    return sequences


def _seqmap_pairs(path: Path) -> list[tuple[str, str]] | None:
    if not path.is_file():
        return None
    pairs = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        row = line.strip()
        if not row or (line_no == 1 and row == "name"):
            continue
        video, sep, name = row.partition("+")
        if not sep or not video or not name:
            raise DatasetError(f"{path}, line {line_no}: expected '<video>+<expression>', got {row!r}")
        pairs.append((video, name))
    return pairs


def _read_expression(layout: DatasetLayout, video: str, name: str, num_frames: int) -> ExpressionSequence:
    path = layout.expression_path(video, name)
    if not path.is_file():
        raise DatasetError(f"expression file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"expression file {path} is not valid JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("label"), dict):
        raise DatasetError(f"expression file {path}: expected an object with a 'label' object")
    if not isinstance(data.get("sentence"), str):
        raise DatasetError(f"expression file {path}: expected a 'sentence' string")
    referred: dict[int, list[int]] = {}
    for key, ids in data["label"].items():
        try:
            frame = int(key)
            referred[frame] = [int(i) for i in ids]
        except (TypeError, ValueError):
            raise DatasetError(
                f"expression file {path}: label entry {key!r}: {ids!r} is not '<frame>': [object ids]"
            ) from None
        if not 0 <= frame < num_frames:
            raise DatasetError(
                f"expression file {path}: label frame {frame} is outside video {video!r} "
                f"(frames 0..{num_frames - 1})"
            )
    audio = layout.audio_path(video, name)
    return ExpressionSequence(
        video=video,
        name=name,
        sentence=data["sentence"],
        audio_path=audio if audio is not None and audio.is_file() else None,
        num_frames=num_frames,
        frame_indices=sorted(referred),
        referred_ids=referred,
        metadata={k: v for k, v in data.items() if k not in _EXPRESSION_KEYS},
    )


def read_labels(path: str | Path) -> np.ndarray:
    """A ``labels_with_ids`` file as float64 ``[K, 6]`` rows ``class, id, x, y, w, h``; empty: ``(0, 6)``."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"label file not found: {path}")
    rows = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        try:
            values = [float(v) for v in fields]
        except ValueError:
            values = []
        if len(values) != 6 or not np.isfinite(values).all():
            raise DatasetError(f"{path}, line {line_no}: expected 6 numbers 'class id x y w h', got {line!r}")
        rows.append(values)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 6)


def labels_to_boxes_cxcywh(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised top-left ``xywh`` of label rows ``[K, 6]`` -> ``(boxes_cxcywh [G, 4], keep [K] bool)``.

    Boxes are clipped to the image ``[0, 1]``; those left with no width or height are dropped
    (``keep`` marks the rows kept, in order).
    """
    x0, y0 = labels[:, 2], labels[:, 3]
    x1, y1 = x0 + labels[:, 4], y0 + labels[:, 5]
    x0, x1 = np.clip(x0, 0.0, 1.0), np.clip(x1, 0.0, 1.0)
    y0, y1 = np.clip(y0, 0.0, 1.0), np.clip(y1, 0.0, 1.0)
    w, h = x1 - x0, y1 - y0
    keep = (w > 0) & (h > 0)
    boxes = np.stack([(x0 + x1) / 2, (y0 + y1) / 2, w, h], axis=1)[keep]  # [G, 4]
    return boxes, keep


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


# The attribute vocabularies of the attribute files (Echo-Synth's, ``model.data.synth``), in head order.
ATTRIBUTE_COLOURS = ("red", "black", "blue", "gray", "yellow", "white")
ATTRIBUTE_MOTIONS = ("same-direction", "oncoming", "turning-left", "turning-right", "stopped", "walking", "standing")
ATTRIBUTE_POSITIONS = ("left", "ahead", "right")


def read_attributes(path: Path) -> tuple[dict[int, int], dict[int, list[int]], dict[int, list[int]]]:
    """An object attribute file -> ``(colour index by obj id, per-frame motion indices by obj id, per-frame
    position indices by obj id)``."""
    try:
        record = json.loads(path.read_text())
        colours = {int(k): ATTRIBUTE_COLOURS.index(v) for k, v in record.get("colour", {}).items()}
        motions = {int(k): [ATTRIBUTE_MOTIONS.index(m) for m in v] for k, v in record.get("motion", {}).items()}
        positions = {int(k): [ATTRIBUTE_POSITIONS.index(m) for m in v] for k, v in record.get("position", {}).items()}
    except (json.JSONDecodeError, AttributeError, TypeError) as exc:
        raise DatasetError(f"{path}: not an object attribute file ({exc})") from None
    except ValueError as exc:
        raise DatasetError(f"{path}: unknown attribute or object id ({exc}); expected colours {ATTRIBUTE_COLOURS}, "
                           f"motions {ATTRIBUTE_MOTIONS} and positions {ATTRIBUTE_POSITIONS}") from None
    return colours, motions, positions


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


TRAINING_FRAME_PATTERNS = ("*.png", "*.jpg", "*.jpeg")


def training_frames(data: str | Path) -> list[Path]:
    """The frame images of the training sequences of the Echo-Synth (KITTI-layout) dataset ``data``
    (``KITTI/training/image_02/<seq>/``, the sequences that ``split.json`` lists under ``train``; all of
    them without a ``split.json``)."""
    data = Path(data)
    root = data / "KITTI" / "training" / "image_02"
    split = data / "split.json"
    sequences = json.loads(split.read_text())["train"] if split.is_file() else ["*"]
    frames = sorted(p for seq in sequences for pattern in TRAINING_FRAME_PATTERNS
                    for p in root.glob(f"{seq}/{pattern}"))
    if not frames:
        raise FileNotFoundError(f"no frames under {root} "
                                f"(expected an Echo-Synth dataset, `echotrack synth --out {data}`)")
    return frames
