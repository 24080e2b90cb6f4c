"""Training: ``echotrack train --config NAME --data DIR --out RUN [--epochs N] [--resume]``.

Paper Sec. 5.2: AdamW, learning rate 1e-4 (backbone 1e-5), dropped x0.1 at ``train.lr_drop_epoch``;
clips of 2 frames and one spoken expression; loss weights 2 / 2 / 5 / 2 (``model.training.losses``).

The run directory holds

- ``config.json`` -- the resolved config (what ``--resume``, ``eval`` and ``export`` read back);
- ``checkpoint.pt`` -- model, optimiser, scheduler, RNG states and position, written after every epoch
  and on interrupt (Ctrl-C / SIGTERM), so ``--resume`` continues exactly where the run stopped;
- ``model.pt`` -- the weights alone (for ``eval`` / ``export``), after every epoch;
- ``metrics.csv`` -- one row per logged step and one per epoch.

Data parallel: run under ``torchrun --nproc_per_node K`` (gloo on CPU). Every rank starts from rank 0's
weights, takes its own shard of each epoch's clips, and gradients are averaged across ranks before every
step, so all ranks stay identical; rank 0 writes the run directory.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from echotrack.audio import resample
from echotrack.config import EchoTrackConfig, load_config
from model.network.echotrack import EchoTrack, build_echotrack
from model.training.clip import clip_loss
from model.training.losses import ClipCriterion, FrameTargets, build_criterion

CHECKPOINT = "checkpoint.pt"
WEIGHTS = "model.pt"
CONFIG = "config.json"
METRICS = "metrics.csv"
# last decoder layer (aux layers are summed into "loss"); loss_words: the speech auxiliary term
# loss_attr: the attribute auxiliary term (AttributeAux)
LOGGED = ("loss", "loss_cls", "loss_l1", "loss_giou", "loss_refer", "loss_words", "loss_attr")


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


class _Interrupted(Exception):
    pass


def _distributed() -> tuple[int, int]:
    if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1:
        if not dist.is_initialized():
            dist.init_process_group("gloo")
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_fine_level_parameter(name: str) -> bool:
    """Whether parameter ``name`` belongs to ``transformer.fine_level`` (projection, fine attention, gates)."""
    return name.startswith("fine_proj.") or ".fine_attn." in name or name.endswith(".fine_gate")


def restrict_training(model: torch.nn.Module, prefixes: list[str] | None) -> int:
    """``train.trainable``: freeze every parameter whose name starts with none of ``prefixes`` (a prefix matches
    whole name components: ``"refer_embed"`` matches ``refer_embed.0.bias``, not ``refer_embed_x.w``). Parameters
    that were frozen already stay frozen. Returns how many parameters still train; a prefix that names no
    parameter is an error (a typo would otherwise train nothing of what was meant). None: nothing changes."""
    if prefixes is None:
        return sum(p.numel() for p in model.parameters() if p.requires_grad)
    names = [name for name, _ in model.named_parameters()]

    def covered(name: str, prefix: str) -> bool:
        return name == prefix or name.startswith(prefix.rstrip(".") + ".")

    unknown = [prefix for prefix in prefixes if not any(covered(name, prefix) for name in names)]
    if unknown:
        roots = sorted({name.split(".")[0] for name in names})
        raise ValueError(f"train.trainable: {unknown} name no parameter of this model; its modules are {roots}")
    frozen = [p for name, p in model.named_parameters() if not any(covered(name, prefix) for prefix in prefixes)]
    frozen_ids = {id(p) for p in frozen}
    count = sum(p.numel() for p in model.parameters() if p.requires_grad and id(p) not in frozen_ids)
    if count == 0:
        raise ValueError(f"train.trainable: {list(prefixes)} name only parameters that are frozen anyway "
                         "(e.g. the backbone's stem): nothing would train")
    for p in frozen:
        p.requires_grad_(False)
    return count


def build_optimizer(model: EchoTrack, cfg: EchoTrackConfig) -> torch.optim.AdamW:
    """AdamW with the backbone at ``lr * backbone.lr_multiplier`` (1e-5 for 1e-4) and the stride-4 level's
    parameters at ``lr * train.fine_level_lr_multiplier``."""
    backbone, fine, rest = [], [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            if name.startswith("backbone."):
                backbone.append(p)
            else:
                (fine if is_fine_level_parameter(name) else rest).append(p)
    groups = [{"params": rest, "lr": cfg.train.lr}] if rest else []
    if backbone:
        groups.append({"params": backbone, "lr": cfg.train.lr * cfg.backbone.lr_multiplier})
    if fine:
        groups.append({"params": fine, "lr": cfg.train.lr * cfg.train.fine_level_lr_multiplier})
    return torch.optim.AdamW(groups, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)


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


class SpeechAux:
    """The bag-of-words head and vocabulary of the speech warm-up / auxiliary loss (``model.training.speech_warmup``)."""

    def __init__(self, d_model: int, vocab: list[str], pool: str = "mean",
                 balance_from: list[str] | None = None) -> None:
        """``balance_from``: the training transcripts, to weigh each word by its rarity among them
        (``train.speech_word_balance``, ``model.training.speech_warmup.word_pos_weight``); None weighs every word alike."""
        from model.training.speech_warmup import BagOfWordsHead, word_pos_weight, word_targets

        self.vocab = list(vocab)
        self.head = BagOfWordsHead(d_model, len(self.vocab), pool)
        self.pos_weight = word_pos_weight(word_targets(balance_from, self.vocab)) if balance_from else None

    def state_dict(self) -> dict:
        return {"vocab": self.vocab, "head": self.head.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if state["vocab"] != self.vocab:
            raise ValueError(f"the checkpoint's speech word head has a vocabulary of {len(state['vocab'])} words "
                             f"that differs from the training split's {len(self.vocab)} (--resume and "
                             "--speech-init need the training set the head was trained on)")
        self.head.load_state_dict(state["head"])

    def loss(self, sentence: str, weight: float):
        from model.training.speech_warmup import word_targets, words_loss

        targets = word_targets([sentence], self.vocab)
        return lambda audio, mask: weight * words_loss(self.head, audio, mask, targets, self.pos_weight)


class AttributeAux:
    """Training-only linear heads that read each matched query's colour and motion from its embedding.

    Not in the paper. The decoder is trained class-agnostic (one "object" class) and learns what an object
    looks like only through the refer loss, so its query embeddings ``Q'_t`` carry little colour: a linear
    probe (``research/diagnose.py --probe-data``) reads the colour of 34 % of the test objects from the
    embeddings of ``runs/edge-11`` (six colours; 23 % by always answering the most frequent). The cosine
    refer score of Eq. 13 can only match a spoken colour that the embedding holds. These heads push the
    embedding to hold it, with a cross-entropy per attribute on the queries matched to objects whose
    attribute is known (``colour_ids`` / ``motion_ids`` of the dataset, -1 = unknown; Echo-Synth's
    attribute files). Inference and export never see them.

    Measured (``runs/edge-13``: 3,000 clips from ``runs/edge-11`` at weight 0.5): the colour probe rose to
    46 %, but the refer head did not use it (within-frame colour AUC 0.739 against 0.754) and test HOTA
    fell to 37.11 (the same clips without these heads: 40.57); off by default.
    """

    ATTRIBUTES = ("colour", "motion")

    def __init__(self, d_model: int) -> None:
        from model.data.datasets import ATTRIBUTE_COLOURS, ATTRIBUTE_MOTIONS

        widths = {"colour": len(ATTRIBUTE_COLOURS), "motion": len(ATTRIBUTE_MOTIONS)}
        self.head = torch.nn.ModuleDict({a: torch.nn.Linear(d_model, widths[a]) for a in self.ATTRIBUTES})

    def state_dict(self) -> dict:
        return self.head.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.head.load_state_dict(state)

    def loss(self, targets: list[dict], weight: float):
        """``(embeddings [K, d], gt_idx [K], frame t) -> weight * sum over attributes of the mean CE``."""

        def frame_loss(embeddings: torch.Tensor, gt_idx: torch.Tensor, t: int) -> torch.Tensor:
            total = embeddings.new_zeros(())
            for attribute, head in self.head.items():
                labels = targets[t][f"{attribute}_ids"][gt_idx]  # [K], -1 = unknown
                known = labels >= 0
                if known.any():
                    total = total + torch.nn.functional.cross_entropy(head(embeddings[known]), labels[known])
            return weight * total

        return frame_loss


def speed_perturb(wave: torch.Tensor, rate: int, low: float, high: float, generator: torch.Generator
                  ) -> torch.Tensor:
    """``wave`` [S] at ``rate`` Hz played ``r`` times faster, ``r`` uniform on the 0.05 grid of ``[low, high]``
    (``train.audio_speed_perturb``): resampled as if it had been recorded at ``rate * r`` Hz -> [ceil(S / r)]."""
    steps = round((high - low) / 0.05)
    r = low + 0.05 * int(torch.randint(0, steps + 1, (1,), generator=generator))
    recorded_at = round(rate * r)
    if recorded_at == rate:
        return wave
    return torch.from_numpy(resample(wave.numpy(), recorded_at, rate))


def train_step(model: EchoTrack, criterion: ClipCriterion, item: dict, cfg: EchoTrackConfig,
               generator: torch.Generator, speech: SpeechAux | None = None,
               attributes: AttributeAux | None = None) -> dict[str, torch.Tensor]:
    targets = [to_frame_targets(t) for t in item["targets"]]
    if cfg.train.audio_speed_perturb is not None and "waveform_16k" in item:
        item = {**item, "waveform_16k": speed_perturb(item["waveform_16k"], cfg.input.sample_rate_hz,
                                                      *cfg.train.audio_speed_perturb, generator)}
    query_loss = None
    if speech is not None and cfg.train.speech_aux_weight > 0:
        query_loss = speech.loss(item["sentence_text"], cfg.train.speech_aux_weight)
    attribute_loss = None
    if attributes is not None and cfg.train.attribute_aux_weight > 0:
        attribute_loss = attributes.loss(item["targets"], cfg.train.attribute_aux_weight)
    return clip_loss(model, criterion, item["images"], query_inputs(model, item), targets,
                     cfg.train.track_drop_prob, cfg.train.track_fp_prob, generator, query_loss, attribute_loss)


def _epoch_order(num_items: int, epoch: int, seed: int, count: int | None) -> list[int]:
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


def _save(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)  # atomic: an interrupted save never corrupts the last good checkpoint


def _resumed_clips_per_epoch(state: dict, given: int | None, ckpt_path: Path) -> int | None:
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


def train(cfg: EchoTrackConfig | None, options: TrainOptions) -> Path:
    """Train ``cfg`` into ``options.out_dir``, or resume the run there (``cfg`` then comes from the run's
    ``config.json`` and may be None). Returns the run directory."""
    from tqdm import tqdm

    from model.data.datasets import build_clip_dataset

    rank, world_size = _distributed()
    if options.threads:
        torch.set_num_threads(options.threads)
    out = Path(options.out_dir)
    ckpt_path = out / CHECKPOINT
    if options.resume:
        if not ckpt_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        cfg = EchoTrackConfig.from_json(out / CONFIG)
    elif cfg is None:
        raise ValueError("a new run needs a config")
    elif ckpt_path.exists():
        raise ValueError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    epochs = options.epochs or cfg.train.epochs
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        cfg.to_json(out / CONFIG)

    dataset = build_clip_dataset(cfg, options.data_dir, "train")
    if len(dataset) == 0:
        raise ValueError(f"no training clips in {options.data_dir} (split 'train')")
    torch.manual_seed(cfg.train.seed)
    model = build_echotrack(cfg).train()
    criterion = build_criterion(cfg)
    trainable = restrict_training(model, cfg.train.trainable)
    if cfg.train.trainable is not None and (options.progress or rank == 0):
        print(f"train.trainable {list(cfg.train.trainable)}: {trainable:,} parameters train, the rest are frozen")
    optimizer = build_optimizer(model, cfg)
    speech = None
    if cfg.train.speech_warmup_steps or cfg.train.speech_aux_weight:
        from model.training.speech_warmup import vocabulary

        sentences = [seq.sentence for seq in dataset.sequences]
        speech = SpeechAux(cfg.transformer.d_model, vocabulary(sentences), cfg.train.speech_pool,
                           balance_from=sentences if cfg.train.speech_word_balance else None)
        optimizer.add_param_group({"params": list(speech.head.parameters()), "lr": cfg.train.lr})
    attributes = None
    if cfg.train.attribute_aux_weight > 0:
        _check_attribute_files(dataset)
        attributes = AttributeAux(cfg.transformer.d_model)
        optimizer.add_param_group({"params": list(attributes.head.parameters()), "lr": cfg.train.lr})
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.train.lr_drop_epoch, gamma=0.1)
    noise_rng = torch.Generator().manual_seed(cfg.train.seed + rank)
    start_epoch, start_step, global_step = 0, 0, 0
    if options.init_from is not None and not options.resume:
        _load_init(model, speech, Path(options.init_from), options.init_skip, verbose=options.progress or rank == 0,
                   attributes=attributes, cfg=cfg, clips_per_epoch=options.clips_per_epoch)
    if options.speech_init is not None and not options.resume:  # after --init-from: its encoder replaces that one
        _load_speech_init(model, speech, Path(options.speech_init))
    partial: dict = {}
    clips_per_epoch = options.clips_per_epoch
    if options.resume:
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        clips_per_epoch = _resumed_clips_per_epoch(state, clips_per_epoch, ckpt_path)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if speech is not None:
            speech.load_state_dict(state["speech"])
        if attributes is not None:
            attributes.load_state_dict(state["attributes"])
        scheduler.load_state_dict(state["scheduler"])
        noise_rng.set_state(state["noise_rng"][rank] if rank < len(state["noise_rng"]) else state["noise_rng"][0])
        torch.set_rng_state(state["torch_rng"])
        start_epoch, start_step, global_step = state["epoch"], state["step_in_epoch"], state["global_step"]
        partial = state.get("epoch_partial") or {}  # the interrupted epoch's time and loss sums so far
    log = _MetricsLog(out / METRICS) if rank == 0 else None
    warmup = (not options.resume and options.speech_init is None and options.init_from is None
              and cfg.train.speech_warmup_steps > 0)
    if warmup and rank == 0:  # the other ranks receive the warmed-up weights with the broadcast below
        _speech_warmup(model, speech, dataset, cfg, options, log)
    if world_size > 1:
        for p in model.state_dict().values():
            dist.broadcast(p, src=0)
        for p in speech.head.state_dict().values() if speech is not None else ():
            dist.broadcast(p, src=0)
        for p in attributes.head.state_dict().values() if attributes is not None else ():
            dist.broadcast(p, src=0)

    def checkpoint(epoch: int, step_in_epoch: int, epoch_partial: dict | None = None) -> None:
        if world_size > 1:
            noise_states = [torch.zeros_like(noise_rng.get_state()) for _ in range(world_size)]
            dist.all_gather(noise_states, noise_rng.get_state())
        else:
            noise_states = [noise_rng.get_state()]
        if rank != 0:
            return
        _save(ckpt_path, {
            "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(), "noise_rng": noise_states, "torch_rng": torch.get_rng_state(),
            "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": global_step,
            "world_size": world_size, "config": cfg.to_dict(),
            "speech": speech.state_dict() if speech is not None else None,
            "attributes": attributes.state_dict() if attributes is not None else None,
            "epoch_partial": epoch_partial, "clips_per_epoch": clips_per_epoch,
        })

    def on_signal(signum, frame):  # noqa: ARG001
        raise _Interrupted()

    if warmup:
        checkpoint(0, 0)  # --resume after this point skips the warm-up
    previous = signal.signal(signal.SIGTERM, on_signal)
    trained = (list(model.parameters()) + (list(speech.head.parameters()) if speech is not None else [])
               + (list(attributes.head.parameters()) if attributes is not None else []))
    epoch, step = start_epoch, start_step
    started, sums = None, {}
    try:
        for epoch in range(start_epoch, epochs):
            order = _epoch_order(len(dataset), epoch, cfg.train.seed, clips_per_epoch)
            shard = order[rank::world_size]
            first = start_step if epoch == start_epoch else 0
            bar = tqdm(total=len(shard), initial=first, desc=f"epoch {epoch + 1}/{epochs}",
                       disable=not options.progress or rank != 0, dynamic_ncols=True)
            resumed = partial if epoch == start_epoch and partial else {}
            sums: dict[str, float] = dict(resumed.get("sums", {}))
            started = time.perf_counter() - resumed.get("seconds", 0.0)  # wall time of the whole epoch
            for step in range(first, len(shard)):
                rng_at_step = (noise_rng.get_state(), torch.get_rng_state())  # restored on interrupt
                losses = train_step(model, criterion, dataset[shard[step]], cfg, noise_rng, speech, attributes)
                optimizer.zero_grad(set_to_none=True)
                losses["loss"].backward()
                if world_size > 1:
                    _average_gradients(trained, world_size)
                if cfg.train.clip_max_norm > 0:
                    torch.nn.utils.clip_grad_norm_(trained, cfg.train.clip_max_norm)
                optimizer.step()
                global_step += 1
                values = {k: float(losses[k].detach()) for k in LOGGED if k in losses}
                for k, v in values.items():
                    sums[k] = sums.get(k, 0.0) + v
                bar.update(1)
                bar.set_postfix(loss=f"{values['loss']:.3f}")
                if log is not None and global_step % options.log_every == 0:
                    log.write({"kind": "step", "epoch": epoch + 1, "step": global_step,
                               "lr": optimizer.param_groups[0]["lr"], **values})
            bar.close()
            epoch_lr = optimizer.param_groups[0]["lr"]
            scheduler.step()
            n = max(len(shard) if resumed else len(shard) - first, 1)  # older checkpoints: since resume
            if log is not None:
                log.write({"kind": "epoch", "epoch": epoch + 1, "step": global_step, "lr": epoch_lr,
                           "seconds": round(time.perf_counter() - started, 1),
                           **{k: v / n for k, v in sums.items()}})
            if world_size > 1:
                _check_ranks_agree(model)
            checkpoint(epoch + 1, 0)
            if rank == 0:
                _save(out / WEIGHTS, {"model": model.state_dict(), "config": cfg.to_dict(), "epoch": epoch + 1})
    except (KeyboardInterrupt, _Interrupted):
        # `step` is the clip that was interrupted: resume redoes it, from the RNG state it started with.
        if "rng_at_step" in locals():
            noise_rng.set_state(rng_at_step[0])
            torch.set_rng_state(rng_at_step[1])
        in_epoch = {"seconds": time.perf_counter() - started, "sums": sums} if started is not None else None
        checkpoint(epoch, step, in_epoch)
        if rank == 0:
            print(f"\ninterrupted: checkpoint saved to {ckpt_path}; continue with --resume")
        raise SystemExit(130) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
        if world_size > 1 and dist.is_initialized():
            dist.destroy_process_group()
    return out


def _check_attribute_files(dataset) -> None:
    """``train.attribute_aux_weight > 0`` needs attribute files; fail before training if the data has none."""
    videos = sorted({seq.video for seq in dataset.sequences})
    missing = [v for v in videos if (p := dataset.layout.attributes_path(v)) is None or not p.is_file()]
    if missing:
        where = dataset.layout.attributes_path(missing[0])
        raise ValueError(
            f"train.attribute_aux_weight > 0 needs the object attribute files, but {len(missing)} of "
            f"{len(videos)} training videos have none (first: {where or dataset.layout.name + ' has no such files'}). "
            "Echo-Synth writes them; for an older Echo-Synth dataset run "
            "`echotrack synth --out DIR --attributes-only`; otherwise set train.attribute_aux_weight=0"
        )


def read_source(source: Path, flag: str) -> tuple[Path, dict]:
    """``(path, state)`` of a run directory's ``checkpoint.pt`` or of a checkpoint / weights file."""
    path = source / CHECKPOINT if source.is_dir() else source
    if not path.exists():
        raise FileNotFoundError(f"{flag}: no checkpoint at {path}")
    state = torch.load(path, map_location="cpu", weights_only=False)
    if "model" not in state:
        raise ValueError(f"{flag}: {path} is not a checkpoint.pt / model.pt (no 'model' entry)")
    return path, state


