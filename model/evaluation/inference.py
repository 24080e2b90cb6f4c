"""Tracking with the PyTorch model: the reference against which the ONNX engine is checked.

Per spoken query the audio is encoded once; per frame the backbone runs once, whatever the number of
queries; fusion + decoder run once per query, and each query's ``TrackLifecycle`` (the torch-free class
the ONNX engine also runs) decides which queries become the next frame's track queries.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from echotrack.audio import load_audio
from echotrack.config import EchoTrackConfig
from echotrack.preprocess import preprocess_rgb, read_image
from echotrack.tracking import ReferFilter, ReferredTrack, TrackLifecycle, replay
from model.data.layouts import detect_layout, list_sequences
from model.evaluation.mot import mot_rows, write_mot
from model.network.echotrack import EchoTrack, TrackQueries


@dataclass
class _QueryState:
    audio: torch.Tensor  # [1, M, d]
    audio_mask: torch.Tensor  # [1, M]
    lifecycle: TrackLifecycle
    tracks: TrackQueries


class TorchTracker:
    """Streams frames through the model for one or more spoken queries.

    ``add_query(key, waveform_16k)`` (or ``add_text_query``), then ``step(rgb_frame)`` per frame returns
    ``{key: [ReferredTrack, ...]}`` with boxes normalised ``cxcywh``.
    """

    def __init__(self, model: EchoTrack, cfg: EchoTrackConfig) -> None:
        self.model = model.eval()
        self.cfg = cfg
        self.queries: dict[str, _QueryState] = {}

    def _add(self, key: str, inputs: tuple[torch.Tensor, ...]) -> None:
        with torch.inference_mode():
            audio, mask = self.model.encode_query(*inputs)
        self.queries[key] = _QueryState(audio, mask, TrackLifecycle.from_config(self.cfg.tracker),
                                        TrackQueries.empty(1, self.model.d_model))

    def add_query(self, key: str, waveform_16k: np.ndarray) -> None:
        wave = torch.as_tensor(np.asarray(waveform_16k, dtype=np.float32)).reshape(1, -1)
        self._add(key, (wave, torch.zeros_like(wave, dtype=torch.bool)))

    def add_text_query(self, key: str, sentence: str) -> None:
        self._add(key, tuple(self.model.query_encoder.tokenize([sentence])))

    def remove_query(self, key: str) -> None:
        self.queries.pop(key, None)

    def preprocess(self, rgb: np.ndarray) -> torch.Tensor:
        i = self.cfg.input
        image = preprocess_rgb(rgb, (i.image_height, i.image_width), i.pixel_mean, i.pixel_std)
        return torch.from_numpy(image).unsqueeze(0)  # [1, 3, H, W]

    @torch.inference_mode()
    def step(self, rgb: np.ndarray) -> dict[str, list[ReferredTrack]]:
        image = self.preprocess(rgb)
        features = self.model.encode_frame(image)
        results = {}
        for key, state in self.queries.items():
            out = self.model(features, state.audio, state.audio_mask, state.tracks)
            decision = state.lifecycle.step_logits(out.pred_logits[-1, 0].numpy(),
                                                   out.refer_logits[-1, 0].numpy(), out.pred_boxes[-1, 0].numpy())
            state.tracks = out.carry(torch.from_numpy(decision.keep_query_idx))
            results[key] = decision.referred
        return results

    def run(self, frames: Iterable[np.ndarray]) -> Iterator[dict[str, list[ReferredTrack]]]:
        """:meth:`step` on each of ``frames`` in turn (``echotrack.engine.EngineTracker.run`` may overlap them)."""
        for rgb in frames:
            yield self.step(rgb)


def write_replayed(recorded: dict[str, dict], pred_dir, report_threshold: float, refer_threshold: float,
                   refer_momentum: float, report_overlap_iou: float = 1.0) -> None:
    """MOT files of ``predict_split(..., record=recorded)``'s sequences under another reporting rule: a
    fresh ``echotrack.tracking.ReferFilter`` with these settings replays each sequence's observations.
    Equal to a run with that rule (``tests/echotrack/test_tracking.py``, ``tests/model/test_inference.py``)."""
    for key, rec in recorded.items():
        rows = []
        refer_filter = ReferFilter(report_threshold, refer_threshold, refer_momentum, report_overlap_iou)
        for frame, referred in enumerate(replay(rec["frames"], refer_filter)):
            rows += mot_rows(frame + 1, referred, rec["image_wh"])
        write_mot(Path(pred_dir) / f"{key}.txt", rows)


def predict_split(tracker: TorchTracker, root, split: str, pred_dir, progress: bool = True,
                  record: dict[str, dict] | None = None) -> list[str]:
    """Track every (video, expression) of ``split`` and write ``<pred_dir>/<video>+<expression>.txt``
    in MOT format (``frame,id,x,y,w,h,1,1,1``, pixels, 1-based frames). All expressions of a video run
    together, so each frame goes through the backbone once. Returns the sequence names written.

    ``record``, a dict, receives per sequence ``{"image_wh": (w, h), "frames": [observations, ...]}``: every
    frame's live tracks before the reporting rule (``LifecycleStep.observations``), for
    :func:`write_replayed`. ``tracker`` is a ``TorchTracker`` or ``echotrack.engine.EngineTracker``."""
    layout = detect_layout(root)
    pred_dir = Path(pred_dir)
    pred_dir.mkdir(parents=True, exist_ok=True)
    by_video: dict[str, list] = {}
    for seq in list_sequences(root, split):
        by_video.setdefault(seq.video, []).append(seq)
    text_mode = tracker.cfg.query_encoder.kind == "text"
    written = []
    bar = tqdm(total=sum(s[0].num_frames for s in by_video.values()), desc=f"tracking {split}",
               disable=not progress, dynamic_ncols=True)
    for video, sequences in by_video.items():
        tracker.queries.clear()
        for seq in sequences:
            if text_mode:
                tracker.add_text_query(seq.seq_name, seq.sentence)
            else:
                if seq.audio_path is None:
                    raise FileNotFoundError(f"no audio file for expression {seq.seq_name} in {root}")
                tracker.add_query(seq.seq_name, load_audio(seq.audio_path))
        rows: dict[str, list] = {seq.seq_name: [] for seq in sequences}
        sizes: list[tuple[int, int]] = []  # (width, height) of each frame read

        def read_frames(video=video, count=sequences[0].num_frames, sizes=sizes):
            for frame in range(count):
                rgb = read_image(layout.image_path(video, frame))
                sizes.append((rgb.shape[1], rgb.shape[0]))
                yield rgb

        for frame, results in enumerate(tracker.run(read_frames())):
            width, height = sizes[frame]
            for key, referred in results.items():
                rows[key] += mot_rows(frame + 1, referred, (width, height))
                if record is not None:
                    rec = record.setdefault(key, {"image_wh": (width, height), "frames": []})
                    rec["frames"].append(tracker.queries[key].lifecycle.last_step.observations)
            bar.update(1)
        for key, seq_rows in rows.items():
            write_mot(pred_dir / f"{key}.txt", seq_rows)
            written.append(key)
    bar.close()
    return written
