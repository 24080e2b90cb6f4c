"""Fewer sampling points in the deformable encoder of a trained model, as a start for fine-tuning.

The encoder's multi-scale deformable attention (Zhu et al. Eq. 3) samples ``nH * nL * nP`` points for
every one of the ``S`` visual tokens, and that sampling is most of the exported decoder graph's time on a
CPU (``echotrack bench``). This script keeps, for every encoder layer, head and level, the ``--points``
points that carry the most attention on a split's frames (the mean softmax weight ``A_mlqk`` over tokens
and frames), slices their rows out of ``sampling_offsets`` and ``attention_weights``, and writes a
``model.pt`` with ``transformer.enc_points`` set accordingly. Every other weight is copied, so
``echotrack train --init-from OUT`` loads all of them; the attention over the kept points is renormalised
by the softmax, which is what the fine-tuning then adapts to.

    python research/prune_points.py --run RUN --data data/echosynth-train --points 2 --out OUT
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from echotrack.config import EchoTrackConfig
from model.data.datasets import build_clip_dataset
from model.network.echotrack import EchoTrack, TrackQueries, build_echotrack
from model.training.train import WEIGHTS, load_trained, query_inputs, read_source


@torch.no_grad()
def mean_encoder_attention(model: EchoTrack, dataset, frames: int, seed: int = 0) -> list[torch.Tensor]:
    """Per encoder layer, the mean attention weight of every (head, level, point): [nH, nL, nP] each."""
    layers = [layer.self_attn for layer in model.transformer.encoder.layers]
    sums: list[torch.Tensor | None] = [None] * len(layers)
    rows = [0] * len(layers)
    hooks = []
    for i, attn in enumerate(layers):
        def hook(_module, _inputs, output, i=i, attn=attn):
            B, Q, _ = output.shape
            w = output.view(B, Q, attn.n_heads, -1).softmax(-1).view(B * Q, attn.n_heads, attn.n_levels,
                                                                      attn.n_points)
            total = w.sum(0)
            sums[i] = total if sums[i] is None else sums[i] + total
            rows[i] += B * Q
        hooks.append(attn.attention_weights.register_forward_hook(hook))
    try:
        order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed))[:frames].tolist()
        for index in order:
            item = dataset[index]
            audio, mask = model.encode_query(*query_inputs(model, item))
            image = item["images"][:1]
            model(model.encode_frame(image), audio, mask, TrackQueries.empty(1, model.d_model))
    finally:
        for h in hooks:
            h.remove()
    if rows[0] == 0:
        raise ValueError("no frame was run")
    return [s / n for s, n in zip(sums, rows)]


def prune_state(state: dict[str, torch.Tensor], prefix: str, keep: torch.Tensor) -> None:
    """Keep the points ``keep`` [nH, nL, k] (indices into nP) of the attention module at ``prefix``."""
    nH, nL, k = keep.shape
    for name, per_point in (("sampling_offsets", 2), ("attention_weights", 1)):
        for part in ("weight", "bias"):
            key = f"{prefix}.{name}.{part}"
            t = state[key]
            nP = t.shape[0] // (nH * nL * per_point)
            rows = t.view(nH, nL, nP, per_point, *t.shape[1:])
            index = keep.view(nH, nL, k, *([1] * (rows.dim() - 3))).expand(nH, nL, k, *rows.shape[3:])
            state[key] = rows.gather(2, index).reshape(nH * nL * k * per_point, *t.shape[1:]).clone()


def prune_encoder_points(model: EchoTrack, cfg: EchoTrackConfig, dataset, points: int, frames: int
                         ) -> tuple[dict[str, torch.Tensor], EchoTrackConfig, list[float]]:
    """The pruned state dict, its config and, per encoder layer, the share of the attention the kept points
    carried on ``frames`` frames of ``dataset``."""
    n_points = cfg.transformer.enc_points
    if not 0 < points < n_points:
        raise ValueError(f"points must be between 1 and {n_points - 1} (the model's encoder has {n_points})")
    means = mean_encoder_attention(model, dataset, frames)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    shares = []
    for i, mean in enumerate(means):
        keep = mean.topk(points, dim=-1).indices.sort(-1).values  # [nH, nL, k], in the original order
        shares.append(float((mean.gather(-1, keep).sum(-1) / mean.sum(-1)).mean()))
        prune_state(state, f"transformer.encoder.layers.{i}.self_attn", keep)
    pruned_cfg = cfg.replace(**{"transformer.enc_points": points})
    build_echotrack(pruned_cfg).load_state_dict(state)  # the pruned state fits the pruned config's model
    return state, pruned_cfg, shares


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="a run directory (its checkpoint.pt) or a checkpoint / model.pt")
    p.add_argument("--data", required=True, help="an Echo-Synth (or Echo-KITTI layout) dataset")
    p.add_argument("--split", default="train")
    p.add_argument("--points", type=int, required=True, help="encoder points to keep per head and level")
    p.add_argument("--frames", type=int, default=64, help="frames to average the attention over")
    p.add_argument("--out", type=Path, required=True, help="directory for the pruned model.pt")
    args = p.parse_args()
    torch.manual_seed(0)
    # a run directory's checkpoint.pt, as --init-from reads it: it also holds the speech word head, which
    # the run's model.pt does not (a fine-tuning run without it starts the auxiliary head from scratch)
    source_path, source = read_source(Path(args.run), "--run")
    if not source.get("speech"):
        print(f"note: {source_path} holds no speech word head; fine-tuning will start one from scratch")
    model, cfg = load_trained(source_path)
    dataset = build_clip_dataset(cfg.replace(**{"train.clip_frames": 1}), args.data, args.split)
    try:
        state, pruned_cfg, shares = prune_encoder_points(model, cfg, dataset, args.points, args.frames)
    except ValueError as exc:
        raise SystemExit(f"--points: {exc}") from None
    for i, share in enumerate(shares):
        print(f"encoder layer {i}: the kept points carried {share:.1%} of the attention")
    args.out.mkdir(parents=True, exist_ok=True)
    torch.save({"model": state, "config": pruned_cfg.to_dict(), "epoch": source.get("epoch"),
                "speech": source.get("speech")}, args.out / WEIGHTS)
    print(f"wrote {args.out / WEIGHTS} (transformer.enc_points {cfg.transformer.enc_points} -> {args.points})")


if __name__ == "__main__":
    main()
