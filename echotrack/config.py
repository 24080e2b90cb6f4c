"""Typed configuration of EchoTrack, one dataclass per concern, with the `paper`, `edge`, `tiny` and `default`
presets (`default` is the bundled model's configuration, ``echotrack/models/default/config.json``).

Torch-free on purpose: the ONNX service reads the same config from an exported manifest.

Every ablation of the paper (Tables on fusion and ACTL, Sec. 5.5) is a field here, not a code fork:
``fusion.kind`` (``bifcfm`` / ``xattn`` / ``bixatt`` / ``none``), ``fusion.use_frequency``,
``fusion.use_g_a2v``, ``fusion.use_g_v2a``, ``heads.refer_head`` (``actl`` / ``linear``) and
``loss.act_weight``. Presets are data: ``echotrack/presets/<name>.json`` holds only the fields
that differ from the defaults below.

Construction validates every field; a bad value or combination raises ``ValueError`` naming the
field (``fusion.kind``, ``transformer.d_model``, ...). Fields that were removed are listed in
:data:`RETIRED_FIELDS`: a saved config that still holds one at the value every model had loads without it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

PRESETS = ("paper", "edge", "tiny", "default")

# Removed fields -> the value every model had. Old checkpoints (and the bundled model.pt) embed a config dict
# that still holds them; ``EchoTrackConfig.from_dict`` drops such a field at this value and refuses any other.
RETIRED_FIELDS: dict[str, Any] = {
    "transformer.fine_level": False,
    "transformer.fine_gate_init": 0.0,
    "heads.refer_box_grid": 0,
    "heads.refer_box_source": "fused",
    "heads.refer_motion_lateral": False,
    "train.attribute_aux_weight": 0.0,
    "train.audio_speed_perturb": None,
    "train.speech_pool": "mean",
    "train.fine_level_lr_multiplier": 1.0,
    "train.trainable": None,
}


def _fail(field_name: str, message: str) -> None:
    raise ValueError(f"config field '{field_name}': {message}")


def _positive(prefix: str, obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            _fail(f"{prefix}.{name}", f"must be a positive integer, got {value!r}")


def _choice(prefix: str, obj: Any, name: str, choices: tuple[str, ...]) -> None:
    value = getattr(obj, name)
    if value not in choices:
        _fail(f"{prefix}.{name}", f"must be one of {list(choices)}, got {value!r}")


def _unit_interval(prefix: str, obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
            _fail(f"{prefix}.{name}", f"must be a number in [0, 1], got {value!r}")


@dataclass
class InputConfig:
    """Pre-processing constants shared by training, evaluation and the ONNX engine."""

    image_height: int = 384  # frames are resized to exactly this size (letterbox-free; boxes are normalised)
    image_width: int = 640
    pixel_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)  # ImageNet, as torchvision ResNets expect
    pixel_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    sample_rate_hz: int = 16000  # HuBERT's rate; every query is resampled to it
    max_audio_s: float = 30.0
    min_audio_s: float = 0.2

    def validate(self, prefix: str = "input") -> None:
        _positive(prefix, self, "image_height", "image_width", "sample_rate_hz")
        for name in ("image_height", "image_width"):
            if getattr(self, name) % 32:
                _fail(f"{prefix}.{name}", f"must be a multiple of 32 (the backbone stride), got {getattr(self, name)}")
        if len(self.pixel_mean) != 3 or len(self.pixel_std) != 3:
            _fail(f"{prefix}.pixel_mean", "pixel_mean and pixel_std need 3 values (RGB)")
        if not 0 < self.min_audio_s < self.max_audio_s:
            _fail(f"{prefix}.min_audio_s", "need 0 < min_audio_s < max_audio_s")


@dataclass
class BackboneConfig:
    """ResNet with torchvision parameter names (Sec. 3.1); frozen BatchNorm or, from scratch, GroupNorm."""

    depth: int = 50  # 18, 34 or 50
    base_width: int = 64  # channels of conv1/layer1; 64 is torchvision's, smaller widths are for `edge`
    # "frozen_bn" (DETR, for ImageNet weights), "group_norm" (trained from scratch) or "affine_bn" (fixed
    # statistics, trainable scale and shift: a GroupNorm model converted by research/swap_norm.py)
    norm: str = "frozen_bn"
    weights_path: str | None = None  # torchvision-format state dict (.pth); None trains from scratch
    train_backbone: bool = True  # False freezes every backbone parameter
    lr_multiplier: float = 0.1  # backbone lr = lr * lr_multiplier (1e-5 with lr 1e-4, as in MOTR)

    def validate(self, prefix: str = "backbone") -> None:
        if self.depth not in (18, 34, 50):
            _fail(f"{prefix}.depth", f"must be 18, 34 or 50, got {self.depth!r}")
        _positive(prefix, self, "base_width")
        _choice(prefix, self, "norm", ("frozen_bn", "affine_bn", "group_norm"))
        if self.norm == "group_norm" and self.weights_path is not None:
            _fail(f"{prefix}.norm", "torchvision weights need 'frozen_bn' (their BatchNorm statistics "
                  "do not fit GroupNorm); use group_norm only for a backbone trained from scratch")
        if self.base_width % 8:
            _fail(f"{prefix}.base_width", f"must be a multiple of 8, got {self.base_width}")


@dataclass
class QueryEncoderConfig:
    """Encoder of the referring query: HuBERT for speech (the paper) or a text encoder (EchoTrack_RMOT).

    ``pretrained_path`` points at a local directory saved with ``save_pretrained`` (HuBERT-Base for the
    `paper` preset). Without it the encoder is built from the size fields below and trained from scratch.
    """

    kind: str = "hubert"  # "hubert" (spoken query) or "text" (written query, Sec. 5.4)
    pretrained_path: str | None = None
    freeze: bool = True  # frozen HuBERT-Base, as in the paper; from-scratch encoders must set False
    hidden_size: int = 768
    num_layers: int = 12
    num_heads: int = 12
    intermediate_size: int = 3072
    # HuBERT's convolutional feature extractor (wav2vec 2.0's): 7 layers, total stride 320 (20 ms).
    conv_dim: tuple[int, ...] = (512, 512, 512, 512, 512, 512, 512)
    conv_kernel: tuple[int, ...] = (10, 3, 3, 3, 3, 2, 2)
    conv_stride: tuple[int, ...] = (5, 2, 2, 2, 2, 2, 2)
    num_conv_pos_embeddings: int = 128
    num_conv_pos_embedding_groups: int = 16
    # From-scratch HuBERT only (a pretrained one keeps its own): "group" is HuBERT-Base's normalisation of
    # the conv feature extractor (first layer only); "layer" normalises every conv layer, and
    # stable_layer_norm puts LayerNorm before each transformer block -- both train much faster from scratch.
    feat_extract_norm: str = "group"
    stable_layer_norm: bool = False
    # From-scratch HuBERT only: "conv" is HuBERT's feature extractor, a learned conv on the raw waveform;
    # "logmel" replaces its first layer by a fixed log-mel filterbank on the same frames (window
    # conv_kernel[0], hop conv_stride[0]) and a learned 1x1 conv to conv_dim[0] channels
    # (model.query_encoder.LogMelLayer); the later conv layers and the transformer are HuBERT's.
    frontend: str = "conv"
    n_mels: int = 64  # frontend "logmel" only
    vocab_size: int = 30522  # text mode only (BERT's vocabulary size)
    max_text_tokens: int = 32  # text mode only

    def validate(self, prefix: str = "query_encoder") -> None:
        _choice(prefix, self, "kind", ("hubert", "text"))
        _choice(prefix, self, "feat_extract_norm", ("group", "layer"))
        _choice(prefix, self, "frontend", ("conv", "logmel"))
        _positive(prefix, self, "n_mels")
        if self.frontend == "logmel" and self.pretrained_path is not None:
            _fail(f"{prefix}.frontend", "'logmel' builds a HuBERT from scratch; a pretrained one keeps its own "
                  "conv feature extractor (set pretrained_path null, or frontend 'conv')")
        if self.frontend == "logmel" and self.conv_kernel and self.conv_kernel[0] < 2 * self.n_mels:
            _fail(f"{prefix}.n_mels", f"{self.n_mels} mel bands need a window (conv_kernel[0]) of at least "
                  f"{2 * self.n_mels} samples, got {self.conv_kernel[0]}")
        _positive(prefix, self, "hidden_size", "num_layers", "num_heads", "intermediate_size")
        if self.hidden_size % self.num_heads:
            _fail(f"{prefix}.num_heads", f"hidden_size {self.hidden_size} is not divisible by {self.num_heads}")
        if not (len(self.conv_dim) == len(self.conv_kernel) == len(self.conv_stride)) or not self.conv_dim:
            _fail(f"{prefix}.conv_dim", "conv_dim, conv_kernel and conv_stride must be non-empty and equally long")
        if self.hidden_size % self.num_conv_pos_embedding_groups:
            _fail(f"{prefix}.num_conv_pos_embedding_groups", "must divide hidden_size")


@dataclass
class FusionConfig:
    """Audio-visual fusion (Sec. 3.2, Eq. 1-10) and its ablation switches."""

    kind: str = "bifcfm"  # bifcfm | xattn (TransRMOT's one-way cross-attention) | bixatt | none
    num_heads: int = 8
    use_frequency: bool = True  # Bi-FCFM's frequency branch (Eq. 3-8); off = Bi-XAtt + gating
    use_g_a2v: bool = True  # Eq. 9 cross-gating of the visual stream
    use_g_v2a: bool = True  # Eq. 9 cross-gating of the audio stream
    gaussian_mu: float = 0.0  # Eq. 5: centre of the Gaussian over the frequency index (0 = DC)
    gaussian_sigma: float = 0.25  # Eq. 5: width, as a fraction of the number of frequency bins
    omega_kernel: int = 3  # Eq. 6: kernel size of the 1-D convolution omega over the spectrum
    mlp_hidden: int = 64  # Eq. 5: hidden width of the MLP M that predicts epsilon

    def validate(self, d_model: int, prefix: str = "fusion") -> None:
        _choice(prefix, self, "kind", ("bifcfm", "xattn", "bixatt", "none"))
        _positive(prefix, self, "num_heads", "omega_kernel", "mlp_hidden")
        if d_model % self.num_heads:
            _fail(f"{prefix}.num_heads", f"transformer.d_model {d_model} is not divisible by {self.num_heads}")
        if self.omega_kernel % 2 == 0:
            _fail(f"{prefix}.omega_kernel", f"must be odd (same-length convolution), got {self.omega_kernel}")
        if self.gaussian_sigma <= 0:
            _fail(f"{prefix}.gaussian_sigma", f"must be > 0, got {self.gaussian_sigma}")
        if self.kind != "bifcfm":
            for name in ("use_frequency", "use_g_a2v", "use_g_v2a"):
                if getattr(self, name) and self.kind in ("xattn", "none"):
                    _fail(f"{prefix}.{name}", f"only applies to fusion.kind 'bifcfm' or 'bixatt', "
                          f"not {self.kind!r}; set it to false")
            if self.kind == "bixatt" and self.use_frequency:
                _fail(f"{prefix}.use_frequency", "fusion.kind 'bixatt' has no frequency branch; "
                      "use kind 'bifcfm' or set use_frequency=false")


@dataclass
class TransformerConfig:
    """Deformable-DETR encoder/decoder with iterative box refinement (Sec. 3.1)."""

    d_model: int = 256
    num_heads: int = 8
    enc_layers: int = 6
    dec_layers: int = 6
    dim_feedforward: int = 1024
    dropout: float = 0.0  # MOTR trains deformable DETR without dropout
    num_queries: int = 300  # detect queries per frame
    num_feature_levels: int = 4  # backbone stages 2-4 plus one stride-2 conv
    enc_points: int = 4
    dec_points: int = 4

    def validate(self, prefix: str = "transformer") -> None:
        _positive(prefix, self, "d_model", "num_heads", "enc_layers", "dec_layers", "dim_feedforward",
                  "num_queries", "num_feature_levels", "enc_points", "dec_points")
        if self.d_model % self.num_heads:
            _fail(f"{prefix}.num_heads", f"d_model {self.d_model} is not divisible by {self.num_heads}")
        if not 1 <= self.num_feature_levels <= 4:
            _fail(f"{prefix}.num_feature_levels", f"must be 1..4, got {self.num_feature_levels}")
        if not 0.0 <= self.dropout < 1.0:
            _fail(f"{prefix}.dropout", f"must be in [0, 1), got {self.dropout}")


@dataclass
class HeadsConfig:
    """Detection and refer heads (Sec. 3.3, Eq. 12-13)."""

    num_classes: int = 1  # referring MOT detects one "object" class; the refer head selects
    refer_head: str = "actl"  # "actl" (Eq. 12-13) or "linear" (TransRMOT's refer head)
    actl_init_temperature: float = 0.07  # e^phi at initialisation (CLIP's choice)
    prior_prob: float = 0.01  # focal-loss bias initialisation of the class and refer logits
    # True: the refer head also sees how each track query's box moved since the previous frame (an MLP of
    # the shift and scale change, zero for detect queries; model.network.heads.MotionDescriptor), added to the
    # unit-norm Q'_t before Eq. 13. Not in the paper: for movements that come and go ("turning").
    # False: Eq. 13 as it is.
    refer_motion: bool = False

    def validate(self, prefix: str = "heads") -> None:
        _positive(prefix, self, "num_classes")
        _choice(prefix, self, "refer_head", ("actl", "linear"))
        if not isinstance(self.refer_motion, bool):
            _fail(f"{prefix}.refer_motion", f"must be true or false, got {self.refer_motion!r}")
        if self.actl_init_temperature <= 0:
            _fail(f"{prefix}.actl_init_temperature", "must be > 0")
        if not 0 < self.prior_prob < 1:
            _fail(f"{prefix}.prior_prob", "must be in (0, 1)")


@dataclass
class LossConfig:
    """Matching costs and loss weights (Sec. 5.2: 2 / 2 / 5 / 2)."""

    cost_class: float = 2.0
    cost_bbox: float = 5.0
    cost_giou: float = 2.0
    cls_weight: float = 2.0
    giou_weight: float = 2.0
    l1_weight: float = 5.0
    refer_weight: float = 2.0  # TransRMOT's refer focal loss; used with heads.refer_head = "linear"
    act_weight: float = 2.0  # ACTL, Eq. 14; used with heads.refer_head = "actl"
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    aux_loss: bool = True  # losses on every decoder layer

    def validate(self, prefix: str = "loss") -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name != "aux_loss" and (not isinstance(value, (int, float)) or value < 0):
                _fail(f"{prefix}.{f.name}", f"must be a non-negative number, got {value!r}")
        _unit_interval(prefix, self, "focal_alpha")


@dataclass
class TrackerConfig:
    """Track lifecycle at inference (Sec. 5.2 thresholds; MOTR's runtime tracker)."""

    det_threshold: float = 0.7  # class score for a referred detection and for a track to be born
    refer_threshold: float = 0.5  # refer score for a detection to count as referred
    keep_threshold: float = 0.6  # a live track below this score counts a miss
    miss_tolerance_frames: int = 5  # a track ends after this many consecutive misses
    max_tracks: int = 100  # cap on live track queries carried to the next frame
    refer_momentum: float = 0.0  # > 0: a track's refer score is a moving average (echotrack/tracking.py)
    # class score for a live track to be reported; None: det_threshold (MOTR). Between keep and det: hysteresis
    report_threshold: float | None = None
    # < 1: a reported track overlapping an older reported one by IoU above this is not reported (a duplicate)
    report_overlap_iou: float = 1.0
    # not None: a detect query whose refer score is >= referred_det_refer is born down to this class score
    referred_det_threshold: float | None = None
    referred_det_refer: float = 0.5

    def validate(self, prefix: str = "tracker") -> None:
        _unit_interval(prefix, self, "det_threshold", "refer_threshold", "keep_threshold", "referred_det_refer")
        if self.referred_det_threshold is not None:
            _unit_interval(prefix, self, "referred_det_threshold")
            if self.referred_det_threshold > self.det_threshold:
                _fail(f"{prefix}.referred_det_threshold", f"must be <= det_threshold ({self.det_threshold}), "
                      f"got {self.referred_det_threshold!r}")
        if self.report_threshold is not None:
            _unit_interval(prefix, self, "report_threshold")
            if self.report_threshold < self.keep_threshold:
                _fail(f"{prefix}.report_threshold", f"must be >= keep_threshold ({self.keep_threshold}), "
                      f"got {self.report_threshold!r}")
        if not isinstance(self.refer_momentum, (int, float)) or not 0.0 <= self.refer_momentum < 1.0:
            _fail(f"{prefix}.refer_momentum", f"must be in [0, 1), got {self.refer_momentum!r}")
        if not isinstance(self.report_overlap_iou, (int, float)) or not 0.0 < self.report_overlap_iou <= 1.0:
            _fail(f"{prefix}.report_overlap_iou", f"must be in (0, 1], got {self.report_overlap_iou!r}")
        _positive(prefix, self, "miss_tolerance_frames", "max_tracks")


@dataclass
class TrainConfig:
    """Optimisation (Sec. 5.2: AdamW 1e-4, x0.1 at half the epochs; clips of 2 frames)."""

    lr: float = 1e-4
    weight_decay: float = 1e-4
    lr_drop_epoch: int = 50
    epochs: int = 100
    clip_max_norm: float = 0.1
    clip_frames: int = 2
    batch_size: int = 1
    num_workers: int = 0
    seed: int = 42
    # MOTR-style noise on track queries during training: random drop and false positives.
    track_drop_prob: float = 0.1
    track_fp_prob: float = 0.1
    # Bag-of-words warm-up of a from-scratch audio encoder before the first epoch (model/training/speech_warmup.py).
    speech_warmup_steps: int = 0
    speech_warmup_lr: float = 1e-3
    speech_warmup_batch: int = 8
    speech_aux_weight: float = 0.0  # > 0 keeps the bag-of-words loss on every clip's query
    # True: the bag-of-words loss weighs each word's presence by its rarity in the training transcripts
    # (model/training/speech_warmup.py, word_pos_weight), so a rare word (a colour) counts as much as a frequent one.
    speech_word_balance: bool = False

    def validate(self, prefix: str = "train") -> None:
        _positive(prefix, self, "epochs", "clip_frames", "batch_size", "lr_drop_epoch", "speech_warmup_batch")
        if not isinstance(self.speech_warmup_steps, int) or self.speech_warmup_steps < 0:
            _fail(f"{prefix}.speech_warmup_steps", f"must be a non-negative integer, got {self.speech_warmup_steps!r}")
        if self.speech_aux_weight < 0:
            _fail(f"{prefix}.speech_aux_weight", "must be >= 0")
        if self.speech_warmup_lr <= 0:
            _fail(f"{prefix}.speech_warmup_lr", "must be > 0")
        if not isinstance(self.speech_word_balance, bool):
            _fail(f"{prefix}.speech_word_balance", f"must be true or false, got {self.speech_word_balance!r}")
        if self.lr <= 0:
            _fail(f"{prefix}.lr", "must be > 0")
        if self.clip_frames < 1:
            _fail(f"{prefix}.clip_frames", "must be >= 1")
        _unit_interval(prefix, self, "track_drop_prob", "track_fp_prob")


@dataclass
class EchoTrackConfig:
    """The whole model, training and inference configuration."""

    name: str = "custom"
    input: InputConfig = field(default_factory=InputConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    query_encoder: QueryEncoderConfig = field(default_factory=QueryEncoderConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    heads: HeadsConfig = field(default_factory=HeadsConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        self.input.validate()
        self.backbone.validate()
        self.query_encoder.validate()
        self.transformer.validate()
        self.fusion.validate(self.transformer.d_model)
        self.heads.validate()
        self.loss.validate()
        self.tracker.validate()
        self.train.validate()
        speech = self.train.speech_warmup_steps or self.train.speech_aux_weight
        if speech and (self.query_encoder.kind != "hubert" or self.query_encoder.freeze):
            _fail("train.speech_warmup_steps", "the speech warm-up and aux loss train a from-scratch HuBERT: "
                  "they need query_encoder.kind 'hubert' and query_encoder.freeze false (or set both to 0)")
        if self.tracker.keep_threshold > self.tracker.det_threshold:
            _fail("tracker.keep_threshold", "must not exceed tracker.det_threshold")

    # ---- (de)serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self, path: str | Path | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EchoTrackConfig:
        """The config of a dict written by :meth:`to_dict`; retired fields (:data:`RETIRED_FIELDS`) are dropped
        at the value every model had, and refused (``ValueError``) at any other."""
        return cls(**_build_kwargs(cls, _drop_retired(data), prefix=""))

    @classmethod
    def from_json(cls, path: str | Path) -> EchoTrackConfig:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"config file not found: {path}") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"config file {path} is not valid JSON: {exc}") from None
        return cls.from_dict(data)

    def replace(self, **overrides: Any) -> EchoTrackConfig:
        """A copy with dotted overrides, e.g. ``cfg.replace(**{"fusion.kind": "xattn"})``."""
        data = self.to_dict()
        for dotted, value in overrides.items():
            _set_dotted(data, dotted, value)
        return EchoTrackConfig.from_dict(data)


def _drop_retired(data: Any) -> Any:
    """``data`` without the :data:`RETIRED_FIELDS` it holds at their old value; another value raises."""
    if not isinstance(data, dict):
        return data
    data = {key: dict(value) if isinstance(value, dict) else value for key, value in data.items()}
    for dotted, old in RETIRED_FIELDS.items():
        section, name = dotted.split(".")
        fields = data.get(section)
        if not isinstance(fields, dict) or name not in fields:
            continue
        value = fields.pop(name)
        if value != old or isinstance(value, bool) != isinstance(old, bool):
            raise ValueError(f"config field '{dotted}' was removed (every shipped model had {json.dumps(old)}, this "
                             f"config has {json.dumps(value, default=repr)}); this checkpoint needs an older EchoTrack")
    return data


def _build_kwargs(cls: type, data: dict[str, Any], prefix: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ValueError(f"config field '{prefix.rstrip('.') or '<root>'}': expected an object, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            raise ValueError(f"config field '{prefix}{key}': unknown field (known: {sorted(fields)})")
        sub = _SECTIONS.get(key) if cls is EchoTrackConfig else None
        if sub is not None:
            kwargs[key] = sub(**_build_kwargs(sub, value, prefix=f"{key}."))
        elif isinstance(value, list):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return kwargs


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = data
    for part in parts[:-1]:
        if part not in node or not isinstance(node[part], dict):
            raise ValueError(f"config field '{dotted}': unknown section '{part}'")
        node = node[part]
    if parts[-1] not in node:
        raise ValueError(f"config field '{dotted}': unknown field")
    node[parts[-1]] = value


_SECTIONS: dict[str, type] = {
    "input": InputConfig,
    "backbone": BackboneConfig,
    "query_encoder": QueryEncoderConfig,
    "fusion": FusionConfig,
    "transformer": TransformerConfig,
    "heads": HeadsConfig,
    "loss": LossConfig,
    "tracker": TrackerConfig,
    "train": TrainConfig,
}


def load_config(name_or_path: str | Path) -> EchoTrackConfig:
    """A preset by name (``paper``, ``edge``, ``tiny``, ``default``) or a JSON file written by ``to_json``."""
    name = str(name_or_path)
    if name in PRESETS:
        text = resources.files("echotrack").joinpath("presets", f"{name}.json").read_text()
        return EchoTrackConfig.from_dict(json.loads(text))
    path = Path(name)
    if path.suffix == ".json" or path.exists():
        return EchoTrackConfig.from_json(path)
    raise ValueError(f"unknown config {name!r}: expected one of {list(PRESETS)} or a path to a JSON file")
