"""The torch-free streaming engine: an exported model directory run with ONNX Runtime (issue 4, "Engine").

Per query the query encoder runs once, cached by the caller as an :class:`EncodedQuery`: the
``audio_encoder`` graph for a spoken query (:meth:`Engine.encode_query`), or, for a model trained in
text mode (manifest ``query.kind == "text"``), the ``text_encoder`` graph on the sentence's byte tokens
(:meth:`Engine.encode_text`, tokenized by ``echotrack.text`` as in PyTorch). Per frame a
:class:`StreamSession` preprocesses the frame (``echotrack.preprocess.preprocess_rgb``), runs the
``backbone`` once, then ``fusion`` (Bi-FCFM, Eq. 1-10) and ``decoder`` (deformable encoder, QIM, decoder,
heads, Eq. 12-13) once per active query, and each query's ``echotrack.tracking.TrackLifecycle`` -- the
class the PyTorch evaluation runs -- decides the tracks. The state between frames is four small arrays
per query (``hs``, ``query_pos``, ``tgt`` ``[1, T, d]`` and ``boxes_cxcywh [1, T, 4]``), the rows
``keep_query_idx`` of the last outputs.

Pipelined streams. Only ``decoder`` and the lifecycle need the previous frame's tracks; ``preprocess``,
``backbone`` and ``fusion`` need only the frame and the queries. :meth:`StreamSession.run` therefore encodes
frame ``t + 1`` on a worker thread while frame ``t`` is tracked on the caller's, with the same results as
:meth:`StreamSession.step` frame for frame: more frames per second on two cores (each stage with its own
``threads``), a longer latency per frame (``echotrack bench``'s ``-pipelined`` backends measure both).
``echotrack eval --backend onnx`` runs this way from two cores on.

Threads and memory. Each ONNX Runtime session gets ``intra_op_num_threads=threads``, one inter-op
thread and sequential execution, so a stream never uses more than ``threads`` cores. ``Engine`` is
shared by streams on several threads (``InferenceSession.run`` is thread-safe; all per-stream state is
in the ``StreamSession``, used by one thread at a time). Intra-op threads spin while a run lasts,
between its operators, and stop when it returns (``session.force_spinning_stop = 1``): the four sessions
run one after another on the same cores, and threads of one that kept spinning after its run would steal
the cores from the next, while waking sleeping threads for each of the decoder's hundreds of small
operators costs a few per cent of the frame. With several streams at once spinning threads fight over the
cores, so the server does not spin unless ``ECHOTRACK_SPIN=1`` (``Engine(spin=...)``).
The CPU memory arena, which keeps the largest buffers it ever served, is kept for the per-frame graphs
(backbone: fixed shapes; fusion and decoder: ``M`` bounded by ``input.max_audio_s`` or
``query_encoder.max_text_tokens``, and ``T`` by ``tracker.max_tracks``, so the arena is bounded too)
and disabled for the audio and text encoders, which run once per query.

Every graph input and output name comes from ``echotrack.model_format`` (the graph contract).

This module imports no torch (ARCHITECTURE.md, invariant 1): numpy, onnxruntime and ``echotrack`` only.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from echotrack import text
from echotrack.audio import AudioError, check_duration
from echotrack.config import EchoTrackConfig
from echotrack.model_format import (
    AUDIO_FEATURES,
    AUDIO_PADDING_MASK,
    CARRIED,
    DECODER_OUTPUTS,
    FORMAT_VERSION,
    FRAME_GRAPHS,
    FUSED_AUDIO,
    FUSED_VISUAL,
    GRAPH_IO,
    IMAGE,
    MANIFEST,
    PRED_BOXES,
    PRED_LOGITS,
    QUERY_GRAPHS,
    REFER_LOGITS,
    TOKEN_IDS,
    TOKEN_PADDING_MASK,
    TRACK_BOXES,
    TRACK_INPUTS,
    VISUAL_TOKENS,
    WAVEFORM,
    file_sha256,
    graph_names,
    manifest_query,
)
from echotrack.preprocess import preprocess_rgb
from echotrack.tracking import ReferredTrack, TrackLifecycle

STATIC_SHAPE_GRAPHS = FRAME_GRAPHS  # keep the memory arena (see the module docstring)
STAGES = ("preprocess", "backbone", "fusion", "decoder", "lifecycle")


class EngineError(ValueError):
    """A model directory or an input the engine cannot use; the message names it."""


class QueryError(EngineError):
    """A query the engine cannot encode (:meth:`Engine.encode_query`, :meth:`Engine.encode_text`); ``code``
    names the problem for the service's error responses."""

    code = "query_invalid"


