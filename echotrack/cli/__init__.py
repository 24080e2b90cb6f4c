"""The ``echotrack`` command. Thin: each subcommand parses its arguments and calls a library function.

``echotrack demo``'s is :mod:`echotrack.cli.demo`; ``python -m echotrack.cli`` runs the command too. Heavy
libraries (torch, transformers; for ``demo`` the engine, OpenCV and PyAV) are imported inside the subcommands
that need them, so the serving subcommands work from the base install, where torch is absent.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Callable


def _cmd_info(args: argparse.Namespace) -> int:
    from echotrack.config import load_config

    cfg = load_config(args.config)
    try:
        import torch  # noqa: F401
    except ImportError:
        print("echotrack info needs the training extra: pip install 'echotrack[train]'", file=sys.stderr)
        return 2
    from model.network.echotrack import build_echotrack, parameter_counts

    model = build_echotrack(cfg)
    report = {"config": cfg.name, **parameter_counts(model)}
    print(json.dumps(report, indent=2))
    return 0


def _add_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="parameter counts of a config, as JSON")
    p.add_argument("--config", default="edge", help="preset name (paper, edge, tiny) or a config JSON file")
    p.set_defaults(func=_cmd_info)


def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="generate an Echo-Synth dataset (synthetic scenes, spoken expressions)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--videos", type=int, default=64, help="number of videos")
    p.add_argument("--frames", type=int, default=40, help="frames per video (10 fps)")
    p.add_argument("--seed", type=int, default=None,
                   help="same arguments and seed give an identical dataset (default 0; with --fresh-from, drawn)")
    p.add_argument("--engines", default="espeak",
                   help="comma-separated speech engines: espeak (espeak-ng), flite (apt-get install flite); each "
                        "expression draws one voice of all the engines' voices")
    p.add_argument("--voices", default="en-US,en-US+f3,en-GB-x-rp+m3,en+f4",
                   help="comma-separated espeak-ng voices (engine espeak) with variants (+f* female, +m* male)")
    p.add_argument("--flite-voices", default="slt,awb,rms,kal16",
                   help="comma-separated flite voices, with --engines ...,flite (flite -lv lists them)")
    p.add_argument("--speeds", default="0.8,1.0,1.2", help="comma-separated speaking-rate factors, 0.5-1.5")
    p.add_argument("--snr-db", default="none,20,10", help="comma-separated SNRs in dB; 'none' = clean")
    p.add_argument("--fresh-from", action="append", default=[], metavar="DATASET",
                   help="(repeatable) a fresh evaluation draw: a seed, voices, speeds and SNRs that none of these "
                        "datasets used; --voices, --flite-voices, --speeds, --snr-db then only say how many")
    p.add_argument("--size", default="192x320", help="frame size HxW (the edge model's input size)")
    p.add_argument("--test-fraction", type=float, default=0.25, help="share of videos in the test split")
    p.add_argument("--renditions", type=int, default=1,
                   help="speak each expression this many times (independent voice, speed, noise draws), "
                        "each written as its own expression: more voices per sentence for training")
    p.add_argument("--attributes-only", action="store_true",
                   help="only (re)write the object attribute files of the dataset at --out, drawn again from "
                        "its split.json (for datasets generated before those files existed)")
    p.set_defaults(func=_torch_command("synth", "model.data.synth:run_from_args"))


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a model on a dataset (checkpoints every epoch; --resume)")
    _train_arguments(p)

    def run(args: argparse.Namespace) -> int:
        if not _has_torch():
            return _missing_extra("train")
        from model.training.train import main_from_args

        return main_from_args(args)

    p.set_defaults(func=run)


def _train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="edge", help="preset (paper, edge, tiny) or config JSON")
    p.add_argument("--data", required=True, help="dataset root (Echo-KITTI layout, e.g. from echotrack synth)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, config, metrics)")
    p.add_argument("--epochs", type=int, default=None, help="total epochs (default: the config's)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--clips-per-epoch", type=int, default=None,
                   help="clips sampled per epoch (default: all; --resume keeps the run's)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field, e.g. --set fusion.kind=xattn (repeatable; VALUE is JSON "
                        "or a plain string)")
    p.add_argument("--speech-init", default=None, metavar="RUN",
                   help="start the audio encoder (and its word head) from another run's checkpoint instead of "
                        "running the speech warm-up (runs that differ only elsewhere share one warm-up); with "
                        "--init-from, it replaces that run's encoder and word head")
    p.add_argument("--init-from", default=None, metavar="RUN",
                   help="start every weight whose name and shape match from another run (fine-tuning)")
    p.add_argument("--init-skip", action="append", default=[], metavar="PREFIX",
                   help="with --init-from: parameter-name prefixes to keep freshly initialised, e.g. fusion.")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="HOTA / MOTA / IDF1 of a model (or of predictions) on a dataset split")
    p.add_argument("--data", required=True, help="dataset root")
    p.add_argument("--split", default="test")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--weights", default=None, help="run directory, model.pt, or 'default' (the bundled model)")
    src.add_argument("--predictions", default=None, help="directory of <video>+<expression>.txt MOT files")
    src.add_argument("--model", default=None,
                     help="exported model directory for --backend onnx (default: the bundled model)")
    p.add_argument("--backend", choices=("torch", "onnx"), default="torch",
                   help="torch: the PyTorch model (--weights); onnx: the exported graphs (--model)")
    p.add_argument("--out", default=None, help="directory for predictions and metrics.json")
    p.add_argument("--threads", type=int, default=None,
                   help="torch intra-op threads; onnx: the cores to use (default 2)")
    p.add_argument("--pipelined", action=argparse.BooleanOptionalAction, default=True,
                   help="onnx, 2+ threads: two frames at once, encoding the next on threads // 2 while tracking "
                        "this one on the rest (faster for the edge model; --no-pipelined for a model whose "
                        "decoder dominates, e.g. the paper preset)")
    p.add_argument("--no-progress", action="store_true")

    def run(args: argparse.Namespace) -> int:
        if not _has_torch():
            return _missing_extra("eval")
        from model.evaluation.run import run_eval

        run_eval(args.data, args.split, weights=args.weights, predictions=args.predictions, out=args.out,
                 threads=args.threads, progress=not args.no_progress, backend=args.backend, model_dir=args.model,
                 pipelined=args.pipelined)
        return 0

    p.set_defaults(func=run)


def _has_torch() -> bool:
    import importlib.util

    return importlib.util.find_spec("torch") is not None


def _missing_extra(command: str) -> int:
    print(f"echotrack {command} needs the training extra: pip install 'echotrack[train]'", file=sys.stderr)
    return 2


def _torch_command(command: str, target: str) -> Callable[[argparse.Namespace], int]:
    """The ``func`` of a subcommand that needs the training extra: ``target`` (``"module:function"``, imported
    only when the command runs) called with the parsed arguments, exit status 0; without torch, the hint."""

    def run(args: argparse.Namespace) -> int:
        if not _has_torch():
            return _missing_extra(command)
        module, _, function = target.partition(":")
        getattr(importlib.import_module(module), function)(args)
        return 0

    return run


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="the HTTP + WebSocket service (ONNX Runtime; no torch needed)")
    p.add_argument("--model", default=None, help="exported model directory (default: the bundled model)")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1; 0.0.0.0 to expose)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000)")
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes (share a query store dir)")
    p.add_argument("--threads", type=int, default=None, help="ONNX Runtime threads per session")
    p.add_argument("--query-store", default=None, help="shared query store directory (for workers / replicas)")
    p.add_argument("--max-streams", type=int, default=None, help="concurrent streams per worker")

    def run(args: argparse.Namespace) -> int:
        from service.app import serve
        from service.settings import Settings

        overrides = {"model_dir": args.model, "host": args.host, "port": args.port, "threads": args.threads,
                     "query_store_dir": args.query_store, "max_streams": args.max_streams}
        settings = Settings(**{k: v for k, v in overrides.items() if v is not None})
        serve(settings, workers=args.workers)
        return 0

    p.set_defaults(func=run)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="track the bundled clip's spoken query; writes an annotated MP4 + JSON")
    p.add_argument("--model", default=None, help="exported model directory (default: the bundled model)")
    p.add_argument("--clip", default=None, help="clip directory (default: the bundled demo clip)")
    p.add_argument("--out", default="echotrack-demo", help="output directory (default: %(default)s)")
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime threads (default: %(default)s)")

    def run(args: argparse.Namespace) -> int:
        from echotrack.cli.demo import run_from_args  # the engine, OpenCV and PyAV: only for this command

        return run_from_args(args)

    p.set_defaults(func=run)


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="ONNX graphs + manifest.json of a model (what serve and demo run)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--weights", default=None, help="run directory, model.pt, or 'default' (the bundled model)")
    src.add_argument("--config", default=None,
                     help="export an untrained model of this preset or config JSON (for latency benchmarks)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--int8", action="store_true",
                   help="dynamic int8 quantization of MatMul/Gemm in the audio encoder, fusion and decoder; the "
                        "backbone is quantized statically")
    p.add_argument("--calibration", default=None, metavar="DATA|CLIP",
                   help="with --int8: where the 64 frames that calibrate the static int8 backbone come from: a "
                        "dataset root (frames spread over its training sequences) or a clip (its first frames; "
                        "one scene calibrates poorly). Default: 16 rendered Echo-Synth scenes")
    p.add_argument("--hota-cost", default=None, metavar="DATA",
                   help="with --int8: also track a split of this dataset with the int8 and the fp32 graphs and "
                        "write the HOTA cost into manifest.json (int8_hota)")
    p.add_argument("--hota-split", default="test", help="the split --hota-cost tracks (default: test)")
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime threads for --hota-cost (default: 2)")
    p.set_defaults(func=_torch_command("export", "export.onnx_export:export_from_args"))


# bench.options.BACKENDS, written out so that building the parser imports no torch (a test keeps the two equal)
BENCH_BACKENDS = ("torch", "onnx", "onnx-int8", "onnx-pipelined", "onnx-int8-pipelined")


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="CPU latency per stage, FPS and scaling curves of torch / ONNX Runtime backends")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--model", default=None, help="exported model directory (for the onnx backend)")
    src.add_argument("--weights", default=None, help="run directory, model.pt, or 'default' (the bundled model)")
    src.add_argument("--config", default=None, help="an untrained model of this preset or config JSON")
    p.add_argument("--backends", default=",".join(BENCH_BACKENDS),
                   help="comma-separated: " + ", ".join(BENCH_BACKENDS) + " (the pipelined ones run at 2+ threads)")
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts, each backend at each")
    p.add_argument("--frames", type=int, default=60, help="measured frames per run (the clip, cycled)")
    p.add_argument("--clip", default=None,
                   help="clip directory, as for demo --clip: frames/ and query.wav (default: the bundled demo clip)")
    p.add_argument("--warmup", type=int, default=None, help="warm-up frames, not counted (default min(5, N/4))")
    p.add_argument("--block", type=int, default=5,
                   help="frames per backend per round: the backends take turns, so machine drift hits them alike")
    p.add_argument("--out", default="echotrack-bench", help="directory for bench.json, bench.md, bench.png")
    p.add_argument("--spin", action=argparse.BooleanOptionalAction, default=True,
                   help="ONNX Runtime threads spin within a run (--no-spin: as the server does by default)")
    p.add_argument("--scaling", action=argparse.BooleanOptionalAction, default=True,
                   help="scaling curves: resolution, live tracks, audio length, queries (onnx)")
    p.set_defaults(func=_torch_command("bench", "bench.cli:bench_from_args"))


SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_info, _add_synth, _add_train, _add_eval,
                                                                   _add_serve, _add_demo, _add_export, _add_bench]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="echotrack", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"echotrack {args.command}: error: {exc}", file=sys.stderr)
        return 2

