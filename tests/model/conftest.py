import pytest
import torch

from echotrack.config import load_config
from model.training.losses import FrameTargets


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
