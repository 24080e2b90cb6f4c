"""``echotrack export --int8``: dynamic int8 quantization with ``onnxruntime.quantization``.

Only ``MatMul`` / ``Gemm`` weights are quantized dynamically (signed int8 with one scale per output channel;
activations are quantized per run from their observed range), which is where the transformer-shaped
graphs -- audio encoder, fusion, decoder -- spend their time. Per-channel scales cost no time against
per-tensor ones and give a clearly smaller error on real decoder inputs.

Which products stay fp32 (:func:`fp32_products`):

- *Narrow products*: a ``MatMul`` / ``Gemm`` whose weight has fewer than ``MIN_INNER_DIM`` input features
  costs nothing, and quantizing its few inputs with one per-run scale is where int8 hurts most. In the
  bundled model these are the motion descriptor's first layer (``model/network/heads.py``, 5 inputs: a track's
  few-pixel shift next to the 1 that marks it).
- *Few-row products of the per-frame graphs* (``few_rows=True``: fusion and decoder): int8 pays only on the
  products over the frame's visual tokens (a static ``1,275 x 128`` input at ``edge``). The others run on
  the queries (``T + 40`` rows), the audio tokens or a single row: they cost little, and one per-run scale
  over a handful of query rows is where the class and refer scores move. A product stays fp32 unless its
  input's row count is static and at least ``MIN_ROWS``. Keeping them fp32 lowers the int8 decoder's error
  against fp32 in the class and refer probabilities and the boxes (``research/int8_sensitivity.py --graph
  decoder`` measures it on recorded decoder inputs) without slowing the decoder graph.

*The backbone* is quantized statically (:func:`quantize_backbone`: QDQ, int8 weights per channel, uint8
activations whose percentile ranges are calibrated on ``CALIBRATION_FRAMES`` frames: by default rendered
Echo-Synth scenes, or a dataset's training frames, or a clip; :func:`calibration_images`). Dynamic
``ConvInteger`` is not known to beat ORT's fp32 convolutions on CPU. A backbone whose normalisation folds into
its convolutions (``backbone.norm``: ``frozen_bn`` or ``affine_bn``) gains most. A GroupNorm one (the ``edge``
preset's, the bundle's) keeps a fp32 normalisation between every two integer convolutions and gains less.
Ranges from a single clip cost far more accuracy than ranges from many scenes, hence rendered scenes by
default.

*Weights computed in the graph.* ``nn.MultiheadAttention`` keeps its query, key and value projections in one
packed weight, so the exported graph slices (``Split``) and transposes it before each ``MatMul``: ONNX Runtime
folds that when it loads the graph, but the quantizer sees no constant weight and would leave those products
fp32: in Bi-FCFM two of its four products over the frame's visual tokens (``a2v_attention``'s query projection
and ``v2a_attention``'s key and value projection, three fifths of their multiply-adds).
:func:`fold_constants` evaluates such constant subgraphs into initializers first (every other node keeps its
name, so ``keep_fp32`` lists still match), so that those products are quantized too.

``onnxruntime.quantization`` rewrites every ``Gemm`` into ``<name>_MatMul`` + ``Add`` before it reads
``nodes_to_exclude``, so a ``Gemm`` excluded by its own name alone would be quantized anyway.
:func:`quantize_graph` passes both names and checks the result.
The accuracy cost (HOTA) is measured by ``echotrack eval --backend onnx`` on the int8 export.
"""

from __future__ import annotations

import contextlib
import io
import math
import tempfile
from pathlib import Path

from export.quiet import quiet

MIN_INNER_DIM = 16
MIN_ROWS = 256
FOLD_MAX_ELEMENTS = 1 << 22
# quantize_dynamic logs this on every graph; the products it would affect are found on the folded graph here
PRE_PROCESS_ADVICE = "Please consider to run pre-processing before quantization"
# The stem's max-pooling stays fp32 between a DequantizeLinear and a QuantizeLinear: ONNX Runtime's uint8
# MaxPool made the int8 backbone slower than leaving it out.
BACKBONE_INT8_OPS = ("Conv", "Relu", "Add")
CALIBRATION_FRAMES = 64
CALIBRATION_FRAMES_PER_SCENE = 4
CALIBRATION_SEED = 3000  # the test set is seed 1000, validation 2000
CALIBRATION_SIZE_HW = (192, 320)  # Echo-Synth's frame size; frames are resized to the model's input


