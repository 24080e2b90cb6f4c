"""The torch-free engine (echotrack/engine.py) against the PyTorch tracker (model/evaluation/inference.py).

ARCHITECTURE.md invariants: 1. ``echotrack.engine`` imports no torch (checked in a fresh interpreter);
2. for the same weights and frames the engine gives the same tracks as ``TorchTracker``, for spoken
queries and, on a text-mode model (``tiny_text_export``, tests/conftest.py), for written ones. The
untrained tiny model scores every query near its prior, so the thresholds are set from its own scores on
the first frame (births, misses and ends all happen) and the comparison is not vacuous.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from echotrack.audio import load_audio
from echotrack.cli import build_parser
from echotrack.engine import Engine, EngineError, EngineTracker
from echotrack.preprocess import read_image
from model.data.datasets import detect_layout, list_sequences
from model.data.synth import generate
from model.evaluation.inference import TorchTracker
from model.evaluation.run import run_eval

NUM_FRAMES = 4


@pytest.fixture(scope="module")
def setup(tmp_path_factory, own_score_thresholds, tiny_audio_export, export_under_config):
    """The session's tiny spoken-query export (tests/conftest.py) under its own-score thresholds, a 4-frame
    Echo-Synth clip and three of its spoken queries."""
    root = tmp_path_factory.mktemp("engine")
    data = root / "synth"
    generate(data, num_videos=1, num_frames=NUM_FRAMES, seed=3, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    sequences = list_sequences(data, "test")
    layout = detect_layout(data)
    frames = [read_image(layout.image_path(sequences[0].video, f)) for f in range(NUM_FRAMES)]
    waves = [load_audio(s.audio_path) for s in sequences[:3]]
    model, base = tiny_audio_export.model, tiny_audio_export.cfg
    thresholds = own_score_thresholds(model, base, frames[0], (torch.from_numpy(waves[0])[None], None))
    cfg = base.replace(**thresholds)
    export = export_under_config(tiny_audio_export, cfg, root)
    return SimpleNamespace(model=model, cfg=cfg, thresholds=thresholds, dir=export.dir,
                           engine=Engine(export.dir, threads=2),
                           data=data, frames=frames, waves=waves, checkpoint=export.checkpoint)


def _assert_same_tracks(torch_tracker: TorchTracker, stream, frames: list[np.ndarray], keys: list[str]) -> None:
    """Frame by frame: the engine stream's tracks equal the PyTorch tracker's (IDs, boxes within 0.5 px,
    scores within 1e-4, the number of carried track queries), and tracks exist and keep their IDs."""
    height, width = frames[0].shape[:2]
    seen: dict[int, int] = {}
    for index, rgb in enumerate(frames):
        want = torch_tracker.step(rgb)
        got = stream.step(rgb)
        assert got.frame_index == index and set(got.timings_ms) == {"preprocess", "backbone", "fusion", "decoder",
                                                                    "lifecycle"}
        assert list(got.results) == keys
        for key in keys:
            assert [r.track_id for r in got.results[key]] == [r.track_id for r in want[key]]
            for g, w in zip(got.results[key], want[key]):
                np.testing.assert_allclose(g.box_cxcywh * [width, height, width, height],
                                           w.box_cxcywh * [width, height, width, height], atol=0.5)
                assert abs(g.score - w.score) < 1e-4 and abs(g.refer_score - w.refer_score) < 1e-4
            for r in got.results[key]:
                seen[r.track_id] = seen.get(r.track_id, 0) + 1
            state = stream._queries[key]
            assert state.tracks["track_hs"].shape[1] == len(torch_tracker.queries[key].tracks)
    assert len(seen) >= 3 and max(seen.values()) >= 2  # tracks exist and some keep their ID over frames


def test_engine_tracks_equal_the_pytorch_tracker(setup):
    torch_tracker = TorchTracker(setup.model, setup.cfg)
    stream = setup.engine.new_stream()
    keys = ["a", "b"]
    for key, wave in zip(keys, setup.waves):
        torch_tracker.add_query(key, wave)
        stream.add_query(key, setup.engine.encode_query(wave))
    _assert_same_tracks(torch_tracker, stream, setup.frames, keys)


def test_a_graph_whose_names_differ_from_the_contract_is_refused(setup, tmp_path):
    """The engine checks every graph's input and output names against ``echotrack.model_format.GRAPH_IO``:
    a fusion graph that is in fact the backbone is refused, naming what it has and what was expected."""
    manifest = json.loads((setup.dir / "manifest.json").read_text())
    swapped = tmp_path / "swapped"
    shutil.copytree(setup.dir, swapped)
    shutil.copy(setup.dir / manifest["graphs"]["backbone"]["file"], swapped / manifest["graphs"]["fusion"]["file"])
    with pytest.raises(EngineError, match=r"has inputs \['image'\] .*expected \['visual_tokens', 'audio_features'"):
        Engine(swapped, threads=1, verify=False)  # (the copied graph's hash differs from the manifest's)


@pytest.fixture(scope="module")
def text_engine(tiny_text_export):
    return Engine(tiny_text_export.dir, threads=2)


def test_text_queries_track_like_the_pytorch_tracker(tiny_text_export, text_engine):
    """EngineTracker.add_text_query (what ``echotrack eval --backend onnx`` calls for a text model) against
    TorchTracker.add_text_query, two sentences on one stream."""
    assert text_engine.query_kind == "text" and text_engine.tokenizer == {"kind": "byte", "max_tokens": 32}
    torch_tracker = TorchTracker(tiny_text_export.model, tiny_text_export.cfg)
    engine_tracker = EngineTracker(text_engine)
    keys = ["a", "b"]
    for key, sentence in zip(keys, tiny_text_export.sentences):
        torch_tracker.add_text_query(key, sentence)
        engine_tracker.add_text_query(key, sentence)
    _assert_same_tracks(torch_tracker, engine_tracker.stream, tiny_text_export.frames, keys)


def test_encode_text_checks_the_sentence_and_the_query_kind(tiny_text_export, text_engine, setup):
    query = text_engine.encode_text("the red cars turning left")
    assert query.duration_s is None and query.features.shape == (1, len("the red cars turning left") + 2, 32)
    assert not query.padding_mask.any()
    assert text_engine.encode_text("x" * 100).features.shape[1] == 32  # truncated to max_tokens
    for empty in ("", "  \n"):
        with pytest.raises(EngineError, match="empty"):
            text_engine.encode_text(empty)
    with pytest.raises(EngineError, match="written queries"):
        text_engine.encode_query(setup.waves[0])
    with pytest.raises(EngineError, match="written queries"):
        EngineTracker(text_engine).add_query("q", setup.waves[0])
    with pytest.raises(EngineError, match="spoken queries"):
        setup.engine.encode_text("the red cars")
    with pytest.raises(EngineError, match="spoken queries"):
        EngineTracker(setup.engine).add_text_query("q", "the red cars")


def test_the_manifest_query_entry_is_checked(setup, tiny_text_export, tmp_path):
    old = tmp_path / "old"  # written before the entry existed: a spoken-query model
    shutil.copytree(setup.dir, old)
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["query"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    assert Engine(old, threads=1).query_kind == "hubert"
    manifest["query"] = {"kind": "text", "graph": "text_encoder", "tokenizer": {"kind": "byte", "max_tokens": 32}}
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(EngineError, match="text_encoder"):  # the graph is missing
        Engine(old, threads=1)
    text = tmp_path / "text"
    shutil.copytree(tiny_text_export.dir, text)
    manifest = json.loads((text / "manifest.json").read_text())
    manifest["query"]["tokenizer"] = {"kind": "wordpiece", "max_tokens": 32}
    (text / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(EngineError, match="tokenizer"):
        Engine(text, threads=1)
    manifest["query"] = {"kind": "hubert", "graph": "audio_encoder", "tokenizer": None}
    manifest["graphs"]["audio_encoder"] = manifest["graphs"]["text_encoder"]
    (text / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(EngineError, match="query_encoder.kind 'text'"):
        Engine(text, threads=1)


def test_queries_share_the_backbone_and_change_between_frames(setup):
    engine = setup.engine
    stream = engine.new_stream()
    calls: list[str] = []
    original = engine.run

    def counting(name, feeds):
        calls.append(name)
        return original(name, feeds)

    engine.run = counting
    try:
        queries = [engine.encode_query(w) for w in setup.waves]
        calls.clear()
        stream.add_query("a", queries[0])
        stream.add_query("b", queries[1])
        assert set(stream.step(setup.frames[0]).results) == {"a", "b"}
        assert calls == ["backbone", "fusion", "fusion", "decoder", "decoder"]  # encode the frame, then track
        stream.add_query("c", queries[2])
        stream.remove_query("a")
        stream.remove_query("never-added")  # ignored
        assert stream.query_keys == ["b", "c"]
        calls.clear()
        assert set(stream.step(setup.frames[1]).results) == {"b", "c"}
        assert calls.count("backbone") == 1 and calls.count("decoder") == 2
        assert stream.backbone_runs == 2
    finally:
        del engine.run


def _changing_queries(stream, queries, frames, pipelined):
    """Run ``frames`` through ``stream`` (``step``, or ``run`` pipelined), adding query "b" after frame 1,
    removing "a" after frame 3 and replacing "b" after frame 5; each frame's tracks."""
    stream.add_query("a", queries[0])
    out = []
    results = stream.run(frames, pipelined=True) if pipelined else (stream.step(rgb) for rgb in frames)
    for result in results:
        assert set(result.timings_ms) == {"preprocess", "backbone", "fusion", "decoder", "lifecycle"}
        out.append((result.frame_index, _track_ids(result)))
        if result.frame_index == 1:
            stream.add_query("b", queries[1])
        elif result.frame_index == 3:
            stream.remove_query("a")
        elif result.frame_index == 5:
            stream.add_query("b", queries[2])
    return out


