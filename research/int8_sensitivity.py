"""Which of a graph's products make its dynamic int8 version inaccurate, on real inputs.

Records the inputs ``--graph`` receives on the demo clip (as ``research/profile_graph.py`` does), runs the
fp32 graph and int8 versions of it on them, and prints each output's error against fp32: for a
``*logits`` output the mean absolute difference of the probabilities (sigmoid), for the others the
mean absolute difference. Versions: every ``MatMul`` / ``Gemm`` quantized; narrow products fp32; the
export's rule (``export/quantize.py``: for fusion and decoder, also every product off the visual tokens);
and with ``--per-node``, each product alone kept fp32, the ones that lower the error most first.

    python research/int8_sensitivity.py --graph decoder --per-node --top 10

``--data DIR`` records the inputs on a dataset split instead (every ``--every``-th call of the graph, as
``echotrack eval --backend onnx`` tracks it). For the decoder, each version also counts the decisions that
int8 changes against fp32 on the same inputs: detect queries whose birth differs (the model's own
``TrackLifecycle.births`` rule and thresholds), and track queries whose refer score crosses the refer
threshold on one side only::

    python research/int8_sensitivity.py --graph decoder --data data/echosynth-val-20 --every 4

The findings are in ``export/quantize.py``'s docstring. One decoder quantization and run takes ~4 s on the
demo clip's 40 inputs, ~20 s on val-20's ~1,400.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import onnx

from echotrack.models import DEFAULT_DIR
from export.onnx_export import PER_FRAME_INT8_GRAPHS
from export.quantize import fold_constants, fp32_products, narrow_products, quantize_graph
from profile_graph import graph_session, record_calls, record_feeds


def output_errors(got: list[list[np.ndarray]], ref: list[list[np.ndarray]], names: list[str]) -> dict[str, float]:
    """Per output name, the error of ``got`` against ``ref`` (lists over the recorded inputs)."""
    def sigmoid(x):
        return 1 / (1 + np.exp(-x))

    errors = {}
    for i, name in enumerate(names):
        transform = sigmoid if name.endswith("logits") else (lambda x: x)
        errors[name] = float(np.mean([np.abs(transform(g[i]) - transform(r[i])).mean() for g, r in zip(got, ref)]))
    return errors


def record_split_feeds(model_dir: Path, graph: str, data: Path, split: str, every: int,
                       threads: int = 2) -> list[dict[str, np.ndarray]]:
    """The inputs of every ``every``-th call of ``graph`` while the engine of ``model_dir`` tracks ``split``
    of ``data``."""
    from echotrack.engine import Engine, EngineTracker
    from model.evaluation.inference import predict_split

    engine = Engine(model_dir, threads=threads)
    feeds = record_calls(engine, graph, every)
    with tempfile.TemporaryDirectory() as tmp:
        predict_split(EngineTracker(engine), data, split, tmp, progress=False)
    return feeds


def decision_flips(got: list[list[np.ndarray]], ref: list[list[np.ndarray]], feeds: list[dict[str, np.ndarray]],
                   names: list[str], lifecycle) -> dict[str, int]:
    """Decoder decisions of ``got`` that differ from ``ref``'s on the same inputs: ``births`` (fp32's count),
    ``births_differ`` (detect queries born in one only, by ``lifecycle.births``) and ``refer_flips`` (track
    queries whose refer probability is on the two sides of ``lifecycle.refer_threshold``)."""
    from echotrack.tracking import sigmoid

    cls, refer = names.index("pred_logits"), names.index("refer_logits")
    births = differ = flips = 0
    for g, r, feed in zip(got, ref, feeds):
        tracks = feed["track_hs"].shape[1]
        (c_g, r_g), (c_r, r_r) = ((sigmoid(o[cls][0]).max(-1), sigmoid(o[refer][0])) for o in (g, r))
        born_g = lifecycle.births(c_g[tracks:], r_g[tracks:])
        born_r = lifecycle.births(c_r[tracks:], r_r[tracks:])
        births += int(born_r.sum())
        differ += int((born_g != born_r).sum())
        flips += int(((r_g[:tracks] >= lifecycle.refer_threshold) != (r_r[:tracks] >= lifecycle.refer_threshold)).sum())
    return {"births": births, "births_differ": differ, "refer_flips": flips}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=DEFAULT_DIR, help="an fp32 export directory (default: the bundle)")
    p.add_argument("--graph", default="decoder", choices=["fusion", "decoder"])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--per-node", action="store_true", help="also keep each product alone fp32")
    p.add_argument("--top", type=int, default=10)
    p.add_argument("--data", type=Path, default=None, help="record the inputs on this dataset instead of the demo")
    p.add_argument("--split", default="test")
    p.add_argument("--every", type=int, default=4, help="with --data: keep every N-th call of the graph")
    args = p.parse_args(argv)
    if args.every < 1:
        raise SystemExit("--every must be >= 1")

    if args.data is None:
        feeds = record_feeds(args.model, args.graph, 1, args.frames)
    else:
        feeds = record_split_feeds(args.model, args.graph, args.data, args.split, args.every)
    source = args.model / f"{args.graph}.onnx"
    lifecycle = None
    if args.graph == "decoder":
        from echotrack.config import EchoTrackConfig
        from echotrack.engine import read_manifest
        from echotrack.tracking import TrackLifecycle

        config = EchoTrackConfig.from_dict(read_manifest(args.model)["config"])
        lifecycle = TrackLifecycle.from_config(config.tracker)

    def run(path: Path) -> list[list[np.ndarray]]:
        session = graph_session(path, threads=1)  # as the engine runs it
        return [session.run(None, f) for f in feeds]

    names = [o.name for o in graph_session(source, threads=1).get_outputs()]
    ref = run(source)
    proto = onnx.load(str(source))
    fold_constants(proto)  # as quantize_graph does: products' names and weights as they are quantized
    products = [n.name for n in proto.graph.node if n.op_type in ("MatMul", "Gemm")]
    with tempfile.TemporaryDirectory() as tmp:
        def errors(keep_fp32: list[str]) -> dict[str, float]:
            got = run(quantize_graph(source, Path(tmp) / "int8.onnx", keep_fp32))
            e = output_errors(got, ref, names)
            return e if lifecycle is None else {**e, **decision_flips(got, ref, feeds, names, lifecycle)}

        def show(label: str, e: dict[str, float]) -> None:
            print(f"  {label:40s} " + "  ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                                                for k, v in e.items()))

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
