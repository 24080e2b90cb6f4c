"""Turn a GroupNorm model's backbone into one whose normalisation folds into its convolutions.

GroupNorm (the ``edge`` preset's ``backbone.norm``) normalises every frame by its own statistics, so its
exported graph keeps 24 normalisations between the convolutions, which cost the fp32 backbone time and limit
what its static int8 version gains (``research/int8_ceiling.py --backbone`` measures both). A per-channel
affine with fixed statistics (``backbone.norm = "affine_bn"``, :class:`model.network.backbone.AffineBatchNorm2d`)
folds into the convolution before it. This script makes such a model from a trained GroupNorm one, as a
start for fine-tuning (``echotrack train --init-from OUT``):

1. *Copy.* Every weight of ``--from`` is copied; each ``bn*`` / ``downsample.1`` GroupNorm's scale and shift
   become the new normalisation's.
2. *Calibrate.* The fixed statistics are each normalisation's per-channel mean and variance of its input over
   ``--calibrate-frames`` training frames, measured with the normalisations before it already calibrated
   (one pass: each normalises its batch by the batch's statistics while it accumulates them).
3. *Distil.* The backbone and its input projection (everything ``EchoTrack.encode_frame`` runs) are trained
   for ``--steps`` steps to give the teacher's multi-scale features: the mean over levels of
   ``||student - teacher||^2 / ||teacher||^2`` on batches of ``--batch`` random training frames (Adam, its
   learning rate decayed from ``--lr`` to ``--lr-final`` on a cosine).
   The rest of the model is untouched. Every ``--save-every`` steps ``OUT/checkpoint.pt`` is written;
   ``--resume`` goes on from it.

``OUT/model.pt`` (and ``config.json``) carry everything else of the source (its speech head included), so
``echotrack train --init-from OUT/model.pt --config OUT/config.json`` fine-tunes the whole model next.

    python research/swap_norm.py --from default --data data/echosynth-train-v48x3-720 --out OUT --steps 1500

The conversion alone does not reproduce the features (a mean relative error of 0.33 / 0.27 / 0.19 at
``layer2``-``layer4`` after 1,400 steps): GroupNorm's per-frame statistics are not a fixed affine. What
fine-tuning recovers is in DEVELOPERS.md.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from echotrack.config import EchoTrackConfig
from echotrack.models import DEFAULT_DIR
from echotrack.preprocess import preprocess_rgb, read_image
from model.data.datasets import training_frames
from model.network.backbone import AffineBatchNorm2d
from model.network.echotrack import EchoTrack, build_echotrack
from model.training.train import CHECKPOINT, WEIGHTS, read_source


def load_batch(paths: list[Path], cfg: EchoTrackConfig) -> Tensor:
    """The frames at ``paths``, preprocessed as the model sees them: [B, 3, H, W]."""
    hw = (cfg.input.image_height, cfg.input.image_width)
    return torch.from_numpy(np.stack([preprocess_rgb(read_image(p), hw, cfg.input.pixel_mean, cfg.input.pixel_std)
                                      for p in paths]))


def swapped_model(teacher: EchoTrack, cfg: EchoTrackConfig) -> tuple[EchoTrack, EchoTrackConfig]:
    """A model of ``cfg`` with ``backbone.norm = "affine_bn"`` and every weight of ``teacher`` (step 1); its new
    normalisations' statistics are still 0 / 1 until :func:`calibrate`."""
    student_cfg = cfg.replace(**{"backbone.norm": "affine_bn"})
    student = build_echotrack(student_cfg)
    own = student.state_dict()
    state = teacher.state_dict()
    missing = [k for k in own if k not in state and not k.endswith(("running_mean", "running_var"))]
    if missing:
        raise ValueError(f"the source has no weights for {missing[:5]}... (is its backbone GroupNorm?)")
    student.load_state_dict({**own, **{k: v for k, v in state.items() if k in own}})
    return student, student_cfg


def affine_norms(model: EchoTrack) -> list[AffineBatchNorm2d]:
    return [m for m in model.backbone.modules() if isinstance(m, AffineBatchNorm2d)]