def test_a_pipelined_stream_tracks_as_step_does_while_queries_change(setup):
    engine = Engine(setup.dir, threads=1)
    queries = [engine.encode_query(w) for w in setup.waves]
    frames = setup.frames * 2  # 8 frames
    stepped = _changing_queries(engine.new_stream(), queries, frames, pipelined=False)
    stream = engine.new_stream()
    pipelined = _changing_queries(stream, queries, frames, pipelined=True)
    assert pipelined == stepped
    assert [index for index, _ in pipelined] == list(range(len(frames)))
    assert [set(tracks) for _, tracks in pipelined] == [{"a"}] * 2 + [{"a", "b"}] * 2 + [{"b"}] * 4
    assert stream.backbone_runs == len(frames)
    assert any(tracks.get("b") for _, tracks in pipelined)  # the query added mid-stream tracks something
    assert list(stream.run([], pipelined=True)) == []


def test_a_pipelined_stream_overlaps_the_next_frame_and_raises_a_stage_error(setup):
    engine = Engine(setup.dir, threads=1)
    query = engine.encode_query(setup.waves[0])
    original = engine.run
    events: list[tuple[str, str]] = []

    def logged(name, feeds):
        events.append((threading.current_thread().name, name))
        if name == "backbone" and sum(n == "backbone" for _, n in events) == 3:
            raise EngineError("backbone failed on the third frame")
        return original(name, feeds)

    engine.run = logged
    stream = engine.new_stream()
    stream.add_query("q", query)
    got = []
    with pytest.raises(EngineError, match="third frame"):
        for result in stream.run(setup.frames, pipelined=True):
            got.append(result.frame_index)
    assert got == [0, 1]  # the frames encoded before the failure were tracked and returned
    encode_threads = {thread for thread, name in events if name in ("backbone", "fusion")}
    track_threads = {thread for thread, name in events if name == "decoder"}
    assert encode_threads and track_threads == {threading.current_thread().name}
    assert not encode_threads & track_threads
    del engine.run
    # a live source: frame 1 comes only once frame 0's tracks are out, and nothing waits for it meanwhile
    delivered = threading.Event()
    waits: list[bool] = []

    def camera():
        yield setup.frames[0]
        waits.append(delivered.wait(timeout=30))
        yield setup.frames[1]
        raise OSError("camera unplugged")

    got = []
    with pytest.raises(OSError, match="unplugged"):
        for result in stream.run(camera(), pipelined=True):
            got.append(result.frame_index)
            delivered.set()
    assert waits == [True] and len(got) == 2
    # closing the iterator early leaves no worker behind
    before = threading.active_count()
    results = stream.run(setup.frames, pipelined=True)
    next(results)
    results.close()
    assert threading.active_count() == before


