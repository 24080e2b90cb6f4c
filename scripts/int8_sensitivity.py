"""Which of a graph's products make its dynamic int8 version inaccurate, on real inputs.

Records the inputs ``--graph`` receives on the demo clip (as ``scripts/profile_graph.py`` does), runs the
fp32 graph and int8 versions of it on them, and prints each output's error against fp32: for a
``*logits`` output the mean absolute difference of the probabilities (sigmoid), for the others the
mean absolute difference. Versions: every ``MatMul`` / ``Gemm`` quantized; narrow products fp32; the
export's rule (``export/quantize.py``: for fusion and decoder, also every product off the visual tokens);
and with ``--per-node``, each product alone kept fp32, the ones that lower the error most first.

    python scripts/int8_sensitivity.py --graph decoder --per-node --top 10

The findings are in ``export/quantize.py``'s docstring. One decoder quantization and run takes ~4 s.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import onnx

from echotrack.models import DEFAULT_DIR
from export.onnx_export import PER_FRAME_INT8_GRAPHS
from export.quantize import fp32_products, narrow_products, quantize_graph
from profile_graph import graph_session, record_feeds


def output_errors(got: list[list[np.ndarray]], ref: list[list[np.ndarray]], names: list[str]) -> dict[str, float]:
    """Per output name, the error of ``got`` against ``ref`` (lists over the recorded inputs)."""
    def sigmoid(x):
        return 1 / (1 + np.exp(-x))

    errors = {}
    for i, name in enumerate(names):
        transform = sigmoid if name.endswith("logits") else (lambda x: x)
        errors[name] = float(np.mean([np.abs(transform(g[i]) - transform(r[i])).mean() for g, r in zip(got, ref)]))
    return errors


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=DEFAULT_DIR, help="an fp32 export directory (default: the bundle)")
    p.add_argument("--graph", default="decoder", choices=["fusion", "decoder"])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--per-node", action="store_true", help="also keep each product alone fp32")
    p.add_argument("--top", type=int, default=10)
    args = p.parse_args(argv)

    feeds = record_feeds(args.model, args.graph, 1, args.frames)
    source = args.model / f"{args.graph}.onnx"

    def run(path: Path) -> list[list[np.ndarray]]:
        session = graph_session(path, threads=1)  # as the engine runs it
        return [session.run(None, f) for f in feeds]

    names = [o.name for o in graph_session(source, threads=1).get_outputs()]
    ref = run(source)
    proto = onnx.load(str(source))
    products = [n.name for n in proto.graph.node if n.op_type in ("MatMul", "Gemm")]
    with tempfile.TemporaryDirectory() as tmp:
        def errors(keep_fp32: list[str]) -> dict[str, float]:
            return output_errors(run(quantize_graph(source, Path(tmp) / "int8.onnx", keep_fp32)), ref, names)

        def show(label: str, e: dict[str, float]) -> None:
            print(f"  {label:40s} " + "  ".join(f"{k} {v:.4g}" for k, v in e.items()))

        print(f"{source}: {len(feeds)} recorded inputs, {len(products)} MatMul/Gemm; error against fp32:")
        show("all quantized", errors([]))
        narrow = narrow_products(proto)
        show(f"narrow products fp32 ({len(narrow)})", errors(narrow))
        rule = fp32_products(proto, few_rows=args.graph in PER_FRAME_INT8_GRAPHS)
        show(f"export's rule, fp32 ({len(rule)})", errors(rule))
        if args.per_node:
            key = next((n for n in names if n.startswith("refer")), names[0])
            rows = sorted(((errors([n]), n) for n in products), key=lambda row: row[0][key])
            print(f"each product alone kept fp32, lowest {key} error first:")
            for e, n in rows[: args.top]:
                show(n, e)


if __name__ == "__main__":
    main()
