"""The ``echotrack bench`` command's wiring (echotrack/cli.py -> bench/cli.py)."""

from __future__ import annotations

import pytest

from bench.cli import _int_list
from bench.options import BACKENDS
from echotrack.cli import BENCH_BACKENDS, build_parser


def test_cli_parses_bench():
    args = build_parser().parse_args(["bench", "--config", "tiny", "--backends", "torch,onnx", "--threads", "1",
                                      "--frames", "4", "--out", "x", "--no-scaling"])
    assert (args.config, args.backends, args.threads, args.frames, args.scaling) == ("tiny", "torch,onnx", "1", 4,
                                                                                     False)
    assert args.spin is True and args.block == 5
    assert build_parser().parse_args(["bench", "--config", "tiny", "--block", "3"]).block == 3
    assert build_parser().parse_args(["bench", "--config", "tiny", "--no-spin"]).spin is False


def test_the_cli_offers_the_bench_backends():
    assert BENCH_BACKENDS == BACKENDS
    assert build_parser().parse_args(["bench", "--config", "tiny"]).backends == ",".join(BACKENDS)


def test_thread_counts_are_comma_separated_integers():
    assert _int_list("1, 2,", "--threads") == (1, 2)
    with pytest.raises(ValueError, match="--threads must be comma-separated integers"):
        _int_list("1,two", "--threads")
