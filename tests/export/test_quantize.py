"""export/quantize.py: dynamic int8 of MatMul / Gemm weights; narrow and few-row products kept fp32."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

import export.quantize
import int8_sensitivity
from export.quantize import (
    MIN_INNER_DIM,
    few_row_products,
    fold_constants,
    fp32_products,
    narrow_products,
    quantize_graph,
)
from int8_sensitivity import output_errors


def _save_model(path, nodes, x_shape, y_shape, initializers, opset: int):
    """Save and return the one-input (``x``), one-output (``y``) float model of ``nodes``."""
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, x_shape)],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, y_shape)], initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return model


def _two_layer_model(path, narrow_in: int = 5, wide: int = 64, rows=None):
    """``x [rows, narrow_in] -> MatMul(narrow_in x wide) -> Relu -> Gemm(transB, wide x wide) -> y``."""
    rng = np.random.default_rng(0)
    w1 = numpy_helper.from_array(rng.normal(size=(narrow_in, wide)).astype(np.float32), "w_narrow")
    w2 = numpy_helper.from_array(rng.normal(size=(wide, wide)).astype(np.float32) / 8, "w_wide")
    nodes = [helper.make_node("MatMul", ["x", "w_narrow"], ["h"], name="narrow"),
             helper.make_node("Relu", ["h"], ["r"], name="relu"),
             helper.make_node("Gemm", ["r", "w_wide"], ["y"], name="wide", transB=1)]
    return _save_model(path, nodes, [rows, narrow_in], [rows, wide], [w1, w2], opset=17)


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


def _packed_weight_model(path, rows: int = 300, width: int = 32):
    """``y = x @ split(w_packed)[0].T + x @ split(w_packed)[1].T``, as ``nn.MultiheadAttention`` exports its
    projections: the products' weights are computed in the graph from one packed initializer."""
    rng = np.random.default_rng(0)
    packed = numpy_helper.from_array(rng.normal(size=(2 * width, width)).astype(np.float32) / 8, "w_packed")
    sizes = numpy_helper.from_array(np.array([width, width], dtype=np.int64), "sizes")
    nodes = [helper.make_node("Split", ["w_packed", "sizes"], ["w_q", "w_k"], name="split", axis=0),
             helper.make_node("Transpose", ["w_q"], ["w_q_t"], name="transpose_q", perm=[1, 0]),
             helper.make_node("Transpose", ["w_k"], ["w_k_t"], name="transpose_k", perm=[1, 0]),
             helper.make_node("MatMul", ["x", "w_q_t"], ["q"], name="project_q"),
             helper.make_node("MatMul", ["x", "w_k_t"], ["k"], name="project_k"),
             helper.make_node("Add", ["q", "k"], ["y"], name="add")]
    return _save_model(path, nodes, [rows, width], [rows, width], [packed, sizes], opset=18)


