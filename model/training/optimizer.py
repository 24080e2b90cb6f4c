"""The optimiser and learning-rate schedule of a training run (paper Sec. 5.2: AdamW, lr 1e-4 with the
backbone at 1e-5, dropped x0.1 at ``train.lr_drop_epoch``)."""

from __future__ import annotations

import torch

from echotrack.config import EchoTrackConfig
from model.network.echotrack import EchoTrack


def build_optimizer(model: EchoTrack, cfg: EchoTrackConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters: the backbone's at ``lr * backbone.lr_multiplier`` (1e-5 for 1e-4),
    every other at ``train.lr``."""
    backbone, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (backbone if name.startswith("backbone.") else rest).append(p)
    groups = [{"params": rest, "lr": cfg.train.lr}] if rest else []
    if backbone:
        groups.append({"params": backbone, "lr": cfg.train.lr * cfg.backbone.lr_multiplier})
    return torch.optim.AdamW(groups, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: EchoTrackConfig) -> torch.optim.lr_scheduler.StepLR:
    """Every group's learning rate times 0.1 every ``train.lr_drop_epoch`` epochs."""
    return torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.train.lr_drop_epoch, gamma=0.1)
