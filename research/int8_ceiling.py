"""How much faster int8 can make the model on this CPU: ONNX Runtime's integer kernels against fp32.

Issue 4 asks for int8 >= 1.3x fp32 end to end. This prints what bounds it:

1. *Products.* For each ``MxKxN`` shape (default: a 1024-cube and the decoder's products over the 1,275
   visual tokens), ONNX Runtime's fp32 ``MatMul``; the int8 kernel alone (``MatMulInteger``, uint8 x int8,
   its input already quantized: what a statically quantized graph runs); and ``DynamicQuantizeMatMul``
   (fp32 in and out, the input quantized on every call: what ``echotrack export --int8`` runs). GFLOP/s
   (GOP/s for the integer kernel) and the ratio to fp32, best of ``--reps`` runs.
2. *Backbone* (``--backbone``): the export's backbone graph quantized statically (``quantize_static``, QDQ,
   per-channel int8 weights, uint8 activations with MinMax ranges from the first half of the demo clip's
   frames; convolutions, ReLUs and residual additions), timed against fp32 on the other half
   in interleaved rounds, with the features' mean error relative to their mean magnitude.

    python research/int8_ceiling.py --backbone
    python research/int8_ceiling.py --write-static-backbone runs/static-backbone   # then echotrack eval on it

Findings (DEVELOPERS.md, "Performance notes"): the integer kernel is about 2x fp32 on session 28's CPU and
3.6-4.2x on session 29's (AVX-512 VNNI); the per-call quantization keeps 1.4-1.7x (1.8-2.7x) of fp32 on the
decoder's shapes, but the products are only about 30 % of the decoder graph's time. The ``edge`` backbone's
GroupNorm after every convolution stays fp32 between the integer convolutions, which holds its static int8
version to about 1.2x. Calibrated on the demo clip alone its features moved by half and it cost 9 HOTA on
the test set (``--write-static-backbone --calibration demo``); from rendered scenes (the default) they move by
10 % and it costs 0.12 (DEVELOPERS.md, "Sessions 30-31"). ``--backbone-norm frozen_bn`` times a backbone of
the same shape whose BatchNorm folds into the convolutions (random weights): 1.37x (session 28) to 2.09x
(session 29) over its own fp32, which is itself 1.4-1.5x faster than the GroupNorm one.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from echotrack.engine import session_options
from echotrack.models import DEFAULT_DIR
from export.quantize import quantize_backbone
from profile_graph import graph_session, record_feeds

DEFAULT_SHAPES = ("1024x1024x1024", "1275x128x128", "1275x128x512", "1275x512x128")


def _session(nodes, inputs, outputs, initializers, threads: int) -> ort.InferenceSession:
    graph = helper.make_graph(nodes, "product", inputs, outputs, initializers)
    opsets = [helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)]
    model = helper.make_model(graph, opset_imports=opsets)
    model.ir_version = 8
    return ort.InferenceSession(model.SerializeToString(), session_options(threads, "product"),
                                providers=["CPUExecutionProvider"])


def _best_ms(session: ort.InferenceSession, feed: dict[str, np.ndarray], reps: int) -> float:
    for _ in range(2):
        session.run(None, feed)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        session.run(None, feed)
        times.append(1e3 * (time.perf_counter() - t0))
    return min(times)


def product_rates(m: int, k: int, n: int, threads: int, reps: int = 20) -> dict[str, float]:
    """G(FL)OP/s of ``[m, k] x [k, n]`` as fp32 ``MatMul``, ``MatMulInteger`` and ``DynamicQuantizeMatMul``."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(m, k)).astype(np.float32)
    x_u8 = rng.integers(0, 256, size=(m, k)).astype(np.uint8)
    w = numpy_helper.from_array(rng.normal(size=(k, n)).astype(np.float32), "w")
    w_s8 = numpy_helper.from_array(rng.integers(-127, 128, size=(k, n)).astype(np.int8), "w_s8")
    scale = numpy_helper.from_array(np.full(n, 0.01, np.float32), "scale")
    zero = numpy_helper.from_array(np.zeros(n, np.int8), "zero")

    def io(name, dtype, shape):
        return helper.make_tensor_value_info(name, dtype, shape)

    sessions = {
        "fp32": (_session([helper.make_node("MatMul", ["x", "w"], ["y"])], [io("x", TensorProto.FLOAT, [m, k])],
                          [io("y", TensorProto.FLOAT, [m, n])], [w], threads), {"x": x}),
        "MatMulInteger": (_session([helper.make_node("MatMulInteger", ["x", "w_s8"], ["y"])],
                                   [io("x", TensorProto.UINT8, [m, k])], [io("y", TensorProto.INT32, [m, n])],
                                   [w_s8], threads), {"x": x_u8}),
        "DynamicQuantizeMatMul": (_session([helper.make_node("DynamicQuantizeMatMul", ["x", "w_s8", "scale", "zero"],
                                                             ["y"], domain="com.microsoft")],
                                           [io("x", TensorProto.FLOAT, [m, k])], [io("y", TensorProto.FLOAT, [m, n])],
                                           [w_s8, scale, zero], threads), {"x": x}),
    }
    ops = 2.0 * m * k * n
    return {name: ops / (1e6 * _best_ms(s, feed, reps)) for name, (s, feed) in sessions.items()}


