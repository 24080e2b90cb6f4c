"""export/quantize.py: where a static int8 backbone's calibration frames come from."""

import json

import cv2
import numpy as np
import pytest

from export.quantize import CALIBRATION_SEED, calibration_images, quantize_backbone
from model.data.datasets import training_frames
from model.data.synth import render_frames


def _dataset(root, train=("0000", "0002"), test=("0001",), frames=5):
    """A KITTI-layout image tree whose frame ``t`` of video ``v`` is filled with the value ``10 * v + t``."""
    for video in (*train, *test):
        folder = root / "KITTI" / "training" / "image_02" / video
        folder.mkdir(parents=True)
        for t in range(frames):
            cv2.imwrite(str(folder / f"{t:06d}.png"), np.full((8, 12, 3), 10 * int(video) + t, np.uint8))
    (root / "split.json").write_text(json.dumps({"train": list(train), "test": list(test)}))
    return root


def test_a_dataset_gives_frames_spread_over_its_training_sequences_only(tmp_path):
    root = _dataset(tmp_path)
    assert [p.parent.name for p in training_frames(root)] == ["0000"] * 5 + ["0002"] * 5
    images, what = calibration_images(root, frames=4)
    assert [int(image[0, 0, 0]) for image in images] == [0, 2, 20, 22]  # evenly over the 10 training frames
    assert what == f"training frames of {root}"
    everything, _ = calibration_images(root, frames=50)
    assert len(everything) == 10


def test_a_dataset_without_frames_is_a_clear_error(tmp_path):
    (tmp_path / "KITTI" / "training" / "image_02").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="no frames under"):
        training_frames(tmp_path)


def test_the_default_renders_echo_synth_scenes_of_the_calibration_seed():
    images, what = calibration_images(None, frames=6)
    assert len(images) == 6 and what == f"2 Echo-Synth scenes rendered (seed {CALIBRATION_SEED})"
    assert all(image.shape == (192, 320, 3) and image.dtype == np.uint8 for image in images)
    again = render_frames(2, 4, (192, 320), seed=CALIBRATION_SEED)
    assert all(np.array_equal(a, b) for a, b in zip(images, again))  # deterministic
    assert len({image.tobytes() for image in images}) == 6  # distinct frames of distinct scenes


def test_rendered_frames_are_rgb_of_the_generator_s_scenes(tmp_path):
    from model.data.synth import generate

    generate(tmp_path, num_videos=1, num_frames=4, seed=5, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    written = sorted((tmp_path / "KITTI" / "training" / "image_02" / "0000").glob("*.png"))
    rendered = render_frames(1, 4, (64, 96), seed=5, span=4)
    # the same scene as the generator's video 0, in RGB (the files are BGR on disk, read back as RGB)
    first = cv2.cvtColor(cv2.imread(str(written[0])), cv2.COLOR_BGR2RGB)
    assert np.array_equal(first, rendered[0])


def test_quantize_backbone_refuses_an_unknown_calibration_method(tmp_path):
    with pytest.raises(ValueError, match="calibration method"):
        quantize_backbone(tmp_path / "in.onnx", tmp_path / "out.onnx", [{"image": np.zeros(1)}], method="mean")
