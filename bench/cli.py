"""``echotrack bench``'s command: the parsed arguments (``echotrack.cli``) to :class:`~bench.options.BenchOptions`,
the model and the clip, then the run, the markdown printed and where the files went."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bench.inputs import DEMO_DIR, load_bench_model
from bench.options import BenchOptions
from bench.report import format_markdown
from bench.run import run_bench


def _int_list(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise ValueError(f"{name} must be comma-separated integers, got {text!r}") from None


def bench_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """``echotrack bench``: build the options, run, print the markdown and where the files are."""
    options = BenchOptions(
        backends=tuple(b.strip() for b in args.backends.split(",") if b.strip()),
        threads=_int_list(args.threads, "--threads"), frames=args.frames, warmup=args.warmup, block=args.block,
        scaling=args.scaling, spin=args.spin,
    )
    bm = load_bench_model(args.weights, args.config, args.model)
    report = run_bench(bm, args.out, options, clip_dir=args.clip if args.clip is not None else DEMO_DIR)
    out = Path(args.out)
    print(format_markdown(report))
    print(f"JSON: {out / 'bench.json'}")
    print(f"markdown: {out / 'bench.md'}")
    if "scaling" in report:
        print(f"plot: {out / 'bench.png'}")
    return report
