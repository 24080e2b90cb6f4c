"""bench/machine.py: the CPU read from /proc/cpuinfo, the GEMM peak's FLOP count and libraries, and the machine
checks on the peaks. No timing assertions."""

from __future__ import annotations

import numpy as np

from bench.machine import _ort_matmul, cpu_description, gemm_peak, machine_warnings, peak_of
from bench.report import _machine_name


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
    assert _machine_name({"cpu_count": 2}) == "2 CPUs"  # a report that recorded no CPU model


def _peak(gflops, before=None, after=None):
    before = gflops if before is None else before
    after = gflops if after is None else after
    return {"gflops": gflops, "gflops_before": before, "gflops_after": after}


def test_machine_warnings_flag_shared_cores_and_a_changing_speed():
    """Peaks of three kinds: a quiet machine, the other core busy, the speed changing during a thread count's
    runs."""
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


def test_the_peak_is_the_better_of_before_and_after():
    before = {"gflops": 80.0, "library": "torch"}
    after = {"gflops": 90.0, "library": "onnxruntime"}
    assert peak_of(before, after) == {"gflops": 90.0, "library": "onnxruntime", "gflops_before": 80.0,
                                      "gflops_after": 90.0}
    assert peak_of(after, before)["gflops_before"] == 90.0 and peak_of(after, before)["library"] == "onnxruntime"


def test_gemm_peak_times_both_libraries_on_the_same_product():
    a, b = np.random.default_rng(0).standard_normal((2, 64, 64)).astype(np.float32)
    np.testing.assert_allclose(_ort_matmul(a, b, threads=1)()[0], a @ b, rtol=1e-4, atol=1e-4)
    peak = gemm_peak(threads=1, size=64, reps=2)
    assert set(peak["by_library"]) == {"torch", "onnxruntime"}
    assert peak["gflops"] == peak["by_library"][peak["library"]]["gflops"] == max(
        v["gflops"] for v in peak["by_library"].values())
    assert all(v["gflops"] >= v["gflops_median"] > 0 for v in peak["by_library"].values())
