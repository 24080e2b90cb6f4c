"""Choose the tracker's class and refer thresholds on a validation set, never on the test set.

The paper's thresholds (class > 0.7, refer > 0.5, Sec. 5.2) suit a model trained for 100 epochs; the
scores of a model trained for a few CPU hours are lower and less confident (focal losses with alpha 0.25
keep probabilities low until the model is sure). This script tracks the validation split under every
combination of

- ``--det``: the class score for a track to be born (``tracker.det_threshold``);
- ``--keep-gap``: the keep threshold is ``det`` minus it (by default 0.1, as 0.7 / 0.6 in the paper); a live
  track under it counts a miss;
- ``--miss``: the consecutive misses after which a track ends (``tracker.miss_tolerance_frames``);
- ``--referred-det`` and ``--referred-refer``: a second, lower birth threshold for detect queries whose refer
  score reaches the second value (``tracker.referred_det_threshold``, ``tracker.referred_det_refer``; ``none``:
  off, MOTR's rule);
- ``--refer``: the refer score for a track to be reported (``tracker.refer_threshold``);
- ``--momentum``: the tracks' refer-score average (``tracker.refer_momentum``, 0 = the paper);
- ``--report``: the class score for a live track to be reported (``tracker.report_threshold``; by default
  the birth threshold, as in MOTR);
- ``--overlap``: the IoU above which a reported track that overlaps an older reported one is not reported
  (``tracker.report_overlap_iou``, 1 = off, the paper);

scores each with TrackEval's HOTA, prints the grid, and with ``--write`` stores the best setting in the
run's ``config.json`` and ``model.pt`` (``tracker.*``), which ``export`` then carries into the manifest. The
grid and the choice are written to ``RUN/thresholds.json``.

The first five decide which tracks live, so the model runs once per combination of them. The other four
decide only which live tracks are reported (``echotrack.tracking.ReferFilter``), so each of their
combinations replays the recorded tracks (``model.evaluation.inference.write_replayed``) instead of tracking again.

    python scripts/tune_thresholds.py --run RUN_DIR --data data/echosynth-val --write
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time
from pathlib import Path

import torch

from model.evaluation.inference import TorchTracker, predict_split, write_replayed
from model.evaluation.metrics import evaluate_predictions_dir
from model.training.train import CONFIG, WEIGHTS, load_trained


def _keep(det: float, gap: float = 0.1) -> float:
    return round(max(det - gap, 0.0), 3)


def _referred_det(value: str) -> float | None:
    return None if value.lower() in ("none", "off") else float(value)


def _tracker_fields(det: float, refer: float, momentum: float, report: float | None = None,
                    overlap: float = 1.0, keep_gap: float = 0.1, miss: int | None = None,
                    referred_det: float | None = None, referred_refer: float = 0.5) -> dict:
    fields = {"tracker.det_threshold": det, "tracker.refer_threshold": refer,
              "tracker.keep_threshold": _keep(det, keep_gap), "tracker.refer_momentum": momentum,
              "tracker.report_threshold": report, "tracker.report_overlap_iou": overlap,
              "tracker.referred_det_threshold": referred_det, "tracker.referred_det_refer": referred_refer}
    return fields if miss is None else {**fields, "tracker.miss_tolerance_frames": miss}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--data", required=True, help="a validation set (not the test set)")
    p.add_argument("--split", default="test", help="its split to track")
    p.add_argument("--det", type=float, nargs="+", default=[0.4, 0.5, 0.6, 0.7])
    p.add_argument("--keep-gap", type=float, nargs="+", default=[0.1],
                   help="keep threshold = det - this (a live track under it counts a miss); each value is a model "
                        "pass")
    p.add_argument("--miss", type=int, nargs="+", default=None,
                   help="tracker.miss_tolerance_frames values to try, each a model pass (default: the run's)")
    p.add_argument("--referred-det", type=_referred_det, nargs="+", default=[None],
                   help="tracker.referred_det_threshold values to try ('none': off), each <= its det and a model "
                        "pass: a detect query whose refer score is >= --referred-refer is born down to it")
    p.add_argument("--referred-refer", type=float, nargs="+", default=[0.5],
                   help="tracker.referred_det_refer values to try, each a model pass (only with --referred-det)")
    p.add_argument("--refer", type=float, nargs="+", default=[0.2, 0.3, 0.4, 0.5])
    p.add_argument("--momentum", type=float, nargs="+", default=[0.0],
                   help="tracker.refer_momentum values to try (0: the paper's per-frame refer decision)")
    p.add_argument("--report", type=float, nargs="+", default=None,
                   help="tracker.report_threshold values to try, each in [det - 0.1, 1] (default: the birth "
                        "threshold only, MOTR's rule; a lower one reports tracked objects whose score dipped)")
    p.add_argument("--overlap", type=float, nargs="+", default=[1.0],
                   help="tracker.report_overlap_iou values to try, each in (0, 1] (1: every reported track, the "
                        "paper; lower: of two reported tracks overlapping above it, only the older one)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--merge", type=Path, default=None,
                   help="an earlier thresholds.json on the same --data: its grid joins this one's in the choice "
                        "(tune in stages without re-running points)")
    p.add_argument("--write", action="store_true", help="store the best setting in the run")
    return p


def _merged_grid(args: argparse.Namespace, run_miss: int) -> list[dict]:
    """The grid rows of ``--merge`` (none without it), each with every setting this script now tunes."""
    if args.merge is None:
        return []
    earlier = json.loads(args.merge.read_text())
    if earlier["data"] != args.data:
        raise SystemExit(f"--merge: {args.merge} was tuned on {earlier['data']}, not on {args.data}")
    # rows from before a setting was tuned ran at its default (the miss tolerance: the run's)
    return [{"momentum": 0.0, "report": None, "overlap": 1.0, "keep_gap": 0.1, "miss": run_miss,
             "referred_det": None, "referred_refer": 0.5, **row} for row in earlier["grid"]]


def _model_passes(args: argparse.Namespace, run_miss: int) -> list[tuple]:
    """``(det, keep_gap, miss, referred_det, referred_refer)`` of every lifecycle setting: one model pass each."""
    births = [(d, r) for d, r in itertools.product(args.referred_det, args.referred_refer)
              if d is not None or r == args.referred_refer[0]]  # off is one pass, whatever --referred-refer
    return [(det, keep_gap, miss, referred_det, referred_refer) for det, keep_gap, miss, (referred_det, referred_refer)
            in itertools.product(args.det, args.keep_gap, args.miss or [run_miss], births)]


def _track_and_replay(model, cfg, args: argparse.Namespace, det: float, keep_gap: float, miss: int,
                      referred_det: float | None, referred_refer: float) -> list[dict]:
    """One model pass with this lifecycle setting, then every reporting rule replayed on its recorded tracks and
    scored: the grid rows (none when ``referred_det`` is above ``det``)."""
    recorded: dict[str, dict] = {}
    keep = _keep(det, keep_gap)
    lifecycle = f"det {det:g} keep {keep:g} miss {miss}"
    if referred_det is not None:
        if referred_det > det:
            print(f"{lifecycle}: referred det {referred_det:g} skipped (above det)")
            return []
        lifecycle += f" referred det {referred_det:g} at refer {referred_refer:g}"
    t0 = time.perf_counter()
    passing = cfg.replace(**_tracker_fields(det, 0.5, 0.0, keep_gap=keep_gap, miss=miss,
                                            referred_det=referred_det, referred_refer=referred_refer))
    with tempfile.TemporaryDirectory() as tmp:  # one model pass; its reporting rule does not matter
        predict_split(TorchTracker(model, passing), args.data, args.split, tmp, progress=False, record=recorded)
    print(f"{lifecycle}: tracked {len(recorded)} sequences in {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    for refer, momentum, report, overlap in itertools.product(args.refer, args.momentum, args.report or [None],
                                                              args.overlap):
        report_at = det if report is None else report
        if not keep <= report_at <= 1.0:
            print(f"{lifecycle}: report {report_at:.2f} skipped (outside [{keep}, 1])")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            write_replayed(recorded, tmp, report_at, refer, momentum, overlap)
            combined = evaluate_predictions_dir(args.data, args.split, tmp)["combined"]
        rows.append({"det": det, "keep_gap": keep_gap, "miss": miss, "referred_det": referred_det,
                     "referred_refer": referred_refer, "refer": refer, "momentum": momentum,
                     "report": report, "overlap": overlap,
                     **{k: combined[k] for k in ("HOTA", "DetA", "AssA", "MOTA")}})
        print(f"{lifecycle} refer {refer:g} momentum {momentum:g} report {report_at:g} overlap {overlap:g}: "
              f"HOTA {combined['HOTA']:.2f} DetA {combined['DetA']:.2f} AssA {combined['AssA']:.2f}", flush=True)
    return rows


def _write_best(run: Path, cfg, best: dict) -> None:
    """The best setting into the run's ``config.json`` and ``model.pt``."""
    tuned = cfg.replace(**_tracker_fields(best["det"], best["refer"], best["momentum"], best["report"],
                                          best["overlap"], best["keep_gap"], best["miss"],
                                          best["referred_det"], best["referred_refer"]))
    tuned.to_json(run / CONFIG)
    state = torch.load(run / WEIGHTS, map_location="cpu", weights_only=False)
    state["config"] = tuned.to_dict()
    torch.save(state, run / WEIGHTS)
    print(f"thresholds written to {run / CONFIG} and {run / WEIGHTS}")


def main() -> None:
    args = _parser().parse_args()
    torch.set_num_threads(args.threads)
    model, cfg = load_trained(args.run)
    run_miss = cfg.tracker.miss_tolerance_frames
    grid = _merged_grid(args, run_miss)
    for setting in _model_passes(args, run_miss):
        grid += _track_and_replay(model, cfg, args, *setting)
    best = max(grid, key=lambda row: row["HOTA"])
    print(f"best on {args.data}: det {best['det']} keep {_keep(best['det'], best['keep_gap'])} "
          f"miss {best['miss']} referred det {best['referred_det']} at refer {best['referred_refer']} "
          f"refer {best['refer']} momentum {best['momentum']} "
          f"report {best['report'] if best['report'] is not None else 'det'} overlap {best['overlap']} "
          f"(HOTA {best['HOTA']:.2f})")
    (args.run / "thresholds.json").write_text(json.dumps({"data": args.data, "grid": grid, "best": best}, indent=2))
    if args.write:
        _write_best(args.run, cfg, best)

if __name__ == "__main__":
    main()
