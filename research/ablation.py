"""The paper's component ablation (Sec. 5.5: fusion and ACTL) at an equal, reduced training budget.

Four variants of one config, identical but for the fusion and the refer head:

    baseline  fusion.kind=xattn (TransRMOT's one-way cross-attention) + linear refer head
    +Bi-FCFM  fusion.kind=bifcfm                                       + linear refer head
    +ACTL     fusion.kind=xattn                                        + ACTL refer head (Eq. 12-14)
    both      fusion.kind=bifcfm                                       + ACTL   (= the config itself)

Training four detectors from scratch is beyond a CPU budget, so the protocol is fine-tuning at an equal
budget: every variant starts from the same trained run (``--init-from``) with the parts under study --
the fusion (``fusion.*``) and the refer heads (``refer_embed.*``) -- freshly initialised in all four,
``both`` included, then trains ``--clips`` clips with ``echotrack train`` (same data order and schedule)
and is scored with ``echotrack eval`` on the same test split, at the same tracker thresholds (``--set``),
and with the threshold-free refer ROC AUC of ``research/diagnose.py`` (a refer head whose scores sit
below the shared threshold after a short fine-tune scores a low HOTA whatever its ranking). The backbone,
the audio encoder, the Deformable-DETR transformer and the class / box heads start trained, so the
differences measure how well each fusion and refer head learn to select the referred objects. A variant
whose run directory holds ``model.pt`` is not retrained, one with ``eval/metrics.json`` is not
re-evaluated and one with ``diagnose.json`` is not re-diagnosed, so the script can be rerun after an
interrupt. Writes ``ablation.json`` and ``ablation.md`` (the README table) into ``--out``.

    python research/ablation.py --data data/echosynth-train --test data/echosynth-test \
        --init-from RUN --clips 500 --out OUT \
        --set tracker.det_threshold=0.4 --set tracker.refer_threshold=0.3
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

import torch

from diagnose import diagnose  # research/diagnose.py, beside this script

VARIANTS = {
    "baseline": {"fusion.kind": "xattn", "fusion.use_frequency": False, "fusion.use_g_a2v": False,
                 "fusion.use_g_v2a": False, "heads.refer_head": "linear"},
    "+Bi-FCFM": {"heads.refer_head": "linear"},
    "+ACTL": {"fusion.kind": "xattn", "fusion.use_frequency": False, "fusion.use_g_a2v": False,
              "fusion.use_g_v2a": False},
    "both": {},
}
DIRS = {"baseline": "baseline", "+Bi-FCFM": "bifcfm", "+ACTL": "actl", "both": "both"}
METRICS = ("HOTA", "DetA", "AssA", "MOTA", "IDF1")
FRESH = ("fusion.", "refer_embed.")  # freshly initialised in every variant


def _run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def _last_epoch(run: Path) -> dict[str, str]:
    with (run / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["kind"] == "epoch"]
    if not rows:
        raise SystemExit(f"{run}/metrics.csv has no finished epoch")
    return rows[-1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="edge")
    p.add_argument("--data", required=True, help="training set")
    p.add_argument("--test", required=True, help="test set (split 'test')")
    p.add_argument("--init-from", required=True, help="the trained run every variant starts from")
    p.add_argument("--clips", type=int, default=600, help="training clips per variant (one epoch)")
    p.add_argument("--diagnose-clips", type=int, default=150,
                   help="test frames for the threshold-free refer ROC AUC of research/diagnose.py")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--only", nargs="*", default=None, help="variants to run (default: all)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="config override shared by all four variants, e.g. tracker.refer_threshold=0.3 "
                        "(the thresholds chosen for the shared run; repeatable)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    exe = str(Path(sys.executable).with_name("echotrack"))
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, overrides in VARIANTS.items():
        run = args.out / DIRS[name]
        if args.only is not None and name not in args.only:
            continue
        if not (run / "model.pt").exists():
            shared = [a for kv in args.set for a in ("--set", kv)]
            sets = shared + [a for k, v in overrides.items() for a in ("--set", f"{k}={json.dumps(v)}")]
            _run([exe, "train", "--config", args.config, *sets, "--data", args.data, "--out", str(run),
                  "--epochs", "1", "--clips-per-epoch", str(args.clips), "--init-from", args.init_from,
                  *(a for prefix in FRESH for a in ("--init-skip", prefix)),
                  "--threads", str(args.threads), "--no-progress"])
        if not (run / "eval" / "metrics.json").exists():
            _run([exe, "eval", "--data", args.test, "--split", "test", "--weights", str(run),
                  "--out", str(run / "eval"), "--threads", str(args.threads), "--no-progress"])
        diag_path = run / "diagnose.json"
        if not diag_path.exists():  # threshold-free: how well the refer head ranks referred objects
            diag_path.write_text(json.dumps(diagnose(str(run), args.test, clips=args.diagnose_clips), indent=2))
        diag = json.loads(diag_path.read_text())
        report = json.loads((run / "eval" / "metrics.json").read_text())
        epoch = _last_epoch(run)
        results[name] = {
            **{k: report["combined"][k] for k in METRICS},
            "refer_auc": diag["refer_auc"], "localised": diag["localised"],
            "loss": float(epoch["loss"]), "loss_refer": float(epoch["loss_refer"]),
            "num_sequences": report["num_sequences"], "overrides": overrides, "shared": args.set,
        }
    (args.out / "ablation.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = ["| variant | fusion | refer head | " + " | ".join(METRICS) + " | refer AUC | train loss | refer loss |",
             "|---|---|---|" + "---|" * (len(METRICS) + 3)]
    for name, r in results.items():
        fusion = "vanilla x-attn" if r["overrides"].get("fusion.kind") == "xattn" else "Bi-FCFM"
        head = "linear" if r["overrides"].get("heads.refer_head") == "linear" else "ACTL"
        lines.append(f"| {name} | {fusion} | {head} | " + " | ".join(f"{r[k]:.2f}" for k in METRICS)
                     + f" | {r['refer_auc']:.3f} | {r['loss']:.3f} | {r['loss_refer']:.3f} |")
    table = "\n".join(lines) + "\n"
    (args.out / "ablation.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