@dataclass
class EncodedQuery:
    """A query after the audio (or text) encoder: encode once, reuse on every frame and stream."""

    features: np.ndarray  # [1, M, d] float32
    padding_mask: np.ndarray  # [1, M] bool, True at padded frames / tokens
    duration_s: float | None  # seconds of a spoken query; None for a written one


@dataclass
class FrameResult:
    """One frame of one stream: the referred tracks per query key and the time per stage."""

    frame_index: int
    results: dict[str, list[ReferredTrack]]
    timings_ms: dict[str, float]  # preprocess, backbone, fusion, decoder, lifecycle (summed over queries)


def read_manifest(model_dir: str | Path, verify: bool = True) -> dict[str, Any]:
    """``<model_dir>/manifest.json``, checked: format version, the query entry, the four graphs of its
    query kind, and (``verify``) each file's sha256. Raises ``FileNotFoundError`` for a missing directory /
    file, ``EngineError`` otherwise."""
    model_dir = Path(model_dir)
    path = model_dir / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"no exported model in {model_dir}: {MANIFEST} not found "
                                "(create one with `echotrack export --out DIR`)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise EngineError(f"{path} is not valid JSON: {exc}") from None
    if manifest.get("format_version") != FORMAT_VERSION:
        raise EngineError(f"{path}: format_version {manifest.get('format_version')!r} is not supported "
                          f"(expected {FORMAT_VERSION})")
    names = _query_graphs(manifest_query(manifest), path)
    graphs = manifest.get("graphs", {})
    missing = [name for name in names if name not in graphs]
    if missing:
        raise EngineError(f"{path}: graphs {missing} missing (expected {list(names)})")
    for name in names:
        file = model_dir / graphs[name]["file"]
        if not file.is_file():
            raise FileNotFoundError(f"graph file {file} listed in {path} not found")
        if verify and file_sha256(file) != graphs[name]["sha256"]:
            raise EngineError(f"graph file {file} does not match the sha256 in {path} "
                              "(modified or corrupted; re-export the model)")
    return manifest


def _query_graphs(query: Any, path: Path) -> tuple[str, ...]:
    """The graphs a manifest's ``query`` entry needs; ``EngineError`` for an unknown kind or tokenizer."""
    if not isinstance(query, dict) or query.get("kind") not in QUERY_GRAPHS:
        raise EngineError(f"{path}: query {query!r} is not supported (expected kind one of {list(QUERY_GRAPHS)})")
    tokenizer = query.get("tokenizer")
    if query["kind"] == "text" and not (isinstance(tokenizer, dict) and tokenizer.get("kind") == text.TOKENIZER_KIND
                                        and isinstance(tokenizer.get("max_tokens"), int)
                                        and tokenizer["max_tokens"] >= 2):
        raise EngineError(f"{path}: query tokenizer {tokenizer!r} is not supported (expected "
                          f"{{'kind': {text.TOKENIZER_KIND!r}, 'max_tokens': N >= 2}})")
    return graph_names(query["kind"])


def session_options(threads: int, graph: str, spin: bool = True) -> ort.SessionOptions:
    """The ONNX Runtime options the engine runs graph ``graph`` with (``research/profile_graph.py`` too).

    ``spin=False`` keeps idle threads asleep even within a run: slower for one stream, but better when many
    streams run at once on few cores (their spinning threads then compete with each other's work).
    """
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.enable_cpu_mem_arena = graph in STATIC_SHAPE_GRAPHS
    # Spin-wait between a run's operators (waking sleeping threads for each small op is slow), but stop
    # when the run returns: the four sessions run one after another on the same cores, and threads still
    # spinning after their run would steal the cores from the next session.
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    options.add_session_config_entry("session.force_spinning_stop", "1")
    return options


