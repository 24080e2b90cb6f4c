"""bench/report.py: the edge preset's targets and their markdown rows, from a report built by hand."""

from __future__ import annotations

from bench.report import edge_targets, format_markdown


def _run(backend, fps, audio_ms):
    stats = {"p50": 1e3 / fps, "p90": 1e3 / fps, "p99": 1e3 / fps, "mean": 1e3 / fps, "n": 1}
    stages = {s: dict(stats) for s in ("preprocess", "backbone", "fusion", "decoder", "lifecycle")}
    stages["audio_encode"] = {**stats, "p50": audio_ms}
    gflops = {s: {"achieved": 1.0, "share_of_peak": 0.5} for s in ("audio_encode", "backbone", "fusion", "decoder",
                                                                   "frame")}
    return {"backend": backend, "threads": 2, "stages": stages, "frame": stats, "fps": fps, "fps_mean": fps,
            "gflops": gflops}


def test_edge_targets_and_their_rows():
    report = {"runs": [_run("torch", 10.0, 50.0), _run("onnx", 25.0, 20.0)],
              "ratios": {"onnx/torch": {"2": 2.5}},
              "ratios_paired": {"onnx/torch": {"2": {"ratio": 2.5, "low": 2.25, "high": 2.75, "rounds": 4}}}}
    targets = edge_targets(report)
    assert targets == {
        "onnx_fp32_fps_2_threads": {"target": ">= 20", "value": 25.0, "met": True},
        "audio_encode_3s_ms": {"target": "<= 30", "value": 20.0, "met": True},
        "onnx_over_torch": {"target": ">= 1.5", "value": 2.5, "met": True, "interval_95": [2.25, 2.75]},
    }
    report.update(config="edge", weights="random init (edge)", image_hw=[160, 256], frames=1, warmup=1, clip=None,
                  machine={"cpu_count": 2, "torch": "t", "onnxruntime": "o"}, block=5, targets=targets,
                  flops={"per_stage": {"audio_encode": 1e9, "backbone": 1e9, "fusion": 1e9, "decoder": 1e9},
                         "decoder_tracks": 0},
                  gemm_peak={"2": {"gflops": 2.0, "by_library": {"torch": {"gflops": 2.0}}}})
    markdown = format_markdown(report)
    assert "| onnx_over_torch | >= 1.5 | 2.50 (2.25-2.75) | yes |" in markdown
    assert "| audio_encode_3s_ms | <= 30 | 20.00 | yes |" in markdown
    assert "| onnx/torch | 2.50x (2.25-2.75) |" in markdown and "of the demo clip" in markdown
    assert "Pipelined" not in markdown and "### Scaling" not in markdown