def test_fold_constants_evaluates_weights_computed_from_initializers_and_keeps_the_other_nodes(tmp_path):
    model = _packed_weight_model(tmp_path / "packed.onnx")
    assert few_row_products(model) == [] and fp32_products(model) == []
    assert [n.name for n, _ in export.quantize._products(model)] == []  # the quantizer sees no constant weight
    assert fold_constants(model) == 3  # the Split and both Transposes
    assert [n.name for n in model.graph.node] == ["project_q", "project_k", "add"]
    assert {i.name for i in model.graph.initializer} == {"w_q_t", "w_k_t"}  # the packed weight is read no more
    assert [n.name for n, _ in export.quantize._products(model)] == ["project_q", "project_k"]
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(tmp_path / "folded.onnx"))
    x = np.random.default_rng(1).normal(size=(300, 32)).astype(np.float32)
    before, after = (ort.InferenceSession(str(tmp_path / f), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
                     for f in ("packed.onnx", "folded.onnx"))
    np.testing.assert_array_equal(before, after)


def test_fold_constants_keeps_nodes_whose_outputs_are_too_large(tmp_path):
    model = _packed_weight_model(tmp_path / "packed.onnx")
    assert fold_constants(model, max_elements=32 * 32 - 1) == 0
    assert len(model.graph.node) == 6


def test_fold_constants_keeps_a_node_that_onnx_reference_cannot_evaluate(tmp_path, monkeypatch):
    import onnx.reference

    class Failing:
        def __init__(self, model):
            raise NotImplementedError("no kernel")

    monkeypatch.setattr(onnx.reference, "ReferenceEvaluator", Failing)
    model = _packed_weight_model(tmp_path / "packed.onnx")
    assert fold_constants(model) == 0 and len(model.graph.node) == 6


def test_quantize_graph_quantizes_products_whose_weights_the_graph_computes(tmp_path):
    _packed_weight_model(tmp_path / "fp32.onnx")
    quantize_graph(tmp_path / "fp32.onnx", tmp_path / "int8.onnx", few_rows=True)  # 300 rows: enough
    ops = list(_int8_ops(tmp_path / "int8.onnx").values())
    assert "MatMul" not in ops and ops.count("MatMulInteger") == 2
    quantize_graph(tmp_path / "fp32.onnx", tmp_path / "kept.onnx", keep_fp32=["project_k"])  # names still match
    assert list(_int8_ops(tmp_path / "kept.onnx").values()).count("MatMulInteger") == 1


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
    # all but its four products over the frame's tokens (three of them read the attention's packed weights)
    assert lines[3].lstrip().startswith("export's rule, fp32 (10)")
    errors = [float(line.split("fused_visual ")[1].split()[0]) for line in lines[1:4]]
    assert errors[0] > 0 and errors[0] == errors[1]  # no product kept fp32 either way: the same int8 graph
    assert errors[2] != errors[0]
    assert lines[4].startswith("each product alone kept fp32") and len(lines) == 7


def _int8_ops(path):
    return {n.name: n.op_type for n in onnx.load(str(path)).graph.node}


def test_a_gemm_kept_fp32_by_its_name_stays_fp32(tmp_path):
    # onnxruntime.quantization renames every Gemm to "<name>_MatMul" before it reads nodes_to_exclude
    _two_layer_model(tmp_path / "fp32.onnx", narrow_in=32)
    quantize_graph(tmp_path / "fp32.onnx", tmp_path / "int8.onnx", keep_fp32=["wide"])
    ops = _int8_ops(tmp_path / "int8.onnx")
    assert ops.get("wide", ops.get("wide_MatMul")) in ("Gemm", "MatMul")
    assert "MatMulInteger" in ops.values()  # the other product was quantized
    x = np.random.default_rng(1).normal(size=(7, 32)).astype(np.float32)
    fp32, int8 = (ort.InferenceSession(str(tmp_path / f), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
                  for f in ("fp32.onnx", "int8.onnx"))
    assert not np.array_equal(fp32, int8)


def test_quantize_graph_refuses_an_export_that_quantized_a_kept_product(tmp_path, monkeypatch):
    import onnxruntime.quantization as q

    real = q.quantize_dynamic
    monkeypatch.setattr(q, "quantize_dynamic", lambda *a, nodes_to_exclude=None, **k: real(*a, **k))
    _two_layer_model(tmp_path / "fp32.onnx", narrow_in=32)
    with pytest.raises(RuntimeError, match="wide"):
        quantize_graph(tmp_path / "fp32.onnx", tmp_path / "int8.onnx", keep_fp32=["wide"])


def test_few_row_products_are_those_without_a_static_row_count_of_min_rows(tmp_path):
    rows = export.quantize.MIN_ROWS
    assert few_row_products(_two_layer_model(tmp_path / "a.onnx", rows=None)) == ["narrow", "wide"]  # dynamic
    assert few_row_products(_two_layer_model(tmp_path / "b.onnx", rows=rows - 1)) == ["narrow", "wide"]
    assert few_row_products(_two_layer_model(tmp_path / "c.onnx", rows=rows)) == []
    assert few_row_products(_two_layer_model(tmp_path / "d.onnx", rows="N")) == ["narrow", "wide"]  # symbolic


def test_fp32_products_adds_the_few_row_ones_only_when_asked(tmp_path):
    model = _two_layer_model(tmp_path / "a.onnx", rows=8)
    assert fp32_products(model) == ["narrow"]
    assert fp32_products(model, few_rows=True) == ["narrow", "wide"]
    quantize_graph(tmp_path / "a.onnx", tmp_path / "int8.onnx", few_rows=True)
    assert "MatMulInteger" not in _int8_ops(tmp_path / "int8.onnx").values()  # nothing ran over enough rows


def test_decision_flips_count_births_and_refer_crossings_that_differ():
    from echotrack.tracking import TrackLifecycle

    def logit(p):
        p = np.asarray(p, dtype=np.float64)
        return np.log(p / (1 - p))

    names = ["pred_logits", "pred_boxes_cxcywh", "refer_logits"]
    lifecycle = TrackLifecycle(det_threshold=0.75, refer_threshold=0.25, referred_det_threshold=0.5,
                               referred_det_refer=0.4)

    def outputs(cls, refer):  # one track query, then the detect queries
        return [logit(cls)[None, :, None], np.zeros((1, len(cls), 4)), logit(refer)[None]]

    feeds = [{"track_hs": np.zeros((1, 1, 8), np.float32)}]
    ref = [outputs([0.9, 0.8, 0.6, 0.3], [0.3, 0.1, 0.5, 0.9])]  # detect queries 1 and 2 are born
    got = [outputs([0.9, 0.7, 0.6, 0.6], [0.2, 0.1, 0.5, 0.9])]  # 1 is not, 3 is; the track's refer drops
    flips = int8_sensitivity.decision_flips(got, ref, feeds, names, lifecycle)
    assert flips == {"births": 2, "births_differ": 2, "refer_flips": 1}
    assert int8_sensitivity.decision_flips(ref, ref, feeds, names, lifecycle)["births_differ"] == 0


def test_split_inputs_are_recorded_every_nth_call(tiny_text_export):
    every_call = int8_sensitivity.record_split_feeds(tiny_text_export.dir, "decoder", tiny_text_export.data, "test",
                                                     every=1, threads=1)
    every_other = int8_sensitivity.record_split_feeds(tiny_text_export.dir, "decoder", tiny_text_export.data,
                                                      "test", every=2, threads=1)
    assert len(every_call) > 2 and len(every_other) == (len(every_call) + 1) // 2
    assert all(np.array_equal(a["fused_visual"], b["fused_visual"]) for a, b in zip(every_other, every_call[::2]))
