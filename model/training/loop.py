"""The epoch loop of ``echotrack train``: one optimiser step per clip, a checkpoint after every epoch and on
interrupt (Ctrl-C / SIGTERM), so that ``--resume`` continues exactly where the run stopped.

Data parallel (``torchrun``): every rank takes its own shard of each epoch's clips and gradients are averaged
across ranks before every step, so all ranks stay identical; rank 0 writes the run directory.
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass, field

import torch
import torch.distributed as dist
from tqdm import tqdm

from echotrack.config import EchoTrackConfig
from model.network.echotrack import EchoTrack
from model.training.checkpoint import CHECKPOINT, LOGGED, MetricsLog, Run, save_checkpoint, save_weights
from model.training.clip import clip_loss
from model.training.losses import ClipCriterion, FrameTargets
from model.training.speech_aux import SpeechAux


class Interrupted(Exception):
    """SIGTERM, raised in the loop like Ctrl-C's ``KeyboardInterrupt``."""


@dataclass
class _Position:
    """Where the loop is, as an interrupt saves it: the clip being trained (redone on resume, from the RNG
    states it started with) and the epoch's wall-time start and loss sums so far."""

    epoch: int
    step: int
    rng_at_step: tuple[torch.Tensor, torch.Tensor] | None = None
    started: float | None = None
    sums: dict[str, float] = field(default_factory=dict)


def to_frame_targets(target: dict) -> FrameTargets:
    return FrameTargets(
        boxes_cxcywh=target["boxes_cxcywh"],
        labels=target["labels"],
        obj_ids=target["obj_ids"],
        referred=target["referred"],
    )


def query_inputs(model: EchoTrack, item: dict) -> tuple[torch.Tensor, ...]:
    """What ``model.encode_query`` takes, for one dataset item (batch 1)."""
    if "waveform_16k" in item:
        wave = item["waveform_16k"].unsqueeze(0)  # [1, S]
        return wave, torch.zeros_like(wave, dtype=torch.bool)
    return model.query_encoder.tokenize([item["sentence"]])


def train_step(model: EchoTrack, criterion: ClipCriterion, item: dict, cfg: EchoTrackConfig,
               generator: torch.Generator, speech: SpeechAux | None = None) -> dict[str, torch.Tensor]:
    """The losses of one clip (``model.training.clip.clip_loss``), with the speech auxiliary term if set."""
    targets = [to_frame_targets(t) for t in item["targets"]]
    query_loss = None
    if speech is not None and cfg.train.speech_aux_weight > 0:
        query_loss = speech.loss(item["sentence_text"], cfg.train.speech_aux_weight)
    return clip_loss(model, criterion, item["images"], query_inputs(model, item), targets,
                     cfg.train.track_drop_prob, cfg.train.track_fp_prob, generator, query_loss)


def epoch_order(num_items: int, epoch: int, seed: int, count: int | None) -> list[int]:
    """The clips of ``epoch``, a permutation of the dataset drawn from ``seed`` and the epoch, repeated or cut
    to ``count`` clips (None: every clip once)."""
    g = torch.Generator().manual_seed(seed * 1000003 + epoch)
    order = torch.randperm(num_items, generator=g).tolist()
    if count is not None:
        reps = math.ceil(count / max(num_items, 1))
        order = (order * reps)[:count]
    return order


def _average_gradients(parameters, world_size: int) -> None:
    for p in parameters:
        if p.requires_grad:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)
            p.grad /= world_size


def _check_ranks_agree(model: EchoTrack) -> None:
    """Every rank must hold the same weights after averaged steps; fail loudly if not."""
    checksum = torch.stack([p.detach().double().sum() for p in model.parameters()]).sum().view(1)
    gathered = [torch.zeros_like(checksum) for _ in range(dist.get_world_size())]
    dist.all_gather(gathered, checksum)
    if not all(torch.allclose(g, gathered[0], rtol=1e-9, atol=1e-6) for g in gathered):
        raise RuntimeError(f"data-parallel ranks diverged: weight checksums {[float(g) for g in gathered]}")


