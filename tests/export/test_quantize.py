"""export/quantize.py: dynamic int8 of MatMul / Gemm weights, with narrow products kept fp32."""

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

import int8_sensitivity
from export.quantize import MIN_INNER_DIM, narrow_products, quantize_graph
from int8_sensitivity import output_errors


def _two_layer_model(path, narrow_in: int = 5, wide: int = 64):
    """``x [N, narrow_in] -> MatMul(narrow_in x wide) -> Relu -> Gemm(transB, wide x wide) -> y``."""
    rng = np.random.default_rng(0)
    w1 = numpy_helper.from_array(rng.normal(size=(narrow_in, wide)).astype(np.float32), "w_narrow")
    w2 = numpy_helper.from_array(rng.normal(size=(wide, wide)).astype(np.float32) / 8, "w_wide")
    nodes = [helper.make_node("MatMul", ["x", "w_narrow"], ["h"], name="narrow"),
             helper.make_node("Relu", ["h"], ["r"], name="relu"),
             helper.make_node("Gemm", ["r", "w_wide"], ["y"], name="wide", transB=1)]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, narrow_in])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, wide])], [w1, w2])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return model


def test_narrow_products_are_the_matmuls_and_gemms_with_few_input_features(tmp_path):
    assert narrow_products(_two_layer_model(tmp_path / "a.onnx")) == ["narrow"]
    assert narrow_products(_two_layer_model(tmp_path / "b.onnx", narrow_in=MIN_INNER_DIM)) == []
    # a transposed Gemm weight is [out, in]: its second dimension counts
    assert narrow_products(_two_layer_model(tmp_path / "c.onnx"), min_inner=65) == ["narrow", "wide"]


def test_quantize_graph_keeps_the_narrow_product_fp32_and_quantizes_the_rest(tmp_path):
    _two_layer_model(tmp_path / "fp32.onnx")
    quantize_graph(tmp_path / "fp32.onnx", tmp_path / "int8.onnx")
    graph = onnx.load(str(tmp_path / "int8.onnx")).graph
    ops = [n.op_type for n in graph.node]
    assert ops.count("MatMul") == 1 and "MatMulInteger" in ops  # the Gemm became an integer product
    assert next(n for n in graph.node if n.op_type == "MatMul").input[1] == "w_narrow"  # still the fp32 weight
    x = np.random.default_rng(1).normal(size=(7, 5)).astype(np.float32)
    fp32, int8 = (ort.InferenceSession(str(tmp_path / f), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
                  for f in ("fp32.onnx", "int8.onnx"))
    assert not np.array_equal(fp32, int8) and np.abs(fp32 - int8).max() < 0.05 * np.abs(fp32).max()


def test_sensitivity_errors_compare_logits_as_probabilities():
    ref = [[np.zeros(3), np.zeros(3)]]
    got = [[np.full(3, 100.0), np.full(3, 2.0)]]
    errors = output_errors(got, ref, ["refer_logits", "boxes"])
    assert abs(errors["refer_logits"] - 0.5) < 1e-9 and errors["boxes"] == 2.0


def test_sensitivity_script_prints_the_errors_of_each_int8_version_on_recorded_inputs(capsys):
    int8_sensitivity.main(["--graph", "fusion", "--frames", "2", "--per-node", "--top", "2"])
    lines = capsys.readouterr().out.splitlines()
    assert "2 recorded inputs" in lines[0] and "MatMul/Gemm" in lines[0]
    assert lines[1].lstrip().startswith("all quantized") and "fused_visual" in lines[1]
    assert lines[2].lstrip().startswith("narrow products fp32 (0)")  # the fusion graph has none
    errors = [float(line.split("fused_visual ")[1].split()[0]) for line in lines[1:3]]
    assert errors[0] > 0 and errors[0] == errors[1]  # no product kept fp32 either way: the same int8 graph
    assert lines[3].startswith("each product alone kept fp32") and len(lines) == 6