# ONNX Runtime graph rewrites the engine turns off because they make its graphs slower on CPU. Fusing each
# residual Add into the LayerNormalization after it (SkipLayerNormalization) made the bundle's decoder
# graph slower in every alternating round, idle or under load, with outputs within 1.1e-5; each fused node
# runs over all of the encoder's tokens.
# `python research/profile_graph.py --graph decoder --optimizers-off ""` measures it again with ORT's defaults.
DISABLED_OPTIMIZERS = ("SkipLayerNormFusion",)


def create_session(path: str | Path, threads: int, graph: str, spin: bool = True,
                   options: ort.SessionOptions | None = None,
                   disabled_optimizers: tuple[str, ...] = DISABLED_OPTIMIZERS) -> ort.InferenceSession:
    """An ONNX Runtime CPU session for graph file ``path`` as the engine runs it: ``session_options``
    (or ``options``) and the graph rewrites of ``DISABLED_OPTIMIZERS`` off."""
    options = options if options is not None else session_options(threads, graph, spin)
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"],
                                disabled_optimizers=list(disabled_optimizers))


class Engine:
    """The ONNX Runtime sessions of one exported model, shared by all streams.

    Args:
        model_dir: a directory written by ``echotrack export``.
        threads: intra-op threads of each session (the cores one stream uses).
        verify: check the sha256 of every graph file against the manifest before loading.
        spin: let intra-op threads spin between a run's operators (``session_options``): True for one
            stream at a time (the benchmark, ``demo``, ``eval``); the server passes its ``spin`` setting,
            False by default, since concurrent streams' spinning threads compete for the cores.

    ``query_kind`` is ``"hubert"`` (spoken queries: :meth:`encode_query`) or ``"text"`` (written queries:
    :meth:`encode_text`), from the manifest; the other method raises ``EngineError``.
    """

    def __init__(self, model_dir: str | Path, threads: int = 2, verify: bool = True, spin: bool = True) -> None:
        if not isinstance(threads, int) or threads < 1:
            raise EngineError(f"threads must be a positive integer, got {threads!r}")
        self.model_dir = Path(model_dir)
        self.manifest = read_manifest(self.model_dir, verify=verify)
        try:
            self.config = EchoTrackConfig.from_dict(self.manifest["config"])
        except (KeyError, ValueError, TypeError) as exc:
            raise EngineError(f"{self.model_dir / MANIFEST}: bad config: {exc}") from None
        self.threads = threads
        self.spin = spin
        query = manifest_query(self.manifest)
        self.query_kind: str = query["kind"]  # "hubert" or "text"
        self.tokenizer: dict[str, Any] | None = query.get("tokenizer")  # {"kind": "byte", "max_tokens": N}
        if self.query_kind != self.config.query_encoder.kind:
            raise EngineError(f"{self.model_dir / MANIFEST}: query kind {self.query_kind!r} differs from the "
                              f"config's query_encoder.kind {self.config.query_encoder.kind!r}")
        self.sessions = {name: self._session(name) for name in graph_names(self.query_kind)}

    def _session(self, name: str) -> ort.InferenceSession:
        file = self.model_dir / self.manifest["graphs"][name]["file"]
        try:
            session = create_session(file, self.threads, name, self.spin)
        except Exception as exc:  # ORT raises its own exception types for unreadable graphs
            raise EngineError(f"graph file {file} could not be loaded by ONNX Runtime: {exc}") from None
        inputs, outputs = list(GRAPH_IO[name].inputs), list(GRAPH_IO[name].outputs)
        got_in = [i.name for i in session.get_inputs()]
        got_out = [o.name for o in session.get_outputs()]
        if got_in != inputs or got_out != outputs:
            raise EngineError(f"graph file {file} has inputs {got_in} and outputs {got_out}, "
                              f"expected {inputs} and {outputs}")
        return session

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Run graph ``name`` (``audio_encoder`` or ``text_encoder``, ``backbone``, ``fusion``, ``decoder``);
        outputs in order."""
        return self.sessions[name].run(None, feeds)

    def run_backbone(self, image: np.ndarray) -> np.ndarray:
        """``image [1, 3, H, W]`` (from :meth:`preprocess`) -> ``visual_tokens [1, N, d]``, shared by every query."""
        (visual_tokens,) = self.run("backbone", {IMAGE: image})
        return visual_tokens

    def encode_query(self, waveform_16k: np.ndarray) -> EncodedQuery:
        """A 16 kHz mono waveform ``[S]`` (or ``[1, S]``) in ``[-1, 1]`` -> its :class:`EncodedQuery`.

        Raises :class:`QueryError` for a wrong shape, non-finite samples, a duration outside
        ``input.min_audio_s .. input.max_audio_s``, or a model trained on written queries.
        """
        if self.query_kind != "hubert":
            raise QueryError("this model was trained on written queries (query_encoder.kind 'text'): "
                              "send the query as text, not audio")
        wave = np.asarray(waveform_16k, dtype=np.float32)
        if wave.ndim == 2 and wave.shape[0] == 1:
            wave = wave[0]
        if wave.ndim != 1:
            raise QueryError(f"waveform_16k must be a mono waveform [S], got shape {wave.shape}")
        if not np.isfinite(wave).all():
            raise QueryError("waveform_16k contains non-finite samples (NaN or inf)")
        i = self.config.input
        try:
            check_duration(wave, i.sample_rate_hz, i.min_audio_s, i.max_audio_s)
        except AudioError as exc:
            raise QueryError(f"waveform_16k: {exc}") from None
        features, padding_mask = self.run("audio_encoder", {WAVEFORM: wave[None]})
        return EncodedQuery(features, padding_mask.astype(bool), wave.shape[0] / i.sample_rate_hz)

    def encode_text(self, sentence: str) -> EncodedQuery:
        """A written query -> its :class:`EncodedQuery` (``duration_s`` None), for a text-mode model.

        The sentence is tokenized as PyTorch's ``ByteTokenizer`` does (``echotrack.text.encode``: its
        UTF-8 bytes, truncated to ``max_tokens`` with [CLS] and [SEP]). Raises :class:`QueryError` for an
        empty sentence or a model trained on spoken queries.
        """
        if self.query_kind != "text":
            raise QueryError("this model was trained on spoken queries (query_encoder.kind 'hubert'): "
                              "send the query as audio, not text")
        try:
            sentence = text.check_sentence(sentence)
        except text.TextError as exc:
            raise QueryError(str(exc)) from None
        token_ids = np.asarray([text.encode(sentence, self.tokenizer["max_tokens"])], dtype=np.int64)  # [1, M]
        features, padding_mask = self.run("text_encoder", {TOKEN_IDS: token_ids,
                                                           TOKEN_PADDING_MASK: np.zeros(token_ids.shape, bool)})
        return EncodedQuery(features, padding_mask.astype(bool), None)

    def preprocess(self, rgb: np.ndarray) -> np.ndarray:
        """RGB uint8 ``[h, w, 3]`` -> the backbone's ``image [1, 3, H, W]`` (the shared pre-processing)."""
        i = self.config.input
        return preprocess_rgb(rgb, (i.image_height, i.image_width), i.pixel_mean, i.pixel_std)[None]

    def new_stream(self) -> StreamSession:
        return StreamSession(self)