def _step(run: Run, criterion: ClipCriterion, item: dict, trained: list) -> dict[str, float]:
    """One optimiser step on one clip; the logged losses."""
    losses = train_step(run.model, criterion, item, run.cfg, run.noise_rng, run.speech)
    run.optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    if run.world_size > 1:
        _average_gradients(trained, run.world_size)
    if run.cfg.train.clip_max_norm > 0:
        torch.nn.utils.clip_grad_norm_(trained, run.cfg.train.clip_max_norm)
    run.optimizer.step()
    run.global_step += 1
    return {k: float(losses[k].detach()) for k in LOGGED if k in losses}


def _run_epoch(run: Run, position: _Position, dataset, criterion: ClipCriterion, epochs: int, progress: bool,
               log_every: int, log: MetricsLog | None) -> None:
    """Epoch ``position.epoch`` from clip ``position.step`` on (a resumed epoch's time and sums carried over),
    then its metrics row, the scheduler's step, the checkpoint and ``model.pt``."""
    epoch, first = position.epoch, position.step
    shard = epoch_order(len(dataset), epoch, run.cfg.train.seed, run.clips_per_epoch)[run.rank::run.world_size]
    bar = tqdm(total=len(shard), initial=first, desc=f"epoch {epoch + 1}/{epochs}",
               disable=not progress or run.rank != 0, dynamic_ncols=True)
    resumed = run.partial if epoch == run.epoch and run.partial else {}
    position.sums = dict(resumed.get("sums", {}))
    position.started = time.perf_counter() - resumed.get("seconds", 0.0)  # wall time of the whole epoch
    trained = run.trained_parameters()
    for step in range(first, len(shard)):
        position.step = step
        position.rng_at_step = (run.noise_rng.get_state(), torch.get_rng_state())  # restored on interrupt
        values = _step(run, criterion, dataset[shard[step]], trained)
        for k, v in values.items():
            position.sums[k] = position.sums.get(k, 0.0) + v
        bar.update(1)
        bar.set_postfix(loss=f"{values['loss']:.3f}")
        if log is not None and run.global_step % log_every == 0:
            log.write({"kind": "step", "epoch": epoch + 1, "step": run.global_step,
                       "lr": run.optimizer.param_groups[0]["lr"], **values})
    bar.close()
    epoch_lr = run.optimizer.param_groups[0]["lr"]
    run.scheduler.step()
    n = max(len(shard) if resumed else len(shard) - first, 1)  # older checkpoints: since resume
    if log is not None:
        log.write({"kind": "epoch", "epoch": epoch + 1, "step": run.global_step, "lr": epoch_lr,
                   "seconds": round(time.perf_counter() - position.started, 1),
                   **{k: v / n for k, v in position.sums.items()}})
    if run.world_size > 1:
        _check_ranks_agree(run.model)
    save_checkpoint(run, epoch + 1, 0)
    save_weights(run, epoch + 1)


def _on_sigterm(signum, frame):  # noqa: ARG001
    raise Interrupted()


def run_epochs(run: Run, dataset, criterion: ClipCriterion, epochs: int, progress: bool = True,
               log_every: int = 20, log: MetricsLog | None = None) -> None:
    """Train ``run`` from its position to the end of epoch ``epochs``. On Ctrl-C or SIGTERM the clip being
    trained is saved as the position to resume from (its RNG states restored first), then ``SystemExit(130)``."""
    position = _Position(run.epoch, run.step_in_epoch)
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        for epoch in range(run.epoch, epochs):
            position.epoch = epoch
            position.step = run.step_in_epoch if epoch == run.epoch else 0
            _run_epoch(run, position, dataset, criterion, epochs, progress, log_every, log)
    except (KeyboardInterrupt, Interrupted):
        if position.rng_at_step is not None:
            run.noise_rng.set_state(position.rng_at_step[0])
            torch.set_rng_state(position.rng_at_step[1])
        in_epoch = None
        if position.started is not None:
            in_epoch = {"seconds": time.perf_counter() - position.started, "sums": position.sums}
        save_checkpoint(run, position.epoch, position.step, in_epoch)
        if run.rank == 0:
            print(f"\ninterrupted: checkpoint saved to {run.out / CHECKPOINT}; continue with --resume")
        raise SystemExit(130) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
        if run.world_size > 1 and dist.is_initialized():
            dist.destroy_process_group()
