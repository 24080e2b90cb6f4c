"""Where an exported graph spends its time: ONNX Runtime's profiler, per op type, on real inputs.

Streams the bundled demo clip (frames and spoken query) through the engine of ``--model``, records the
inputs the chosen graph receives on every frame, then runs that graph alone on them with ORT profiling
on and prints each op type's mean time per run and share of the total. Other exports of the same
model (``--compare DIR``, e.g. an ``--int8`` export) are timed on the same inputs, interleaved in rounds
so that the machine's drift hits them alike, with their output's max deviation from ``--model``'s.

    python research/profile_graph.py --model echotrack/models/default --graph decoder --compare runs/int8
    python research/profile_graph.py --graph decoder --optimizers-off ""   # against ORT's own rewrites

Numbers for the decoder are in DEVELOPERS.md ("Performance notes"). Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from echotrack.audio import load_audio
from echotrack.demo import find_clip
from echotrack.engine import DISABLED_OPTIMIZERS, Engine, create_session, session_options
from echotrack.models import DEFAULT_DIR


def record_calls(engine: Engine, graph: str, every: int = 1) -> list[dict[str, np.ndarray]]:
    """From now on, a copy of the inputs of every ``every``-th call of ``graph`` on ``engine`` is appended to
    the returned list."""
    feeds: list[dict[str, np.ndarray]] = []
    calls = 0
    run = engine.run

    def recording_run(name, inputs):
        nonlocal calls
        if name == graph:
            if calls % every == 0:
                feeds.append({k: v.copy() for k, v in inputs.items()})
            calls += 1
        return run(name, inputs)

    engine.run = recording_run
    return feeds


def record_feeds(model_dir: Path, graph: str, threads: int, frames: int) -> list[dict[str, np.ndarray]]:
    """The inputs ``graph`` receives on the first ``frames`` frames of the demo clip."""
    engine = Engine(model_dir, threads=threads)
    feeds = record_calls(engine, graph)
    clip = find_clip(DEFAULT_DIR / "demo")
    stream = engine.new_stream()
    stream.add_query("q", engine.encode_query(load_audio(clip.audio_path)))
    for path in clip.frame_paths[:frames]:
        stream.step(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB))
    if not feeds:
        raise SystemExit(f"graph {graph!r} never ran (audio_encoder runs once per query, not per frame)")
    return feeds


def graph_session(path: Path, threads: int, profile_dir: str | None = None,
                  disabled_optimizers: tuple[str, ...] = DISABLED_OPTIMIZERS) -> ort.InferenceSession:
    options = session_options(threads, path.stem)  # as the engine runs it
    if profile_dir is not None:
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(profile_dir) / "profile")
    return create_session(path, threads, path.stem, options=options, disabled_optimizers=disabled_optimizers)


def profile_ops(path: Path, feeds: list[dict[str, np.ndarray]], threads: int) -> list[tuple[str, float, float]]:
    """``(op type, ms per run, calls per run)``, most expensive first."""
    with tempfile.TemporaryDirectory() as tmp:
        session = graph_session(path, threads, tmp)
        for f in feeds:
            session.run(None, f)
        events = json.loads(Path(session.end_profiling()).read_text())
    total_us, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            total_us[e["args"]["op_name"]] += e["dur"]
            calls[e["args"]["op_name"]] += 1
    return [(op, us / len(feeds) / 1e3, calls[op] / len(feeds)) for op, us in total_us.most_common()]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=DEFAULT_DIR, help="an export directory (default: the bundle)")
    p.add_argument("--graph", default="decoder", choices=["backbone", "fusion", "decoder"])
    p.add_argument("--compare", type=Path, nargs="*", default=[], help="other exports of the same model")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--rounds", type=int, default=5, help="timing rounds over the frames, interleaved")
    p.add_argument("--top", type=int, default=15)
    p.add_argument("--optimizers-off", action="append", default=[], metavar="LIST",
                   help="also time --model's graph with these comma-separated ONNX Runtime rewrites off instead of "
                        f"the engine's ({','.join(DISABLED_OPTIMIZERS)}); '' = ORT's defaults, all on (repeatable)")
    args = p.parse_args()

    feeds = record_feeds(args.model, args.graph, args.threads, args.frames)
    file = args.model / f"{args.graph}.onnx"
    ops = profile_ops(file, feeds, args.threads)
    total = sum(ms for _, ms, _ in ops)
    print(f"{file}: {len(feeds)} recorded inputs, {args.threads} thread(s); kernel time {total:.2f} ms per run")
    for op, ms, n in ops[: args.top]:
        print(f"  {op:28s} {ms:7.2f} ms  {100 * ms / total:5.1f} %  {n:4.0f} calls")

    files = [file, *(d / f"{args.graph}.onnx" for d in args.compare)]
    sessions = [graph_session(f, args.threads) for f in files]
    labels = [str(f) for f in files]
    for off in args.optimizers_off:
        off_list = tuple(name for name in off.split(",") if name)
        files.append(file)
        sessions.append(graph_session(file, args.threads, disabled_optimizers=off_list))
        labels.append(f"{file} with {', '.join(off_list) or 'no'} rewrites off")
    outputs = [[s.run(None, f) for f in feeds] for s in sessions]  # also the warm-up
    times: list[list[float]] = [[] for _ in sessions]
    for _ in range(args.rounds):
        for i, s in enumerate(sessions):
            for f in feeds:
                t0 = time.perf_counter()
                s.run(None, f)
                times[i].append(1e3 * (time.perf_counter() - t0))
    base = float(np.median(times[0]))
    print(f"median wall time per run over {args.rounds} interleaved rounds:")
    for i, label in enumerate(labels):
        deviation = max(float(np.abs(a - b).max()) for got, ref in zip(outputs[i], outputs[0])
                        for a, b in zip(got, ref) if a.dtype.kind == "f")
        median = float(np.median(times[i]))
        print(f"  {label}: {median:.2f} ms ({base / median:.2f}x), max output deviation {deviation:.3g}")


if __name__ == "__main__":
    main()