@dataclass
class _QueryState:
    query: EncodedQuery
    lifecycle: TrackLifecycle
    tracks: dict[str, np.ndarray] = field(default_factory=dict)  # decoder track inputs, [1, T, d|4]


@dataclass
class _EncodedFrame:
    """A frame after the stages that need no track state (``StreamSession._encode_frame``)."""

    visual_tokens: np.ndarray  # [1, N, d]
    fused: dict[str, tuple[EncodedQuery, np.ndarray, np.ndarray]]  # key -> (query, fused_visual, fused_audio)
    timings: dict[str, float]


class StreamSession:
    """One video stream: per query its lifecycle (own ID counter, from 1) and carried track queries.

    Use from one thread at a time; the :class:`Engine` behind it may serve other streams concurrently.
    """

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.frame_index = 0
        self.backbone_runs = 0  # one per frame, whatever the number of queries
        self._queries: dict[str, _QueryState] = {}

    @property
    def query_keys(self) -> list[str]:
        return list(self._queries)

    def add_query(self, key: str, query: EncodedQuery) -> None:
        """Track ``query`` from the next frame on under ``key`` (replacing a query of the same key)."""
        if not isinstance(query, EncodedQuery):
            raise EngineError(f"query {key!r} must be an EncodedQuery (from Engine.encode_query or encode_text)")
        lifecycle = TrackLifecycle.from_config(self.engine.config.tracker)
        self._queries[key] = _QueryState(query, lifecycle, self._empty_tracks())

    def remove_query(self, key: str) -> None:
        """Stop tracking ``key`` (its tracks end; an unknown key is ignored)."""
        self._queries.pop(key, None)

    def reset(self) -> None:
        """Start the stream over: frame 0, no tracks, IDs from 1 again; the queries stay."""
        self.frame_index = 0
        for key, state in list(self._queries.items()):
            self.add_query(key, state.query)

    def _empty_tracks(self) -> dict[str, np.ndarray]:
        d = self.engine.config.transformer.d_model
        return {name: np.zeros((1, 0, 4 if name == TRACK_BOXES else d), dtype=np.float32) for name in TRACK_INPUTS}

    def step(self, rgb: np.ndarray) -> FrameResult:
        """One RGB uint8 frame ``[h, w, 3]`` -> the referred tracks of every query (boxes normalised
        ``cxcywh``). The backbone runs once; fusion and decoder once per query."""
        return self._track(self._encode_frame(rgb, self._current_queries()))

    def run(self, frames: Iterable[np.ndarray], pipelined: bool = True) -> Iterator[FrameResult]:
        """RGB uint8 frames, in order -> their :class:`FrameResult`, in order: :meth:`step` on each.

        ``pipelined`` overlaps two frames: while frame ``t`` is tracked on the calling thread (``decoder`` and
        lifecycle, which need frame ``t - 1``'s tracks), frame ``t + 1`` is encoded on a worker thread
        (``preprocess``, ``backbone``, ``fusion`` of each query, which need only the frame and the query). The
        results are the same as :meth:`step`'s, frame for frame; a frame's latency grows (it waits for both
        stages one after the other) while the frames per second rise, as far as the two stages are balanced (edge
        model, two cores: 1.2x; the paper preset, whose decoder is two thirds of the frame: 0.75x). The two stages
        run at once, each with the engine's ``threads``: for two cores use ``Engine(threads=1)``.

        Queries may be added or removed between frames as with :meth:`step`: a query added after the next frame
        was handed to the worker gets its fusion computed when that frame is tracked; a removed one is dropped.
        The worker reads the next frame from ``frames`` once the current one is encoded and taken, so a live
        source that has no next frame yet delays nothing: frame ``t`` is tracked meanwhile. An error in either
        stage, or in ``frames``, is raised here; closing the iterator early waits for the frame being read and
        encoded.
        """
        if not pipelined:
            for rgb in frames:
                yield self.step(rgb)
            return
        source = iter(frames)
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="echotrack-encode") as pool:
            pending = pool.submit(self._read_and_encode, source, self._current_queries())
            while (encoded := pending.result()) is not None:
                pending = pool.submit(self._read_and_encode, source, self._current_queries())
                yield self._track(encoded)

    def _read_and_encode(self, source: Iterator[np.ndarray], queries: dict[str, EncodedQuery]) -> _EncodedFrame | None:
        """The worker's task in :meth:`run`: the next frame of ``source``, encoded; None at its end."""
        rgb = next(source, None)
        return None if rgb is None else self._encode_frame(rgb, queries)

    def _current_queries(self) -> dict[str, EncodedQuery]:
        return {key: state.query for key, state in self._queries.items()}

    def _encode_frame(self, rgb: np.ndarray, queries: dict[str, EncodedQuery]) -> _EncodedFrame:
        """The stages that need only the frame and the queries: preprocess, backbone (once), fusion per query."""
        timings = dict.fromkeys(STAGES, 0.0)
        t0 = time.perf_counter()
        image = self.engine.preprocess(rgb)
        t1 = time.perf_counter()
        visual_tokens = self.engine.run_backbone(image)
        self.backbone_runs += 1
        timings["preprocess"], timings["backbone"] = 1e3 * (t1 - t0), 1e3 * (time.perf_counter() - t1)
        encoded = _EncodedFrame(visual_tokens, {}, timings)
        for key, query in queries.items():
            encoded.fused[key] = (query, *self._fuse(encoded, query))
        return encoded

    def _fuse(self, encoded: _EncodedFrame, query: EncodedQuery) -> list[np.ndarray]:
        """Bi-FCFM of one query on an encoded frame: ``[fused_visual, fused_audio]``."""
        t0 = time.perf_counter()
        fused = self.engine.run("fusion", {VISUAL_TOKENS: encoded.visual_tokens, AUDIO_FEATURES: query.features,
                                           AUDIO_PADDING_MASK: query.padding_mask})
        encoded.timings["fusion"] += 1e3 * (time.perf_counter() - t0)
        return fused

    def _track(self, encoded: _EncodedFrame) -> FrameResult:
        """The stages that need the previous frame's tracks: decoder and lifecycle, per current query."""
        timings = encoded.timings
        results = {}
        for key, state in self._queries.items():
            query, fused_visual, fused_audio = encoded.fused.get(key, (None, None, None))
            if query is not state.query:  # added (or replaced) after this frame was encoded
                fused_visual, fused_audio = self._fuse(encoded, state.query)
            t0 = time.perf_counter()
            out = dict(zip(DECODER_OUTPUTS, self.engine.run("decoder", {
                FUSED_VISUAL: fused_visual, FUSED_AUDIO: fused_audio,
                AUDIO_PADDING_MASK: state.query.padding_mask, **state.tracks}), strict=True))
            t1 = time.perf_counter()
            decision = state.lifecycle.step_logits(out[PRED_LOGITS][0], out[REFER_LOGITS][0],
                                                   out[PRED_BOXES][0])  # [Q, C], [Q], [Q, 4]
            keep = decision.keep_query_idx  # [T_next]
            state.tracks = {name: out[output][:, keep] for name, output in CARRIED.items()}
            timings["decoder"] += 1e3 * (t1 - t0)
            timings["lifecycle"] += 1e3 * (time.perf_counter() - t1)
            results[key] = decision.referred
        result = FrameResult(self.frame_index, results, timings)
        self.frame_index += 1
        return result


