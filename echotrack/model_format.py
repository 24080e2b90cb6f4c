"""The exported-model format shared by its writer (``export/``) and its reader (``echotrack/engine.py``).
Torch-free: the service imports it.

The manifest's ``"query"`` entry says how a referring query enters the model::

    {"kind": "hubert", "graph": "audio_encoder", "tokenizer": null}                         # spoken
    {"kind": "text", "graph": "text_encoder", "tokenizer": {"kind": "byte", "max_tokens": N}}  # written

``kind`` is the config's ``query_encoder.kind``. A manifest written before the entry existed describes a
spoken-query model (:func:`manifest_query` fills it in).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

MANIFEST = "manifest.json"
FORMAT_VERSION = 1
QUERY_GRAPHS = {"hubert": "audio_encoder", "text": "text_encoder"}  # query_encoder.kind -> its graph
FRAME_GRAPHS = ("backbone", "fusion", "decoder")  # every model has these
DECODER_INPUTS = ("fused_visual", "fused_audio", "audio_padding_mask", "track_hs", "track_query_pos", "track_tgt",
                  "track_boxes_cxcywh")
BACKBONE_OUTPUTS = ("visual_tokens",)
FINE_MAP = "fine_map"  # the stride-4 map [1, d, H/4, W/4] of a transformer.fine_level model: backbone -> decoder


def backbone_output_names(fine_level: bool) -> list[str]:
    """The backbone graph's outputs; a ``transformer.fine_level`` model also gives its stride-4 map."""
    return [*BACKBONE_OUTPUTS, *((FINE_MAP,) if fine_level else ())]


def decoder_input_names(needs_image: bool, fine_level: bool = False) -> list[str]:
    """The decoder graph's inputs; a ``transformer.fine_level`` model also takes the backbone's stride-4
    ``fine_map``, and a model whose refer head samples the frame's pixels (``heads.refer_box_source =
    "image"``, ``HeadsConfig.needs_image``) the normalised ``image`` last."""
    return [*DECODER_INPUTS, *((FINE_MAP,) if fine_level else ()), *(("image",) if needs_image else ())]


def graph_names(query_kind: str) -> tuple[str, ...]:
    """The four graphs of a model whose queries are of ``query_kind`` (``"hubert"`` or ``"text"``)."""
    if query_kind not in QUERY_GRAPHS:
        raise ValueError(f"query kind must be one of {list(QUERY_GRAPHS)}, got {query_kind!r}")
    return (QUERY_GRAPHS[query_kind], *FRAME_GRAPHS)


def query_entry(query_kind: str, tokenizer: dict[str, Any] | None = None) -> dict[str, Any]:
    """The manifest's ``"query"`` entry (see the module docstring)."""
    if (query_kind == "text") != (tokenizer is not None):
        raise ValueError(f"a {query_kind!r} query entry takes {'a' if query_kind == 'text' else 'no'} tokenizer")
    return {"kind": query_kind, "graph": graph_names(query_kind)[0], "tokenizer": tokenizer}


def manifest_query(manifest: dict[str, Any]) -> dict[str, Any]:
    """The manifest's ``"query"`` entry; a manifest without one describes a spoken-query model."""
    return manifest.get("query") or query_entry("hubert")


def file_sha256(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()
