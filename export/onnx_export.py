"""PyTorch -> ONNX: the four graphs the torch-free engine runs (``echotrack/engine.py``).

The split is the one of ``model.network.echotrack.EchoTrack`` (paper Sec. 3, Fig. 2); each graph has batch 1:

- ``audio_encoder`` (spoken queries, ``query_encoder.kind "hubert"``): HuBERT + projection (Sec. 3.1),
  ``waveform_16k [1, S]`` -> ``audio_features [1, M, d]``, ``audio_padding_mask [1, M]``; ``S`` dynamic.
  Run once per spoken query.
- ``text_encoder`` instead, for a text-mode model (``"text"``, EchoTrack_RMOT, Sec. 5.4): BERT + projection,
  ``token_ids [1, M]`` int64 and ``token_padding_mask [1, M]`` bool -> the same two outputs, one query token
  per text token (``M`` dynamic, at most ``query_encoder.max_text_tokens``). The outputs keep their
  ``audio_*`` names: they are the query tokens the fusion and the decoder take, whatever the modality.
  Only the :class:`~model.query_encoder.ByteTokenizer` is exported (the engine tokenizes with
  ``echotrack.text``); a model with a pretrained Hugging Face tokenizer is refused.
- ``backbone``: ResNet + input projection, flattened: ``image [1, 3, H, W]`` -> ``visual_tokens [1, N, d]``;
  ``H, W`` fixed by ``input.image_height/width``. Run once per frame, whatever the number of queries.
- ``fusion``: Bi-FCFM (Eq. 1-10): ``visual_tokens``, ``audio_features``, ``audio_padding_mask`` ->
  ``fused_visual [1, N, d]``, ``fused_audio [1, M, d]``. Once per (frame, query).
- ``decoder``: deformable encoder, QIM on the carried track queries, deformable decoder and heads
  (class, box, ACTL refer, Eq. 12-13): the fused tokens and the ``T`` track queries (``T`` dynamic,
  0 included) -> the last decoder layer's ``pred_logits [1, Q, C]``, ``pred_boxes_cxcywh [1, Q, 4]``,
  ``refer_logits [1, Q]`` and the decoder state ``hs``, ``query_pos``, ``tgt`` ``[1, Q, d]``, ``Q = T + D``.

Every input and output name is the graph contract's (``echotrack.model_format.GRAPH_IO``).

Exported with the dynamo exporter (``torch.onnx.export(..., dynamo=True)``), opset 18 (17 produced an
invalid ``Split`` in the decoder). One post-processing step: every ``Reshape`` gets ``allowzero=1``.
The exporter computes target shapes such as ``[1, T, nH, dh]`` from PyTorch sizes at run time; with
ONNX's default ``allowzero=0`` a 0 in one (no live tracks) means "copy the input's dimension", not 0,
and the decoder fails for ``T = 0``. ``allowzero=1`` on those is PyTorch's ``view`` semantics; constant
targets (e.g. ``[0, groups, -1]`` of a GroupNorm, where 0 does mean "copy") are left as they are.
"""

from __future__ import annotations

import argparse
import datetime
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import onnx
import torch
from torch import Tensor, nn

from echotrack import text
from echotrack.config import EchoTrackConfig
from echotrack.model_format import GRAPH_IO, query_entry
from export.manifest import build_manifest, file_sha256, write_manifest
from export.quiet import quiet
from model.network.echotrack import EchoTrack, TrackQueries
from model.network.query_encoder import ByteTokenizer

OPSET = 18
# MatMul/Gemm-heavy graphs, quantized dynamically by --int8; the Conv backbone is quantized statically
INT8_GRAPHS = ("audio_encoder", "text_encoder", "fusion", "decoder")
# of those, the graphs that run on every frame: only their products over the visual tokens are quantized
# (export/quantize.py, few_row_products); the query encoders run once per query
PER_FRAME_INT8_GRAPHS = ("fusion", "decoder")
EXAMPLE_SENTENCE = "the red cars turning left"  # example input of the text encoder; any length runs


class AudioEncoderGraph(nn.Module):
    """``waveform_16k [1, S]`` -> ``(audio_features [1, M, d], audio_padding_mask [1, M])``."""

    def __init__(self, model: EchoTrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, waveform_16k: Tensor) -> tuple[Tensor, Tensor]:
        return self.model.encode_query(waveform_16k, None)