def frozen_bn_backbone(model_dir: Path, out_path: Path, seed: int = 0) -> Path:
    """The backbone graph of ``model_dir``'s config with ``backbone.norm = frozen_bn``: random weights and
    BatchNorm statistics (variances 0.5-2, means +-0.1), for timing only. Its per-channel affine norm can
    fold into the convolutions, which GroupNorm cannot; no such model is trained (``edge`` uses GroupNorm)."""
    import torch

    from echotrack.config import EchoTrackConfig
    from echotrack.engine import read_manifest
    from export.onnx_export import export_graph, graph_specs
    from model.network.backbone import FrozenBatchNorm2d
    from model.network.echotrack import build_echotrack

    cfg = EchoTrackConfig.from_dict(read_manifest(model_dir)["config"]).replace(**{"backbone.norm": "frozen_bn"})
    torch.manual_seed(seed)
    model = build_echotrack(cfg).eval()
    for module in model.modules():
        if isinstance(module, FrozenBatchNorm2d):
            module.running_var.uniform_(0.5, 2.0)
            module.running_mean.normal_(0.0, 0.1)
    spec = next(s for s in graph_specs(model, cfg) if s.name == "backbone")
    return export_graph(spec, out_path)


def backbone_comparison(model_dir: Path, threads: int, frames: int, rounds: int,
                        norm: str = "bundle") -> dict[str, Any]:
    """fp32 and static-int8 backbone: median ms per frame over interleaved rounds, and the relative error.
    ``norm="frozen_bn"``: a backbone of the same shape with foldable BatchNorm (:func:`frozen_bn_backbone`)
    instead of ``model_dir``'s own, on the same frames."""
    feeds = record_feeds(model_dir, "backbone", threads, frames)
    calibration, measured = feeds[: len(feeds) // 2], feeds[len(feeds) // 2:]
    with tempfile.TemporaryDirectory(prefix="echotrack-int8-") as tmp:
        fp32_path = (frozen_bn_backbone(model_dir, Path(tmp) / "fp32-backbone.onnx") if norm == "frozen_bn"
                     else model_dir / "backbone.onnx")
        int8_path = quantize_backbone(fp32_path, Path(tmp) / "backbone.onnx", calibration)
        norms = sum(n.op_type in ("InstanceNormalization", "GroupNormalization")
                    for n in onnx.load(str(int8_path)).graph.node)
        sessions = {"fp32": graph_session(fp32_path, threads), "int8": graph_session(int8_path, threads)}
        outputs = {name: [s.run(None, f)[0] for f in measured] for name, s in sessions.items()}
        times: dict[str, list[float]] = {name: [] for name in sessions}
        for _ in range(rounds):
            for name, s in sessions.items():
                t0 = time.perf_counter()
                for f in measured:
                    s.run(None, f)
                times[name].append(1e3 * (time.perf_counter() - t0) / len(measured))
    error = float(np.mean([np.abs(q - r).mean() / np.abs(r).mean() for q, r in zip(outputs["int8"], outputs["fp32"])]))
    fp32_ms, int8_ms = float(np.median(times["fp32"])), float(np.median(times["int8"]))
    return {"fp32_ms": fp32_ms, "int8_ms": int8_ms, "speedup": fp32_ms / int8_ms, "relative_error": error,
            "fp32_norms": norms, "norm": norm,
            "calibration_frames": len(calibration), "measured_frames": len(measured)}


def write_static_backbone(model_dir: Path, out_dir: Path, threads: int, frames: int,
                          calibration: str | None = None) -> Path:
    """A copy of the export ``model_dir`` (its graphs and manifest) whose backbone alone is statically int8
    (``export.quantize.quantize_backbone``, as ``echotrack export --int8``), the manifest's hash updated: what
    the backbone's int8 costs in accuracy, by ``echotrack eval --backend onnx --model out_dir``. Its ranges
    come from ``frames`` frames of ``calibration``: ``"demo"`` (the demo clip's, as streamed by the engine:
    session 29's figures) or what ``export.quantize.calibration_images`` reads (``None``: rendered Echo-Synth
    scenes, as ``export --int8``)."""
    import json
    import shutil

    from echotrack.engine import read_manifest
    from echotrack.model_format import MANIFEST, file_sha256

    manifest = read_manifest(model_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for graph in manifest["graphs"].values():
        if graph["file"] != "backbone.onnx":
            shutil.copyfile(model_dir / graph["file"], out_dir / graph["file"])
    if calibration == "demo":
        feeds, source = record_feeds(model_dir, "backbone", threads, frames), "the first demo frames"
    else:
        from export.quantize import calibration_feeds

        pre = manifest["preprocessing"]
        feeds, source = calibration_feeds(pre["image_hw"], pre["pixel_mean"], pre["pixel_std"], calibration, frames)
    target = out_dir / manifest["graphs"]["backbone"]["file"]
    quantize_backbone(model_dir / manifest["graphs"]["backbone"]["file"], target, feeds)
    manifest["graphs"]["backbone"]["sha256"] = file_sha256(target)
    manifest["backbone_static_int8"] = {"calibration": source, "calibration_frames": len(feeds),
                                        "from": str(model_dir)}
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return out_dir


def parse_shape(text: str) -> tuple[int, int, int]:
    try:
        m, k, n = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"shape must be MxKxN, got {text!r}") from None
    return m, k, n


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--shapes", type=parse_shape, nargs="+", default=[parse_shape(s) for s in DEFAULT_SHAPES])
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--backbone", action="store_true", help="also quantize the backbone statically and time it")
    p.add_argument("--backbone-norm", choices=("bundle", "frozen_bn"), default="bundle",
                   help="frozen_bn: time a backbone of the same shape with foldable BatchNorm (random weights)")
    p.add_argument("--model", type=Path, default=DEFAULT_DIR, help="an fp32 export directory (default: the bundle)")
    p.add_argument("--frames", type=int, default=40, help="demo frames for --backbone: half calibrate, half measure")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--write-static-backbone", type=Path, metavar="DIR",
                   help="write a copy of --model with only its backbone statically int8 (calibrated on --frames "
                        "frames of --calibration) for `echotrack eval --backend onnx --model DIR`, and exit")
    p.add_argument("--calibration", default=None, metavar="DATA|CLIP|demo",
                   help="with --write-static-backbone: a dataset root, a clip, or 'demo' (the demo clip as streamed); "
                        "default: rendered Echo-Synth scenes, as `echotrack export --int8`")
    args = p.parse_args(argv)
    if args.write_static_backbone is not None:
        out = write_static_backbone(args.model, args.write_static_backbone, max(args.threads), args.frames,
                                    args.calibration)
        print(f"{out}: {args.model}'s graphs, the backbone statically int8; measure it with "
              f"`echotrack eval --backend onnx --model {out}`")
        return

    for threads in args.threads:
        print(f"{threads} thread(s): G(FL)OP/s, and the ratio to fp32")
        for m, k, n in args.shapes:
            rates = product_rates(m, k, n, threads, args.reps)
            cells = [f"fp32 {rates['fp32']:6.1f}"] + [f"{name} {rates[name]:6.1f} ({rates[name] / rates['fp32']:.2f}x)"
                                                     for name in ("MatMulInteger", "DynamicQuantizeMatMul")]
            print(f"  {m}x{k}x{n}: " + "  ".join(cells))
        if args.backbone:
            b = backbone_comparison(args.model, threads, args.frames, args.rounds, args.backbone_norm)
            what = "backbone" if b["norm"] == "bundle" else "frozen-BN backbone (random weights)"
            print(f"  {what}, static int8 (QDQ, {b['calibration_frames']} calibration frames):"
                  f" fp32 {b['fp32_ms']:.2f} ms, int8 {b['int8_ms']:.2f} ms ({b['speedup']:.2f}x),"
                  f" features' relative error {b['relative_error']:.4f} over {b['measured_frames']} frames;"
                  f" {b['fp32_norms']} fp32 normalisations between the integer convolutions")


if __name__ == "__main__":
    main()
