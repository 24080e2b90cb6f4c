"""What the bench measures: the backends, the stages of a frame, and :class:`BenchOptions`.

The stages follow the model's split (paper Sec. 3, Fig. 2): ``audio_encode`` (HuBERT + projection, Sec. 3.1;
once per query, timed on ``QUERY_SECONDS`` of speech), ``preprocess``, ``backbone`` (ResNet, input projection,
flattening), ``fusion`` (Bi-FCFM, Eq. 1-10), ``decoder`` (deformable encoder, QIM, decoder, heads, Eq. 12-13)
and ``lifecycle`` (``echotrack.tracking.TrackLifecycle``).
"""

from __future__ import annotations

from dataclasses import dataclass

BACKENDS = ("torch", "onnx", "onnx-int8", "onnx-pipelined", "onnx-int8-pipelined")
PIPELINED = "-pipelined"  # suffix of a backend streamed with StreamSession.run (two stages at once)
STAGES = ("audio_encode", "preprocess", "backbone", "fusion", "decoder", "lifecycle")
FRAME_STAGES = STAGES[1:]
QUERY_SECONDS = 3.0  # the audio-encode stage is timed on this much speech


@dataclass
class BenchOptions:
    """What to measure. ``frames`` are measured frames; ``warmup`` more run first and are not counted
    (default ``min(5, max(1, frames // 4))``). Scaling points run ``scaling_frames`` frames each."""

    backends: tuple[str, ...] = BACKENDS
    threads: tuple[int, ...] = (1, 2)
    frames: int = 60
    warmup: int | None = None
    block: int = 5  # frames per backend per round: backends take turns (bench.timing.run_interleaved)
    audio_reps: int = 10
    scaling: bool = True
    scaling_frames: int = 8
    resolutions_hw: tuple[tuple[int, int], ...] = ((160, 256), (192, 320), (256, 448))
    tracks: tuple[int, ...] = (0, 10, 30, 60)
    audio_seconds: tuple[float, ...] = (1.0, 3.0, 10.0, 30.0)
    queries: tuple[int, ...] = (1, 2, 4)
    spin: bool = True  # ONNX Runtime threads spin within a run (echotrack.engine.session_options)

    def __post_init__(self) -> None:
        unknown = [b for b in self.backends if b not in BACKENDS]
        if unknown or not self.backends:
            raise ValueError(f"backends: unknown {unknown} (choose from {', '.join(BACKENDS)})")
        if not self.threads or any(not isinstance(t, int) or t < 1 for t in self.threads):
            raise ValueError(f"threads must be positive integers, got {self.threads}")
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if self.warmup is None:
            self.warmup = min(5, max(1, self.frames // 4))
        if self.warmup < 0:
            raise ValueError(f"warmup must be >= 0, got {self.warmup}")
        if self.block < 1:
            raise ValueError(f"block must be >= 1, got {self.block}")
