"""A uniform "model soup": the element-wise mean of the weights of several runs fine-tuned from one start.

Runs that continue the same checkpoint with different data orders, clip lengths or switches stay in one
basin of the loss, and the mean of their weights often scores better than each of them (Wortsman et al.,
"Model soups", ICML 2022); it costs one forward pass, like any one of them. The runs must share the
architecture: every tensor of the first run's ``model.pt`` must be in each other run with the same shape.
A parameter that one run adds through a switch whose output starts at zero (``heads.refer_motion``'s
``motion_descriptor``, whose last layer is zero-initialised) is averaged with zeros for the runs that lack
it when ``--missing-as-zero`` is given; the run that has it must then come first, since the soup takes the
first run's config. The tracker thresholds are the first run's: tune them again on
validation (``scripts/tune_thresholds.py --run OUT ... --write``).

    python research/average_weights.py --runs RUN_A RUN_B --missing-as-zero --out SOUP
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from echotrack.config import EchoTrackConfig
from model.network.echotrack import build_echotrack
from model.training.train import CONFIG, WEIGHTS, architecture_differences, weights_file


def average_states(states: list[dict[str, torch.Tensor]], missing_as_zero: bool = False) -> dict[str, torch.Tensor]:
    """The element-wise mean of ``states`` over the keys of ``states[0]`` (float tensors in float32; integer
    buffers, such as counters, are the first state's)."""
    if not states:
        raise ValueError("no weights to average")
    first = states[0]
    for i, state in enumerate(states[1:], start=2):
        extra = sorted(set(state) - set(first))
        if extra:
            raise ValueError(f"run {i} has tensors the first run lacks (put the run with the most first): {extra[:5]}")
        missing = sorted(set(first) - set(state))
        if missing and not missing_as_zero:
            raise ValueError(f"run {i} lacks {len(missing)} tensors of the first run ({missing[:5]}); "
                             "--missing-as-zero averages them with zeros (right only for zero-initialised switches)")
        for key in set(first) & set(state):
            if state[key].shape != first[key].shape:
                raise ValueError(f"{key}: shape {tuple(state[key].shape)} in run {i}, {tuple(first[key].shape)} "
                                 "in the first run")
    out = {}
    for key, ref in first.items():
        if not ref.is_floating_point():
            out[key] = ref.clone()
            continue
        total = torch.zeros(ref.shape, dtype=torch.float32)
        for state in states:
            if key in state:
                total += state[key].float()
        out[key] = (total / len(states)).to(ref.dtype)
    return out


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", required=True, type=Path, help="run directories (their model.pt) or files")
    p.add_argument("--out", required=True, type=Path, help="a new run directory for the soup's model.pt")
    p.add_argument("--missing-as-zero", action="store_true",
                   help="average a tensor that a later run lacks with zeros (zero-initialised switches only)")
    args = p.parse_args(argv)
    if len(args.runs) < 2:
        raise SystemExit("--runs: give at least two runs")
    if (args.out / WEIGHTS).exists():
        raise SystemExit(f"--out: {args.out / WEIGHTS} exists; choose a new directory")
    sources = [torch.load(weights_file(r), map_location="cpu", weights_only=False) for r in args.runs]
    for run, source in zip(args.runs[1:], sources[1:], strict=True):
        for line in architecture_differences(source["config"], sources[0]["config"]):
            print(f"note: {run} differs from {args.runs[0]} in {line}")
    try:
        state = average_states([s["model"] for s in sources], args.missing_as_zero)
    except ValueError as exc:
        raise SystemExit(f"--runs: {exc}") from None
    cfg = EchoTrackConfig.from_dict(sources[0]["config"])
    build_echotrack(cfg).load_state_dict(state)  # the soup fits the first run's architecture
    args.out.mkdir(parents=True, exist_ok=True)
    cfg.to_json(args.out / CONFIG)
    torch.save({"model": state, "config": cfg.to_dict(), "epoch": sources[0].get("epoch")}, args.out / WEIGHTS)
    (args.out / "soup.json").write_text(json.dumps({"runs": [str(r) for r in args.runs],
                                                    "missing_as_zero": args.missing_as_zero}, indent=2) + "\n")
    print(f"wrote {args.out / WEIGHTS}: the mean of {len(args.runs)} runs")
    return args.out


if __name__ == "__main__":
    main()
