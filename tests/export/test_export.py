"""ONNX export (export/onnx_export.py, manifest.py, quantize.py): every graph against the PyTorch model
on random and on real Echo-Synth inputs, the checker, the manifest, int8 and the CLI wiring; for a
text-mode model the text encoder graph (``tiny_text_export``, tests/conftest.py) and the tokenizer check.

The tiny model is the session's ``tiny_audio_export`` (tests/conftest.py), exported once for the whole run.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

import export.quantize
from echotrack.audio import load_audio
from echotrack.cli import build_parser
from echotrack.config import EchoTrackConfig, load_config
from echotrack.models import DEFAULT_DIR
from echotrack.preprocess import preprocess_rgb, read_image
from export import onnx_export
from export.manifest import file_sha256
from export.onnx_export import OPSET, export_model
from export.quantize import few_row_products
from model.data.datasets import detect_layout, list_sequences
from model.data.synth import generate
from model.network.echotrack import TrackQueries, build_echotrack

TOL = 1e-4


@pytest.fixture(scope="module")
def exported(tmp_path_factory, tiny_audio_export):
    """The session's tiny spoken-query export (tests/conftest.py) and two real Echo-Synth frames and a query."""
    root = tmp_path_factory.mktemp("export")
    cfg, model = tiny_audio_export.cfg, tiny_audio_export.model
    data = root / "synth"
    generate(data, num_videos=1, num_frames=2, seed=11, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    seq = list_sequences(data, "test")[0]
    layout = detect_layout(data)
    frames = [read_image(layout.image_path(seq.video, f)) for f in range(2)]
    i = cfg.input
    images = [preprocess_rgb(f, (i.image_height, i.image_width), i.pixel_mean, i.pixel_std)[None] for f in frames]
    return SimpleNamespace(cfg=cfg, model=model, dir=tiny_audio_export.dir, manifest=tiny_audio_export.manifest,
                           checkpoint=tiny_audio_export.checkpoint, wave=load_audio(seq.audio_path), images=images,
                           data=data)


def _run(exported, name: str, **feeds) -> list[np.ndarray]:
    path = exported.dir / exported.manifest["graphs"][name]["file"]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(None, {k: np.ascontiguousarray(v) for k, v in feeds.items()})


def _assert_close(onnx_outputs, torch_outputs, exact_outputs=None) -> None:
    """Each ONNX Runtime output within ``TOL`` of PyTorch's. With ``exact_outputs`` (the same model in float64),
    within twice PyTorch's own fp32 error where that is larger: on a real frame the tiny backbone's GroupNorms
    amplify fp32 rounding (on some machines PyTorch's fp32 and ONNX Runtime's each differ from float64 by more
    than ``TOL``), which no exporter can remove."""
    exact_outputs = [None] * len(torch_outputs) if exact_outputs is None else exact_outputs
    for got, want, exact in zip(onnx_outputs, torch_outputs, exact_outputs, strict=True):
        want = want.detach().numpy()
        assert got.shape == want.shape and got.dtype == want.dtype
        if want.dtype == bool:
            np.testing.assert_array_equal(got, want)
        else:
            bound = TOL if exact is None else max(TOL, 2 * float(np.abs(want - exact.detach().numpy()).max()))
            assert np.abs(got - want).max() <= bound


def _torch_audio(model, wave: np.ndarray):
    with torch.inference_mode():
        return model.encode_query(torch.from_numpy(wave).reshape(1, -1), None)


def _torch_visual(model, image: np.ndarray):
    with torch.inference_mode():
        return model.flatten_frame(model.encode_frame(torch.from_numpy(image)))  # [1, N, d], shapes


def test_audio_encoder_matches_pytorch_for_any_length(exported):
    rng = np.random.default_rng(0)
    waves = [0.3 * rng.standard_normal(n).astype(np.float32) for n in (3200, 27_911)] + [exported.wave]
    for wave in waves:
        got = _run(exported, "audio_encoder", waveform_16k=wave[None])
        _assert_close(got, _torch_audio(exported.model, wave))


def test_logmel_audio_encoder_exports_and_matches_pytorch(exported, tmp_path):
    """``query_encoder.frontend = "logmel"``: the fixed DFT basis is a ``Conv`` (no ONNX ``DFT``), any length."""
    cfg = exported.cfg.replace(**{"query_encoder.frontend": "logmel", "query_encoder.conv_kernel": [64, 8],
                                  "query_encoder.conv_stride": [32, 4], "query_encoder.n_mels": 16})
    torch.manual_seed(2)
    model = build_echotrack(cfg).eval()
    spec = next(s for s in onnx_export.graph_specs(model, cfg) if s.name == "audio_encoder")
    path = onnx_export.export_graph(spec, tmp_path / spec.file)
    assert "DFT" not in {node.op_type for node in onnx.load(str(path)).graph.node}
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(3)
    for wave in (0.3 * rng.standard_normal(4100).astype(np.float32), exported.wave):
        _assert_close(session.run(None, {"waveform_16k": wave[None]}), _torch_audio(model, wave))


def test_backbone_matches_pytorch(exported):
    rng = np.random.default_rng(1)
    exact = copy.deepcopy(exported.model).double()
    for image in [rng.standard_normal((1, 3, 64, 96)).astype(np.float32), exported.images[0]]:
        (got,) = _run(exported, "backbone", image=image)
        _assert_close([got], [_torch_visual(exported.model, image)[0]],
                      [_torch_visual(exact, image.astype(np.float64))[0]])


def test_fusion_matches_pytorch_with_padding_and_on_real_inputs(exported):
    model = exported.model
    rng = np.random.default_rng(2)
    visual = rng.standard_normal((1, 128, 32)).astype(np.float32)
    audio = rng.standard_normal((1, 37, 32)).astype(np.float32)
    mask = np.zeros((1, 37), bool)
    mask[0, 30:] = True  # padded tail
    real_visual = _torch_visual(model, exported.images[0])[0].numpy()
    real_audio, real_mask = (t.numpy() for t in _torch_audio(model, exported.wave))
    for v, a, m in [(visual, audio, mask), (real_visual, real_audio, real_mask)]:
        got = _run(exported, "fusion", visual_tokens=v, audio_features=a, audio_padding_mask=m)
        with torch.inference_mode():
            want = model.fuse(torch.from_numpy(v), torch.from_numpy(a), torch.from_numpy(m))
        _assert_close(got, want)


def _decoder_feeds(fused_visual, fused_audio, mask, tracks: TrackQueries) -> dict[str, np.ndarray]:
    return {"fused_visual": fused_visual, "fused_audio": fused_audio, "audio_padding_mask": mask,
            **{f"track_{name}": t.detach().numpy() for name, t in
               zip(("hs", "query_pos", "tgt", "boxes_cxcywh"), tracks._fields())}}


def _torch_decoder(model, spatial_shapes, fused_visual, fused_audio, mask, tracks):
    with torch.inference_mode():
        out = model.decode(torch.from_numpy(fused_visual), torch.from_numpy(fused_audio), torch.from_numpy(mask),
                           tracks, spatial_shapes)
    return out, [out.pred_logits[-1], out.pred_boxes[-1], out.refer_logits[-1], out.hs, out.query_pos, out.tgt]


@pytest.mark.parametrize("num_tracks", [0, 3])
def test_decoder_matches_pytorch_for_a_dynamic_number_of_tracks(exported, num_tracks):
    model = exported.model
    generator = torch.Generator().manual_seed(num_tracks)
    fused_visual = torch.randn(1, 128, 32, generator=generator).numpy()
    fused_audio = torch.randn(1, 21, 32, generator=generator).numpy()
    mask = np.zeros((1, 21), bool)
    mask[0, 17:] = True
    tracks = TrackQueries(*(torch.randn(1, num_tracks, 32, generator=generator) for _ in range(3)),
                          torch.rand(1, num_tracks, 4, generator=generator))
    spatial_shapes = _torch_visual(model, exported.images[0])[1]
    got = _run(exported, "decoder", **_decoder_feeds(fused_visual, fused_audio, mask, tracks))
    _, want = _torch_decoder(model, spatial_shapes, fused_visual, fused_audio, mask, tracks)
    assert got[0].shape[1] == num_tracks + exported.cfg.transformer.num_queries
    _assert_close(got, want)


def test_decoder_matches_pytorch_on_two_real_frames_with_carried_tracks(exported):
    model = exported.model
    audio, mask = (t.numpy() for t in _torch_audio(model, exported.wave))
    tracks = TrackQueries.empty(1, 32)
    for image in exported.images:
        visual, spatial_shapes = _torch_visual(model, image)
        with torch.inference_mode():
            fused_visual, fused_audio = (t.numpy() for t in model.fuse(visual, torch.from_numpy(audio),
                                                                       torch.from_numpy(mask)))
        got = _run(exported, "decoder", **_decoder_feeds(fused_visual, fused_audio, mask, tracks))
        out, want = _torch_decoder(model, spatial_shapes, fused_visual, fused_audio, mask, tracks)
        _assert_close(got, want)
        tracks = out.carry(torch.tensor([5, 0, 2]))  # some rows, reordered, as the lifecycle may keep them
    assert len(tracks) == 3


def test_decoder_with_the_motion_descriptor_matches_pytorch(exported, tmp_path):
    """``heads.refer_motion``: each track box's movement since the last frame (the track boxes are a decoder
    input already) exports with the decoder, for 0 and several tracks."""
    torch.manual_seed(2)
    cfg = exported.cfg.replace(**{"heads.refer_motion": True})
    model = build_echotrack(cfg).eval()
    with torch.no_grad():  # a descriptor that has learned something (its last layer starts at zero)
        torch.nn.init.normal_(model.motion_descriptor.mlp.layers[-1].weight, std=0.5)
    spec = next(s for s in onnx_export.graph_specs(model, cfg) if s.name == "decoder")
    session = ort.InferenceSession(str(onnx_export.export_graph(spec, tmp_path / spec.file)),
                                   providers=["CPUExecutionProvider"])
    audio, mask = (t.numpy() for t in _torch_audio(model, exported.wave))
    visual, spatial_shapes = _torch_visual(model, exported.images[0])
    with torch.inference_mode():
        fused_visual, fused_audio = (t.numpy() for t in model.fuse(visual, torch.from_numpy(audio),
                                                                   torch.from_numpy(mask)))
    for num_tracks in (0, 3):
        generator = torch.Generator().manual_seed(num_tracks)
        tracks = TrackQueries(*(torch.randn(1, num_tracks, 32, generator=generator) for _ in range(3)),
                              torch.rand(1, num_tracks, 4, generator=generator) * 0.5 + 0.2)
        got = session.run(None, _decoder_feeds(fused_visual, fused_audio, mask, tracks))
        _, want = _torch_decoder(model, spatial_shapes, fused_visual, fused_audio, mask, tracks)
        _assert_close(got, want)
    without = build_echotrack(exported.cfg).eval()
    without.load_state_dict(model.state_dict(), strict=False)
    _, plain = _torch_decoder(without, spatial_shapes, fused_visual, fused_audio, mask, tracks)
    assert np.abs(got[2] - plain[2].numpy()).max() > 1e-3  # the descriptor changes the refer logits


def test_graphs_pass_the_full_checker_and_the_manifest_describes_them(exported):
    manifest = exported.manifest
    assert manifest["format_version"] == 1 and manifest["opset"] == OPSET >= 18
    assert EchoTrackConfig.from_dict(manifest["config"]) == exported.cfg
    assert manifest["thresholds"] == exported.cfg.to_dict()["tracker"]
    assert manifest["preprocessing"] == {"image_hw": [64, 96], "pixel_mean": list(exported.cfg.input.pixel_mean),
                                         "pixel_std": list(exported.cfg.input.pixel_std), "sample_rate_hz": 16000}
    assert manifest["source_checkpoint"]["sha256"] == file_sha256(exported.checkpoint)
    assert (exported.dir / manifest["source_checkpoint"]["path"]).resolve() == exported.checkpoint.resolve()
    assert manifest["int8"] is False and manifest["exported_at"]
    assert set(manifest["graphs"]) == {"audio_encoder", "backbone", "fusion", "decoder"}
    assert manifest["query"] == {"kind": "hubert", "graph": "audio_encoder", "tokenizer": None}
    for name, graph in manifest["graphs"].items():
        path = exported.dir / graph["file"]
        assert path.name == f"{name}.onnx" and graph["sha256"] == file_sha256(path)
        onnx.checker.check_model(str(path), full_check=True)
        proto = onnx.load(str(path))
        assert {o.domain: o.version for o in proto.opset_import}[""] == OPSET
        assert [i.name for i in proto.graph.input] == [i["name"] for i in graph["inputs"]]
    io = {name: {v["name"]: (v["shape"], v["dtype"]) for v in g["inputs"] + g["outputs"]}
          for name, g in manifest["graphs"].items()}
    assert io["audio_encoder"]["waveform_16k"] == ([1, "S"], "float32")
    assert io["audio_encoder"]["audio_padding_mask"][1] == "bool"
    assert io["backbone"]["image"] == ([1, 3, 64, 96], "float32")
    assert io["backbone"]["visual_tokens"] == ([1, 128, 32], "float32")
    assert io["fusion"]["audio_features"] == ([1, "M", 32], "float32")
    assert io["decoder"]["track_boxes_cxcywh"] == ([1, "T", 4], "float32")
    assert io["decoder"]["refer_logits"] == ([1, "T + 8"], "float32")
    assert list(io["decoder"])[-6:] == ["pred_logits", "pred_boxes_cxcywh", "refer_logits", "hs", "query_pos", "tgt"]


def test_every_exported_graph_has_the_contracts_names_in_order(exported, tiny_text_export):
    """``echotrack.model_format.GRAPH_IO`` is what the exporter names and what the engine checks; the bundled
    model's graphs carry the same names."""
    from echotrack.model_format import GRAPH_IO

    for export_dir in (exported.dir, tiny_text_export.dir, DEFAULT_DIR):
        manifest = json.loads((export_dir / "manifest.json").read_text())
        for name, graph in manifest["graphs"].items():
            proto = onnx.load(str(export_dir / graph["file"]), load_external_data=False).graph
            initializers = {i.name for i in proto.initializer}
            assert [i.name for i in proto.input if i.name not in initializers] == list(GRAPH_IO[name].inputs)
            assert [o.name for o in proto.output] == list(GRAPH_IO[name].outputs)


def test_int8_export_quantizes_matmuls_and_loads_in_the_engine(exported, tmp_path, monkeypatch):
    from echotrack.engine import Engine

    def reuse_fp32(spec, path):  # the fp32 export itself is tested above; reuse its files
        shutil.copy(exported.dir / spec.file, path)
        return path

    monkeypatch.setattr(onnx_export, "export_graph", reuse_fp32)
    tokens = exported.manifest["graphs"]["fusion"]["inputs"][0]["shape"][1]  # the tiny model's visual tokens
    monkeypatch.setattr(export.quantize, "MIN_ROWS", tokens)  # the bundle's is 1,275 > MIN_ROWS
    manifest = json.loads(export_model(exported.model, exported.cfg, tmp_path, int8=True).read_text())
    assert manifest["int8"] is True
    fp32 = exported.manifest["graphs"]
    # the tiny model's frozen BatchNorm folds into its convolutions: its backbone is int8 too, statically
    assert exported.cfg.backbone.norm == "frozen_bn"
    assert manifest["int8_backbone"] == {"static": True, "calibration_frames": 64,
                                         "calibration": "16 Echo-Synth scenes rendered (seed 3000)",
                                         "calibration_method": "percentile"}
    backbone_ops = {n.op_type for n in onnx.load(str(tmp_path / "backbone.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= backbone_ops
    assert "DynamicQuantizeLinear" not in backbone_ops
    for name in ("audio_encoder", "fusion", "decoder"):
        graph = onnx.load(str(tmp_path / f"{name}.onnx")).graph
        ops = {n.op_type for n in graph.node}
        assert "DynamicQuantizeLinear" in ops and ops & {"MatMulInteger", "ConvInteger"} == {"MatMulInteger"}
        constants = {i.name: i for i in graph.initializer}
        matmuls = [n for n in graph.node if n.op_type == "MatMulInteger"]  # inputs: A, B, A's and B's zero points
        assert matmuls and all(list(constants[n.input[3]].dims) == [constants[n.input[1]].dims[-1]]
                               for n in matmuls)  # B (the weight) quantized per output channel
        assert manifest["graphs"][name]["sha256"] != fp32[name]["sha256"]
        if name != "audio_encoder":  # per-frame graphs: only the products over the visual tokens are int8
            source = onnx.load(str(exported.dir / f"{name}.onnx"))
            export.quantize.fold_constants(source)  # as quantize_graph does: the attention's packed weights too
            few = set(few_row_products(source))
            over_tokens = {node.name for node, _ in export.quantize._products(source)} - few
            still_fp32 = {n.name.removesuffix("_MatMul") for n in graph.node if n.op_type in ("MatMul", "Gemm")}
            assert few and over_tokens and few <= still_fp32 and not over_tokens & still_fp32
    engine = Engine(tmp_path, threads=1)
    stream = engine.new_stream()
    stream.add_query("q", engine.encode_query(exported.wave))
    result = stream.step(np.zeros((64, 96, 3), np.uint8))
    assert set(result.results) == {"q"}


def test_int8_export_quantizes_a_group_norm_backbone_statically_too(exported, tmp_path, monkeypatch):
    def reuse_fp32(spec, path):
        shutil.copy(exported.dir / spec.file, path)
        return path

    monkeypatch.setattr(onnx_export, "export_graph", reuse_fp32)
    cfg = exported.cfg.replace(**{"backbone.norm": "group_norm"})  # the graphs are reused; the config must not matter
    manifest = json.loads(export_model(exported.model, cfg, tmp_path, int8=True,
                                       calibration=DEFAULT_DIR / "demo").read_text())
    assert manifest["graphs"]["backbone"]["sha256"] != exported.manifest["graphs"]["backbone"]["sha256"]
    assert manifest["int8_backbone"]["calibration"] == f"clip {DEFAULT_DIR / 'demo'}"
    assert manifest["int8_backbone"]["calibration_frames"] == 60  # the demo clip has fewer than 64 frames


def test_export_cli_loads_the_weights_and_names_the_checkpoint(exported, tmp_path, monkeypatch, capsys):
    calls = {}

    def fake_export(model, cfg, out_dir, source_checkpoint=None, int8=False, calibration=None):
        calls.update(model=model, cfg=cfg, out_dir=out_dir, checkpoint=source_checkpoint, int8=int8,
                     calibration=calibration)
        (tmp_path / "manifest.json").write_text(json.dumps(exported.manifest))
        for graph in exported.manifest["graphs"].values():
            shutil.copy(exported.dir / graph["file"], tmp_path)
        return tmp_path / "manifest.json"

    monkeypatch.setattr(onnx_export, "export_model", fake_export)
    args = build_parser().parse_args(["export", "--weights", str(exported.checkpoint), "--out", str(tmp_path),
                                      "--int8"])
    assert args.func(args) == 0
    assert calls["checkpoint"] == exported.checkpoint and calls["int8"] is True and calls["calibration"] is None
    with_clip = build_parser().parse_args(["export", "--weights", str(exported.checkpoint), "--out", str(tmp_path),
                                           "--int8", "--calibration", "my-clip"])
    assert with_clip.func(with_clip) == 0 and calls["calibration"] == "my-clip"
    no_int8 = build_parser().parse_args(["export", "--weights", str(exported.checkpoint), "--out", str(tmp_path),
                                         "--calibration", "my-clip"])
    with pytest.raises(SystemExit, match="add --int8"):
        no_int8.func(no_int8)
    assert calls["cfg"] == exported.cfg
    state = exported.model.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in calls["model"].state_dict().items())
    assert "decoder.onnx" in capsys.readouterr().out


# ---- text mode (EchoTrack_RMOT): the text encoder graph instead of the audio encoder -------------------
def test_text_encoder_matches_pytorch_for_any_length(tiny_text_export):
    """``text_encoder.onnx`` fed by the torch-free tokenizer (echotrack.text) equals the PyTorch encoder fed
    by ``TextEncoder.tokenize``: short, long (truncated to max_text_tokens) and non-ASCII sentences."""
    from echotrack import text

    model, cfg = tiny_text_export.model, tiny_text_export.cfg
    max_tokens = cfg.query_encoder.max_text_tokens
    path = tiny_text_export.dir / "text_encoder.onnx"
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for sentence in ["a", "the red cars turning left", "der grüne Wagen rechts 🚗", "x" * 100,
                     *tiny_text_export.sentences[:2]]:
        ids = np.asarray([text.encode(sentence, max_tokens)], np.int64)  # [1, M]
        token_ids, token_mask = model.query_encoder.tokenize([sentence])
        np.testing.assert_array_equal(ids, token_ids.numpy())  # one byte rule for both
        assert ids.shape[1] == min(len(sentence.encode()) + 2, max_tokens)
        got = session.run(None, {"token_ids": ids, "token_padding_mask": np.zeros(ids.shape, bool)})
        with torch.inference_mode():
            want = model.encode_query(token_ids, token_mask)
        _assert_close(got, want)


def test_text_model_manifest_records_the_query_kind_and_the_tokenizer(tiny_text_export):
    out = tiny_text_export.dir
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["query"] == {"kind": "text", "graph": "text_encoder",
                                 "tokenizer": {"kind": "byte", "max_tokens": 32}}
    assert set(manifest["graphs"]) == {"text_encoder", "backbone", "fusion", "decoder"}
    assert not (out / "audio_encoder.onnx").exists()
    graph = manifest["graphs"]["text_encoder"]
    onnx.checker.check_model(str(out / graph["file"]), full_check=True)
    assert graph["sha256"] == file_sha256(out / graph["file"])
    io = {v["name"]: (v["shape"], v["dtype"]) for v in graph["inputs"] + graph["outputs"]}
    assert io == {"token_ids": ([1, "M"], "int64"), "token_padding_mask": ([1, "M"], "bool"),
                  "audio_features": ([1, "M", 32], "float32"), "audio_padding_mask": ([1, "M"], "bool")}
    fusion = {v["name"]: v["shape"] for v in manifest["graphs"]["fusion"]["inputs"]}
    assert fusion["audio_features"] == [1, "M", 32]  # the text tokens are the fusion's query tokens


def test_a_pretrained_hf_tokenizer_is_refused_naming_the_path(tmp_path):
    import transformers

    from export.onnx_export import query_spec

    bert = transformers.BertModel(transformers.BertConfig(
        vocab_size=300, hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
        max_position_embeddings=32), add_pooling_layer=False)
    bert.save_pretrained(tmp_path)
    cfg = load_config("tiny").replace(**{"query_encoder.kind": "text", "query_encoder.pretrained_path": str(tmp_path)})
    assert query_spec(build_echotrack(cfg), cfg)["tokenizer"] == {"kind": "byte", "max_tokens": 32}  # no files
    (tmp_path / "vocab.txt").write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "red", "car"]))
    model = build_echotrack(cfg)
    assert isinstance(model.query_encoder.tokenizer, transformers.PreTrainedTokenizerBase)
    with pytest.raises(ValueError, match="query_encoder.pretrained_path"):
        export_model(model, cfg, tmp_path / "onnx")
    assert not (tmp_path / "onnx").exists()  # refused before anything was written


