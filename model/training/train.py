"""Training: ``echotrack train --config NAME --data DIR --out RUN [--epochs N] [--resume]``.

Paper Sec. 5.2: AdamW, learning rate 1e-4 (backbone 1e-5), dropped x0.1 at ``train.lr_drop_epoch``;
clips of 2 frames and one spoken expression; loss weights 2 / 2 / 5 / 2 (``model.training.losses``).

:func:`train` sets a run up and hands it to the epoch loop; the concerns live beside it:

- ``model.training.checkpoint`` -- the run directory (``config.json``, ``checkpoint.pt``, ``model.pt``,
  ``metrics.csv``), saving and ``--resume``;
- ``model.training.warm_start`` -- ``--init-from`` and ``--speech-init``;
- ``model.training.optimizer`` -- AdamW's parameter groups and the schedule;
- ``model.training.speech_aux`` -- the speech word head: warm-up and auxiliary loss;
- ``model.training.loop`` -- the epoch loop, its interrupt handling and data parallelism.

Data parallel: run under ``torchrun --nproc_per_node K`` (gloo on CPU). Every rank starts from rank 0's
weights, takes its own shard of each epoch's clips, and gradients are averaged across ranks before every
step, so all ranks stay identical; rank 0 writes the run directory.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from echotrack.config import EchoTrackConfig, load_config
from model.data.datasets import build_clip_dataset
from model.network.echotrack import build_echotrack
from model.training.checkpoint import (
    CHECKPOINT,
    CONFIG,
    METRICS,
    WEIGHTS,
    MetricsLog,
    Run,
    load_trained,
    read_source,
    restore_checkpoint,
    save_checkpoint,
    weights_file,
)
from model.training.loop import query_inputs, run_epochs, to_frame_targets
from model.training.losses import build_criterion
from model.training.optimizer import build_optimizer, build_scheduler
from model.training.speech_aux import SpeechAux, run_speech_warmup
from model.training.warm_start import architecture_differences, load_init, load_speech_init, replays_source_clips

__all__ = [  # what other code imports from here (the run directory's names and readers among them)
    "CHECKPOINT", "CONFIG", "METRICS", "WEIGHTS", "SpeechAux", "TrainOptions", "architecture_differences",
    "load_trained", "main_from_args", "query_inputs", "read_source", "replays_source_clips", "to_frame_targets",
    "train", "weights_file",
]


@dataclass
class TrainOptions:
    data_dir: Path
    out_dir: Path
    epochs: int | None = None  # None: the config's train.epochs
    resume: bool = False
    clips_per_epoch: int | None = None  # None: every clip of the split once per epoch
    log_every: int = 20
    threads: int | None = None
    progress: bool = True
    speech_init: Path | None = None  # a run (or checkpoint.pt) whose audio encoder replaces the warm-up
    init_from: Path | None = None  # a run (or checkpoint.pt / model.pt) to start every matching weight from
    init_skip: tuple[str, ...] = ()  # parameter-name prefixes that keep their fresh initialisation


def _distributed() -> tuple[int, int]:
    if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1:
        if not dist.is_initialized():
            dist.init_process_group("gloo")
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _run_config(cfg: EchoTrackConfig | None, options: TrainOptions, rank: int) -> EchoTrackConfig:
    """The run's config: the saved one when resuming, else ``cfg``, written to ``config.json`` by rank 0."""
    out = Path(options.out_dir)
    if options.resume:
        if not (out / CHECKPOINT).exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {out / CHECKPOINT}")
        cfg = EchoTrackConfig.from_json(out / CONFIG)
    elif cfg is None:
        raise ValueError("a new run needs a config")
    elif (out / CHECKPOINT).exists():
        raise ValueError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        cfg.to_json(out / CONFIG)
    return cfg


def _speech_aux(cfg: EchoTrackConfig, dataset) -> SpeechAux | None:
    """The speech word head over the split's vocabulary, for a run with a speech warm-up or auxiliary loss."""
    if not (cfg.train.speech_warmup_steps or cfg.train.speech_aux_weight):
        return None
    from model.training.speech_warmup import vocabulary  # (imports transformers, as SpeechAux does)

    sentences = [seq.sentence for seq in dataset.sequences]
    return SpeechAux(cfg.transformer.d_model, vocabulary(sentences),
                     balance_from=sentences if cfg.train.speech_word_balance else None)


