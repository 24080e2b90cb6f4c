"""scripts/tune_thresholds.py on a tiny untrained run: the grid, --merge and --write."""

import json
import subprocess
import sys
from pathlib import Path

import torch

from echotrack.config import load_config
from model.network.echotrack import build_echotrack
from model.training.train import load_trained

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "tune_thresholds.py"


def _tune(*args: str) -> str:
    out = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300,
                         cwd=SCRIPT.parents[1])
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_grid_merge_and_write(synth_data, tmp_path):
    cfg = load_config("tiny")
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"model": build_echotrack(cfg).state_dict(), "config": cfg.to_dict(), "epoch": 0}, run / "model.pt")
    cfg.to_json(run / "config.json")
    # an untrained model's scores sit near the 0.01 prior: a 0.99 threshold reports nothing (HOTA 0), a
    # 0.001 threshold reports every query, some of which overlap the objects
    _tune("--run", str(run), "--data", str(synth_data), "--det", "0.99", "--refer", "0.5", "--keep-gap", "0.2",
          "--miss", "3", "--threads", "1")
    first = json.loads((run / "thresholds.json").read_text())
    assert len(first["grid"]) == 1 and first["grid"][0]["HOTA"] == 0.0
    assert (first["grid"][0]["keep_gap"], first["grid"][0]["miss"]) == (0.2, 3)
    (run / "stage1.json").write_text(json.dumps(first))
    printed = _tune("--run", str(run), "--data", str(synth_data), "--det", "0.001", "--refer", "0.001",
                    "--momentum", "0.5", "--report", "0.001", "0.5", "--overlap", "1", "0.3", "--miss", "2",
                    "--merge", str(run / "stage1.json"), "--write", "--threads", "1")
    tuned = json.loads((run / "thresholds.json").read_text())
    assert len(tuned["grid"]) == 5  # the merged stage and this one's two report thresholds x two overlaps
    assert [row["overlap"] for row in tuned["grid"]] == [1.0, 1.0, 0.3, 1.0, 0.3]  # the merged row: off
    # one model pass for det 0.001; its report 0.5 replays to nothing reported (the scores sit near 0.01)
    assert [row["HOTA"] for row in tuned["grid"] if row["report"] == 0.5] == [0.0, 0.0]
    assert printed.count("tracked") == 1
    best = tuned["best"]
    assert best["HOTA"] > 0 and (best["det"], best["refer"], best["momentum"], best["report"]) == (
        0.001, 0.001, 0.5, 0.001)
    assert "thresholds written" in printed
    _, written = load_trained(run)
    assert (written.tracker.det_threshold, written.tracker.refer_threshold) == (0.001, 0.001)
    assert written.tracker.refer_momentum == 0.5 and written.tracker.keep_threshold == 0.0
    assert written.tracker.report_threshold == 0.001
    assert written.tracker.report_overlap_iou == best["overlap"]
    assert written.tracker.miss_tolerance_frames == 2 == best["miss"]


def test_referred_birth_passes(synth_data, tmp_path):
    """--referred-det: each value (and 'none') is a model pass of its own, and the rule reaches it: with a
    birth threshold no score reaches, only the referred births (refer score >= 0) track anything."""
    cfg = load_config("tiny")
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"model": build_echotrack(cfg).state_dict(), "config": cfg.to_dict(), "epoch": 0}, run / "model.pt")
    cfg.to_json(run / "config.json")
    printed = _tune("--run", str(run), "--data", str(synth_data), "--det", "0.99", "--keep-gap", "0.99",
                    "--referred-det", "none", "0.001", "1.0", "--referred-refer", "0", "--refer", "0.001",
                    "--report", "0.001", "--write", "--threads", "1")
    assert printed.count("tracked") == 2 and "referred det 1 skipped (above det)" in printed
    grid = json.loads((run / "thresholds.json").read_text())["grid"]
    assert [row["referred_det"] for row in grid] == [None, 0.001]
    assert grid[0]["HOTA"] == 0.0 < grid[1]["HOTA"]
    _, written = load_trained(run)
    assert (written.tracker.referred_det_threshold, written.tracker.referred_det_refer) == (0.001, 0.0)
