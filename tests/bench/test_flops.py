"""bench/flops.py: the FLOP counter against a closed form, and the achieved GFLOP/s against the peak."""

from __future__ import annotations

import pytest
import torch

from bench.flops import add_achieved_gflops, count_flops


def test_flop_count_of_a_linear_layer():
    layer = torch.nn.Linear(16, 8)
    x = torch.randn(5, 16)
    assert count_flops(lambda: layer(x)) == 2 * 5 * 16 * 8  # multiply-adds of a [5, 16] x [16, 8] GEMM


def test_achieved_gflops_divide_the_flops_by_the_p50_and_the_peak():
    flops = {"audio_encode": 3e9, "preprocess": 0, "backbone": 2e9, "fusion": 1e9, "decoder": 1e9, "lifecycle": 0}
    stages = {s: {"p50": 10.0} for s in flops}  # ms
    runs = [{"threads": 2, "stages": stages, "frame": {"p50": 40.0}}]
    add_achieved_gflops(runs, flops, {"2": {"gflops": 100.0}})
    gflops = runs[0]["gflops"]
    assert set(gflops) == {"audio_encode", "backbone", "fusion", "decoder", "frame"}
    assert gflops["backbone"] == {"achieved": pytest.approx(200.0), "share_of_peak": pytest.approx(2.0)}
    assert gflops["frame"]["achieved"] == pytest.approx(4e9 / 40e6)  # the per-frame stages, not the audio encode
