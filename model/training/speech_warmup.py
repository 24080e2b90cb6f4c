"""Speech warm-up: teach a from-scratch audio encoder which words an utterance contains.

The paper starts from HuBERT-Base pretrained on LibriSpeech (Sec. 3.1), so its audio tokens already
carry the words of the expression and the refer loss (Eq. 14) only has to align them with the tracks.
No pretrained weights can reach our machines, and the refer loss alone is far too weak a signal to
learn speech recognition from scratch. So before the tracking epochs, ``train.speech_warmup_steps``
steps train the audio encoder on the training split's own utterances with a bag-of-words objective
(and ``train.speech_aux_weight`` keeps it as an auxiliary term of every tracking step):

    p = sigmoid(W · Avg(A) + b),   L_words = BCE(p, y),   y_w = 1 iff word w occurs in the transcript,

where ``A`` are the encoder's audio tokens (the same ``Avg`` as ``Q_a`` of Eq. 12) over the vocabulary of
the training transcripts. The mean over words weighs every word alike, so the template words, which occur in
most transcripts and are heard at once, make most of the loss; with ``train.speech_word_balance`` each word's
positive term is weighted by its rarity, ``pos_weight_w = clip(#negatives_w / #positives_w, 1, 100)``
(:func:`word_pos_weight`), so a word present in one transcript in eleven (a colour on Echo-Synth) weighs as much,
summed over the transcripts, where it is present as where it is absent.

Only transcripts are used (every audio layout ships its ``sentence``), no attribute labels; the head is
discarded afterwards. ``echotrack train`` logs the loss and, at the end, the share of utterances whose word
set is recovered exactly.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from model.network.fusion import masked_mean
from model.network.query_encoder import AudioEncoder, waveform_batch

_WORD = re.compile(r"[a-z]+")


def words(sentence: str) -> list[str]:
    """Lower-case alphabetic words of a transcript, in order."""
    return _WORD.findall(sentence.lower())


def vocabulary(sentences: Sequence[str]) -> list[str]:
    """Sorted set of the words of ``sentences``."""
    return sorted({w for s in sentences for w in words(s)})


def word_targets(sentences: Sequence[str], vocab: Sequence[str]) -> Tensor:
    """``[N, V]`` float multi-hot: 1 where word ``vocab[v]`` occurs in sentence ``n``."""
    index = {w: i for i, w in enumerate(vocab)}
    targets = torch.zeros(len(sentences), len(vocab))
    for n, sentence in enumerate(sentences):
        for w in words(sentence):
            if w in index:
                targets[n, index[w]] = 1.0
    return targets


POS_WEIGHT_CAP = 100.0


def word_pos_weight(targets: Tensor, cap: float = POS_WEIGHT_CAP) -> Tensor:
    """``[V]`` weight of each word's positive BCE term: ``#negatives / #positives`` over ``targets [N, V]``,
    clipped to ``[1, cap]`` (module docstring); a word absent from every transcript gets ``cap``."""
    positives = targets.sum(0)
    ratio = (targets.shape[0] - positives) / positives.clamp(min=1.0)
    return torch.where(positives > 0, ratio, torch.full_like(ratio, cap)).clamp(1.0, cap)


def words_loss(head: BagOfWordsHead, audio: Tensor, padding_mask: Tensor | None, targets: Tensor,
               pos_weight: Tensor | None = None) -> Tensor:
    """``L_words`` of the module docstring: mean BCE of ``head``'s word logits against ``targets [B, V]``,
    each word's positive term weighted by ``pos_weight [V]`` when given (:func:`word_pos_weight`)."""
    return F.binary_cross_entropy_with_logits(head(audio, padding_mask), targets, pos_weight=pos_weight)


class BagOfWordsHead(nn.Module):
    """Word logits of an utterance, ``W · Avg(A) + b`` (module docstring):
    ``forward(audio [B, M, d], padding_mask [B, M] (True = padded)) -> [B, V]``."""

    def __init__(self, d_model: int, vocab_size: int) -> None:
        super().__init__()
        self.linear = nn.Linear(d_model, vocab_size)

    def forward(self, audio: Tensor, padding_mask: Tensor | None) -> Tensor:
        return self.linear(masked_mean(audio, padding_mask).squeeze(1))


