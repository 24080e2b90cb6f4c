"""The machine the bench runs on: its CPU (model and the instruction sets the kernels use), a fp32 GEMM peak
per thread count (the reference for the achieved GFLOP/s), and what those peaks say about whether the machine
was quiet and steady while the bench ran (:func:`machine_warnings`)."""

from __future__ import annotations

import os
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch
from onnx import TensorProto, helper

from bench.timing import timed_interleaved, torch_threads
from echotrack.engine import session_options

GEMM_SIZE = 1024
# The instruction sets the kernels choose between: int8 products gain most with a dot-product (VNNI) unit, so
# int8 / fp32 differs between machines that read alike in fp32.
KERNEL_ISA = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_int8", "asimddp", "i8mm")
# Machine checks on the GEMM peaks (``machine_warnings``). On a quiet machine the t-thread peak is close to t
# times the 1-thread one; another job on the same cores pulls it well below. The peak is timed before and after
# each thread count's runs, and on a machine whose speed holds the two stay close. The thresholds sit between
# what quiet runs and runs on a shared or drifting machine read.
MIN_THREAD_EFFICIENCY = 0.7
MIN_PEAK_STABILITY = 0.75


def cpu_description(cpuinfo: str | Path = "/proc/cpuinfo") -> dict[str, Any]:
    """``{"model": ..., "isa": [...]}``: the CPU's model name (with x86's family and model numbers, which tell
    generations apart where a virtual machine names only "AMD EPYC": 25/17 is Zen 4, 26 Zen 5) and which of
    ``KERNEL_ISA`` it has, from Linux's ``/proc/cpuinfo``; elsewhere ``platform.processor()`` and no list."""
    fields: dict[str, str] = {}
    flags: set[str] = set()
    try:
        for line in Path(cpuinfo).read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            key = key.strip().lower()
            if key in ("flags", "features"):
                flags = flags or set(value.split())
            elif key in ("model name", "cpu model", "hardware", "cpu family", "model"):
                fields.setdefault(key, value.strip())
    except OSError:
        pass
    name = fields.get("model name") or fields.get("cpu model") or fields.get("hardware")
    name = name or platform.processor() or platform.machine()
    if "cpu family" in fields and "model" in fields:
        name += f" (family {fields['cpu family']}, model {fields['model']})"
    return {"model": name, "isa": [isa for isa in KERNEL_ISA if isa in flags]}


def machine_info() -> dict[str, Any]:
    """The report's ``machine``: CPU count, processor, ``cpu_model`` / ``cpu_isa`` and the library versions."""
    return {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
            **{f"cpu_{key}": value for key, value in cpu_description().items()},
            "torch": torch.__version__, "onnxruntime": ort.__version__}


def _ort_matmul(a: np.ndarray, b: np.ndarray, threads: int) -> Callable[[], Any]:
    """A call of ONNX Runtime's fp32 ``MatMul`` on ``a @ b`` (a one-node graph, both operands inputs), in a
    session with the engine's options on ``threads`` threads."""
    inputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, list(x.shape)) for name, x in (("a", a), ("b", b))]
    output = helper.make_tensor_value_info("c", TensorProto.FLOAT, [a.shape[0], b.shape[1]])
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "gemm_peak", inputs, [output])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    session = ort.InferenceSession(model.SerializeToString(), session_options(threads, "gemm_peak"),
                                   providers=["CPUExecutionProvider"])
    feed = {"a": a, "b": b}
    return lambda: session.run(None, feed)


def gemm_peak(threads: int, size: int = GEMM_SIZE, reps: int = 10) -> dict[str, Any]:
    """GFLOP/s of a ``size x size`` fp32 matmul (``2 size^3`` FLOPs) on ``threads`` threads, with each library
    the bench runs: ``torch.mm`` and ONNX Runtime's ``MatMul``, taking turns, ``reps`` runs each.

    Their kernels differ by machine, and on some CPUs one library's is far faster than the other's, so a peak
    from one library alone could be beaten by the other's backbone. The peak is the better library's best run
    (``gflops``, ``library``); ``by_library`` has each one's best and median.
    """
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=generator)
    b = torch.randn(size, size, generator=generator)
    out = torch.empty(size, size)
    with torch_threads(threads):
        times = timed_interleaved({"torch": lambda: torch.mm(a, b, out=out),
                                   "onnxruntime": _ort_matmul(a.numpy(), b.numpy(), threads)}, reps, warmup=3)
    flops = 2.0 * size**3
    by_library = {name: {"gflops": flops / (1e6 * min(t)), "gflops_median": flops / (1e6 * float(np.median(t)))}
                  for name, t in times.items()}
    library = max(by_library, key=lambda name: by_library[name]["gflops"])
    return {"size": size, "threads": threads, "library": library, **by_library[library], "by_library": by_library}


def peak_of(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """The report's peak at one thread count from the :func:`gemm_peak` timed before and after its runs: on a
    shared machine the better of the two is the peak; both values are kept for :func:`machine_warnings`."""
    return {**max(before, after, key=lambda g: g["gflops"]),
            "gflops_before": before["gflops"], "gflops_after": after["gflops"]}


def machine_warnings(gemm_peak: dict[str, dict[str, Any]]) -> list[str]:
    """What the run's GEMM peaks say about the machine while it ran: the cores were not all ours (the peak at
    ``t`` threads under ``MIN_THREAD_EFFICIENCY`` of ``t`` times the 1-thread one), or its speed changed during
    a thread count's runs (the peaks before and after them further apart than ``MIN_PEAK_STABILITY``). Both make
    that thread count's latencies slower and its ratios less certain than their intervals say."""
    warnings = []
    one = gemm_peak.get("1", {}).get("gflops")
    for threads, peak in sorted(gemm_peak.items(), key=lambda kv: int(kv[0])):
        t = int(threads)
        if one and t > 1 and peak["gflops"] < MIN_THREAD_EFFICIENCY * t * one:
            warnings.append(f"the {t}-thread GEMM peak ({peak['gflops']:.1f} GFLOP/s) is only "
                            f"{peak['gflops'] / one:.2f}x the 1-thread one ({one:.1f}; a quiet machine gives close "
                            f"to {t}x): other work shared the cores, so the {t}-thread figures are slowed and "
                            "their ratios less certain")
        before, after = peak.get("gflops_before"), peak.get("gflops_after")
        if before and after and min(before, after) < MIN_PEAK_STABILITY * max(before, after):
            warnings.append(f"at {t} thread(s) the GEMM peak moved from {before:.1f} GFLOP/s before the runs to "
                            f"{after:.1f} after them: the machine's speed changed while they ran")
    return warnings
