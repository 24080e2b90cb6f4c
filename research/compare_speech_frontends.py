"""Which speech front end learns to hear the sentence faster from scratch: HuBERT's learned conv or log-mel.

For each ``--frontends`` value it builds the ``--config`` model's audio encoder with
``query_encoder.frontend`` set to it (same seed), trains it ``--steps`` steps of the speech warm-up
(``model.training.speech_warmup``: bag-of-words loss, batch ``train.speech_warmup_batch``, lr
``train.speech_warmup_lr``, speed perturbation) on ``--data``'s training utterances and prints its final
loss and the per-word ROC AUC of the content words on ``--eval-data``'s test utterances (unseen voices), the
colour words first.

    python research/compare_speech_frontends.py --data data/echosynth-train-v48x3-720 \\
        --eval-data data/echosynth-test --steps 600 --json frontends-600.json

DEVELOPERS.md has the result. ``--weights MODEL.pt``
instead scores a trained model's audio encoder and speech word head (e.g. the bundle's) on ``--eval-data``
without training anything. ``--save DIR`` writes each trained encoder and word head as ``DIR/FRONTEND.pt``,
which ``echotrack train --init-from echotrack/models/default/model.pt --speech-init DIR/logmel.pt --set
query_encoder.frontend=logmel ...`` puts into a trained tracker (the rest of the model from ``--init-from``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from echotrack.config import EchoTrackConfig, load_config
from model.data.datasets import ATTRIBUTE_COLOURS, build_clip_dataset
from model.network.echotrack import build_echotrack
from model.training.speech_warmup import content_word_auc, vocabulary, warmup_speech_encoder
from model.training.train import SpeechAux, _parse_override


def _print_aucs(name: str, mean_auc: float, auc: dict[str, float]) -> None:
    print(f"{name}: content-word AUC {mean_auc:.3f}; lowest: "
          + ", ".join(f"{w} {a:.2f}" for w, a in sorted(auc.items(), key=lambda item: item[1])[:8]))


def _score_trained(weights: Path, eval_data: str) -> None:
    state = torch.load(weights, map_location="cpu", weights_only=False)
    if not state.get("speech"):
        raise SystemExit(f"{weights}: no speech word head in this checkpoint")
    cfg = EchoTrackConfig.from_dict(state["config"])
    model = build_echotrack(cfg)
    model.load_state_dict({k: v.float() for k, v in state["model"].items()})
    speech = SpeechAux(cfg.transformer.d_model, state["speech"]["vocab"])
    speech.load_state_dict(state["speech"])
    test = build_clip_dataset(cfg, eval_data, "test").utterances()
    _print_aucs(str(weights), *content_word_auc(model.query_encoder, speech.head, speech.vocab, test))


def save_encoder(path: Path, encoder: torch.nn.Module, speech: SpeechAux, cfg: EchoTrackConfig,
                 result: dict) -> None:
    """A checkpoint that ``echotrack train --speech-init`` reads: the encoder under ``query_encoder.``, the
    word head, the config it was built from and the warm-up's figures (``speech_warmup``: steps, seconds, loss,
    word AUCs on the eval set; ``scripts/bundle_default_model.py --speech-encoder`` writes them into the card)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": {f"query_encoder.{k}": v for k, v in encoder.state_dict().items()},
                "speech": speech.state_dict(), "config": cfg.to_dict(), "speech_warmup": result}, path)
    print(f"wrote {path}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="edge")
    p.add_argument("--data", default=None, help="training set (its 'train' split's utterances)")
    p.add_argument("--weights", type=Path, default=None,
                   help="only score this model.pt's audio encoder and word head (no training, no --data)")
    p.add_argument("--eval-data", required=True, help="word AUC on this set's 'test' split")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--frontends", default="logmel,conv", help="comma-separated query_encoder.frontend values")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field for every front end (as echotrack train --set)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--save", type=Path, default=None, metavar="DIR",
                   help="write each trained audio encoder and word head to DIR/FRONTEND.pt (for --speech-init)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.weights is not None:
        _score_trained(args.weights, args.eval_data)
        return
    if args.data is None:
        raise SystemExit("--data is required unless --weights is given")
    base = load_config(args.config).replace(**dict(_parse_override(item) for item in args.set))
    train = build_clip_dataset(base, args.data, "train").utterances()
    test = build_clip_dataset(base, args.eval_data, "test").utterances()
    vocab = vocabulary([t for _, t in train])
    print(f"{len(train)} training utterances, {len(test)} test utterances, {len(vocab)} words")
    report = {}
    for frontend in args.frontends.split(","):
        torch.manual_seed(args.seed)
        cfg = base.replace(**{"query_encoder.frontend": frontend})
        encoder = build_echotrack(cfg).query_encoder
        speech = SpeechAux(cfg.transformer.d_model, vocab)
        result = warmup_speech_encoder(encoder, train, args.steps, cfg.train.speech_warmup_lr, head=speech.head,
                                       vocab=vocab, batch_size=cfg.train.speech_warmup_batch, seed=args.seed,
                                       progress=True, speed_range=(0.6, 1.5))
        mean_auc, auc = content_word_auc(encoder, speech.head, vocab, test)
        colours = {w: a for w, a in auc.items() if w in ATTRIBUTE_COLOURS}
        report[frontend] = {**result, "content_word_auc": mean_auc,
                            "colour_word_auc": float(np.mean(list(colours.values()))) if colours else None,
                            "words": auc}
        if args.save is not None:
            save_encoder(args.save / f"{frontend}.pt", encoder, speech, cfg,
                         {"steps": args.steps, "seed": args.seed, "eval_data": args.eval_data, **report[frontend]})
        print(f"{frontend}: loss {result['loss']:.3f}, content-word AUC {report[frontend]['content_word_auc']:.3f}, "
              f"colours " + ", ".join(f"{w} {a:.2f}" for w, a in sorted(colours.items())) +
              f" ({result['seconds']:.0f} s)")
    if args.json is not None:
        args.json.write_text(json.dumps({"steps": args.steps, "data": args.data, "eval_data": args.eval_data,
                                         **report}, indent=2) + "\n")


if __name__ == "__main__":
    main()
