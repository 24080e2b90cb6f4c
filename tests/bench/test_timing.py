"""bench/timing.py: backends take turns in rotating rounds, each timed block after the settle time."""

from __future__ import annotations

import numpy as np
import pytest

from bench import timing
from bench.runners import FrameRunner
from bench.timing import SETTLE_S, run_interleaved, timed_interleaved


def test_interleaved_rounds_rotate_and_count(monkeypatch):
    """Backends take turns in blocks; the order rotates each round; warm-up frames are run, not recorded."""
    calls = []

    def runner(name):
        def step(rgb):
            calls.append((name, int(rgb[0])))
            return {s: 1.0 for s in ("preprocess", "backbone", "fusion", "decoder", "lifecycle")}
        return FrameRunner(step, lambda: 0, [np.array([k]) for k in range(4)])

    runners = {"a": runner("a"), "b": runner("b")}
    monkeypatch.setattr(timing.time, "sleep", lambda s: calls.append(("idle", s)))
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
    monkeypatch.setattr(timing.time, "sleep", lambda s: calls.append(f"idle {s}"))
    times = timed_interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, reps=2, warmup=1)
    assert calls == ["a", "b"] + [f"idle {SETTLE_S}", "a", f"idle {SETTLE_S}", "b"] * 2
    assert [len(v) for v in times.values()] == [2, 2]
    calls.clear()
    monkeypatch.setattr(timing.time, "perf_counter", iter([0.0, 0.004, 1.0, 1.002]).__next__)
    assert timed_interleaved({"a": lambda: calls.append("a")}, reps=2, warmup=0)["a"] == pytest.approx([4.0, 2.0])
    assert calls == ["a", "a"]  # one call alone: nothing to wait for