class TextEncoderGraph(nn.Module):
    """``token_ids [1, M]``, ``token_padding_mask [1, M]`` -> ``(audio_features [1, M, d],
    audio_padding_mask [1, M])`` (the query tokens of a written query)."""

    def __init__(self, model: EchoTrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, token_ids: Tensor, token_padding_mask: Tensor) -> tuple[Tensor, Tensor]:
        return self.model.encode_query(token_ids, token_padding_mask)


class BackboneGraph(nn.Module):
    """``image [1, 3, H, W]`` (normalised) -> ``visual_tokens [1, N, d]`` (levels flattened, concatenated)."""

    def __init__(self, model: EchoTrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: Tensor) -> Tensor:
        visual_tokens, _ = self.model.flatten_frame(self.model.encode_frame(image))
        return visual_tokens


class FusionGraph(nn.Module):
    """Bi-FCFM, Eq. 1-10: ``[1, N, d]``, ``[1, M, d]``, ``[1, M]`` -> ``[1, N, d]``, ``[1, M, d]``."""

    def __init__(self, model: EchoTrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, visual_tokens: Tensor, audio_features: Tensor,
                audio_padding_mask: Tensor) -> tuple[Tensor, Tensor]:
        return self.model.fuse(visual_tokens, audio_features, audio_padding_mask)


class DecoderGraph(nn.Module):
    """``EchoTrack.decode`` with plain tensors in and out; the level sizes are fixed at export.

    Inputs: ``fused_visual [1, N, d]``, ``fused_audio [1, M, d]``, ``audio_padding_mask [1, M]`` and the
    track queries ``track_hs``, ``track_query_pos``, ``track_tgt`` ``[1, T, d]``,
    ``track_boxes_cxcywh [1, T, 4]``. Outputs: the last layer's ``pred_logits [1, Q, C]``,
    ``pred_boxes_cxcywh [1, Q, 4]``, ``refer_logits [1, Q]``, then ``hs``, ``query_pos``, ``tgt`` ``[1, Q, d]``.
    """

    def __init__(self, model: EchoTrack, spatial_shapes: list[tuple[int, int]]) -> None:
        super().__init__()
        self.model = model
        self.spatial_shapes = spatial_shapes

    def forward(self, fused_visual: Tensor, fused_audio: Tensor, audio_padding_mask: Tensor,
                track_hs: Tensor, track_query_pos: Tensor, track_tgt: Tensor,
                track_boxes_cxcywh: Tensor) -> tuple[Tensor, ...]:
        tracks = TrackQueries(track_hs, track_query_pos, track_tgt, track_boxes_cxcywh)
        out = self.model.decode(fused_visual, fused_audio, audio_padding_mask, tracks, self.spatial_shapes)
        return out.pred_logits[-1], out.pred_boxes[-1], out.refer_logits[-1], out.hs, out.query_pos, out.tgt


@dataclass
class GraphSpec:
    """One graph to export: the module, example inputs, I/O names and the dynamic axes per input."""

    name: str
    module: nn.Module
    example_inputs: tuple[Tensor, ...]
    input_names: list[str]
    output_names: list[str]
    dynamic_axes: list[dict[int, str]]  # per input: axis -> symbolic name

    @property
    def file(self) -> str:
        return f"{self.name}.onnx"


def contract_spec(name: str, module: nn.Module, example_inputs: tuple[Tensor, ...],
                  dynamic_axes: list[dict[int, str]]) -> GraphSpec:
    """The :class:`GraphSpec` of graph ``name`` with the contract's input and output names
    (``echotrack.model_format.GRAPH_IO``)."""
    io = GRAPH_IO[name]
    return GraphSpec(name, module, example_inputs, list(io.inputs), list(io.outputs), dynamic_axes)


