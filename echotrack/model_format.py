"""The exported-model format shared by its writer (``export/``) and its reader (``echotrack/engine.py``).
Torch-free: the service imports it.

It owns the graph contract: the four graphs of a model (:func:`graph_names`) and, in :data:`GRAPH_IO`, the
names of every graph's inputs and outputs in their order; neither side spells a name itself.

The manifest's ``"query"`` entry says how a referring query enters the model::

    {"kind": "hubert", "graph": "audio_encoder", "tokenizer": null}                         # spoken
    {"kind": "text", "graph": "text_encoder", "tokenizer": {"kind": "byte", "max_tokens": N}}  # written

``kind`` is the config's ``query_encoder.kind``. A manifest written before the entry existed describes a
spoken-query model (:func:`manifest_query` fills it in).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MANIFEST = "manifest.json"
FORMAT_VERSION = 1
QUERY_GRAPHS = {"hubert": "audio_encoder", "text": "text_encoder"}  # query_encoder.kind -> its graph
FRAME_GRAPHS = ("backbone", "fusion", "decoder")  # every model has these

# ---- the graph contract: every input and output name, in the graphs' order ----------------------------------
# export/onnx_export.py names the graphs' inputs and outputs from these, echotrack/engine.py feeds and checks
# them by these; the bundled model's graphs carry exactly these names.
WAVEFORM = "waveform_16k"  # [1, S] float32, 16 kHz mono in [-1, 1]
TOKEN_IDS = "token_ids"  # [1, M] int64, the byte tokens of a written query
TOKEN_PADDING_MASK = "token_padding_mask"  # [1, M] bool, True at padding
# The query tokens [1, M, d] and their padding mask [1, M]; "audio" also for a written query: they are what
# fusion and decoder take, whatever the modality.
AUDIO_FEATURES = "audio_features"
AUDIO_PADDING_MASK = "audio_padding_mask"
IMAGE = "image"  # [1, 3, H, W] float32, the normalised frame
VISUAL_TOKENS = "visual_tokens"  # [1, N, d], the backbone's levels flattened and concatenated
FUSED_VISUAL = "fused_visual"  # F'_v [1, N, d] (Eq. 10)
FUSED_AUDIO = "fused_audio"  # F'_a [1, M, d] (Eq. 10)
# The T track queries carried from the previous frame, [1, T, d] x 3 and [1, T, 4] (T >= 0)
TRACK_HS = "track_hs"
TRACK_QUERY_POS = "track_query_pos"
TRACK_TGT = "track_tgt"
TRACK_BOXES = "track_boxes_cxcywh"
# The decoder's outputs for its Q = T + D queries: the last layer's heads, then the decoder state
PRED_LOGITS = "pred_logits"  # [1, Q, C]
PRED_BOXES = "pred_boxes_cxcywh"  # [1, Q, 4]
REFER_LOGITS = "refer_logits"  # [1, Q]
HS = "hs"  # [1, Q, d]
QUERY_POS = "query_pos"  # [1, Q, d]
TGT = "tgt"  # [1, Q, d]

QUERY_OUTPUTS = (AUDIO_FEATURES, AUDIO_PADDING_MASK)
TRACK_INPUTS = (TRACK_HS, TRACK_QUERY_POS, TRACK_TGT, TRACK_BOXES)
DECODER_INPUTS = (FUSED_VISUAL, FUSED_AUDIO, AUDIO_PADDING_MASK, *TRACK_INPUTS)
DECODER_OUTPUTS = (PRED_LOGITS, PRED_BOXES, REFER_LOGITS, HS, QUERY_POS, TGT)
# Which decoder output becomes which track input of the next frame (its rows that the lifecycle keeps)
CARRIED = {TRACK_HS: HS, TRACK_QUERY_POS: QUERY_POS, TRACK_TGT: TGT, TRACK_BOXES: PRED_BOXES}


@dataclass(frozen=True)
class GraphIO:
    """The input and the output names of one graph, in order."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]


GRAPH_IO = {
    "audio_encoder": GraphIO((WAVEFORM,), QUERY_OUTPUTS),
    "text_encoder": GraphIO((TOKEN_IDS, TOKEN_PADDING_MASK), QUERY_OUTPUTS),
    "backbone": GraphIO((IMAGE,), (VISUAL_TOKENS,)),
    "fusion": GraphIO((VISUAL_TOKENS, *QUERY_OUTPUTS), (FUSED_VISUAL, FUSED_AUDIO)),
    "decoder": GraphIO(DECODER_INPUTS, DECODER_OUTPUTS),
}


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
