"""bench/stats.py: latency percentiles and paired FPS ratios against closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from bench.stats import latency_stats, paired_ratio, paired_ratios


def test_latency_stats_closed_form():
    stats = latency_stats(np.arange(1, 102, dtype=float))  # 1 .. 101: percentile k is 1 + k
    assert stats["p50"] == pytest.approx(51.0)
    assert stats["p90"] == pytest.approx(91.0)
    assert stats["p99"] == pytest.approx(100.0)
    assert stats["mean"] == pytest.approx(51.0)
    assert stats["n"] == 101


def test_paired_ratio_is_exact_for_a_constant_speed_up():
    """A backend exactly 2x faster in every round gives 2x with a zero-width interval, whatever the drift;
    the point ratio is that of the pooled medians."""
    drift = [10.0, 30.0, 20.0, 50.0]
    slow = [[d, d * 1.1] for d in drift]
    fast = [[d / 2, d * 1.1 / 2] for d in drift]
    r = paired_ratio(fast, slow)
    assert r["ratio"] == pytest.approx(2.0) and r["low"] == pytest.approx(2.0) and r["high"] == pytest.approx(2.0)
    assert r["rounds"] == 4
    noisy = paired_ratio([[d / 2 * (1 + 0.2 * (i % 2))] for i, d in enumerate(drift)], [[d] for d in drift])
    assert noisy["low"] <= noisy["ratio"] <= noisy["high"] and noisy["low"] < noisy["high"]
    with pytest.raises(ValueError, match="same number of rounds"):
        paired_ratio(fast, slow[:3])


def test_paired_ratios_pair_the_backends_that_ran_at_the_same_thread_count():
    def run(backend, threads, ms):
        return {"backend": backend, "threads": threads, "blocks_ms": [[ms], [ms]]}

    ratios = paired_ratios([run("torch", 1, 40.0), run("onnx", 1, 20.0), run("onnx", 2, 10.0),
                            run("onnx-pipelined", 2, 5.0)])
    assert set(ratios) == {"onnx/torch", "onnx-pipelined/onnx"}
    assert set(ratios["onnx/torch"]) == {"1"} and ratios["onnx/torch"]["1"]["ratio"] == pytest.approx(2.0)
    assert ratios["onnx-pipelined/onnx"]["2"]["ratio"] == pytest.approx(2.0)
