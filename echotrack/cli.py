"""The ``echotrack`` command. Thin: each subcommand parses its arguments and calls a library function.

Heavy libraries (torch, transformers) are imported inside the subcommands that need them, so the
serving subcommands work from the base install, where torch is absent.
"""

from __future__ import annotations

import argparse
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
    from model.echotrack import build_echotrack, parameter_counts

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
    p.add_argument("--seed", type=int, default=0, help="same arguments and seed give an identical dataset")
    p.add_argument("--voices", default="en-US,en-US+f3,en-GB-x-rp+m3,en+f4",
                   help="comma-separated espeak-ng voices with variants (+f* female, +m* male)")
    p.add_argument("--speeds", default="0.8,1.0,1.2", help="comma-separated speaking-rate factors, 0.5-1.5")
    p.add_argument("--snr-db", default="none,20,10", help="comma-separated SNRs in dB; 'none' = clean")
    p.add_argument("--size", default="192x320", help="frame size HxW (the edge model's input size)")
    p.add_argument("--test-fraction", type=float, default=0.25, help="share of videos in the test split")

    def run(args: argparse.Namespace) -> int:
        if not _has_torch():
            return _missing_extra("synth")
        from model.data.synth import run_from_args

        run_from_args(args)
        return 0

    p.set_defaults(func=run)


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a model on a dataset (checkpoints every epoch; --resume)")
    _train_arguments(p)

    def run(args: argparse.Namespace) -> int:
        if not _has_torch():
            return _missing_extra("train")
        from model.train import main_from_args

        return main_from_args(args)

    p.set_defaults(func=run)


def _train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="edge", help="preset (paper, edge, tiny) or config JSON")
    p.add_argument("--data", required=True, help="dataset root (Echo-KITTI layout, e.g. from echotrack synth)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, config, metrics)")
    p.add_argument("--epochs", type=int, default=None, help="total epochs (default: the config's)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--clips-per-epoch", type=int, default=None, help="clips sampled per epoch (default: all)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="HOTA / MOTA / IDF1 of a model (or of predictions) on a dataset split")
    p.add_argument("--data", required=True, help="dataset root")
    p.add_argument("--split", default="test")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--weights", default=None, help="run directory, model.pt, or 'default' (the bundled model)")
    src.add_argument("--predictions", default=None, help="directory of <video>+<expression>.txt MOT files")
    p.add_argument("--out", default=None, help="directory for predictions and metrics.json")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--no-progress", action="store_true")

    def run(args: argparse.Namespace) -> int:
        if not _has_torch():
            return _missing_extra("eval")
        from model.evaluation import run_eval

        run_eval(args.data, args.split, weights=args.weights, predictions=args.predictions, out=args.out,
                 threads=args.threads, progress=not args.no_progress)
        return 0

    p.set_defaults(func=run)


def _has_torch() -> bool:
    import importlib.util

    return importlib.util.find_spec("torch") is not None


def _missing_extra(command: str) -> int:
    print(f"echotrack {command} needs the training extra: pip install 'echotrack[train]'", file=sys.stderr)
    return 2


SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_info, _add_synth, _add_train, _add_eval]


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


if __name__ == "__main__":
    sys.exit(main())