def query_spec(model: EchoTrack, cfg: EchoTrackConfig) -> dict[str, Any]:
    """The manifest's ``"query"`` entry for ``model`` (``echotrack.model_format.query_entry``).

    Raises ``ValueError`` for a text-mode model whose tokenizer is not the :class:`ByteTokenizer` (the
    engine has no other one: a Hugging Face tokenizer from ``query_encoder.pretrained_path``).
    """
    kind = cfg.query_encoder.kind
    if kind == "hubert":
        return query_entry(kind)
    tokenizer = getattr(model.query_encoder, "tokenizer", None)
    if not isinstance(tokenizer, ByteTokenizer):
        raise ValueError(f"export of a text-mode model needs the built-in ByteTokenizer, but the model uses "
                         f"{type(tokenizer).__name__} (the tokenizer files in query_encoder.pretrained_path "
                         f"{cfg.query_encoder.pretrained_path!r}); the engine can only tokenize bytes: train "
                         "with a pretrained_path that has no tokenizer files, or without pretrained_path")
    return query_entry(kind, {"kind": text.TOKENIZER_KIND, "max_tokens": model.query_encoder.max_tokens})


def _query_graph(model: EchoTrack, cfg: EchoTrackConfig, generator: torch.Generator) -> GraphSpec:
    """The query encoder's graph with its example input: 1 s of noise, or :data:`EXAMPLE_SENTENCE`."""
    if cfg.query_encoder.kind == "hubert":
        waveform = 0.1 * torch.randn(1, cfg.input.sample_rate_hz, generator=generator)  # 1 s: [1, S]
        return contract_spec("audio_encoder", AudioEncoderGraph(model), (waveform,), [{1: "S"}])
    token_ids, token_padding_mask = model.query_encoder.tokenize([EXAMPLE_SENTENCE])  # [1, M], [1, M]
    return contract_spec("text_encoder", TextEncoderGraph(model), (token_ids, token_padding_mask), [{1: "M"}, {1: "M"}])


def graph_specs(model: EchoTrack, cfg: EchoTrackConfig, example_tracks: int = 3) -> list[GraphSpec]:
    """The four graphs of ``model`` with example inputs at the config's sizes (``example_tracks`` rows of
    track queries for the decoder; any ``T >= 0`` runs). The first is the query encoder's:
    ``audio_encoder`` or, for a text-mode model, ``text_encoder`` (``ValueError`` unless its tokenizer is
    the ByteTokenizer, see :func:`query_spec`)."""
    query_spec(model, cfg)
    model = model.eval()
    d = cfg.transformer.d_model
    height, width = cfg.input.image_height, cfg.input.image_width
    generator = torch.Generator().manual_seed(0)
    query = _query_graph(model, cfg, generator)
    image = torch.randn(1, 3, height, width, generator=generator)
    with torch.no_grad():
        visual, spatial_shapes = model.flatten_frame(model.encode_frame(image))  # [1, N, d]
        audio, audio_mask = model.encode_query(*query.example_inputs)  # [1, M, d], [1, M]
    tracks = [torch.randn(1, example_tracks, d, generator=generator) for _ in range(3)]
    boxes = torch.rand(1, example_tracks, 4, generator=generator)
    audio_axes = {1: "M"}
    track_axes = {1: "T"}
    return [
        query,
        contract_spec("backbone", BackboneGraph(model), (image,), [{}]),
        contract_spec("fusion", FusionGraph(model), (visual, audio, audio_mask), [{}, audio_axes, audio_axes]),
        contract_spec("decoder", DecoderGraph(model, spatial_shapes), (visual, audio, audio_mask, *tracks, boxes),
                  [{}, audio_axes, audio_axes, track_axes, track_axes, track_axes, track_axes]),
    ]


# What the dynamo exporter prints on every export of these graphs, all of it harmless: onnxscript's optimizer
# skipping a multi-output Split, onnx_ir defaulting an empty attribute to INTS, torch's registry missing
# torchvision's ops, and torch's own deprecation of LeafSpec inside torch.export.
EXPORTER_LOGGERS = ("onnxscript.optimizer._constant_folding", "onnx_ir._convenience",
                    "torch.onnx._internal.exporter._registration")
EXPORTER_WARNINGS = (r"`isinstance\(treespec, LeafSpec\)` is deprecated",)


