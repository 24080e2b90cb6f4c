"""Reading the referring-tracking datasets' files: Echo-KITTI, Refer-KITTI, Echo-BDD and Echo-Synth.

:func:`detect_layout` finds where a dataset's files live (:class:`DatasetLayout`), :func:`list_sequences`
reads its expressions (one :class:`ExpressionSequence` per video and expression), :func:`read_labels` its
boxes and :func:`read_attributes` Echo-Synth's per-object attributes. Torch-free; the training clips built
from them are ``model.data.datasets``. Layouts (ARCHITECTURE.md, "Dataset layout"):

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
maps to a file.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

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


def read_number_rows(path: Path, columns: int, expected: str, error: type[ValueError] = ValueError,
                     sep: str | None = None, extra_columns: bool = False) -> np.ndarray:
    """The non-blank lines of the text file ``path`` as float64 ``[R, columns]``.

    Each line is split on ``sep`` (None: on whitespace; otherwise spaces are removed first) into finite
    numbers, exactly ``columns`` of them (``extra_columns``: at least that many, the rest ignored); any other
    line raises ``error`` naming the file, the line and ``expected``.
    """
    rows = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split() if sep is None else line.replace(" ", "").split(sep)
        try:
            values = [float(v) for v in fields]
        except ValueError:
            values = []
        counted = len(values) == columns or (extra_columns and len(values) > columns)
        if not counted or not np.isfinite(values[:columns]).all():
            raise error(f"{path}, line {line_no}: expected {expected}, got {line!r}")
        rows.append(values[:columns])
    return np.asarray(rows, dtype=np.float64).reshape(-1, columns)


def read_labels(path: str | Path) -> np.ndarray:
    """A ``labels_with_ids`` file as float64 ``[K, 6]`` rows ``class, id, x, y, w, h``; empty: ``(0, 6)``."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"label file not found: {path}")
    return read_number_rows(path, 6, "6 numbers 'class id x y w h'", DatasetError)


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
