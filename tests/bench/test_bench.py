"""The CPU benchmark (bench/__init__.py): the report's structure and files on the tiny preset, the
statistics against closed forms, the GEMM peak's FLOP count, and the CLI wiring. No timing assertions."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

import bench
from bench import (
    DEMO_DIR,
    SETTLE_S,
    BenchModel,
    BenchOptions,
    FrameRunner,
    _count_flops,
    _machine_name,
    _ort_matmul,
    cpu_description,
    format_markdown,
    gemm_peak,
    latency_stats,
    load_demo,
    machine_warnings,
    paired_ratio,
    run_bench,
    run_interleaved,
    timed_interleaved,
)
from echotrack.cli import build_parser
from export import onnx_export


def test_latency_stats_closed_form():
    stats = latency_stats(np.arange(1, 102, dtype=float))  # 1 .. 101: percentile k is 1 + k
    assert stats["p50"] == pytest.approx(51.0)
    assert stats["p90"] == pytest.approx(91.0)
    assert stats["p99"] == pytest.approx(100.0)
    assert stats["mean"] == pytest.approx(51.0)
    assert stats["n"] == 101


def test_cpu_description_reads_model_and_kernel_isa(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpu0 = "processor\t: 0\ncpu family\t: 25\nmodel\t\t: 17\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 fma avx512f"
    cpu1 = "processor\t: 1\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\nflags\t\t: fpu"
    cpuinfo.write_text(f"{cpu0} avx512vl avx512_vnni\n\n{cpu1}\n")
    cpu = cpu_description(cpuinfo)  # the first processor's; the flags in KERNEL_ISA's order
    assert cpu == {"model": "AMD EPYC (family 25, model 17)", "isa": ["avx2", "fma", "avx512f", "avx512_vnni"]}
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd asimddp i8mm\n")
    assert cpu_description(arm)["isa"] == ["asimddp", "i8mm"] and cpu_description(arm)["model"]  # platform's name
    assert cpu_description(tmp_path / "missing")["isa"] == []
    machine = {"cpu_count": 2, "cpu_model": cpu["model"], "cpu_isa": cpu["isa"]}
    assert _machine_name(machine) == "2 CPUs, AMD EPYC (family 25, model 17) with avx2, fma, avx512f, avx512_vnni"
    assert _machine_name({"cpu_count": 2}) == "2 CPUs"  # a report from before the CPU was recorded


def _peak(gflops, before=None, after=None):
    before = gflops if before is None else before
    after = gflops if after is None else after
    return {"gflops": gflops, "gflops_before": before, "gflops_after": after}


def test_machine_warnings_flag_shared_cores_and_a_changing_speed():
    """Peaks as this project's runs read them: quiet (session 34's first run), the other core busy (its last),
    the speed changing during a thread count's runs (session 32's second)."""
    assert machine_warnings({"1": _peak(93.8, 86.0), "2": _peak(171.8, 171.8, 155.9)}) == []
    busy = machine_warnings({"1": _peak(61.9), "2": _peak(64.3)})
    assert len(busy) == 1 and "2-thread GEMM peak (64.3 GFLOP/s) is only 1.04x the 1-thread one" in busy[0]
    drift = machine_warnings({"2": _peak(167.0, 158.0, 167.0), "1": _peak(85.8, 85.8, 56.1)})
    assert drift == ["at 1 thread(s) the GEMM peak moved from 85.8 GFLOP/s before the runs to 56.1 after them: "
                     "the machine's speed changed while they ran"]
    # one thread count alone: only its own stability can be checked
    assert machine_warnings({"2": _peak(64.3)}) == []
    assert len(machine_warnings({"2": _peak(64.3, 39.2, 64.3)})) == 1
    # four threads are held to four times the 1-thread peak
    assert len(machine_warnings({"1": _peak(90.0), "4": _peak(200.0)})) == 1
    assert machine_warnings({"1": _peak(90.0), "4": _peak(300.0)}) == []


def test_flop_count_of_a_linear_layer():
    layer = torch.nn.Linear(16, 8)
    x = torch.randn(5, 16)
    assert _count_flops(lambda: layer(x)) == 2 * 5 * 16 * 8  # multiply-adds of a [5, 16] x [16, 8] GEMM


def test_gemm_peak_times_both_libraries_on_the_same_product():
    a, b = np.random.default_rng(0).standard_normal((2, 64, 64)).astype(np.float32)
    np.testing.assert_allclose(_ort_matmul(a, b, threads=1)()[0], a @ b, rtol=1e-4, atol=1e-4)
    peak = gemm_peak(threads=1, size=64, reps=2)
    assert set(peak["by_library"]) == {"torch", "onnxruntime"}
    assert peak["gflops"] == peak["by_library"][peak["library"]]["gflops"] == max(
        v["gflops"] for v in peak["by_library"].values())
    assert all(v["gflops"] >= v["gflops_median"] > 0 for v in peak["by_library"].values())


def test_interleaved_rounds_rotate_and_count(monkeypatch):
    """Backends take turns in blocks; the order rotates each round; warm-up frames are run, not recorded."""
    calls = []

    def runner(name):
        def step(rgb):
            calls.append((name, int(rgb[0])))
            return {s: 1.0 for s in ("preprocess", "backbone", "fusion", "decoder", "lifecycle")}
        return FrameRunner(step, lambda: 0, [np.array([k]) for k in range(4)])

    runners = {"a": runner("a"), "b": runner("b")}
    monkeypatch.setattr(bench.time, "sleep", lambda s: calls.append(("idle", s)))
    run_interleaved(runners, measured=5, warmup=1, block=2)
    # every block starts after SETTLE_S of idle time (the previous library's threads stop spinning), warm-up not
    idle = ("idle", SETTLE_S)
    assert calls[:2] == [("a", 0), ("b", 0)] and SETTLE_S > 0
    blocks = [[idle, ("a", 1), ("a", 2)], [idle, ("b", 1), ("b", 2)], [idle, ("b", 3), ("b", 0)],
              [idle, ("a", 3), ("a", 0)], [idle, ("a", 1)], [idle, ("b", 1)]]
    assert calls[2:] == [c for b in blocks for c in b]  # each runner continues its own clip
    for r in runners.values():
        assert [len(b) for b in r.blocks] == [2, 2, 1]
        assert r.result()["frame"]["n"] == 5 and len(r.per_stage["decoder"]) == 5
    calls.clear()
    run_interleaved({"a": runner("a"), "b": runner("b")}, measured=5, warmup=1, block=2, settle_s=0)
    assert [name for name, _ in calls] == ["a", "b"] + ["a", "a", "b", "b"] + ["b", "b", "a", "a"] + ["a", "b"]


def test_timed_calls_take_turns_after_their_warm_up(monkeypatch):
    calls = []
    monkeypatch.setattr(bench.time, "sleep", lambda s: calls.append(f"idle {s}"))
    times = timed_interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, reps=2, warmup=1)
    assert calls == ["a", "b"] + [f"idle {SETTLE_S}", "a", f"idle {SETTLE_S}", "b"] * 2
    assert [len(v) for v in times.values()] == [2, 2]
    calls.clear()
    monkeypatch.setattr(bench.time, "perf_counter", iter([0.0, 0.004, 1.0, 1.002]).__next__)
    assert timed_interleaved({"a": lambda: calls.append("a")}, reps=2, warmup=0)["a"] == pytest.approx([4.0, 2.0])
    assert calls == ["a", "a"]  # one call alone: nothing to wait for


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


def test_a_clip_of_ones_own_loads_as_the_demo_command_reads_it(tmp_path):
    """``--clip``: JPEG frames in order and a FLAC query at 16 kHz; a directory without them is named."""
    import cv2
    import soundfile as sf

    (tmp_path / "frames").mkdir()
    for k, value in enumerate((10, 200)):
        cv2.imwrite(str(tmp_path / "frames" / f"{k:06d}.jpg"), np.full((24, 32, 3), value, np.uint8))
    sf.write(tmp_path / "query.flac", 0.1 * np.sin(np.arange(8000) / 5.0), 8000)
    frames, query = load_demo(tmp_path)
    assert [f.shape for f in frames] == [(24, 32, 3)] * 2 and frames[0].mean() < 50 < frames[1].mean()
    assert query.dtype == np.float32 and abs(len(query) - 16000) <= 1  # 1 s, resampled to 16 kHz
    with pytest.raises(FileNotFoundError, match="neither frames"):
        load_demo(tmp_path / "frames")
    args = build_parser().parse_args(["bench", "--config", "tiny", "--clip", str(tmp_path)])
    assert args.clip == str(tmp_path)


def test_options_reject_unknown_backend():
    with pytest.raises(ValueError, match="backends"):
        BenchOptions(backends=("torch", "tensorrt"))
    with pytest.raises(ValueError, match="threads"):
        BenchOptions(threads=(0,))


def test_cli_parses_bench():
    args = build_parser().parse_args(["bench", "--config", "tiny", "--backends", "torch,onnx", "--threads", "1",
                                      "--frames", "4", "--out", "x", "--no-scaling"])
    assert (args.config, args.backends, args.threads, args.frames, args.scaling) == ("tiny", "torch,onnx", "1", 4,
                                                                                     False)
    assert args.spin is True and args.block == 5
    assert build_parser().parse_args(["bench", "--config", "tiny", "--block", "3"]).block == 3
    assert build_parser().parse_args(["bench", "--config", "tiny", "--no-spin"]).spin is False


def test_run_bench_tiny(tmp_path, tiny_audio_export, monkeypatch):
    """On the session's tiny export (tests/conftest.py): the bench's own export of the eager model copies those
    files (the export is tested in test_export.py), so the eager and ONNX runs share weights as in a real run."""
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


def test_the_cli_offers_the_bench_backends():
    from bench import BACKENDS
    from echotrack.cli import BENCH_BACKENDS

    assert BENCH_BACKENDS == BACKENDS
    assert build_parser().parse_args(["bench", "--config", "tiny"]).backends == ",".join(BACKENDS)