def test_hota_cost_tracks_a_split_with_both_exports_and_bootstraps_the_difference(tiny_text_export, tmp_path,
                                                                                   monkeypatch):
    from export.quantize import hota_cost
    from model.evaluation.metrics import evaluate_predictions_dir

    def reuse_fp32(spec, path):
        shutil.copy(tiny_text_export.dir / spec.file, path)
        return path

    monkeypatch.setattr(onnx_export, "export_graph", reuse_fp32)
    export_model(tiny_text_export.model, tiny_text_export.cfg, tmp_path / "int8", int8=True)
    cost = hota_cost(tiny_text_export.dir, tmp_path / "int8", tiny_text_export.data, "test", tmp_path / "cost",
                     threads=1, progress=False, resamples=20)
    sequences = list_sequences(tiny_text_export.data, "test")
    assert cost["num_sequences"] == len(sequences) and cost["split"] == "test"
    for name in ("fp32", "int8"):
        predictions = tmp_path / "cost" / name / "predictions"
        assert sorted(p.stem for p in predictions.glob("*.txt")) == sorted(s.seq_name for s in sequences)
        assert any(p.stat().st_size for p in predictions.glob("*.txt"))  # the own-score thresholds give tracks
        scored = evaluate_predictions_dir(tiny_text_export.data, "test", predictions)["combined"]["HOTA"]
        assert abs(cost[name] - scored) < 1e-9
        assert json.loads((tmp_path / "cost" / name / "metrics.json").read_text())["backend"] == "onnx"
    assert abs(cost["cost"] - (cost["fp32"] - cost["int8"])) < 1e-9
    assert cost["cost_ci95"][0] <= cost["cost_ci95"][1]


