"""The bench's outputs: ``bench.json`` (the report as built by ``bench.run.run_bench``), ``bench.md`` (its
markdown tables: latency per stage, FPS, pipelined latency, GFLOP/s, ratios, targets, scaling curves) and
``bench.png`` (the scaling curves)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bench.flops import GFLOPS_STAGES
from bench.inputs import DEMO_DIR
from bench.machine import GEMM_SIZE
from bench.options import PIPELINED, QUERY_SECONDS, STAGES

# Issue 4's targets for the edge preset on 2 threads: (report key, target name, minimum ratio).
RATIO_TARGETS = (("onnx/torch", "onnx_over_torch", 1.5), ("onnx-int8/onnx", "int8_over_fp32", 1.3),
                 ("onnx-int8-pipelined/onnx-pipelined", "int8_over_fp32_pipelined", 1.3))


def edge_targets(report: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Issue 4's targets for ``edge`` on 2 threads, where measured (``met``: the measured value reaches it)."""
    runs = {(r["backend"], r["threads"]): r for r in report["runs"]}
    targets = {}
    if ("onnx", 2) in runs:
        fps = runs[("onnx", 2)]["fps"]
        targets["onnx_fp32_fps_2_threads"] = {"target": ">= 20", "value": fps, "met": fps >= 20}
        audio = runs[("onnx", 2)]["stages"]["audio_encode"]["p50"]
        targets["audio_encode_3s_ms"] = {"target": "<= 30", "value": audio, "met": audio <= 30}
    if ("onnx-pipelined", 2) in runs:
        fps = runs[("onnx-pipelined", 2)]["fps"]
        targets["onnx_fp32_fps_2_threads_pipelined"] = {"target": ">= 20", "value": fps, "met": fps >= 20}
    for key, name, bound in RATIO_TARGETS:
        value = report["ratios"].get(key, {}).get("2")
        if value is not None:
            targets[name] = {"target": f">= {bound}", "value": value, "met": value >= bound}
            paired = report.get("ratios_paired", {}).get(key, {}).get("2")
            if paired is not None:
                targets[name]["interval_95"] = [paired["low"], paired["high"]]
    return targets


def write_report(report: dict[str, Any], out_dir: Path) -> None:
    """``bench.json`` and ``bench.md`` into ``out_dir``, and ``bench.png`` when the report has scaling curves."""
    (out_dir / "bench.json").write_text(json.dumps(report, indent=2))
    (out_dir / "bench.md").write_text(format_markdown(report))
    if "scaling" in report:
        plot_scaling(report, out_dir / "bench.png")


def format_markdown(report: dict[str, Any]) -> str:
    """The report as markdown tables: latency per stage, FPS, GFLOP/s, ratios, scaling curves."""
    lines = _header(report) + _latency_table(report["runs"]) + _pipelined_table(report["runs"])
    lines += _gflops_section(report) + _ratio_table(report) + _targets_table(report.get("targets"))
    if "scaling" in report:
        lines += _scaling_markdown(report["scaling"])
    return "\n".join(lines) + "\n"


def _header(report: dict[str, Any]) -> list[str]:
    h, w = report["image_hw"]
    return [f"## echotrack bench: `{report['config']}` ({h}x{w}), {report['weights']}", "",
            f"{report['frames']} measured frames (+{report['warmup']} warm-up) of {_clip_name(report)}; audio encode "
            f"on {QUERY_SECONDS:g} s of speech; {_machine_name(report['machine'])}, torch "
            f"{report['machine']['torch']}, onnxruntime {report['machine']['onnxruntime']} (threads "
            f"{'spinning within runs' if report.get('ort_spin', True) else 'not spinning'}).", "",
            f"The backends took turns in rounds of {report.get('block', '?')} frames each, the order rotating "
            "(interleaved, so drift of the machine's speed hits them alike).", ""]


def _latency_table(runs: list[dict[str, Any]]) -> list[str]:
    lines = ["Latency in ms, p50 / p90 / p99; FPS = 1000 / p50 of the whole frame (mean in brackets).", "",
             "| backend | threads | " + " | ".join(STAGES) + " | frame | FPS |",
             "|---|---:|" + "---:|" * (len(STAGES) + 2)]
    for r in runs:
        cells = [" / ".join(f"{r['stages'][s][p]:.1f}" for p in ("p50", "p90", "p99")) if s in r["stages"] else "-"
                 for s in STAGES]
        frame = " / ".join(f"{r['frame'][p]:.1f}" for p in ("p50", "p90", "p99"))
        lines.append(f"| {r['backend']} | {r['threads']} | " + " | ".join(cells)
                     + f" | {frame} | **{_fps(r['fps'])}** ({_fps(r['fps_mean'])}) |")
    return lines