def _products(model):
    """``(node, weight dims)`` of the ``MatMul`` / ``Gemm`` nodes of ``model`` with a constant 2-D weight."""
    weights = {init.name: list(init.dims) for init in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type in ("MatMul", "Gemm") and len(node.input) >= 2 and len(weights.get(node.input[1], [])) == 2:
            yield node, weights[node.input[1]]


def narrow_products(model, min_inner: int = MIN_INNER_DIM) -> list[str]:
    """Names of the ``MatMul`` / ``Gemm`` nodes of ``model`` (an ``onnx.ModelProto``) whose constant weight
    has fewer than ``min_inner`` input features."""
    narrow = []
    for node, dims in _products(model):
        trans_b = node.op_type == "Gemm" and any(a.name == "transB" and a.i for a in node.attribute)
        if (dims[1] if trans_b else dims[0]) < min_inner:
            narrow.append(node.name)
    return narrow


def few_row_products(model, min_rows: int | None = None) -> list[str]:
    """Names of the ``MatMul`` / ``Gemm`` nodes of ``model`` with a constant weight whose input does not have
    a static row count (the product of all but its last dimension) of at least ``min_rows`` (default
    ``MIN_ROWS``), by ONNX shape inference."""
    import onnx

    min_rows = MIN_ROWS if min_rows is None else min_rows
    inferred = onnx.shape_inference.infer_shapes(model).graph
    shapes = {}
    for value in list(inferred.input) + list(inferred.value_info):
        dims = value.type.tensor_type.shape.dim
        shapes[value.name] = [d.dim_value if d.HasField("dim_value") else None for d in dims]
    few = []
    for node, _ in _products(model):
        shape = shapes.get(node.input[0])
        if not shape or None in shape[:-1] or math.prod(shape[:-1]) < min_rows:
            few.append(node.name)
    return few


def fp32_products(model, few_rows: bool = False) -> list[str]:
    """The products the int8 export keeps fp32: the narrow ones, and with ``few_rows`` the few-row ones."""
    keep = set(narrow_products(model))
    if few_rows:
        keep |= set(few_row_products(model))
    return [node.name for node, _ in _products(model) if node.name in keep]


def fold_constants(model, max_elements: int = FOLD_MAX_ELEMENTS) -> int:
    """Replace, in place, every node of ``model`` (an ``onnx.ModelProto``) whose inputs are all constants by
    initializers holding its outputs, evaluated with ``onnx.reference``; returns how many nodes were folded.

    Nodes with an output of more than ``max_elements`` elements, outside the default domain, producing a graph
    output or that ``onnx.reference`` cannot evaluate are kept. Every node that remains keeps its name, and
    initializers no node reads any more are dropped."""
    import numpy as np
    from onnx import helper, numpy_helper
    from onnx.reference import ReferenceEvaluator

    graph = model.graph
    constants = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
    graph_outputs = {out.name for out in graph.output}
    opsets = [o for o in model.opset_import if o.domain in ("", "ai.onnx")]
    kept, new_inits = [], []
    for node in graph.node:
        inputs = [name for name in node.input if name]
        foldable = (node.domain in ("", "ai.onnx") and (inputs or node.op_type == "Constant")
                    and all(name in constants for name in inputs) and not graph_outputs & set(node.output)
                    and not any(attr.type == attr.GRAPH for attr in node.attribute))
        if foldable:
            single = helper.make_model(helper.make_graph(
                [node], "fold", [helper.make_tensor_value_info(n, helper.np_dtype_to_tensor_dtype(constants[n].dtype),
                                                              constants[n].shape) for n in dict.fromkeys(inputs)],
                [helper.make_empty_tensor_value_info(out) for out in node.output]), opset_imports=opsets)
            try:
                values = ReferenceEvaluator(single).run(None, {n: constants[n] for n in inputs})
            except Exception:  # an operator onnx.reference cannot evaluate: ONNX Runtime still folds it itself
                values = None
            if values is not None and all(np.asarray(v).size <= max_elements for v in values):
                for name, value in zip(node.output, values):
                    constants[name] = np.asarray(value)
                    new_inits.append(numpy_helper.from_array(constants[name], name))
                continue
        kept.append(node)
    folded = len(graph.node) - len(kept)
    if folded:
        read = {name for node in kept for name in node.input} | graph_outputs
        inits = [init for init in list(graph.initializer) + new_inits if init.name in read]
        del graph.node[:], graph.initializer[:]
        graph.node.extend(kept)
        graph.initializer.extend(inits)
    return folded


def quantize_graph(fp32_path: str | Path, int8_path: str | Path, keep_fp32: list[str] | None = None,
                   few_rows: bool = False) -> Path:
    """Write the int8 version of the ONNX file ``fp32_path`` to ``int8_path``, its constant subgraphs folded
    first (:func:`fold_constants`); the nodes named in ``keep_fp32`` stay fp32 (default: :func:`fp32_products`
    with ``few_rows``). Raises ``RuntimeError`` if one of them was quantized all the same."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    int8_path = Path(int8_path)
    model = onnx.load(str(fp32_path))
    fold_constants(model)
    if keep_fp32 is None:
        keep_fp32 = fp32_products(model, few_rows=few_rows)
    # quantize_dynamic renames each Gemm to "<name>_MatMul" before it matches nodes_to_exclude
    exclude = sorted({name for kept in keep_fp32 for name in (kept, f"{kept}_MatMul")})
    with tempfile.TemporaryDirectory(prefix="echotrack-quantize-") as tmp, quiet(root_messages=[PRE_PROCESS_ADVICE]):
        folded = Path(tmp) / Path(fp32_path).name
        onnx.save(model, str(folded))
        quantize_dynamic(str(folded), str(int8_path), op_types_to_quantize=["MatMul", "Gemm"],
                         weight_type=QuantType.QInt8, per_channel=True, nodes_to_exclude=exclude)
    onnx.checker.check_model(str(int8_path), full_check=True)
    float_products = {node.name for node in onnx.load(str(int8_path)).graph.node if node.op_type in ("MatMul", "Gemm")}
    quantized = [kept for kept in keep_fp32 if kept not in float_products and f"{kept}_MatMul" not in float_products]
    if quantized:
        raise RuntimeError(f"{int8_path}: products meant to stay fp32 were quantized: {quantized}")
    return int8_path


def hota_cost(fp32_dir: str | Path, int8_dir: str | Path, data: str | Path, split: str, out_dir: str | Path,
              threads: int = 2, progress: bool = True, resamples: int = 1000) -> dict:
    """The HOTA that the int8 export ``int8_dir`` loses against the fp32 export ``fp32_dir`` on ``split`` of
    ``data`` (``echotrack export --int8 --hota-cost DATA``).

    Both are tracked by the engine exactly as ``echotrack eval --backend onnx`` does, their metrics and
    predictions written to ``out_dir/fp32`` and ``out_dir/int8``; a paired bootstrap over the sequences
    (``model.evaluation.metrics.paired_bootstrap``) gives the cost's 95 % interval. Returns ``{"data", "split",
    "fp32", "int8", "cost" (fp32 - int8), "cost_ci95": [low, high], "num_sequences", "out"}``.
    """
    from model.evaluation.metrics import evaluate_predictions_dir, paired_bootstrap
    from model.evaluation.run import run_eval

    out_dir = Path(out_dir)
    raw = {}
    for name, model_dir in (("fp32", fp32_dir), ("int8", int8_dir)):
        report = run_eval(data, split, out=out_dir / name, threads=threads, progress=progress, backend="onnx",
                          model_dir=model_dir)
        raw[name] = evaluate_predictions_dir(data, split, report["predictions"], include_raw=True)["raw"]
    boot = paired_bootstrap(raw["fp32"], raw["int8"], resamples=resamples)
    return {"data": str(data), "split": split, "fp32": boot["a"], "int8": boot["b"], "cost": -boot["diff"],
            "cost_ci95": [-boot["ci_high"], -boot["ci_low"]], "num_sequences": boot["num_sequences"],
            "out": str(out_dir)}


def calibration_images(source: str | Path | None = None, frames: int = CALIBRATION_FRAMES) -> tuple[list, str]:
    """``frames`` RGB uint8 images for a static int8 backbone's ranges, and what they are.

    ``source``: ``None`` renders them (``frames / CALIBRATION_FRAMES_PER_SCENE`` Echo-Synth scenes of seed
    ``CALIBRATION_SEED``, none of the test or validation sets', ``model.data.synth.render_frames``: the
    bundled model's domain); an Echo-KITTI dataset root (``KITTI/training/image_02``) gives frames evenly
    spaced over its training sequences (``model.data.datasets.training_frames``); any other directory is a
    clip (the layout ``echotrack demo --clip`` reads) whose first ``frames`` frames are taken. A single clip
    is one scene, and its ranges fit other scenes' features much worse than ranges from training frames do.
    """
    from echotrack.preprocess import read_image

    if source is None:
        from model.data.synth import render_frames

        scenes = max(1, math.ceil(frames / CALIBRATION_FRAMES_PER_SCENE))
        images = render_frames(scenes, CALIBRATION_FRAMES_PER_SCENE, CALIBRATION_SIZE_HW, seed=CALIBRATION_SEED)
        return images[:frames], f"{scenes} Echo-Synth scenes rendered (seed {CALIBRATION_SEED})"
    source = Path(source)
    if (source / "KITTI" / "training" / "image_02").is_dir():
        from model.data.datasets import training_frames

        paths = training_frames(source)
        picked = [paths[i * len(paths) // min(frames, len(paths))] for i in range(min(frames, len(paths)))]
        return [read_image(path) for path in picked], f"training frames of {source}"
    from echotrack.demo import find_clip

    return [read_image(path) for path in find_clip(source).frame_paths[:frames]], f"clip {source}"


def calibration_feeds(image_hw: tuple[int, int], pixel_mean, pixel_std, source: str | Path | None = None,
                      frames: int = CALIBRATION_FRAMES) -> tuple[list[dict], str]:
    """The backbone graph's inputs (``{"image": [1, 3, H, W]}``) for :func:`calibration_images` of ``source``,
    preprocessed as the engine does (``image_hw``, ``pixel_mean``, ``pixel_std``: a config's ``input`` or a
    manifest's ``preprocessing``), and what they are."""
    import numpy as np

    from echotrack.preprocess import preprocess_rgb

    images, what = calibration_images(source, frames)
    return [{"image": preprocess_rgb(image, tuple(image_hw), pixel_mean, pixel_std)[None].astype(np.float32)}
            for image in images], what


def quantize_backbone(fp32_path: str | Path, int8_path: str | Path, calibration: list[dict],
                      method: str = "percentile") -> Path:
    """The backbone graph ``fp32_path`` quantized statically into ``int8_path``: QDQ, int8 weights per channel,
    uint8 activations whose ranges are measured on the ``calibration`` feeds (``method``: ``"percentile"``,
    each range the 0.001 to 99.999 percentile, or ``"minmax"``); its convolutions, ReLUs and residual
    additions (``BACKBONE_INT8_OPS``). Percentile ranges, which ignore the rarest activations, move the
    features less than min-max ones."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Feeds(CalibrationDataReader):
        def __init__(self) -> None:
            self._feeds = iter(calibration)

        def get_next(self):
            return next(self._feeds, None)

    if not calibration:
        raise ValueError("quantize_backbone needs at least one calibration frame")
    methods = {"percentile": CalibrationMethod.Percentile, "minmax": CalibrationMethod.MinMax}
    if method not in methods:
        raise ValueError(f"calibration method {method!r}: expected one of {sorted(methods)}")
    int8_path = Path(int8_path)
    with tempfile.TemporaryDirectory(prefix="echotrack-quantize-") as tmp:
        prepared = Path(tmp) / "backbone-prepared.onnx"
        quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
        # the histogram calibrators print their progress to stdout: keep it off the callers' own output
        with contextlib.redirect_stdout(io.StringIO()):
            quantize_static(str(prepared), str(int8_path), Feeds(), quant_format=QuantFormat.QDQ,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
                            calibrate_method=methods[method],
                            op_types_to_quantize=list(BACKBONE_INT8_OPS))
    onnx.checker.check_model(str(int8_path), full_check=True)
    return int8_path