def _new_run(cfg: EchoTrackConfig, options: TrainOptions, dataset, rank: int, world_size: int) -> Run:
    """Model, optimiser (the speech head's group last), schedule and noise RNG, seeded from ``train.seed``."""
    torch.manual_seed(cfg.train.seed)
    model = build_echotrack(cfg).train()
    optimizer = build_optimizer(model, cfg)
    speech = _speech_aux(cfg, dataset)
    if speech is not None:
        optimizer.add_param_group({"params": list(speech.head.parameters()), "lr": cfg.train.lr})
    return Run(cfg, model, optimizer, build_scheduler(optimizer, cfg),
               torch.Generator().manual_seed(cfg.train.seed + rank), speech, Path(options.out_dir), rank, world_size,
               options.clips_per_epoch)


def _start_from_sources(run: Run, options: TrainOptions) -> None:
    """``--init-from``, then ``--speech-init`` (its encoder replaces the one ``--init-from`` loaded)."""
    if options.init_from is not None:
        load_init(run.model, run.speech, Path(options.init_from), options.init_skip,
                  verbose=options.progress or run.rank == 0, cfg=run.cfg, clips_per_epoch=options.clips_per_epoch)
    if options.speech_init is not None:
        load_speech_init(run.model, run.speech, Path(options.speech_init))


def _broadcast_from_rank_0(run: Run) -> None:
    """Every rank starts from rank 0's weights (and its warmed-up speech head)."""
    for p in run.model.state_dict().values():
        dist.broadcast(p, src=0)
    for p in run.speech.head.state_dict().values() if run.speech is not None else ():
        dist.broadcast(p, src=0)


def train(cfg: EchoTrackConfig | None, options: TrainOptions) -> Path:
    """Train ``cfg`` into ``options.out_dir``, or resume the run there (``cfg`` then comes from the run's
    ``config.json`` and may be None). Returns the run directory."""
    rank, world_size = _distributed()
    if options.threads:
        torch.set_num_threads(options.threads)
    cfg = _run_config(cfg, options, rank)
    dataset = build_clip_dataset(cfg, options.data_dir, "train")
    if len(dataset) == 0:
        raise ValueError(f"no training clips in {options.data_dir} (split 'train')")
    run = _new_run(cfg, options, dataset, rank, world_size)
    criterion = build_criterion(cfg)
    if options.resume:
        restore_checkpoint(run, run.out / CHECKPOINT)
    else:
        _start_from_sources(run, options)
    log = MetricsLog(run.out / METRICS) if rank == 0 else None
    warmup = (not options.resume and options.speech_init is None and options.init_from is None
              and cfg.train.speech_warmup_steps > 0)
    if warmup and rank == 0:  # the other ranks receive the warmed-up weights with the broadcast below
        run_speech_warmup(run.model, run.speech, dataset, cfg, run.out, options.progress, log)
    if world_size > 1:
        _broadcast_from_rank_0(run)
    if warmup:
        save_checkpoint(run, 0, 0)  # --resume after this point skips the warm-up
    run_epochs(run, dataset, criterion, options.epochs or cfg.train.epochs, options.progress, options.log_every,
               log)
    return run.out


def _parse_override(item: str) -> tuple[str, object]:
    """``FIELD=VALUE`` -> (FIELD, VALUE parsed as JSON, or the raw string)."""
    key, sep, raw = item.partition("=")
    if not sep or not key:
        raise SystemExit(f"--set: expected FIELD=VALUE, got {item!r}")
    try:
        return key.strip(), json.loads(raw)
    except json.JSONDecodeError:
        return key.strip(), raw


def main_from_args(args) -> int:
    options = TrainOptions(
        data_dir=Path(args.data), out_dir=Path(args.out), epochs=args.epochs, resume=args.resume,
        clips_per_epoch=args.clips_per_epoch, threads=args.threads, progress=not args.no_progress,
        speech_init=Path(args.speech_init) if args.speech_init else None,
        init_from=Path(args.init_from) if args.init_from else None, init_skip=tuple(args.init_skip),
    )
    if args.resume and (args.set or args.speech_init or args.init_from):
        raise SystemExit("--resume continues a run with its saved config: --set, --speech-init and --init-from "
                         "do not apply")
    cfg = None if args.resume else load_config(args.config)
    if cfg is not None and args.set:
        cfg = cfg.replace(**dict(_parse_override(item) for item in args.set))
    train(cfg, options)
    return 0
