"""Choose the tracker's class and refer thresholds on a validation set, never on the test set.

The paper's thresholds (class > 0.7, refer > 0.5, Sec. 5.2) suit a model trained for 100 epochs; the
scores of a model trained for a few CPU hours are lower and less confident (focal losses with alpha 0.25
keep probabilities low until the model is sure). This script tracks the validation split with every pair
of ``--det`` x ``--refer`` thresholds (the keep threshold stays ``det - 0.1``, as 0.7 / 0.6 in the paper)
and every ``--momentum`` of the tracks' refer-score average (``tracker.refer_momentum``, 0 = the paper)
and ``--report`` class threshold for a live track to be reported (``tracker.report_threshold``; by default
the birth threshold, as in MOTR), scores each with TrackEval's HOTA, prints the grid, and with ``--write``
stores the best setting in the run's ``config.json`` and ``model.pt`` (``tracker.*``), which ``export`` then
carries into the manifest. The grid and the choice are written to ``RUN/thresholds.json``.

The model runs once per ``--det``: the refer threshold, momentum and report threshold decide only which
live tracks are reported, never which live (``echotrack.tracking.ReferFilter``), so each of their
combinations replays the recorded tracks (``model.inference.write_replayed``) instead of tracking again.

    python scripts/tune_thresholds.py --run runs/edge --data data/echosynth-val --write
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time
from pathlib import Path

import torch

from model.evaluation import evaluate_predictions_dir
from model.inference import TorchTracker, predict_split, write_replayed
from model.train import CONFIG, WEIGHTS, load_trained


def _keep(det: float) -> float:
    return round(max(det - 0.1, 0.0), 3)


def _tracker_fields(det: float, refer: float, momentum: float, report: float | None = None) -> dict:
    return {"tracker.det_threshold": det, "tracker.refer_threshold": refer, "tracker.keep_threshold": _keep(det),
            "tracker.refer_momentum": momentum, "tracker.report_threshold": report}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--data", required=True, help="a validation set (not the test set)")
    p.add_argument("--split", default="test", help="its split to track")
    p.add_argument("--det", type=float, nargs="+", default=[0.4, 0.5, 0.6, 0.7])
    p.add_argument("--refer", type=float, nargs="+", default=[0.2, 0.3, 0.4, 0.5])
    p.add_argument("--momentum", type=float, nargs="+", default=[0.0],
                   help="tracker.refer_momentum values to try (0: the paper's per-frame refer decision)")
    p.add_argument("--report", type=float, nargs="+", default=None,
                   help="tracker.report_threshold values to try, each in [det - 0.1, 1] (default: the birth "
                        "threshold only, MOTR's rule; a lower one reports tracked objects whose score dipped)")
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
        grid = [{"momentum": 0.0, "report": None, **row} for row in earlier["grid"]]
    for det in args.det:
        recorded: dict[str, dict] = {}
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:  # one model pass; its reporting rule does not matter
            predict_split(TorchTracker(model, cfg.replace(**_tracker_fields(det, 0.5, 0.0))), args.data,
                          args.split, tmp, progress=False, record=recorded)
        print(f"det {det:.2f}: tracked {len(recorded)} sequences in {time.perf_counter() - t0:.0f} s", flush=True)
        for refer, momentum, report in itertools.product(args.refer, args.momentum, args.report or [None]):
            report_at = det if report is None else report
            if not _keep(det) <= report_at <= 1.0:
                print(f"det {det:.2f}: report {report_at:.2f} skipped (outside [{_keep(det)}, 1])")
                continue
            with tempfile.TemporaryDirectory() as tmp:
                write_replayed(recorded, tmp, report_at, refer, momentum)
                combined = evaluate_predictions_dir(args.data, args.split, tmp)["combined"]
            grid.append({"det": det, "refer": refer, "momentum": momentum, "report": report,
                         **{k: combined[k] for k in ("HOTA", "DetA", "AssA", "MOTA")}})
            print(f"det {det:g} refer {refer:g} momentum {momentum:g} report {report_at:g}: "
                  f"HOTA {combined['HOTA']:.2f} DetA {combined['DetA']:.2f} AssA {combined['AssA']:.2f}", flush=True)
    best = max(grid, key=lambda row: row["HOTA"])
    print(f"best on {args.data}: det {best['det']} refer {best['refer']} momentum {best['momentum']} "
          f"report {best['report'] if best['report'] is not None else 'det'} (HOTA {best['HOTA']:.2f})")
    (args.run / "thresholds.json").write_text(json.dumps({"data": args.data, "grid": grid, "best": best}, indent=2))
    if args.write:
        tuned = cfg.replace(**_tracker_fields(best["det"], best["refer"], best["momentum"], best["report"]))
        tuned.to_json(args.run / CONFIG)
        state = torch.load(args.run / WEIGHTS, map_location="cpu", weights_only=False)
        state["config"] = tuned.to_dict()
        torch.save(state, args.run / WEIGHTS)
        print(f"thresholds written to {args.run / CONFIG} and {args.run / WEIGHTS}")


if __name__ == "__main__":
    main()