def _load_speech_init(model: EchoTrack, speech: SpeechAux | None, source: Path) -> None:
    """The audio encoder (``query_encoder.*``) and word head of another run's checkpoint."""
    path, state = read_source(source, "--speech-init")
    prefix = "query_encoder."
    encoder_state = {k[len(prefix):]: v for k, v in state["model"].items() if k.startswith(prefix)}
    try:
        model.query_encoder.load_state_dict(encoder_state)
    except RuntimeError as exc:
        raise ValueError(f"--speech-init: the audio encoder of {path} does not fit this config: {exc}") from None
    if speech is not None:
        if not state.get("speech"):
            raise ValueError(f"--speech-init: {path} holds no speech word head (was it trained with one?)")
        speech.load_state_dict(state["speech"])


_ARCHITECTURE_SECTIONS = ("backbone", "query_encoder", "fusion", "transformer", "heads")
_NOT_ARCHITECTURE = {"backbone.weights_path", "backbone.train_backbone", "backbone.lr_multiplier",
                     "query_encoder.pretrained_path", "query_encoder.freeze", "transformer.dropout",
                     "heads.prior_prob", "heads.actl_init_temperature", "transformer.fine_gate_init"}


def architecture_differences(source: dict, target: dict) -> list[str]:
    """``"field (there X, here Y)"`` for each model-shaping config field (dotted) on which the config dicts
    ``source`` and ``target`` differ: the layers those fields shape cannot be loaded from the source.
    A field that one of them lacks (a config written before the field existed) counts as its default."""
    def flat(d: dict, prefix: str = "") -> dict:
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    defaults = flat({k: v for k, v in EchoTrackConfig().to_dict().items() if k in _ARCHITECTURE_SECTIONS})
    a = {**defaults, **flat({k: source.get(k, {}) for k in _ARCHITECTURE_SECTIONS})}
    b = {**defaults, **flat({k: target.get(k, {}) for k in _ARCHITECTURE_SECTIONS})}
    return [f"{k} (there {a.get(k)!r}, here {b.get(k)!r})" for k in sorted(set(a) | set(b))
            if k not in _NOT_ARCHITECTURE and a.get(k) != b.get(k)]


