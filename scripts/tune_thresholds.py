"""Choose the tracker's class and refer thresholds on a validation set, never on the test set.

The paper's thresholds (class > 0.7, refer > 0.5, Sec. 5.2) suit a model trained for 100 epochs; the
scores of a model trained for a few CPU hours are lower and less confident (focal losses with alpha 0.25
keep probabilities low until the model is sure). This script tracks the validation split with every pair
of ``--det`` x ``--refer`` thresholds (the keep threshold stays ``det - 0.1``, as 0.7 / 0.6 in the paper)
and every ``--momentum`` of the tracks' refer-score average (``tracker.refer_momentum``, 0 = the paper),
scores each with TrackEval's HOTA, prints the grid, and with ``--write`` stores the best pair in the run's
``config.json`` and ``model.pt`` (``tracker.*``), which ``export`` then carries into the manifest. The grid
and the choice are written to ``RUN/thresholds.json``.

    python scripts/tune_thresholds.py --run runs/edge --data data/echosynth-val --write
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
from pathlib import Path

import torch

from model.evaluation import evaluate_predictions_dir
from model.inference import TorchTracker, predict_split
from model.train import CONFIG, WEIGHTS, load_trained


def _tracker_fields(det: float, refer: float, momentum: float) -> dict[str, float]:
    return {"tracker.det_threshold": det, "tracker.refer_threshold": refer,
            "tracker.keep_threshold": round(max(det - 0.1, 0.0), 3), "tracker.refer_momentum": momentum}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--data", required=True, help="a validation set (not the test set)")
    p.add_argument("--split", default="test", help="its split to track")
    p.add_argument("--det", type=float, nargs="+", default=[0.4, 0.5, 0.6, 0.7])
    p.add_argument("--refer", type=float, nargs="+", default=[0.2, 0.3, 0.4, 0.5])
    p.add_argument("--momentum", type=float, nargs="+", default=[0.0],
                   help="tracker.refer_momentum values to try (0: the paper's per-frame refer decision)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--merge", type=Path, default=None,
                   help="an earlier thresholds.json on the same --data: its grid joins this one's in the choice "
                        "(tune in stages without re-running points)")
    p.add_argument("--write", action="store_true", help="store the best setting in the run")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model, cfg = load_trained(args.run)
    grid = []
    if args.merge is not None:
        earlier = json.loads(args.merge.read_text())
        if earlier["data"] != args.data:
            raise SystemExit(f"--merge: {args.merge} was tuned on {earlier['data']}, not on {args.data}")
        grid = [{"momentum": 0.0, **row} for row in earlier["grid"]]
    for det, refer, momentum in itertools.product(args.det, args.refer, args.momentum):
        trial = cfg.replace(**_tracker_fields(det, refer, momentum))
        with tempfile.TemporaryDirectory() as tmp:
            predict_split(TorchTracker(model, trial), args.data, args.split, tmp, progress=False)
            combined = evaluate_predictions_dir(args.data, args.split, tmp)["combined"]
        grid.append({"det": det, "refer": refer, "momentum": momentum,
                     **{k: combined[k] for k in ("HOTA", "DetA", "AssA", "MOTA")}})
        print(f"det {det:.2f} refer {refer:.2f} momentum {momentum:.2f}: HOTA {combined['HOTA']:.2f} "
              f"DetA {combined['DetA']:.2f} AssA {combined['AssA']:.2f}", flush=True)
    best = max(grid, key=lambda row: row["HOTA"])
    print(f"best on {args.data}: det {best['det']} refer {best['refer']} momentum {best['momentum']} "
          f"(HOTA {best['HOTA']:.2f})")
    (args.run / "thresholds.json").write_text(json.dumps({"data": args.data, "grid": grid, "best": best}, indent=2))
    if args.write:
        tuned = cfg.replace(**_tracker_fields(best["det"], best["refer"], best["momentum"]))
        tuned.to_json(args.run / CONFIG)
        state = torch.load(args.run / WEIGHTS, map_location="cpu", weights_only=False)
        state["config"] = tuned.to_dict()
        torch.save(state, args.run / WEIGHTS)
        print(f"thresholds written to {args.run / CONFIG} and {args.run / WEIGHTS}")


if __name__ == "__main__":
    main()
