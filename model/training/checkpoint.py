"""The files of a run directory, and a run's state as ``checkpoint.pt`` holds it.

- ``config.json`` -- the resolved config (what ``--resume``, ``eval`` and ``export`` read back);
- ``checkpoint.pt`` -- model, optimiser, scheduler, RNG states and position (:func:`save_checkpoint`), so
  ``--resume`` continues exactly where the run stopped (:func:`restore_checkpoint`);
- ``model.pt`` -- the weights alone, with the config (:func:`load_trained`);
- ``metrics.csv`` -- one row per logged step and one per epoch (:class:`MetricsLog`).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.distributed as dist

from echotrack.config import EchoTrackConfig
from model.network.echotrack import EchoTrack, build_echotrack

if TYPE_CHECKING:
    from model.training.speech_aux import SpeechAux

CHECKPOINT = "checkpoint.pt"
WEIGHTS = "model.pt"
CONFIG = "config.json"
METRICS = "metrics.csv"
# last decoder layer (aux layers are summed into "loss"); loss_words: the speech auxiliary term
LOGGED = ("loss", "loss_cls", "loss_l1", "loss_giou", "loss_refer", "loss_words")


@dataclass
class Run:
    """A training run in progress: what its checkpoint holds and where it is written.

    ``epoch``, ``step_in_epoch`` and ``global_step`` are where the run (re)starts; ``partial`` holds the
    interrupted epoch's wall time and loss sums so far (``{}`` at an epoch's start).
    """

    cfg: EchoTrackConfig
    model: EchoTrack
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    noise_rng: torch.Generator  # the MOTR track-query noise of model.training.clip, one stream per rank
    speech: SpeechAux | None
    out: Path
    rank: int = 0
    world_size: int = 1
    clips_per_epoch: int | None = None
    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    partial: dict = field(default_factory=dict)

    def trained_parameters(self) -> list[torch.nn.Parameter]:
        """Every parameter the optimiser steps: the model's and the speech word head's."""
        return list(self.model.parameters()) + (list(self.speech.head.parameters()) if self.speech else [])


def save(path: Path, state: dict) -> None:
    """``torch.save`` through a temporary file: an interrupted save never corrupts the last good one."""
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def save_checkpoint(run: Run, epoch: int, step_in_epoch: int, epoch_partial: dict | None = None) -> None:
    """``RUN/checkpoint.pt`` at clip ``step_in_epoch`` of ``epoch``; every rank's noise RNG, written by rank 0."""
    if run.world_size > 1:
        noise_states = [torch.zeros_like(run.noise_rng.get_state()) for _ in range(run.world_size)]
        dist.all_gather(noise_states, run.noise_rng.get_state())
    else:
        noise_states = [run.noise_rng.get_state()]
    if run.rank != 0:
        return
    save(run.out / CHECKPOINT, {
        "model": run.model.state_dict(), "optimizer": run.optimizer.state_dict(),
        "scheduler": run.scheduler.state_dict(), "noise_rng": noise_states, "torch_rng": torch.get_rng_state(),
        "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": run.global_step,
        "world_size": run.world_size, "config": run.cfg.to_dict(),
        "speech": run.speech.state_dict() if run.speech is not None else None,
        "epoch_partial": epoch_partial, "clips_per_epoch": run.clips_per_epoch,
    })


def save_weights(run: Run, epoch: int) -> None:
    """``RUN/model.pt``: the weights and the config (rank 0)."""
    if run.rank == 0:
        save(run.out / WEIGHTS, {"model": run.model.state_dict(), "config": run.cfg.to_dict(), "epoch": epoch})


def restore_checkpoint(run: Run, path: Path) -> None:
    """``--resume``: the state of checkpoint ``path`` into ``run``, RNG states and position included; the
    epoch size is the checkpoint's (:func:`resumed_clips_per_epoch`)."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    run.clips_per_epoch = resumed_clips_per_epoch(state, run.clips_per_epoch, path)
    run.model.load_state_dict(state["model"])
    run.optimizer.load_state_dict(state["optimizer"])
    if run.speech is not None:
        run.speech.load_state_dict(state["speech"])
    run.scheduler.load_state_dict(state["scheduler"])
    noise = state["noise_rng"]
    run.noise_rng.set_state(noise[run.rank] if run.rank < len(noise) else noise[0])
    torch.set_rng_state(state["torch_rng"])
    run.epoch, run.step_in_epoch, run.global_step = state["epoch"], state["step_in_epoch"], state["global_step"]
    run.partial = state.get("epoch_partial") or {}


def resumed_clips_per_epoch(state: dict, given: int | None, ckpt_path: Path) -> int | None:
    """The epoch size a resumed run goes on with: the checkpoint's, so that ``--resume`` alone continues
    exactly; a different ``--clips-per-epoch`` would change which clips the rest of the run sees."""
    if "clips_per_epoch" not in state:  # a checkpoint written before the epoch size was saved in it
        return given
    saved = state["clips_per_epoch"]
    if given is not None and given != saved:
        raise ValueError(f"--clips-per-epoch {given}: {ckpt_path} was trained with "
                         f"{'every clip' if saved is None else saved} per epoch; --resume continues with that "
                         "(leave --clips-per-epoch out, or start a new run)")
    return saved


def read_source(source: Path, flag: str) -> tuple[Path, dict]:
    """``(path, state)`` of a run directory's ``checkpoint.pt`` or of a checkpoint / weights file."""
    path = source / CHECKPOINT if source.is_dir() else source
    if not path.exists():
        raise FileNotFoundError(f"{flag}: no checkpoint at {path}")
    state = torch.load(path, map_location="cpu", weights_only=False)
    if "model" not in state:
        raise ValueError(f"{flag}: {path} is not a checkpoint.pt / model.pt (no 'model' entry)")
    return path, state


def weights_file(run_or_weights: str | Path) -> Path:
    """A run directory's ``model.pt``, or the given file; a clear error when it is not there."""
    path = Path(run_or_weights)
    weights = path / WEIGHTS if path.is_dir() else path
    if not weights.exists():
        hint = ""
        if path.is_dir() and (path / CHECKPOINT).exists():  # a run cut short, or a speech stage's run directory
            hint = f" (the run has a checkpoint: pass {path / CHECKPOINT} to use its latest weights)"
        raise FileNotFoundError(f"no trained weights at {weights}{hint}")
    return weights


def load_trained(run_or_weights: str | Path, map_location: str = "cpu") -> tuple[EchoTrack, EchoTrackConfig]:
    """A trained model from a run directory or a ``model.pt`` file, in eval mode."""
    state = torch.load(weights_file(run_or_weights), map_location=map_location, weights_only=False)
    cfg = EchoTrackConfig.from_dict(state["config"])
    model = build_echotrack(cfg)
    model.load_state_dict(state["model"])
    return model.eval(), cfg


class MetricsLog:
    """Append-only CSV; columns are fixed by the first row written in this run."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fields: list[str] | None = None
        if path.exists():
            with path.open() as f:
                header = f.readline().strip()
            self.fields = header.split(",") if header else None

    def write(self, row: dict) -> None:
        if self.fields is None:
            self.fields = ["kind", "epoch", "step", "lr", "seconds", *LOGGED]
            with self.path.open("w", newline="") as f:
                csv.DictWriter(f, self.fields).writeheader()
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self.fields, extrasaction="ignore").writerow(row)