def _load_init(model: EchoTrack, speech: SpeechAux | None, source: Path, skip: tuple[str, ...],
               verbose: bool, attributes: AttributeAux | None = None, cfg: EchoTrackConfig | None = None,
               clips_per_epoch: int | None = None) -> None:
    """Every weight of another run whose name and shape match, except the ``skip`` prefixes (fine-tuning
    protocol of ``research/ablation.py``: a shared trained model, the ablated parts freshly initialised).
    Warns when the source's config shapes the model differently from ``cfg`` (e.g. a forgotten ``--set``),
    and when the new run would replay the source's clips (:func:`replays_source_clips`)."""
    path, state = read_source(source, "--init-from")
    if cfg is not None and isinstance(state.get("config"), dict):
        differences = architecture_differences(state["config"], cfg.to_dict())
        if differences:
            warnings.warn(f"--init-from {path} was trained with another architecture in {'; '.join(differences)}: "
                          "the layers these fields shape start fresh unless --speech-init replaces them "
                          "(pass --set FIELD=VALUE to match)", stacklevel=2)
        if replays_source_clips(state, cfg, clips_per_epoch):
            warnings.warn(f"--init-from {path} was trained with the same train.seed ({cfg.train.seed}) and epoch "
                          "size: on the same data this run's epochs draw the source's clips again, in the same "
                          "order (pass --set train.seed=N to draw others)", stacklevel=2)
    own = model.state_dict()
    loaded = {k: v for k, v in state["model"].items()
              if k in own and v.shape == own[k].shape and not k.startswith(tuple(skip))}
    if not loaded:
        raise ValueError(f"--init-from: no weight of {path} fits this model")
    model.load_state_dict({**own, **{k: v.to(own[k].dtype) for k, v in loaded.items()}})
    if speech is not None and state.get("speech") and state["speech"]["vocab"] == speech.vocab:
        speech.load_state_dict(state["speech"])
    if attributes is not None and state.get("attributes"):
        attributes.load_state_dict(state["attributes"])
    if verbose:
        print(f"--init-from {path}: {len(loaded)} of {len(own)} tensors loaded; fresh: "
              f"{sorted({k.split('.')[0] for k in own if k not in loaded})}")


