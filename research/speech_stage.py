"""Continue the speech warm-up of a training run between epochs (a second speech stage).

Loads ``RUN/checkpoint.pt``, trains its audio encoder and bag-of-words head for ``--steps`` more steps of
``model.training.speech_warmup`` (with speed perturbation), writes them back into the checkpoint (everything else,
optimiser and position included, is unchanged, so ``echotrack train --resume`` goes on from there) and
appends a ``speech_warmup_done`` row to ``metrics.csv``. With ``--eval-data`` it prints the per-word ROC AUC
of the content words on that split's utterances before and after (e.g. the test set's unseen voices).

    python research/speech_stage.py --run RUN --data data/echosynth-train --steps 3000 \\
        --eval-data data/echosynth-test

``--from WEIGHTS`` starts ``RUN`` instead from trained weights (a ``model.pt`` with its word head, e.g. the
bundled default model): ``RUN/checkpoint.pt`` and ``RUN/config.json`` are written from it, at step 0, and
``echotrack train --init-from RUN/checkpoint.pt`` fine-tunes the tracker on the new encoder afterwards::

    python research/speech_stage.py --run RUN --from default --data data/echosynth-train-v48x3-720 \\
        --steps 1500 --lr 5e-4 --balance-words --eval-data data/echosynth-val-20
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from echotrack.config import EchoTrackConfig
from echotrack.models import resolve_weights
from model.data.datasets import build_clip_dataset
from model.network.echotrack import build_echotrack
from model.training.checkpoint import CHECKPOINT, CONFIG, METRICS, MetricsLog, save, weights_file
from model.training.speech_aux import SpeechAux
from model.training.speech_warmup import content_word_auc, warmup_speech_encoder


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--data", required=True, help="the run's training set")
    p.add_argument("--from", dest="source", default=None, metavar="WEIGHTS",
                   help="start RUN (new) from these weights: 'default' (the bundled model), a run directory (its "
                        "checkpoint.pt) or a weights file with the word head")
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--lr", type=float, default=None, help="default: the config's train.speech_warmup_lr")
    p.add_argument("--speeds", type=float, nargs=2, default=(0.6, 1.5), metavar=("LO", "HI"))
    p.add_argument("--eval-data", default=None, help="report word AUC on this set's split 'test'")
    p.add_argument("--balance-words", action="store_true",
                   help="weigh each word by its rarity (train.speech_word_balance); written into RUN/config.json, "
                        "so the run's later epochs keep it in their auxiliary loss")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.source is not None:
        start_from_weights(args.run, args.source)
    cfg = EchoTrackConfig.from_json(args.run / CONFIG)
    balance_changed = args.balance_words and not cfg.train.speech_word_balance
    if balance_changed:
        cfg = cfg.replace(**{"train.speech_word_balance": True})
    state = torch.load(args.run / CHECKPOINT, map_location="cpu", weights_only=False)
    if not state.get("speech"):
        raise SystemExit(f"{args.run}: the run has no speech word head (train.speech_warmup_steps / speech_aux_weight)")
    model = build_echotrack(cfg)
    model.load_state_dict(state["model"])
    speech = SpeechAux(cfg.transformer.d_model, state["speech"]["vocab"])
    speech.load_state_dict(state["speech"])
    train_set = build_clip_dataset(cfg, args.data, "train")
    eval_utts = build_clip_dataset(cfg, args.eval_data, "test").utterances() if args.eval_data else None
    report: dict = {}
    if eval_utts:
        report["auc_before"], _ = content_word_auc(model.query_encoder, speech.head, speech.vocab, eval_utts)
        print(f"content-word AUC on {args.eval_data} before: {report['auc_before']:.3f}")
    result = warmup_speech_encoder(
        model.query_encoder, train_set.utterances(), args.steps, args.lr or cfg.train.speech_warmup_lr,
        head=speech.head, vocab=speech.vocab, batch_size=cfg.train.speech_warmup_batch,
        seed=cfg.train.seed + state["global_step"], speed_range=tuple(args.speeds),
        balance_words=cfg.train.speech_word_balance,
    )
    report.update(result)
    if eval_utts:
        report["auc_after"], report["auc_words"] = content_word_auc(model.query_encoder, speech.head, speech.vocab,
                                                                    eval_utts)
        print(f"content-word AUC after: {report['auc_after']:.3f}  {report['auc_words']}")
    state["model"] = model.state_dict()
    state["speech"] = speech.state_dict()
    save(args.run / CHECKPOINT, state)
    if balance_changed:
        cfg.to_json(args.run / CONFIG)
    MetricsLog(args.run / METRICS).write({
        "kind": "speech_warmup_done", "epoch": state["epoch"], "step": state["global_step"],
        "lr": args.lr or cfg.train.speech_warmup_lr, "seconds": round(result["seconds"], 1), "loss": result["loss"]})
    stages = args.run / "speech_stages.json"
    history = json.loads(stages.read_text()) if stages.exists() else []
    history.append({"epoch": state["epoch"], "step_in_epoch": state["step_in_epoch"], "steps": args.steps,
                    "balance_words": cfg.train.speech_word_balance, **report})
    stages.write_text(json.dumps(history, indent=2) + "\n")
    print(f"speech stage: loss {result['loss']:.4f} in {result['seconds']:.0f} s; checkpoint updated")


def start_from_weights(run: Path, source: str) -> None:
    """Write ``run/checkpoint.pt`` (step 0) and ``run/config.json`` from the weights ``source``."""
    if (run / CHECKPOINT).exists():
        raise SystemExit(f"--from: {run} already holds a {CHECKPOINT}; give a new run directory")
    path = resolve_weights(source)
    weights = path / CHECKPOINT if (path / CHECKPOINT).exists() else weights_file(path)  # a run: its checkpoint
    saved = torch.load(weights, map_location="cpu", weights_only=False)
    if not saved.get("speech"):
        raise SystemExit(f"--from {weights}: no speech word head in these weights (a run's model.pt has none: "
                         "pass the run directory, whose checkpoint.pt has it)")
    cfg = EchoTrackConfig.from_dict(saved["config"])
    run.mkdir(parents=True, exist_ok=True)
    cfg.to_json(run / CONFIG)
    # float16 weights (the bundle) stay so here: the stage loads them into float32 and saves the checkpoint again
    save(run / CHECKPOINT, {"model": saved["model"], "speech": saved["speech"], "config": cfg.to_dict(),
                             "epoch": int(saved.get("epoch", 0)), "global_step": 0, "step_in_epoch": 0})
    print(f"--from {weights}: {run / CHECKPOINT} written")


if __name__ == "__main__":
    main()