@torch.no_grad()
def calibrate(model: EchoTrack, batches: list[Tensor]) -> None:
    """Step 2: each normalisation's statistics = the mean / variance of its input over ``batches``, in one
    pass in which every normalisation normalises by its batch's statistics (those before it are then as
    calibrated) while it accumulates them, as BatchNorm's training mode does with a cumulative average."""
    norms = affine_norms(model)
    seen = {id(m): 0 for m in norms}

    def calibrating(module: AffineBatchNorm2d, x: Tensor) -> Tensor:
        mean, var = x.mean(dim=(0, 2, 3)), x.var(dim=(0, 2, 3), unbiased=False)
        n = seen[id(module)]
        module.running_mean.mul_(n / (n + 1)).add_(mean / (n + 1))
        module.running_var.mul_(n / (n + 1)).add_(var / (n + 1))
        seen[id(module)] = n + 1
        scale = module.weight * (var + module.eps).rsqrt()
        return x * scale.reshape(1, -1, 1, 1) + (module.bias - mean * scale).reshape(1, -1, 1, 1)

    for m in norms:
        m.running_mean.zero_()
        m.running_var.zero_()
        m.forward = lambda x, m=m: calibrating(m, x)  # instance attribute: shadows the class's forward
    try:
        for batch in batches:
            model.backbone(batch)
    finally:
        for m in norms:
            del m.forward


def distillation_loss(student: list[Tensor], teacher: list[Tensor]) -> Tensor:
    """Mean over levels of ``||s - t||^2 / ||t||^2`` (step 3)."""
    per_level = [(s - t).pow(2).sum() / t.pow(2).sum().clamp_min(1e-12) for s, t in zip(student, teacher)]
    return torch.stack(per_level).mean()


@torch.no_grad()
def relative_errors(student: EchoTrack, teacher: EchoTrack, frames: Tensor) -> list[float]:
    """Per level, mean |student - teacher| / mean |teacher| of the multi-scale features on ``frames``."""
    s, t = student.encode_frame(frames), teacher.encode_frame(frames)
    return [float((a - b).abs().mean() / b.abs().mean()) for a, b in zip(s, t)]


def distilled_parameters(model: EchoTrack) -> list[nn.Parameter]:
    """What step 3 trains: the backbone (convolutions, normalisations' scale and shift) and its input
    projection; every other parameter keeps the source's value."""
    return [p for module in (model.backbone, model.input_proj) for p in module.parameters()]


def learning_rate(step: int, steps: int, lr: float, lr_final: float) -> float:
    """Cosine decay from ``lr`` at step 0 to ``lr_final`` at step ``steps``."""
    return lr_final + (lr - lr_final) * 0.5 * (1 + math.cos(math.pi * min(step, steps) / max(steps, 1)))


def save(out: Path, student: EchoTrack, cfg: EchoTrackConfig, source_state: dict, extra: dict) -> None:
    """``OUT/model.pt`` (the source's entries, the model and config replaced) and ``OUT/config.json``."""
    out.mkdir(parents=True, exist_ok=True)
    state = {**source_state, "model": student.state_dict(), "config": cfg.to_dict(), "swap_norm": extra}
    tmp = out / (WEIGHTS + ".tmp")
    torch.save(state, tmp)
    tmp.replace(out / WEIGHTS)
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--from", dest="source", default="default",
                   help="a GroupNorm model: run directory, model.pt, or 'default' (the bundle)")
    p.add_argument("--data", type=Path, required=True, help="an Echo-Synth dataset whose frames to use")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--lr-final", type=float, default=1e-5, help="the learning rate at the last step (cosine decay)")
    p.add_argument("--calibrate-frames", type=int, default=512)
    p.add_argument("--eval-frames", type=int, default=32, help="held-out frames the relative error is printed on")
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="go on from OUT/checkpoint.pt")
    return p


def load_teacher(source_arg: str) -> tuple[Path, dict, EchoTrackConfig, EchoTrack]:
    """``--from``'s ``(model.pt path, checkpoint, config, frozen model)``; refuses a backbone that is not
    GroupNorm."""
    source = DEFAULT_DIR / WEIGHTS if source_arg == "default" else Path(source_arg)
    source = source / WEIGHTS if source.is_dir() else source
    _, source_state = read_source(source, "--from")
    cfg = EchoTrackConfig.from_dict(source_state["config"])
    if cfg.backbone.norm != "group_norm":
        raise SystemExit(f"--from {source}: backbone.norm is {cfg.backbone.norm!r}, not 'group_norm'")
    teacher = build_echotrack(cfg)
    teacher.load_state_dict(source_state["model"])
    teacher.eval().requires_grad_(False)
    return source, source_state, cfg, teacher


