"""bench/run.py: the whole benchmark on the tiny preset, the report's structure and files (JSON, markdown,
plot), sequential and pipelined. No timing assertions."""

from __future__ import annotations

import json
import shutil

import pytest

from bench.inputs import DEMO_DIR, BenchModel
from bench.machine import machine_warnings
from bench.options import BenchOptions
from bench.report import _machine_name, format_markdown
from bench.run import run_bench
from export import onnx_export


def test_run_bench_tiny(tmp_path, tiny_audio_export, monkeypatch):
    """On the tiny export shared by the tests (tests/conftest.py): the bench's own export of the eager model
    copies those files (the export is tested on its own), so the eager and ONNX runs share weights as in a real
    run."""
    exports = []

    def export_copy(model, cfg, out_dir, int8=False, source_checkpoint=None):
        assert model is tiny_audio_export.model and cfg == tiny_audio_export.cfg and not int8
        exports.append(shutil.copytree(tiny_audio_export.dir, out_dir))
        return out_dir / "manifest.json"

    monkeypatch.setattr(onnx_export, "export_model", export_copy)
    cfg = tiny_audio_export.cfg
    bm = BenchModel(tiny_audio_export.model, cfg, "random init (tiny)")
    options = BenchOptions(backends=("torch", "onnx"), threads=(1,), frames=3, warmup=1, block=2, audio_reps=2,
                           scaling_frames=2, resolutions_hw=((64, 96),), tracks=(0, 5), audio_seconds=(1.0, 2.0),
                           queries=(1, 2), spin=False)
    report = run_bench(bm, tmp_path, options, log=lambda _: None)

    saved = json.loads((tmp_path / "bench.json").read_text())
    assert saved["fps"].keys() == {"torch", "onnx"}
    assert all(v > 0 for v in saved["fps"].values())
    assert [(r["backend"], r["threads"]) for r in saved["runs"]] == [("torch", 1), ("onnx", 1)]
    for run in saved["runs"]:
        assert set(run["stages"]) == {"audio_encode", "preprocess", "backbone", "fusion", "decoder", "lifecycle"}
        for stats in [*run["stages"].values(), run["frame"]]:
            assert stats["p50"] <= stats["p90"] <= stats["p99"]
        assert run["frame"]["n"] == 3
        # the whole frame includes every per-frame stage
        assert run["frame"]["p50"] >= 0.9 * sum(run["stages"][s]["p50"] for s in ("backbone", "fusion", "decoder"))
        assert set(run["gflops"]) == {"audio_encode", "backbone", "fusion", "decoder", "frame"}
    peak = saved["gemm_peak"]["1"]
    assert peak["gflops"] == max(peak["gflops_before"], peak["gflops_after"]) > 0
    # the peak is the better library's: torch's and ONNX Runtime's kernels differ by machine
    assert set(peak["by_library"]) == {"torch", "onnxruntime"}
    assert peak["gflops"] == max(v["gflops"] for v in peak["by_library"].values())
    assert peak["by_library"][peak["library"]]["gflops"] == peak["gflops"]
    assert saved["ratios"]["onnx/torch"]["1"] == pytest.approx(saved["fps"]["onnx"] / saved["fps"]["torch"])
    paired = saved["ratios_paired"]["onnx/torch"]["1"]
    assert paired["rounds"] == 2 and paired["low"] <= paired["ratio"] <= paired["high"]
    assert paired["ratio"] == pytest.approx(saved["ratios"]["onnx/torch"]["1"])
    assert [len(b) for b in saved["runs"][0]["blocks_ms"]] == [2, 1]
    assert saved["flops"]["per_stage"]["backbone"] > 0

    scaling = saved["scaling"]
    assert [p["image_hw"] for p in scaling["resolution"]] == [[64, 96]]
    assert [p["tracks"] for p in scaling["tracks"]] == [0, 5]
    assert [p["seconds"] for p in scaling["audio_length"]] == [1.0, 2.0]
    assert scaling["audio_length"][0]["audio_tokens"] < scaling["audio_length"][1]["audio_tokens"]
    assert [p["queries"] for p in scaling["queries"]] == [1, 2]
    assert all(p["backbone_runs_per_frame"] == 1 for p in scaling["queries"])  # shared by the queries

    markdown = (tmp_path / "bench.md").read_text()
    assert saved["ort_spin"] is False and "not spinning" in markdown
    assert saved["machine"]["cpu_model"] and isinstance(saved["machine"]["cpu_isa"], list)
    assert _machine_name(saved["machine"]) in markdown
    assert saved["clip"] == str(DEMO_DIR) and "of the demo clip" in markdown
    assert "| torch | 1 |" in markdown and "| onnx | 1 |" in markdown
    assert (tmp_path / "bench.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report["fps"] == saved["fps"]
    assert saved["warnings"] == machine_warnings(saved["gemm_peak"])
    assert all(f"**Machine check:** {w}." in markdown for w in saved["warnings"])
    assert "**Machine check:** made up." in format_markdown({**saved, "warnings": ["made up"]})
    assert len(exports) == 1 and set(saved["export_s"]) == {"onnx"}  # the 64x96 scaling point reuses it


def test_run_bench_pipelined_tiny(tmp_path, tiny_audio_export, monkeypatch):
    """The pipelined backend streams the same export with ``StreamSession.run`` at threads >= 2 only (its two
    stages run at once on threads // 2 each), reports each frame's latency beside the interval between results,
    and is paired with the sequential run of the same export."""
    exports = []

    def export_copy(model, cfg, out_dir, int8=False, source_checkpoint=None):
        exports.append(shutil.copytree(tiny_audio_export.dir, out_dir))
        return out_dir / "manifest.json"

    monkeypatch.setattr(onnx_export, "export_model", export_copy)
    logged = []
    bm = BenchModel(tiny_audio_export.model, tiny_audio_export.cfg, "random init (tiny)")
    options = BenchOptions(backends=("onnx", "onnx-pipelined"), threads=(1, 2), frames=4, warmup=1, block=4,
                           audio_reps=1, scaling=False)
    saved = run_bench(bm, tmp_path, options, log=logged.append)
    assert len(exports) == 1  # one export serves both
    assert [(r["backend"], r["threads"]) for r in saved["runs"]] == [("onnx", 1), ("onnx", 2), ("onnx-pipelined", 2)]
    assert any("pipelined backends skipped at 1 thread" in line for line in logged)
    run = saved["runs"][-1]
    assert run["frame"]["n"] == 4 and run["latency"]["n"] == 4 and [len(b) for b in run["blocks_ms"]] == [4]
    # a frame passes through both stages, so its latency is at least its decoder's time and at least the
    # interval at which results come
    assert run["latency"]["p50"] >= run["stages"]["decoder"]["p50"]
    assert run["latency"]["p99"] >= run["frame"]["p50"] * 0.99
    assert saved["fps"].keys() == {"onnx", "onnx-pipelined"}
    paired = saved["ratios_paired"]["onnx-pipelined/onnx"]["2"]
    assert paired["rounds"] == 1 and paired["ratio"] == pytest.approx(saved["ratios"]["onnx-pipelined/onnx"]["2"])
    markdown = (tmp_path / "bench.md").read_text()
    assert "| onnx-pipelined | 2 |" in markdown and "latency p50 / p90 / p99" in markdown