def replays_source_clips(state: dict, cfg: EchoTrackConfig, clips_per_epoch: int | None) -> bool:
    """Whether a run fine-tuned from ``state`` (a checkpoint or ``model.pt``) would see the clips its source
    saw, in the same order: the epoch order (:func:`_epoch_order`) is a function of ``train.seed``, the epoch,
    the dataset and the epoch size, so the same seed and epoch size on the same data repeat it. The data is
    not recorded in a checkpoint; a source without a recorded epoch size (``model.pt``) counts as the same."""
    source_seed = state.get("config", {}).get("train", {}).get("seed")
    if source_seed != cfg.train.seed:
        return False
    return "clips_per_epoch" not in state or state["clips_per_epoch"] == clips_per_epoch


def _speech_warmup(model: EchoTrack, speech: SpeechAux, dataset, cfg: EchoTrackConfig, options: TrainOptions,
                   log: _MetricsLog | None) -> None:
    """``train.speech_warmup_steps`` of the bag-of-words objective on the split's utterances."""
    from model.training.speech_warmup import warmup_speech_encoder

    def write(step: int, loss: float, lr: float) -> None:
        if log is not None:
            log.write({"kind": "speech_warmup", "epoch": 0, "step": step, "lr": lr, "loss": loss})

    result = warmup_speech_encoder(
        model.query_encoder, dataset.utterances(), cfg.train.speech_warmup_steps, cfg.train.speech_warmup_lr,
        head=speech.head, vocab=speech.vocab, batch_size=cfg.train.speech_warmup_batch, seed=cfg.train.seed,
        progress=options.progress, log=write, balance_words=cfg.train.speech_word_balance,
    )
    if log is not None:
        log.write({"kind": "speech_warmup_done", "epoch": 0, "step": cfg.train.speech_warmup_steps,
                   "lr": cfg.train.speech_warmup_lr, "seconds": round(result["seconds"], 1),
                   "loss": result["loss"]})
    (Path(options.out_dir) / "speech_warmup.json").write_text(json.dumps(result, indent=2) + "\n")
    if options.progress:
        print(f"speech warm-up: loss {result['loss']:.4f}, exact word sets {100 * result['exact_word_sets']:.1f} % "
              f"of utterances ({int(result['vocabulary'])} words), {result['seconds']:.0f} s")


class _MetricsLog:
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