def export_graph(spec: GraphSpec, path: str | Path) -> Path:
    """Export one graph to ``path`` (weights inside the file), fix ``Reshape`` for empty dimensions and
    check it with ``onnx.checker.check_model(full_check=True)``."""
    path = Path(path)
    dynamic_shapes = tuple({axis: torch.export.Dim.DYNAMIC for axis in axes} or None
                           for axes in spec.dynamic_axes)
    with torch.no_grad(), quiet(EXPORTER_LOGGERS, EXPORTER_WARNINGS):
        program = torch.onnx.export(
            spec.module.eval(), spec.example_inputs, dynamo=True, opset_version=OPSET,
            input_names=spec.input_names, output_names=spec.output_names,
            dynamic_shapes=dynamic_shapes, external_data=False, verbose=False, report=False,
        )
    graph = program.model_proto
    _allow_zero_reshapes(graph)
    _name_dynamic_axes(graph, spec)
    onnx.save(graph, str(path))
    onnx.checker.check_model(str(path), full_check=True)
    return path


def _allow_zero_reshapes(graph: onnx.ModelProto) -> None:
    """``allowzero=1`` on every ``Reshape`` whose target shape is computed at run time (from PyTorch
    sizes, where 0 means 0; see the module doc). Constant targets keep ONNX's meaning."""
    constants = {init.name: onnx.numpy_helper.to_array(init) for init in graph.graph.initializer}
    for node in graph.graph.node:
        if node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    constants[node.output[0]] = onnx.numpy_helper.to_array(attr.t)
    for node in graph.graph.node:
        if node.op_type != "Reshape":
            continue
        if node.input[1] in constants:
            continue  # a constant target was written in ONNX's convention (0 = copy), keep it
        attrs = [a for a in node.attribute if a.name == "allowzero"]
        if attrs:
            attrs[0].i = 1
        else:
            node.attribute.append(onnx.helper.make_attribute("allowzero", 1))


def _name_dynamic_axes(graph: onnx.ModelProto, spec: GraphSpec) -> None:
    """Rename the exporter's symbols (``s24``, ``s2 + 8``) to the spec's names (``M``, ``T + 8``)."""
    renames: dict[str, str] = {}
    for value, axes in zip(graph.graph.input, spec.dynamic_axes):
        dims = value.type.tensor_type.shape.dim
        for axis, name in axes.items():
            if dims[axis].dim_param:
                renames[dims[axis].dim_param] = name
    if not renames:
        return
    import re

    pattern = re.compile(r"\b(" + "|".join(re.escape(s) for s in sorted(renames, key=len, reverse=True)) + r")\b")
    for value in [*graph.graph.input, *graph.graph.output, *graph.graph.value_info]:
        for dim in value.type.tensor_type.shape.dim:
            if dim.dim_param:
                dim.dim_param = pattern.sub(lambda m: renames[m.group(1)], dim.dim_param)


def export_model(model: EchoTrack, cfg: EchoTrackConfig, out_dir: str | Path,
                 source_checkpoint: str | Path | None = None, int8: bool = False,
                 calibration: str | Path | None = None) -> Path:
    """Export the four graphs and ``manifest.json`` into ``out_dir``; returns the manifest's path.

    ``source_checkpoint``: the ``model.pt`` the weights came from (its sha256 goes into the manifest).
    ``int8``: dynamic int8 quantization (MatMul / Gemm weights) of the audio (or text) encoder, fusion and
    decoder graphs (``export.quantize``; in fusion and decoder only the products over the visual tokens);
    the backbone is quantized statically, its ranges calibrated on ``calibration`` (a dataset root or a clip;
    default: rendered Echo-Synth scenes; ``export.quantize.calibration_images``).
    """
    query = query_spec(model, cfg)  # refuses an unexportable tokenizer before any graph is written
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    int8_backbone: dict[str, Any] | None = None
    with tempfile.TemporaryDirectory(prefix="echotrack-export-") as tmp:
        for spec in graph_specs(model, cfg):
            target = out_dir / spec.file
            if int8 and spec.name in INT8_GRAPHS:
                from export.quantize import quantize_graph

                fp32 = export_graph(spec, Path(tmp) / spec.file)
                quantize_graph(fp32, target, few_rows=spec.name in PER_FRAME_INT8_GRAPHS)
            elif int8 and spec.name == "backbone":
                from export.quantize import calibration_feeds, quantize_backbone

                feeds, source = calibration_feeds((cfg.input.image_height, cfg.input.image_width),
                                                  cfg.input.pixel_mean, cfg.input.pixel_std, calibration)
                quantize_backbone(export_graph(spec, Path(tmp) / spec.file), target, feeds)
                int8_backbone = {"static": True, "calibration_frames": len(feeds), "calibration": source,
                                 "calibration_method": "percentile"}
            else:
                export_graph(spec, target)
            files[spec.name] = target
    checkpoint = None
    if source_checkpoint is not None:
        source_checkpoint = Path(source_checkpoint)
        checkpoint = {"path": _portable_path(source_checkpoint, out_dir), "sha256": file_sha256(source_checkpoint)}
    extra = {} if int8_backbone is None else {"int8_backbone": int8_backbone}
    manifest = build_manifest(cfg, files, opset=OPSET, query=query, source_checkpoint=checkpoint, int8=int8, **extra,
                              exported_at=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                              exporter={"torch": torch.__version__, "onnx": onnx.__version__})
    return write_manifest(manifest, out_dir)


