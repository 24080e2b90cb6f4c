"""Starting a new run from another one's weights: ``--init-from`` (every weight that fits) and
``--speech-init`` (the audio encoder and the speech word head)."""

from __future__ import annotations

import warnings
from pathlib import Path

from echotrack.config import RETIRED_FIELDS, EchoTrackConfig
from model.network.echotrack import EchoTrack
from model.training.checkpoint import read_source
from model.training.speech_aux import SpeechAux

_ARCHITECTURE_SECTIONS = ("backbone", "query_encoder", "fusion", "transformer", "heads")
_NOT_ARCHITECTURE = {"backbone.weights_path", "backbone.train_backbone", "backbone.lr_multiplier",
                     "query_encoder.pretrained_path", "query_encoder.freeze", "transformer.dropout",
                     "heads.prior_prob", "heads.actl_init_temperature"}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def architecture_differences(source: dict, target: dict) -> list[str]:
    """``"field (there X, here Y)"`` for each model-shaping config field (dotted) on which the config dicts
    ``source`` and ``target`` differ: the layers those fields shape cannot be loaded from the source.
    A field that one of them lacks (a config written before the field existed, or after it was retired,
    ``echotrack.config.RETIRED_FIELDS``) counts as its default."""
    defaults = {**_flat({k: v for k, v in EchoTrackConfig().to_dict().items() if k in _ARCHITECTURE_SECTIONS}),
                **{k: v for k, v in RETIRED_FIELDS.items() if k.split(".")[0] in _ARCHITECTURE_SECTIONS}}
    a = {**defaults, **_flat({k: source.get(k, {}) for k in _ARCHITECTURE_SECTIONS})}
    b = {**defaults, **_flat({k: target.get(k, {}) for k in _ARCHITECTURE_SECTIONS})}
    return [f"{k} (there {a.get(k)!r}, here {b.get(k)!r})" for k in sorted(set(a) | set(b))
            if k not in _NOT_ARCHITECTURE and a.get(k) != b.get(k)]


def replays_source_clips(state: dict, cfg: EchoTrackConfig, clips_per_epoch: int | None) -> bool:
    """Whether a run fine-tuned from ``state`` (a checkpoint or ``model.pt``) would see the clips its source
    saw, in the same order: the epoch order (``model.training.loop.epoch_order``) is a function of
    ``train.seed``, the epoch, the dataset and the epoch size, so the same seed and epoch size on the same data
    repeat it. The data is not recorded in a checkpoint; a source without a recorded epoch size (``model.pt``)
    counts as the same."""
    source_seed = state.get("config", {}).get("train", {}).get("seed")
    if source_seed != cfg.train.seed:
        return False
    return "clips_per_epoch" not in state or state["clips_per_epoch"] == clips_per_epoch


def _warn_about_source(path: Path, state: dict, cfg: EchoTrackConfig, clips_per_epoch: int | None) -> None:
    """Warn when the source's config shapes the model differently from ``cfg`` (e.g. a forgotten ``--set``),
    and when the new run would replay the source's clips (:func:`replays_source_clips`)."""
    differences = architecture_differences(state["config"], cfg.to_dict())
    if differences:
        warnings.warn(f"--init-from {path} was trained with another architecture in {'; '.join(differences)}: "
                      "the layers these fields shape start fresh unless --speech-init replaces them "
                      "(pass --set FIELD=VALUE to match)", stacklevel=3)
    if replays_source_clips(state, cfg, clips_per_epoch):
        warnings.warn(f"--init-from {path} was trained with the same train.seed ({cfg.train.seed}) and epoch "
                      "size: on the same data this run's epochs draw the source's clips again, in the same "
                      "order (pass --set train.seed=N to draw others)", stacklevel=3)


def load_init(model: EchoTrack, speech: SpeechAux | None, source: Path, skip: tuple[str, ...], verbose: bool,
              cfg: EchoTrackConfig | None = None, clips_per_epoch: int | None = None) -> None:
    """Every weight of another run whose name and shape match, except the ``skip`` prefixes (fine-tuning
    protocol of ``research/ablation.py``: a shared trained model, the ablated parts freshly initialised), and
    its speech word head when the vocabularies agree. With ``cfg``, warns about a source of another
    architecture or one whose clips the run would replay (:func:`_warn_about_source`)."""
    path, state = read_source(source, "--init-from")
    if cfg is not None and isinstance(state.get("config"), dict):
        _warn_about_source(path, state, cfg, clips_per_epoch)
    own = model.state_dict()
    loaded = {k: v for k, v in state["model"].items()
              if k in own and v.shape == own[k].shape and not k.startswith(tuple(skip))}
    if not loaded:
        raise ValueError(f"--init-from: no weight of {path} fits this model")
    model.load_state_dict({**own, **{k: v.to(own[k].dtype) for k, v in loaded.items()}})
    if speech is not None and state.get("speech") and state["speech"]["vocab"] == speech.vocab:
        speech.load_state_dict(state["speech"])
    if verbose:
        print(f"--init-from {path}: {len(loaded)} of {len(own)} tensors loaded; fresh: "
              f"{sorted({k.split('.')[0] for k in own if k not in loaded})}")


def load_speech_init(model: EchoTrack, speech: SpeechAux | None, source: Path) -> None:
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
