"""The CPU benchmark, ``echotrack bench``: latency per stage, FPS and scaling curves of the PyTorch model and
of its ONNX Runtime exports (fp32, int8, sequential and pipelined), on the same clip and spoken query in one
process, with the machine it ran on checked against a fp32 GEMM peak.

    echotrack bench --config edge --threads 1,2 --out echotrack-bench
    echotrack bench --model path/to/export --backends onnx,onnx-int8 --no-scaling

It writes ``bench.json``, ``bench.md`` and ``bench.png`` into ``--out``. The modules, in the order a run uses
them: :mod:`bench.options` (backends, stages, :class:`~bench.options.BenchOptions`), :mod:`bench.inputs` (the
model and the clip), :mod:`bench.machine` (CPU, GEMM peak, machine checks), :mod:`bench.timing` (backends
taking turns), :mod:`bench.runners` (one runner per backend), :mod:`bench.stats` (percentiles, paired ratios),
:mod:`bench.flops` (achieved GFLOP/s), :mod:`bench.scaling` (the scaling curves), :mod:`bench.report`
(markdown, JSON, plot), :mod:`bench.run` (:func:`~bench.run.run_bench`, the whole run) and :mod:`bench.cli`
(the command).
"""
