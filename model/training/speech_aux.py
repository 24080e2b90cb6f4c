"""The speech word head of a training run: the warm-up before the first epoch and the auxiliary loss on
every clip's query (``train.speech_warmup_steps``, ``train.speech_aux_weight``; ``model.training.speech_warmup``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import torch

from echotrack.config import EchoTrackConfig
from model.network.echotrack import EchoTrack
from model.training.checkpoint import MetricsLog


class SpeechAux:
    """The bag-of-words head and vocabulary of the speech warm-up / auxiliary loss."""

    def __init__(self, d_model: int, vocab: list[str], balance_from: list[str] | None = None) -> None:
        """``balance_from``: the training transcripts, to weigh each word by its rarity among them
        (``train.speech_word_balance``, ``model.training.speech_warmup.word_pos_weight``); None weighs every
        word alike."""
        # speech_warmup imports the audio encoder, and with it transformers: only runs that use the head load it
        from model.training.speech_warmup import BagOfWordsHead, word_pos_weight, word_targets

        self.vocab = list(vocab)
        self.head = BagOfWordsHead(d_model, len(self.vocab))
        self.pos_weight = word_pos_weight(word_targets(balance_from, self.vocab)) if balance_from else None

    def state_dict(self) -> dict:
        return {"vocab": self.vocab, "head": self.head.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if state["vocab"] != self.vocab:
            raise ValueError(f"the checkpoint's speech word head has a vocabulary of {len(state['vocab'])} words "
                             f"that differs from the training split's {len(self.vocab)} (--resume and "
                             "--speech-init need the training set the head was trained on)")
        self.head.load_state_dict(state["head"])

    def loss(self, sentence: str, weight: float) -> Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor]:
        """``(audio [1, M, d], padding_mask) -> weight * L_words`` of ``sentence``'s words."""
        from model.training.speech_warmup import word_targets, words_loss

        targets = word_targets([sentence], self.vocab)
        return lambda audio, mask: weight * words_loss(self.head, audio, mask, targets, self.pos_weight)


def run_speech_warmup(model: EchoTrack, speech: SpeechAux, dataset, cfg: EchoTrackConfig, out_dir: Path,
                      progress: bool, log: MetricsLog | None) -> None:
    """``train.speech_warmup_steps`` of the bag-of-words objective on the split's utterances; its summary goes
    to ``metrics.csv`` and ``out_dir/speech_warmup.json``."""
    from model.training.speech_warmup import warmup_speech_encoder

    def write(step: int, loss: float, lr: float) -> None:
        if log is not None:
            log.write({"kind": "speech_warmup", "epoch": 0, "step": step, "lr": lr, "loss": loss})

    t = cfg.train
    result = warmup_speech_encoder(
        model.query_encoder, dataset.utterances(), t.speech_warmup_steps, t.speech_warmup_lr, head=speech.head,
        vocab=speech.vocab, batch_size=t.speech_warmup_batch, seed=t.seed, progress=progress, log=write,
        balance_words=t.speech_word_balance,
    )
    if log is not None:
        log.write({"kind": "speech_warmup_done", "epoch": 0, "step": t.speech_warmup_steps,
                   "lr": t.speech_warmup_lr, "seconds": round(result["seconds"], 1), "loss": result["loss"]})
    (Path(out_dir) / "speech_warmup.json").write_text(json.dumps(result, indent=2) + "\n")
    if progress:
        print(f"speech warm-up: loss {result['loss']:.4f}, exact word sets {100 * result['exact_word_sets']:.1f} % "
              f"of utterances ({int(result['vocabulary'])} words), {result['seconds']:.0f} s")