def _track_ids(result):
    return {key: [(r.track_id, r.box_cxcywh.round(5).tolist()) for r in tracks]
            for key, tracks in result.results.items()}


def test_reset_restarts_the_stream_and_streams_run_on_threads(setup):
    engine = setup.engine
    query = engine.encode_query(setup.waves[0])

    def run_stream(out: list) -> None:
        stream = engine.new_stream()
        stream.add_query("q", query)
        out.extend(_track_ids(stream.step(rgb)) for rgb in setup.frames)
        stream.reset()
        out.append(_track_ids(stream.step(setup.frames[0])))

    sequential: list = []
    run_stream(sequential)
    assert sequential[-1] == sequential[0]  # after reset: frame 0 again, IDs from 1 again
    outputs = [[], []]
    threads = [threading.Thread(target=run_stream, args=(out,)) for out in outputs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert outputs[0] == outputs[1] == sequential


def test_a_tampered_graph_is_refused_naming_the_file(setup, tmp_path):
    model_dir = tmp_path / "model"
    shutil.copytree(setup.dir, model_dir)
    with open(model_dir / "fusion.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(EngineError, match="fusion.onnx"):
        Engine(model_dir)
    (model_dir / "manifest.json").unlink()
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        Engine(model_dir)


def test_encode_query_checks_the_audio(setup):
    engine = setup.engine
    with pytest.raises(EngineError, match="shorter"):
        engine.encode_query(np.zeros(1600, np.float32))  # 0.1 s < min_audio_s
    with pytest.raises(EngineError, match="longer"):
        engine.encode_query(np.zeros(16000 * 31, np.float32))
    with pytest.raises(EngineError, match="mono"):
        engine.encode_query(np.zeros((2, 16000), np.float32))
    with pytest.raises(EngineError, match="non-finite"):
        engine.encode_query(np.full(16000, np.nan, np.float32))
    query = engine.encode_query(setup.waves[0])
    assert query.features.shape[0] == 1 and query.features.shape[2] == 32
    assert query.padding_mask.shape == query.features.shape[:2] and not query.padding_mask.any()
    assert query.duration_s == pytest.approx(len(setup.waves[0]) / 16000)


def test_the_engine_runs_without_importing_torch(setup, tiny_text_export):
    code = (
        "import sys, numpy as np\n"
        "from echotrack.engine import Engine\n"
        f"engine = Engine({str(setup.dir)!r}, threads=1)\n"
        "stream = engine.new_stream()\n"
        "stream.add_query('q', engine.encode_query(np.zeros(8000, np.float32)))\n"
        "stream.step(np.zeros((64, 96, 3), np.uint8))\n"
        f"text_engine = Engine({str(tiny_text_export.dir)!r}, threads=1)\n"
        "stream = text_engine.new_stream()\n"
        "stream.add_query('t', text_engine.encode_text('the red cars'))\n"
        "stream.step(np.zeros((64, 96, 3), np.uint8))\n"
        "assert 'torch' not in sys.modules, 'echotrack.engine imported torch'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_eval_with_the_onnx_backend_scores_like_the_torch_backend(setup, tmp_path):
    onnx_report = run_eval(setup.data, "test", backend="onnx", model_dir=setup.dir, out=tmp_path / "onnx",
                           progress=False)
    torch_report = run_eval(setup.data, "test", weights=setup.checkpoint, out=tmp_path / "torch", progress=False)
    assert onnx_report["backend"] == "onnx" and onnx_report["model"] == str(setup.dir)
    assert (tmp_path / "onnx" / "metrics.json").is_file()
    for metric in ("HOTA", "MOTA", "IDF1"):
        assert onnx_report["combined"][metric] == pytest.approx(torch_report["combined"][metric], abs=1e-6)
    args = build_parser().parse_args(["eval", "--data", "d", "--backend", "onnx", "--model", "m"])
    assert (args.backend, args.model) == ("onnx", "m")
    # by default (2 cores) the frames are pipelined; on 1 they run one at a time: the same predictions
    run_eval(setup.data, "test", backend="onnx", model_dir=setup.dir, out=tmp_path / "onnx-1", threads=1,
             progress=False)
    pipelined = sorted((tmp_path / "onnx" / "predictions").glob("*.txt"))
    assert pipelined and [f.read_text() for f in pipelined] == [
        (tmp_path / "onnx-1" / "predictions" / f.name).read_text() for f in pipelined]
    assert any(f.read_text() for f in pipelined)
    assert build_parser().parse_args(["eval", "--data", "d", "--backend", "onnx"]).pipelined is True
    assert build_parser().parse_args(["eval", "--data", "d", "--backend", "onnx", "--no-pipelined"]).pipelined is False


def test_eval_with_the_onnx_backend_on_a_text_model_scores_like_the_torch_backend(tiny_text_export, tmp_path):
    """``echotrack eval --backend onnx`` on a text-mode model: every expression's sentence is a query."""
    onnx_report = run_eval(tiny_text_export.data, "test", backend="onnx", model_dir=tiny_text_export.dir,
                           out=tmp_path / "onnx", progress=False)
    torch_report = run_eval(tiny_text_export.data, "test", weights=tiny_text_export.checkpoint,
                            out=tmp_path / "torch", progress=False)
    predictions = sorted((tmp_path / "onnx").rglob("*.txt"))
    assert predictions and any(p.read_text() for p in predictions)  # some tracks were written
    for metric in ("HOTA", "MOTA", "IDF1"):
        assert onnx_report["combined"][metric] == pytest.approx(torch_report["combined"][metric], abs=1e-6)


def test_sessions_spin_only_while_a_run_lasts():
    """Threads may spin between a run's operators but must stop when it returns (the next session of the
    frame needs the cores); the thread cap holds; the memory arena only for the per-frame graphs."""
    from echotrack.engine import session_options

    for graph in ("audio_encoder", "backbone", "fusion", "decoder"):
        options = session_options(3, graph)
        assert options.intra_op_num_threads == 3 and options.inter_op_num_threads == 1
        assert options.get_session_config_entry("session.intra_op.allow_spinning") == "1"
        assert options.get_session_config_entry("session.force_spinning_stop") == "1"
        assert options.enable_cpu_mem_arena == (graph != "audio_encoder")
    quiet = session_options(2, "decoder", spin=False)  # the server's default: many concurrent streams
    assert quiet.get_session_config_entry("session.intra_op.allow_spinning") == "0"


def test_the_spin_setting_reaches_the_engine(monkeypatch, setup):
    from service.app import load_engine
    from service.settings import Settings

    assert Settings(model_dir=setup.dir).spin is False  # the server: many streams share the cores
    assert load_engine(Settings(model_dir=setup.dir)).spin is False
    monkeypatch.setenv("ECHOTRACK_SPIN", "1")
    assert load_engine(Settings(model_dir=setup.dir)).spin is True
    assert Engine(setup.dir, threads=1).spin is True  # one stream at a time: bench, demo, eval


def test_engine_sessions_run_the_decoder_without_the_skip_layer_norm_fusion(tmp_path):
    """echotrack.engine.DISABLED_OPTIMIZERS reaches ONNX Runtime: the graph it optimises keeps each
    LayerNormalization apart from its residual Add, which ORT's defaults fuse (slower on CPU)."""
    import onnx

    from echotrack.engine import DISABLED_OPTIMIZERS, create_session, session_options
    from echotrack.models import DEFAULT_DIR

    def optimised_ops(disabled):
        options = session_options(1, "decoder")
        options.optimized_model_filepath = str(tmp_path / f"opt-{len(disabled)}.onnx")
        create_session(DEFAULT_DIR / "decoder.onnx", 1, "decoder", options=options, disabled_optimizers=disabled)
        return {n.op_type for n in onnx.load(options.optimized_model_filepath).graph.node}

    assert "SkipLayerNormalization" in optimised_ops(())  # ORT's defaults
    engine_ops = optimised_ops(DISABLED_OPTIMIZERS)
    assert "SkipLayerNormalization" not in engine_ops and "LayerNormalization" in engine_ops


def test_the_manifest_tracker_settings_reach_each_query_lifecycle(setup, tiny_audio_export, export_under_config,
                                                                   tmp_path):
    """Every tracker setting is the manifest's: the same graphs under other reporting settings (the overlap
    rule among them) give each query's lifecycle those settings."""
    referred_det = round(setup.cfg.tracker.det_threshold / 2, 3)
    cfg = setup.cfg.replace(**{"tracker.report_overlap_iou": 0.4, "tracker.refer_momentum": 0.6,
                               "tracker.referred_det_threshold": referred_det, "tracker.referred_det_refer": 0.45})
    stream = Engine(export_under_config(tiny_audio_export, cfg, tmp_path).dir, threads=1).new_stream()
    stream.add_query("a", setup.engine.encode_query(setup.waves[0]))
    lifecycle = stream._queries["a"].lifecycle
    assert (lifecycle.refer_filter.report_overlap_iou, lifecycle.refer_momentum) == (0.4, 0.6)
    assert (lifecycle.referred_det_threshold, lifecycle.referred_det_refer) == (referred_det, 0.45)
    assert lifecycle.det_threshold == setup.cfg.tracker.det_threshold
