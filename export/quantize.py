"""``echotrack export --int8``: dynamic int8 quantization with ``onnxruntime.quantization``.

Only ``MatMul`` / ``Gemm`` weights are quantized (signed int8 with one scale per output channel;
activations are quantized per run from their observed range), which is where the transformer-shaped
graphs -- audio encoder, fusion, decoder -- spend their time. Per-channel scales cost nothing measurable
against per-tensor ones and halve the error: on the demo clip's real decoder inputs, the class logits'
max error relative to their range is 0.044 against 0.077 per tensor. The backbone's convolutions stay
fp32: dynamic ``ConvInteger`` is not known to beat ORT's fp32 convolutions on CPU; quantize them only
once measured faster.

Narrow products stay fp32: a ``MatMul`` / ``Gemm`` whose weight has fewer than ``MIN_INNER_DIM`` input
features costs nothing, and quantizing its few inputs with one per-run scale is where int8 hurts most. In
the bundled model these are the motion descriptor's first layer (``model/heads.py``, 5 inputs: a track's
few-pixel shift next to the 1 that marks it). On the demo clip's recorded decoder inputs, keeping that
layer fp32 cuts the mean refer-probability error of the int8 decoder from 0.021 to 0.0067; no other of
the decoder's 88 products, kept fp32 alone, moved it by more than 0.0005 (``scripts/int8_sensitivity.py``).
The accuracy cost (HOTA) is measured by ``echotrack eval --backend onnx`` on the int8 export.
"""

from __future__ import annotations

from pathlib import Path

MIN_INNER_DIM = 16


def narrow_products(model, min_inner: int = MIN_INNER_DIM) -> list[str]:
    """Names of the ``MatMul`` / ``Gemm`` nodes of ``model`` (an ``onnx.ModelProto``) whose constant weight
    has fewer than ``min_inner`` input features."""
    weights = {init.name: list(init.dims) for init in model.graph.initializer}
    narrow = []
    for node in model.graph.node:
        if node.op_type not in ("MatMul", "Gemm") or len(node.input) < 2 or node.input[1] not in weights:
            continue
        dims = weights[node.input[1]]
        if len(dims) != 2:
            continue
        trans_b = node.op_type == "Gemm" and any(a.name == "transB" and a.i for a in node.attribute)
        if (dims[1] if trans_b else dims[0]) < min_inner:
            narrow.append(node.name)
    return narrow


def quantize_graph(fp32_path: str | Path, int8_path: str | Path, keep_fp32: list[str] | None = None) -> Path:
    """Write the int8 version of the ONNX file ``fp32_path`` to ``int8_path``; the nodes named in ``keep_fp32``
    stay fp32 (default: the narrow products)."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    int8_path = Path(int8_path)
    if keep_fp32 is None:
        keep_fp32 = narrow_products(onnx.load(str(fp32_path)))
    quantize_dynamic(str(fp32_path), str(int8_path), op_types_to_quantize=["MatMul", "Gemm"],
                     weight_type=QuantType.QInt8, per_channel=True, nodes_to_exclude=keep_fp32)
    onnx.checker.check_model(str(int8_path), full_check=True)
    return int8_path
