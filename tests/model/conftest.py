import pytest
import torch

from echotrack.config import load_config
from model.training.losses import FrameTargets


@pytest.fixture(scope="module")
def synth_data(tmp_path_factory):
    """A tiny Echo-Synth dataset (2 videos x 4 frames, 96x64) for training tests."""
    from model.data.synth import generate

    root = tmp_path_factory.mktemp("synth")
    generate(root, num_videos=2, num_frames=4, seed=3, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    return root


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture
def tiny_cfg():
    return load_config("tiny")


def _make_targets(boxes_cxcywh, obj_ids, referred):
    n = len(obj_ids)
    return FrameTargets(
        boxes_cxcywh=torch.tensor(boxes_cxcywh, dtype=torch.float32).reshape(n, 4),
        labels=torch.zeros(n, dtype=torch.long),
        obj_ids=torch.tensor(obj_ids, dtype=torch.long),
        referred=torch.tensor(referred, dtype=torch.bool),
    )


@pytest.fixture
def make_targets():
    """``make_targets(boxes_cxcywh, obj_ids, referred) -> FrameTargets`` (labels all 0)."""
    return _make_targets