def _portable_path(path: Path, out_dir: Path) -> str:
    """``path`` relative to ``out_dir`` when that is short (the bundled model: ``model.pt``), else absolute."""
    try:
        relative = os.path.relpath(path.resolve(), out_dir.resolve())
    except ValueError:  # another drive
        return str(path.resolve())
    return relative if not relative.startswith(os.pardir * 3) else str(path.resolve())


def export_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """``echotrack export``: load the weights (or build an untrained ``--config``), export, print sizes."""
    import json

    if args.config is not None:
        from echotrack.config import load_config
        from model.network.echotrack import build_echotrack

        cfg = load_config(args.config)
        torch.manual_seed(cfg.train.seed)
        model, checkpoint = build_echotrack(cfg).eval(), None
    else:
        from echotrack.models import resolve_weights
        from model.training.train import load_trained, weights_file

        weights = resolve_weights(args.weights)
        model, cfg = load_trained(weights)
        checkpoint = weights_file(weights)
    hota_data = getattr(args, "hota_cost", None)
    if hota_data is not None:
        if not args.int8:
            raise SystemExit("--hota-cost measures what --int8 costs: add --int8")
        from model.data.datasets import list_sequences

        if not list_sequences(hota_data, args.hota_split):  # a wrong path fails here, before the export
            raise SystemExit(f"--hota-cost: no sequences in split {args.hota_split!r} of {hota_data}")
    calibration = getattr(args, "calibration", None)
    if calibration is not None and not args.int8:
        raise SystemExit("--calibration sets the int8 backbone's ranges: add --int8")
    manifest_path = export_model(model, cfg, args.out, source_checkpoint=checkpoint, int8=args.int8,
                                 calibration=calibration)
    manifest = json.loads(manifest_path.read_text())
    if hota_data is not None:
        from export.quantize import hota_cost

        with tempfile.TemporaryDirectory(prefix="echotrack-fp32-") as fp32_dir:
            print("exporting the fp32 graphs to compare with ...")
            export_model(model, cfg, fp32_dir, source_checkpoint=checkpoint)
            cost = hota_cost(fp32_dir, manifest_path.parent, hota_data, args.hota_split,
                             Path(args.out) / "hota-cost", threads=args.threads)
        manifest["int8_hota"] = cost
        write_manifest(manifest, manifest_path.parent)
        low, high = cost["cost_ci95"]
        print(f"int8 HOTA {cost['int8']:.2f} against fp32 {cost['fp32']:.2f} on {cost['num_sequences']} sequences "
              f"of {hota_data} ({args.hota_split}): cost {cost['cost']:+.2f} (95 % interval {low:+.2f} to "
              f"{high:+.2f}); in manifest.json as int8_hota, predictions in {cost['out']}")
    sizes = {name: (manifest_path.parent / g["file"]).stat().st_size for name, g in manifest["graphs"].items()}
    for name, size in sizes.items():
        print(f"{manifest['graphs'][name]['file']:<20} {size / 2**20:8.2f} MiB")
    print(f"{'total':<20} {sum(sizes.values()) / 2**20:8.2f} MiB{'  (int8)' if args.int8 else ''}")
    print(f"manifest written to {manifest_path}")
    return manifest
