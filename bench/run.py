"""The whole benchmark: export the ONNX backends, run every backend at every thread count (taking turns, with
a GEMM peak before and after), count the FLOPs, derive ratios, targets and machine checks, run the scaling
curves, and write the report (:func:`run_bench`)."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.flops import add_achieved_gflops, stage_flops
from bench.inputs import DEMO_DIR, BenchModel, load_demo
from bench.machine import gemm_peak, machine_info, machine_warnings, peak_of
from bench.options import PIPELINED, QUERY_SECONDS, BenchOptions
from bench.report import edge_targets, write_report
from bench.runners import backend_runner
from bench.scaling import scaling_curves
from bench.stats import latency_stats, paired_ratios
from bench.timing import run_interleaved, timed_interleaved
from export import onnx_export


def run_bench(bm: BenchModel, out_dir: str | Path, options: BenchOptions | None = None,
              clip_dir: str | Path = DEMO_DIR, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the benchmark, write ``bench.json``, ``bench.md`` and ``bench.png`` into ``out_dir``; returns
    the report (``report["fps"][backend]``: FPS at the largest thread count)."""
    options = options or BenchOptions()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frames, query = load_demo(clip_dir)
    i = bm.cfg.input
    query_3s = np.resize(query, int(QUERY_SECONDS * i.sample_rate_hz)).astype(np.float32)  # tiled: [S]
    report: dict[str, Any] = {
        "config": bm.cfg.name, "weights": bm.source, "image_hw": [i.image_height, i.image_width],
        "clip": str(clip_dir), "frames": options.frames, "warmup": options.warmup,
        "query_s": len(query) / i.sample_rate_hz, "machine": machine_info(),
        "ort_spin": options.spin, "block": options.block, "gemm_peak": {}, "runs": [], "export_s": {},
    }
    with tempfile.TemporaryDirectory(prefix="echotrack-bench-") as tmp:
        exports = export_backends(bm, options.backends, Path(tmp), report["export_s"], log)
        for threads in options.threads:
            runs, report["gemm_peak"][str(threads)] = run_threads(bm, exports, frames, query, query_3s, threads,
                                                                  options, log)
            report["runs"] += runs
        summarise(report, bm, options, frames[0], query_3s, log)
        if options.scaling:
            scaling = scaling_curves(bm, exports, frames, query, max(options.threads), options, Path(tmp), log)
            if scaling is not None:
                report["scaling"] = scaling
    write_report(report, out_dir)
    return report


def export_backends(bm: BenchModel, backends: tuple[str, ...], workdir: Path, export_s: dict[str, float],
                    log: Callable[[str], None]) -> dict[str, Path]:
    """The export each ONNX backend runs, by its name without the pipelined suffix: ``bm.model_dir`` where it
    is of the same precision, else a fresh export of the eager model into ``workdir`` (its seconds go into
    ``export_s``)."""
    exports: dict[str, Path] = {}
    for backend in dict.fromkeys(b.removesuffix(PIPELINED) for b in backends):
        if backend == "torch":
            continue
        int8 = backend == "onnx-int8"
        if bm.model_dir is not None and bm.model_dir_int8 == int8:
            exports[backend] = bm.model_dir
            continue
        log(f"exporting {backend} ...")
        t0 = time.perf_counter()
        onnx_export.export_model(bm.model, bm.cfg, workdir / backend, int8=int8)
        export_s[backend] = time.perf_counter() - t0
        exports[backend] = workdir / backend
    return exports


def run_threads(bm: BenchModel, exports: dict[str, Path], frames: list[np.ndarray], query: np.ndarray,
                query_3s: np.ndarray, threads: int, options: BenchOptions,
                log: Callable[[str], None]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every backend at ``threads`` (the pipelined ones from 2 threads on), taking turns on the frames and
    then on the audio encode; returns the runs and the GEMM peak timed before and after them."""
    backends = [b for b in options.backends if threads >= 2 or not b.endswith(PIPELINED)]
    if len(backends) < len(options.backends):
        log(f"pipelined backends skipped at {threads} thread: their two stages run at once, on "
            f"threads // 2 intra-op threads each")
    before = gemm_peak(threads)
    log(f"{', '.join(backends)}, {threads} thread(s), taking turns in blocks of "
        f"{options.block}: {options.warmup} + {options.frames} frames each ...")
    runners, encoders = {}, {}
    for backend in backends:
        runners[backend], encoders[backend] = backend_runner(backend, bm, exports, frames, query, query_3s,
                                                             threads, options.spin)
    run_interleaved(runners, options.frames, options.warmup, options.block)
    audio = timed_interleaved(encoders, options.audio_reps)
    runs = []
    for backend, runner in runners.items():
        r = runner.result()
        r["stages"] = {"audio_encode": latency_stats(audio[backend]), **r["stages"]}
        runs.append({"backend": backend, "threads": threads, **r})
    return runs, peak_of(before, gemm_peak(threads))


def summarise(report: dict[str, Any], bm: BenchModel, options: BenchOptions, rgb: np.ndarray,
              query_3s: np.ndarray, log: Callable[[str], None]) -> None:
    """Add to ``report`` what follows from its runs: FLOPs and achieved GFLOP/s (the decoder counted with the
    median number of live tracks), FPS at the largest thread count, paired ratios, the edge preset's
    targets, and the machine checks (also said in ``log``)."""
    flops_tracks = int(np.median([r["live_tracks"]["median"] for r in report["runs"]]))
    flops = stage_flops(bm.model, bm.cfg, rgb, query_3s, flops_tracks)
    report["flops"] = {"per_stage": flops, "decoder_tracks": flops_tracks, "audio_s": QUERY_SECONDS}
    add_achieved_gflops(report["runs"], flops, report["gemm_peak"])
    top = max(options.threads)
    report["fps"] = {r["backend"]: r["fps"] for r in report["runs"] if r["threads"] == top}
    report["ratios_paired"] = paired_ratios(report["runs"])
    report["ratios"] = {name: {t: v["ratio"] for t, v in by_threads.items()}  # FPS ratios, for reading
                        for name, by_threads in report["ratios_paired"].items()}
    if bm.cfg.name in ("edge", "default"):  # the bundled model ("default") is an edge-sized one
        report["targets"] = edge_targets(report)
    report["warnings"] = machine_warnings(report["gemm_peak"])
    for warning in report["warnings"]:
        log(f"warning: {warning}")