def _pipelined_table(runs: list[dict[str, Any]]) -> list[str]:
    """Each pipelined run's FPS and latency beside the sequential run of the same export; none: no lines."""
    pipelined = [r for r in runs if r["backend"].endswith(PIPELINED)]
    if not pipelined:
        return []
    sequential = {(r["backend"], r["threads"]): r for r in runs}
    lines = ["", "Pipelined (`StreamSession.run`): frame t + 1's preprocess, backbone and fusion on one worker "
             "while frame t's decoder and lifecycle run, each stage with threads / 2 intra-op threads; the "
             "frame column above is the interval between results, and a frame's latency (handed to the "
             "stream -> its result) is:", "",
             "| backend | threads | FPS | latency p50 / p90 / p99 | sequential frame p50 | FPS / sequential |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in pipelined:
        base = sequential.get((r["backend"].removesuffix(PIPELINED), r["threads"]))
        latency = " / ".join(f"{r['latency'][p]:.1f}" for p in ("p50", "p90", "p99"))
        lines.append(f"| {r['backend']} | {r['threads']} | {_fps(r['fps'])} | {latency} | "
                     + (f"{base['frame']['p50']:.1f} | {r['fps'] / base['fps']:.2f}x |" if base else "- | - |"))
    return lines


def _gflops_section(report: dict[str, Any]) -> list[str]:
    """The FLOP counts, the GEMM peaks, the machine checks, and the achieved GFLOP/s table."""
    flops = report["flops"]["per_stage"]
    lines = ["", "Achieved GFLOP/s per stage (FLOPs counted on the eager model: "
             + ", ".join(f"{s} {flops[s] / 1e9:.2f}" for s in GFLOPS_STAGES)
             + f" GFLOP; decoder with {report['flops']['decoder_tracks']} tracks) and share of the "
             f"{GEMM_SIZE}x{GEMM_SIZE} fp32 GEMM peak, the better of torch's and ONNX Runtime's: "
             + ", ".join(f"{v['gflops']:.1f} GFLOP/s at {t} thread(s) ({_peak_libraries(v)})"
                         for t, v in report["gemm_peak"].items())
             + ".", ""]
    for warning in report.get("warnings", []):
        lines += [f"**Machine check:** {warning}.", ""]
    lines += ["| backend | threads | audio_encode | backbone | fusion | decoder | frame |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for r in report["runs"]:
        cells = [f"{r['gflops'][s]['achieved']:.1f} ({100 * r['gflops'][s]['share_of_peak']:.0f}%)"
                 if s in r["stages"] or s == "frame" else "-"
                 for s in (*GFLOPS_STAGES, "frame")]
        lines.append(f"| {r['backend']} | {r['threads']} | " + " | ".join(cells) + " |")
    return lines


def _ratio_table(report: dict[str, Any]) -> list[str]:
    if not report["ratios"]:
        return []
    columns = sorted({t for v in report["ratios"].values() for t in v})
    lines = ["", "| FPS ratio | " + " | ".join(f"{t} thread(s)" for t in columns) + " |",
             "|---|" + "---:|" * len(columns)]
    paired = report.get("ratios_paired", {})
    for name, values in report["ratios"].items():
        lines.append(f"| {name} | " + " | ".join(_ratio_cell(values[t], paired.get(name, {}).get(t))
                                                  if t in values else "-" for t in columns) + " |")
    if paired:
        lines += ["", "In brackets: 95 % bootstrap interval over the rounds (each draw keeps a round's blocks "
                  "of both backends together)."]
    return lines


def _targets_table(targets: dict[str, dict[str, Any]] | None) -> list[str]:
    if not targets:
        return []
    lines = ["", "| target (issue 4, edge, 2 threads) | required | measured | met |", "|---|---|---:|---|"]
    for name, t in targets.items():
        interval = " ({:.2f}-{:.2f})".format(*t["interval_95"]) if "interval_95" in t else ""
        lines.append(f"| {name} | {t['target']} | {t['value']:.2f}{interval} | {'yes' if t['met'] else 'no'} |")
    return lines


def _machine_name(machine: dict[str, Any]) -> str:
    """``2 CPUs, AMD EPYC (family 25, model 17) with avx2, avx512f, avx512_vnni``; the CPU's model and
    instruction sets only where the report recorded them."""
    name = f"{machine['cpu_count']} CPUs"
    if machine.get("cpu_model"):
        name += f", {machine['cpu_model']}"
    if machine.get("cpu_isa"):
        name += " with " + ", ".join(machine["cpu_isa"])
    return name


def _clip_name(report: dict[str, Any]) -> str:
    clip = report.get("clip")
    return "the demo clip" if clip is None or Path(clip).resolve() == DEMO_DIR.resolve() else f"the clip `{clip}`"


def _ratio_cell(value: float, paired: dict[str, float] | None) -> str:
    return f"{value:.2f}x" if paired is None else f"{value:.2f}x ({paired['low']:.2f}-{paired['high']:.2f})"


def _peak_libraries(peak: dict[str, Any]) -> str:
    """``"onnxruntime <GFLOP/s>, torch <GFLOP/s>"``: each library's best in the measurement kept as the peak,
    the better first."""
    by_library = peak.get("by_library", {})
    ranked = sorted(by_library.items(), key=lambda kv: -kv[1]["gflops"])
    return ", ".join(f"{name} {v['gflops']:.1f}" for name, v in ranked)


def _fps(fps: float) -> str:
    return f"{fps:.1f}" if fps >= 10 else f"{fps:.3g}"


def _scaling_markdown(s: dict[str, Any]) -> list[str]:
    lines = ["", f"### Scaling ({s['backend']}, {s['threads']} thread(s), {s['frames_per_point']} frames per point)",
             "", "| input HxW | frame p50 ms | FPS |", "|---|---:|---:|"]
    lines += [f"| {p['image_hw'][0]}x{p['image_hw'][1]} | {p['frame_p50_ms']:.1f} | {_fps(p['fps'])} |"
              for p in s["resolution"]]
    lines += ["", "| live tracks T | decoder p50 ms | decoder p90 ms |", "|---:|---:|---:|"]
    lines += [f"| {p['tracks']} | {p['decoder_p50_ms']:.2f} | {p['decoder_p90_ms']:.2f} |" for p in s["tracks"]]
    lines += ["", "| audio s | audio tokens | audio encode p50 ms | frame p50 ms | FPS |", "|---:|---:|---:|---:|---:|"]
    lines += [f"| {p['seconds']:g} | {p['audio_tokens']} | {p['audio_encode_p50_ms']:.1f} | {p['frame_p50_ms']:.1f} "
              f"| {p['fps']:.1f} |" for p in s["audio_length"]]
    lines += ["", "| queries | frame p50 ms | FPS | backbone runs / frame |", "|---:|---:|---:|---:|"]
    lines += [f"| {p['queries']} | {p['frame_p50_ms']:.1f} | {p['fps']:.1f} | {p['backbone_runs_per_frame']:g} |"
              for p in s["queries"]]
    return lines


def plot_scaling(report: dict[str, Any], path: str | Path) -> Path:
    """The four scaling curves, one panel each, as a PNG (matplotlib, Agg)."""
    import matplotlib  # optional and slow to import: only for the plot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = report["scaling"]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6), constrained_layout=True)
    res = s["resolution"]
    axes[0].plot([p["image_hw"][0] * p["image_hw"][1] / 1e3 for p in res], [p["fps"] for p in res], "o-")
    for p in res:
        axes[0].annotate(f"{p['image_hw'][0]}x{p['image_hw'][1]}",
                         (p["image_hw"][0] * p["image_hw"][1] / 1e3, p["fps"]), fontsize=8)
    axes[0].set(xlabel="input pixels (thousands)", ylabel="FPS", title="input resolution")
    axes[1].plot([p["tracks"] for p in s["tracks"]], [p["decoder_p50_ms"] for p in s["tracks"]], "o-")
    axes[1].set(xlabel="live tracks T", ylabel="decoder p50 (ms)", title="live tracks")
    audio = s["audio_length"]
    axes[2].plot([p["seconds"] for p in audio], [p["audio_encode_p50_ms"] for p in audio], "o-", label="audio encode")
    axes[2].plot([p["seconds"] for p in audio], [p["frame_p50_ms"] for p in audio], "s--", label="per frame")
    axes[2].set(xlabel="audio length (s)", ylabel="p50 (ms)", title="audio length")
    axes[2].legend(fontsize=8)
    axes[3].plot([p["queries"] for p in s["queries"]], [p["fps"] for p in s["queries"]], "o-")
    axes[3].set(xlabel="concurrent queries", ylabel="FPS", title="queries on one stream")
    for ax in axes:
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.suptitle(f"echotrack bench: {report['config']}, {s['backend']}, {s['threads']} thread(s)")
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
