"""Does letting ONNX Runtime's threads spin within a run pay off on this machine? Alternating rounds.

Two engines of ``--model`` in one process, one with ``spin=True`` and one with ``spin=False``
(``echotrack.engine.session_options``), stream the demo clip in turn for ``--rounds`` rounds, the order
swapped every round so that the machine's drift hits both alike; prints each round's FPS and the medians.
This is the single-stream case; for concurrent streams compare ``scripts/load_test.py`` with and
without ``--spin``.

    python research/ab_spin.py --rounds 20
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from bench.inputs import load_demo
from bench.runners import bench_engine
from echotrack.engine import Engine
from echotrack.models import DEFAULT_DIR


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(DEFAULT_DIR), help="exported model directory (default: the bundle)")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--frames", type=int, default=40, help="measured frames per engine and round")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    frames, query = load_demo()
    engines = {"spin": Engine(args.model, threads=args.threads, spin=True),
               "no spin": Engine(args.model, threads=args.threads, spin=False)}
    fps: dict[str, list[float]] = {name: [] for name in engines}
    for r in range(args.rounds):
        order = list(engines) if r % 2 == 0 else list(reversed(engines))
        for name in order:
            result = bench_engine(engines[name], frames, query, query, measured=args.frames, warmup=5, audio_reps=0)
            fps[name].append(result["fps"])
        print(f"round {r + 1}: " + ", ".join(f"{n} {fps[n][-1]:.1f} FPS" for n in engines), flush=True)
    wins = sum(a > b for a, b in zip(fps["spin"], fps["no spin"]))
    summary = {"median_fps": {n: float(np.median(v)) for n, v in fps.items()}, "spin_faster_rounds": wins,
               "rounds": args.rounds, "fps": fps}
    print(json.dumps({k: v for k, v in summary.items() if k != "fps"}))
    return summary


if __name__ == "__main__":
    main()