def warmup_speech_encoder(
    encoder: AudioEncoder,
    utterances: Sequence[tuple[np.ndarray, str]],
    steps: int,
    lr: float,
    head: BagOfWordsHead | None = None,
    vocab: Sequence[str] | None = None,
    batch_size: int = 8,
    seed: int = 0,
    progress: bool = True,
    log: Callable[[int, float, float], None] | None = None,
    log_every: int = 20,
    speed_range: tuple[float, float] | None = None,
    score_utterances: int = 512,
    balance_words: bool = False,
) -> dict[str, float]:
    """Train ``encoder`` for ``steps`` AdamW steps of the bag-of-words loss (module docstring).

    Args:
        utterances: ``(waveform_16k [S] float32, transcript)`` pairs.
        head, vocab: the head to train and its vocabulary (``echotrack train`` keeps training both as
            an auxiliary loss); None builds them from the transcripts.
        log: called as ``log(step, loss, lr)`` every ``log_every`` steps.
        speed_range: ``(lo, hi)``: every utterance of a batch is speed-perturbed by a factor drawn uniformly
            from it (:func:`speed_perturb`); None feeds the utterances as they are.
        balance_words: weight each word's positive term by its rarity over ``utterances``
            (:func:`word_pos_weight`, ``train.speech_word_balance``).

    Returns:
        ``{"loss": mean loss of the last 10% of steps, "exact_word_sets": share of utterances whose
        predicted word set (p > 0.5) equals the transcript's (on ``score_utterances`` of them drawn at
        random, all when there are fewer: encoding a large training set once more is slow),
        "vocabulary": V, "seconds": wall time}``.
    """
    if not utterances:
        raise ValueError("speech warm-up: no utterances in the training split")
    if steps <= 0:
        raise ValueError(f"speech warm-up: steps must be positive, got {steps}")
    sentences = [s for _, s in utterances]
    vocab = list(vocab) if vocab is not None else vocabulary(sentences)
    if not vocab:
        raise ValueError("speech warm-up: the transcripts contain no words")
    targets = word_targets(sentences, vocab)  # [N, V]
    head = head if head is not None else BagOfWordsHead(encoder.d_model, len(vocab))
    if head.linear.out_features != len(vocab):
        raise ValueError(f"speech warm-up: head has {head.linear.out_features} outputs for {len(vocab)} words")
    generator = torch.Generator().manual_seed(seed)
    was_training = encoder.training
    started = time.perf_counter()
    recent = _train_words(encoder, head, utterances, targets, steps, lr, batch_size, generator, speed_range,
                          word_pos_weight(targets) if balance_words else None, progress, log, log_every)
    encoder.eval()
    scored = (range(len(utterances)) if len(utterances) <= score_utterances
              else torch.randperm(len(utterances), generator=generator)[:score_utterances].tolist())
    exact = _exact_word_sets(encoder, head, [utterances[n][0] for n in scored], targets[list(scored)])
    encoder.train(was_training)
    return {"loss": float(np.mean(recent)), "exact_word_sets": exact / len(scored),
            "vocabulary": float(len(vocab)), "seconds": time.perf_counter() - started}


