"""``manifest.json``: what an exported model directory holds and how to run it (issue 4, "Export").

Written by ``export.onnx_export.export_model``, read (and its hashes verified) by ``echotrack.engine``::

    {"format_version": 1,
     "config": EchoTrackConfig.to_dict(),
     "opset": 18,
     "query": {"kind": "hubert" | "text", "graph": "audio_encoder" | "text_encoder",
               "tokenizer": null | {"kind": "byte", "max_tokens": N}},
     "graphs": {"audio_encoder" (spoken) | "text_encoder" (written) | "backbone" | "fusion" | "decoder":
                {"file", "sha256", "inputs": [{"name", "shape", "dtype"}], "outputs": [...]}},
     "preprocessing": {"image_hw", "pixel_mean", "pixel_std", "sample_rate_hz"},
     "thresholds": TrackerConfig fields,
     "source_checkpoint": {"path", "sha256"} | null,
     "int8": bool, "exported_at": ISO time, "exporter": {"torch", "onnx"},
     "int8_hota": {"data", "split", "fp32", "int8", "cost", "cost_ci95", ...}  (only with --int8 --hota-cost)}

A shape lists ints and symbolic names (``"M"``, ``"T"``, ``"T + 8"``), as the ONNX graph declares them.
``query`` is ``echotrack.model_format.query_entry`` (documented there).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import onnx

from echotrack.config import EchoTrackConfig
from echotrack.model_format import FORMAT_VERSION, MANIFEST, file_sha256, graph_names


def _value_info(value: onnx.ValueInfoProto) -> dict[str, Any]:
    tensor = value.type.tensor_type
    shape = [dim.dim_param if dim.dim_param else int(dim.dim_value) for dim in tensor.shape.dim]
    dtype = onnx.helper.tensor_dtype_to_np_dtype(tensor.elem_type).name  # "float32", "bool", ...
    return {"name": value.name, "shape": shape, "dtype": dtype}


def graph_io(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """Inputs and outputs of an ONNX file: ``{"inputs": [{name, shape, dtype}], "outputs": [...]}``."""
    graph = onnx.load(str(path), load_external_data=False).graph
    initializers = {init.name for init in graph.initializer}
    return {"inputs": [_value_info(v) for v in graph.input if v.name not in initializers],
            "outputs": [_value_info(v) for v in graph.output]}


def build_manifest(cfg: EchoTrackConfig, files: dict[str, Path], opset: int, query: dict[str, Any],
                   source_checkpoint: dict[str, str] | None, int8: bool, **extra: Any) -> dict[str, Any]:
    """The manifest for graph ``files`` (name -> path, all in one directory) exported from ``cfg``;
    ``query`` from ``echotrack.model_format.query_entry``."""
    if query["kind"] != cfg.query_encoder.kind or set(files) != set(graph_names(query["kind"])):
        raise ValueError(f"query entry {query} and graphs {sorted(files)} do not match "
                         f"query_encoder.kind {cfg.query_encoder.kind!r}")
    graphs = {name: {"file": path.name, "sha256": file_sha256(path), **graph_io(path)}
              for name, path in files.items()}
    i = cfg.input
    return {
        "format_version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "opset": opset,
        "query": query,
        "graphs": graphs,
        "preprocessing": {"image_hw": [i.image_height, i.image_width], "pixel_mean": list(i.pixel_mean),
                          "pixel_std": list(i.pixel_std), "sample_rate_hz": i.sample_rate_hz},
        "thresholds": cfg.to_dict()["tracker"],
        "source_checkpoint": source_checkpoint,
        "int8": bool(int8),
        **extra,
    }


def write_manifest(manifest: dict[str, Any], out_dir: str | Path) -> Path:
    path = Path(out_dir) / MANIFEST
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path