def test_export_cli_hota_cost_needs_int8_and_writes_the_cost_into_the_manifest(exported, tmp_path, monkeypatch,
                                                                                capsys):
    import export.quantize

    exports, costs = [], []

    def fake_export(model, cfg, out_dir, source_checkpoint=None, int8=False, calibration=None):
        exports.append((Path(out_dir), int8))
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "manifest.json").write_text(json.dumps({**exported.manifest, "int8": int8}))
        for graph in exported.manifest["graphs"].values():
            shutil.copy(exported.dir / graph["file"], out_dir)
        return Path(out_dir) / "manifest.json"

    def fake_cost(fp32_dir, int8_dir, data, split, out_dir, threads=2, **_):
        costs.append((json.loads((Path(fp32_dir) / "manifest.json").read_text())["int8"], Path(int8_dir), split))
        return {"data": str(data), "split": split, "fp32": 40.0, "int8": 39.5, "cost": 0.5, "cost_ci95": [0.1, 0.9],
                "num_sequences": 3, "out": str(out_dir)}

    monkeypatch.setattr(onnx_export, "export_model", fake_export)
    monkeypatch.setattr(export.quantize, "hota_cost", fake_cost)
    data = exported.data
    no_int8 = build_parser().parse_args(["export", "--weights", str(exported.checkpoint), "--out", str(tmp_path),
                                         "--hota-cost", str(data)])
    with pytest.raises(SystemExit, match="add --int8"):
        no_int8.func(no_int8)
    assert not exports
    args = build_parser().parse_args(["export", "--weights", str(exported.checkpoint), "--out", str(tmp_path / "q"),
                                      "--int8", "--hota-cost", str(data), "--threads", "1"])
    assert args.func(args) == 0
    assert exports[0] == (tmp_path / "q", True) and exports[1][1] is False  # then the fp32 graphs, elsewhere
    assert costs == [(False, tmp_path / "q", "test")]
    manifest = json.loads((tmp_path / "q" / "manifest.json").read_text())
    assert manifest["int8_hota"]["cost"] == 0.5 and manifest["int8"] is True
    assert "int8 HOTA 39.50 against fp32 40.00" in capsys.readouterr().out