def _train_words(encoder: AudioEncoder, head: BagOfWordsHead, utterances: Sequence[tuple[np.ndarray, str]],
                 targets: Tensor, steps: int, lr: float, batch_size: int, generator: torch.Generator,
                 speed_range: tuple[float, float] | None, pos_weight: Tensor | None, progress: bool,
                 log: Callable[[int, float, float], None] | None, log_every: int) -> list[float]:
    """The warm-up's AdamW steps (one-cycle schedule, gradients clipped to norm 1) on batches drawn with
    ``generator``; the losses of the last 10 % of the steps."""
    params = [p for p in encoder.parameters() if p.requires_grad] + list(head.parameters())
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=lr, total_steps=steps, pct_start=0.1)
    encoder.train()
    recent: list[float] = []
    bar = tqdm(range(steps), desc="speech warm-up", disable=not progress, dynamic_ncols=True)
    for step in bar:
        batch = torch.randint(len(utterances), (min(batch_size, len(utterances)),), generator=generator)
        chosen = [utterances[i][0] for i in batch.tolist()]
        if speed_range is not None:
            factors = torch.empty(len(chosen)).uniform_(*speed_range, generator=generator).tolist()
            chosen = [speed_perturb(w, f) for w, f in zip(chosen, factors, strict=True)]
        audio, audio_mask = encoder(*waveform_batch(chosen))
        loss = words_loss(head, audio, audio_mask, targets[batch], pos_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        schedule.step()
        value = float(loss.detach())
        if step >= steps - max(steps // 10, 1):
            recent.append(value)
        bar.set_postfix(loss=f"{value:.4f}")
        if log is not None and (step + 1) % log_every == 0:
            log(step + 1, value, optimizer.param_groups[0]["lr"])
    bar.close()
    return recent


@torch.no_grad()
def _exact_word_sets(encoder: AudioEncoder, head: BagOfWordsHead, waveforms: Sequence[np.ndarray],
                     targets: Tensor) -> int:
    """How many of ``waveforms`` get exactly their word set ``targets [N, V]`` predicted (p > 0.5)."""
    exact = 0
    for wave, target in zip(waveforms, targets, strict=True):
        predicted = head(*encoder(*waveform_batch([wave])))[0] > 0  # p > 0.5
        exact += bool(torch.equal(predicted, target > 0.5))
    return exact


def speed_perturb(waveform: np.ndarray, factor: float) -> np.ndarray:
    """Resample ``waveform`` to ``1 / factor`` of its length (tempo and pitch times ``factor``), linear
    interpolation: the augmentation of the warm-up, so the encoder meets voices and speeds it was not fed."""
    n = max(int(round(len(waveform) / factor)), 2)
    return np.interp(np.linspace(0, len(waveform) - 1, n), np.arange(len(waveform)), waveform).astype(np.float32)


FUNCTION_WORDS = frozenset({"the", "a", "that", "are", "is", "of", "on", "in", "to", "which", "who", "side", "road"})


def content_word_auc(encoder: AudioEncoder, head: BagOfWordsHead, vocab: Sequence[str],
                     utterances: Sequence[tuple[np.ndarray, str]]) -> tuple[float, dict[str, float]]:
    """:func:`word_auc` without the :data:`FUNCTION_WORDS`: their mean and the per-word AUCs."""
    auc = {w: a for w, a in word_auc(encoder, head, vocab, utterances).items() if w not in FUNCTION_WORDS}
    return float(np.mean(list(auc.values()))), auc


def word_auc(encoder: AudioEncoder, head: BagOfWordsHead, vocab: Sequence[str],
             utterances: Sequence[tuple[np.ndarray, str]]) -> dict[str, float]:
    """ROC AUC of each word's predicted presence over ``utterances`` (words present in some but not all);
    0.5 is chance. How well the encoder hears each word, e.g. on a test set's unseen voices."""
    targets = word_targets([s for _, s in utterances], vocab).numpy()  # [N, V]
    was_training = encoder.training
    encoder.eval()
    with torch.no_grad():
        scores = np.stack([head(*encoder(*waveform_batch([w])))[0].numpy() for w, _ in utterances])  # [N, V]
    encoder.train(was_training)
    result = {}
    for v, word in enumerate(vocab):
        pos, neg = scores[targets[:, v] > 0.5, v], scores[targets[:, v] < 0.5, v]
        if len(pos) and len(neg):
            result[word] = roc_auc(pos, neg)
    return result


def roc_auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counting half (Mann-Whitney); NaN if either is empty."""
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    return float((pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean())
