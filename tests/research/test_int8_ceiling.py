"""research/int8_ceiling.py: fp32 against ONNX Runtime's integer kernels, and a statically quantized backbone."""

import argparse

import pytest

import int8_ceiling
from echotrack.models import DEFAULT_DIR


def test_product_rates_times_the_three_kernels_on_one_shape():
    rates = int8_ceiling.product_rates(64, 32, 16, threads=1, reps=2)
    assert set(rates) == {"fp32", "MatMulInteger", "DynamicQuantizeMatMul"} and all(r > 0 for r in rates.values())


def test_shapes_parse_as_m_k_n():
    assert int8_ceiling.parse_shape("1275x128X512") == (1275, 128, 512)
    with pytest.raises(argparse.ArgumentTypeError, match="MxKxN"):
        int8_ceiling.parse_shape("1275x128")


def test_the_static_backbone_runs_on_frames_it_was_not_calibrated_on(capsys):
    b = int8_ceiling.backbone_comparison(DEFAULT_DIR, threads=1, frames=4, rounds=1)
    assert b["calibration_frames"] == 2 and b["measured_frames"] == 2
    assert b["fp32_ms"] > 0 and b["int8_ms"] > 0 and 0 < b["relative_error"] < 1
    assert b["fp32_norms"] == 24  # the edge backbone's GroupNorms stay fp32 between the integer convolutions
    folded = int8_ceiling.backbone_comparison(DEFAULT_DIR, threads=1, frames=2, rounds=1, norm="frozen_bn")
    assert folded["norm"] == "frozen_bn" and folded["fp32_ms"] > 0 and folded["int8_ms"] > 0
    assert folded["fp32_norms"] == 4  # BatchNorm folds into the convolutions; only the input projection's stay
    int8_ceiling.main(["--threads", "1", "--shapes", "32x16x8", "--reps", "2"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("1 thread(s)") and lines[1].lstrip().startswith("32x16x8: fp32")
    assert "MatMulInteger" in lines[1] and "DynamicQuantizeMatMul" in lines[1] and len(lines) == 2


def test_the_static_backbone_export_loads_and_differs_only_in_its_backbone(tmp_path):
    import json

    import numpy as np
    import onnx

    from echotrack.engine import Engine

    out = tmp_path / "static"
    int8_ceiling.main(["--threads", "1", "--frames", "2", "--write-static-backbone", str(out)])
    original = json.loads((DEFAULT_DIR / "manifest.json").read_text())
    written = json.loads((out / "manifest.json").read_text())
    assert written["backbone_static_int8"]["calibration_frames"] == 2
    assert "Echo-Synth scenes rendered" in written["backbone_static_int8"]["calibration"]
    for name, graph in written["graphs"].items():
        same = graph["sha256"] == original["graphs"][name]["sha256"]
        assert same == (name != "backbone"), name
    ops = {node.op_type for node in onnx.load(str(out / "backbone.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    engine = Engine(out, threads=1)  # the manifest's hashes verify
    stream = engine.new_stream()
    stream.add_query("q", engine.encode_query(np.zeros(16000, np.float32)))
    stream.step(np.zeros((192, 320, 3), np.uint8))
