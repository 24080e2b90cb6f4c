"""``echotrack export --int8``: dynamic int8 quantization with ``onnxruntime.quantization``.

Only ``MatMul`` / ``Gemm`` weights are quantized (signed int8 with one scale per output channel;
activations are quantized per run from their observed range), which is where the transformer-shaped
graphs -- audio encoder, fusion, decoder -- spend their time. Per-channel scales cost nothing measurable
against per-tensor ones and halve the error: on the demo clip's real decoder inputs, the class logits'
max error relative to their range is 0.044 against 0.077 per tensor. The backbone's convolutions stay
fp32: dynamic ``ConvInteger`` is not known to beat ORT's fp32 convolutions on CPU; quantize them only
once measured faster.
The accuracy cost (HOTA) is measured by ``echotrack eval --backend onnx`` on the int8 export.
"""

from __future__ import annotations

from pathlib import Path


def quantize_graph(fp32_path: str | Path, int8_path: str | Path) -> Path:
    """Write the int8 version of the ONNX file ``fp32_path`` to ``int8_path``."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    int8_path = Path(int8_path)
    quantize_dynamic(str(fp32_path), str(int8_path), op_types_to_quantize=["MatMul", "Gemm"],
                     weight_type=QuantType.QInt8, per_channel=True)
    onnx.checker.check_model(str(int8_path), full_check=True)
    return int8_path