@dataclass
class Distillation:
    """Step 3 of one ``--out``: the models, the optimiser and what a checkpoint saves (``step``, ``history``,
    ``rng``, the frame sampler's state)."""

    args: argparse.Namespace
    source: Path
    source_state: dict
    cfg: EchoTrackConfig  # the teacher's: its preprocessing
    teacher: EchoTrack
    student: EchoTrack
    student_cfg: EchoTrackConfig
    optimizer: torch.optim.Optimizer
    rng: random.Random
    step: int = 0
    history: list[dict] = field(default_factory=list)

    @property
    def checkpoint(self) -> Path:
        return self.args.out / CHECKPOINT

    def resume(self) -> None:
        """Go on from ``OUT/checkpoint.pt``: the student, optimiser, step, history and sampler state."""
        if not self.checkpoint.exists():
            raise SystemExit(f"--resume: no {self.checkpoint}")
        saved = torch.load(self.checkpoint, map_location="cpu", weights_only=False)
        self.student.load_state_dict(saved["model"])
        self.optimizer.load_state_dict(saved["optimizer"])
        self.step, self.history, self.rng = saved["step"], saved["history"], random.Random()
        self.rng.setstate(saved["rng"])
        print(f"resumed at step {self.step}")

    def calibrate(self, frames: list[Path], eval_batch: Tensor) -> None:
        """Step 2 on ``frames`` (in batches of 32), then the first history entry."""
        t0 = time.perf_counter()
        calibrate(self.student, [load_batch(frames[i:i + 32], self.cfg) for i in range(0, len(frames), 32)])
        errors = relative_errors(self.student, self.teacher, eval_batch)
        self.history.append({"step": 0, "relative_error": errors})
        print(f"calibrated on {len(frames)} frames in {time.perf_counter() - t0:.0f} s; relative error per "
              f"level {[round(e, 3) for e in errors]}")

    def write_checkpoint(self) -> None:
        """``OUT/checkpoint.pt`` and, through :func:`save`, ``OUT/model.pt`` and ``OUT/config.json``."""
        args = self.args
        args.out.mkdir(parents=True, exist_ok=True)
        tmp = self.checkpoint.with_suffix(".tmp")
        torch.save({"model": self.student.state_dict(), "optimizer": self.optimizer.state_dict(), "step": self.step,
                    "history": self.history, "rng": self.rng.getstate()}, tmp)
        tmp.replace(self.checkpoint)
        save(args.out, self.student, self.student_cfg, self.source_state,
             {"from": str(self.source), "data": str(args.data), "steps": self.step, "history": self.history})

    def train(self, pool: list[Path], eval_batch: Tensor) -> None:
        """Distil up to ``--steps`` on batches drawn from ``pool``; every ``--save-every`` steps (and at the last)
        the relative errors on ``eval_batch`` join the history and a checkpoint is written."""
        args = self.args
        t0, losses = time.perf_counter(), []
        while self.step < args.steps:
            batch = load_batch(self.rng.sample(pool, args.batch), self.cfg)
            with torch.no_grad():
                target = self.teacher.encode_frame(batch)
            loss = distillation_loss(self.student.encode_frame(batch), target)
            for group in self.optimizer.param_groups:
                group["lr"] = learning_rate(self.step, args.steps, args.lr, args.lr_final)
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            losses.append(loss.item())
            self.step += 1
            if self.step % args.save_every == 0 or self.step == args.steps:
                errors = relative_errors(self.student, self.teacher, eval_batch)
                self.history.append({"step": self.step, "loss": float(np.mean(losses)), "relative_error": errors})
                rate = (time.perf_counter() - t0) / len(losses)
                print(f"step {self.step}/{args.steps}: loss {np.mean(losses):.4f}, relative error per level "
                      f"{[round(e, 3) for e in errors]} ({rate:.2f} s/step, "
                      f"{rate * (args.steps - self.step) / 60:.0f} min left)", flush=True)
                losses, t0 = [], time.perf_counter()
                self.write_checkpoint()


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    source, source_state, cfg, teacher = load_teacher(args.source)
    student, student_cfg = swapped_model(teacher, cfg)
    student.eval()  # no dropout; the normalisations have no training mode
    try:
        frames = training_frames(args.data)
    except FileNotFoundError as err:
        raise SystemExit(str(err)) from None
    rng = random.Random(args.seed)
    order = frames[:]
    rng.shuffle(order)
    held_out, pool = order[:args.eval_frames], order[args.eval_frames:]
    eval_batch = load_batch(held_out, cfg)
    params = distilled_parameters(student)
    for q in student.parameters():
        q.requires_grad_(False)
    for q in params:
        q.requires_grad_(True)
    run = Distillation(args, source, source_state, cfg, teacher, student, student_cfg,
                       torch.optim.Adam(params, lr=args.lr), rng)
    if args.resume:
        run.resume()
    else:
        run.calibrate(pool[:args.calibrate_frames], eval_batch)
    run.train(pool, eval_batch)
    if not run.checkpoint.exists():
        run.write_checkpoint()
    print(f"{args.out / WEIGHTS}: fine-tune it with `echotrack train --config {args.out / 'config.json'} "
          f"--init-from {args.out / WEIGHTS} ...`")

if __name__ == "__main__":
    main()
