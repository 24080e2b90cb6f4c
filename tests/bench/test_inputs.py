"""bench/inputs.py and bench/options.py: the clip the bench streams, and the options it refuses."""

from __future__ import annotations

import numpy as np
import pytest

from bench.inputs import load_demo
from bench.options import BenchOptions
from echotrack.cli import build_parser


def test_a_clip_of_ones_own_loads_as_the_demo_command_reads_it(tmp_path):
    """``--clip``: JPEG frames in order and a FLAC query at 16 kHz; a directory without them is named."""
    import cv2
    import soundfile as sf

    (tmp_path / "frames").mkdir()
    for k, value in enumerate((10, 200)):
        cv2.imwrite(str(tmp_path / "frames" / f"{k:06d}.jpg"), np.full((24, 32, 3), value, np.uint8))
    sf.write(tmp_path / "query.flac", 0.1 * np.sin(np.arange(8000) / 5.0), 8000)
    frames, query = load_demo(tmp_path)
    assert [f.shape for f in frames] == [(24, 32, 3)] * 2 and frames[0].mean() < 50 < frames[1].mean()
    assert query.dtype == np.float32 and abs(len(query) - 16000) <= 1  # 1 s, resampled to 16 kHz
    with pytest.raises(FileNotFoundError, match="neither frames"):
        load_demo(tmp_path / "frames")
    args = build_parser().parse_args(["bench", "--config", "tiny", "--clip", str(tmp_path)])
    assert args.clip == str(tmp_path)


def test_options_reject_unknown_backend():
    with pytest.raises(ValueError, match="backends"):
        BenchOptions(backends=("torch", "tensorrt"))
    with pytest.raises(ValueError, match="threads"):
        BenchOptions(threads=(0,))
