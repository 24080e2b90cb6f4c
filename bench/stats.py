"""Statistics of the timings: latency percentiles, and FPS ratios between backends with bootstrap intervals
over the rounds in which they took turns (``bench.timing.run_interleaved``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

# (numerator, denominator) backends whose FPS ratio the report gives: fp32 ONNX over eager PyTorch, int8 over
# fp32, and each pipelined backend over the sequential run of the same export.
RATIO_PAIRS = (("onnx", "torch"), ("onnx-int8", "onnx"), ("onnx-int8", "torch"),
               ("onnx-int8-pipelined", "onnx-pipelined"), ("onnx-pipelined", "onnx"),
               ("onnx-int8-pipelined", "onnx-int8"))


def latency_stats(values_ms: Sequence[float]) -> dict[str, float]:
    """p50 / p90 / p99 / mean of latencies in ms (numpy's linear-interpolation percentiles)."""
    values = np.asarray(values_ms, dtype=np.float64)
    p50, p90, p99 = np.percentile(values, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "mean": float(values.mean()),
            "n": int(values.size)}


def paired_ratio(num_blocks: list[list[float]], den_blocks: list[list[float]], resamples: int = 2000,
                 seed: int = 0) -> dict[str, float]:
    """FPS ratio ``num / den`` = p50 frame time of ``den`` over that of ``num``, with a 95 % bootstrap interval
    that resamples the rounds (block ``i`` of both ran in the same round, so each draw keeps them paired)."""
    if len(num_blocks) != len(den_blocks) or not num_blocks:
        raise ValueError(f"need the same number of rounds for both, got {len(num_blocks)} and {len(den_blocks)}")

    def ratio(rounds: Sequence[int]) -> float:
        num = np.concatenate([num_blocks[i] for i in rounds])
        den = np.concatenate([den_blocks[i] for i in rounds])
        return float(np.median(den) / np.median(num))

    rng = np.random.default_rng(seed)
    n = len(num_blocks)
    draws = [ratio(rng.integers(0, n, size=n)) for _ in range(resamples)]
    low, high = np.percentile(draws, [2.5, 97.5])
    return {"ratio": ratio(range(n)), "low": float(low), "high": float(high), "rounds": n}


def paired_ratios(runs: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """:func:`paired_ratio` of each of ``RATIO_PAIRS`` whose backends both ran, at each thread count:
    ``{"onnx/torch": {"2": {...}}}``."""
    by_key = {(r["backend"], r["threads"]): r for r in runs}
    out: dict[str, dict[str, dict[str, float]]] = {}
    for num, den in RATIO_PAIRS:
        for (backend, threads), run in by_key.items():
            if backend == num and (den, threads) in by_key:
                out.setdefault(f"{num}/{den}", {})[str(threads)] = paired_ratio(
                    run["blocks_ms"], by_key[(den, threads)]["blocks_ms"])
    return out