class EngineTracker:
    """``model.evaluation.inference.TorchTracker``'s interface on an :class:`Engine`, so that
    ``model.evaluation.inference.predict_split`` (``echotrack eval --backend onnx``) runs the exported model.
    ``pipelined``: :meth:`run` overlaps consecutive frames (``StreamSession.run``); the tracks are the same."""

    def __init__(self, engine: Engine, pipelined: bool = False) -> None:
        self.engine = engine
        self.cfg = engine.config
        self.stream = engine.new_stream()
        self.pipelined = pipelined

    @property
    def queries(self) -> dict[str, _QueryState]:
        return self.stream._queries  # predict_split clears it between videos

    def add_query(self, key: str, waveform_16k: np.ndarray) -> None:
        self.stream.add_query(key, self.engine.encode_query(waveform_16k))

    def add_text_query(self, key: str, sentence: str) -> None:
        self.stream.add_query(key, self.engine.encode_text(sentence))

    def remove_query(self, key: str) -> None:
        self.stream.remove_query(key)

    def step(self, rgb: np.ndarray) -> dict[str, list[ReferredTrack]]:
        return self.stream.step(rgb).results

    def run(self, frames: Iterable[np.ndarray]) -> Iterator[dict[str, list[ReferredTrack]]]:
        """:meth:`step` on each of ``frames``, pipelined if the tracker is."""
        for result in self.stream.run(frames, pipelined=self.pipelined):
            yield result.results
