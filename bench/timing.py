"""How the bench times things so that backends compare fairly on a machine whose speed drifts.

The backends run in one process and take turns: :func:`run_interleaved` runs each one's frames in rounds of
``block`` frames, the order rotating every round, so a drift of the machine's speed (common on a shared CPU)
hits them alike and the ratios between them are paired by round. :func:`timed_interleaved` does the same for
repeated single calls (the audio encode, the GEMM peak). Every timed block or call that follows another one
starts after ``SETTLE_S`` of untimed idle time, so that the previous library's spinning threads are quiet.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from bench.runners import FrameRunner

# Idle time before each timed call or block that follows another library's: torch's OpenMP workers spin-wait
# for a while after each parallel region, and ONNX Runtime threads started then share the cores with them,
# which slows ONNX Runtime's GEMM peak and the first frame of each block that follows torch's. Long enough
# for those workers to go to sleep; not timed, and the same for every backend.
SETTLE_S = 0.03


def timed_interleaved(calls: dict[str, Callable[[], Any]], reps: int, warmup: int = 1,
                      settle_s: float = SETTLE_S) -> dict[str, list[float]]:
    """ms per call of each of ``calls``, taking turns (``warmup`` untimed calls each first), ``reps`` each;
    with several calls, ``settle_s`` of idle time before each timed one (``SETTLE_S``)."""
    for _ in range(warmup):
        for call in calls.values():
            call()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(reps):
        for name, call in calls.items():
            if len(calls) > 1 and settle_s > 0:
                time.sleep(settle_s)
            t0 = time.perf_counter()
            call()
            times[name].append(1e3 * (time.perf_counter() - t0))
    return times


def timed(fn: Callable[[], Any], reps: int, warmup: int = 1) -> list[float]:
    """ms per call of ``fn`` over ``reps`` calls, after ``warmup`` untimed ones."""
    return timed_interleaved({"fn": fn}, reps, warmup)["fn"]


def run_interleaved(runners: dict[str, FrameRunner], measured: int, warmup: int, block: int,
                    settle_s: float = SETTLE_S) -> None:
    """Warm each runner up, then ``measured`` frames each in rounds of ``block`` frames per runner; the
    order rotates every round (round r starts with runner r mod n), so no runner always follows another.
    With several runners each block starts after ``settle_s`` of idle time (``SETTLE_S``)."""
    for runner in runners.values():
        runner.run(warmup, record=False)
    names = list(runners)
    done = 0
    for r in range(-(-measured // block)):
        count = min(block, measured - done)
        for name in names[r % len(names):] + names[: r % len(names)]:
            if len(runners) > 1 and settle_s > 0:
                time.sleep(settle_s)
            runners[name].run(count)
        done += count


@contextmanager
def torch_threads(threads: int):
    """``torch.set_num_threads(threads)`` inside the block, the previous value restored after it."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
