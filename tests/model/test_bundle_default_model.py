"""scripts/bundle_default_model.py: bundling a run writes weights, config and card; --retune changes only
the tracker settings and the card's status and test metrics."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import torch

from echotrack.config import load_config
from model.network.echotrack import build_echotrack
from model.training.train import load_trained

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bundle_default_model.py"
METRICS = ("HOTA", "DetA", "AssA", "MOTA", "IDF1", "DetRe", "DetPr", "AssRe", "AssPr", "LocA")


def _bundle(*args: str) -> str:
    out = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300,
                         cwd=SCRIPT.parents[1])
    assert out.returncode == 0, out.stderr
    return out.stdout


def _metrics(path: Path, hota: float) -> Path:
    row = dict.fromkeys(METRICS, hota)
    path.write_text(json.dumps({"HOTA": hota, "num_sequences": 3, "combined": row,
                                "breakdown": {"speed": {"1.0": {**row, "num_sequences": 3}}}}))
    return path


def _tiny_run(run: Path, cfg, loss: float = 3.5, seconds: float = 60) -> None:
    """A run directory as `echotrack train` leaves it: an untrained tiny model and one epoch row."""
    run.mkdir()
    torch.save({"model": build_echotrack(cfg).state_dict(), "config": cfg.to_dict(), "epoch": 1}, run / "model.pt")
    with (run / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["kind", "epoch", "step", "lr", "seconds", "loss", "loss_refer", "loss_words"])
        w.writeheader()
        w.writerow({"kind": "epoch", "epoch": 1, "step": 10, "lr": 1e-4, "seconds": seconds, "loss": loss,
                    "loss_refer": 0.04, "loss_words": 0.2})


def test_bundle_then_retune_the_tracker(tmp_path):
    cfg = load_config("tiny")
    run, out = tmp_path / "run", tmp_path / "bundle"
    _tiny_run(run, cfg)
    _bundle("--run", str(run), "--eval", str(_metrics(tmp_path / "m1.json", 40.0)), "--out", str(out),
            "--data-command", "SYNTH-TRAIN", "--test-command", "SYNTH-TEST", "--train-command", "TRAIN",
            "--eval-command", "EVAL-1", "--eval-note", "NOTE-1")
    card = (out / "MODEL_CARD.md").read_text()
    assert "(HOTA 40.00)" in card and "| 1 | 1 | 3.500 |" in card and "NOTE-1" in card
    assert "overlap by IoU" not in card  # off (1.0) by default: no such sentence
    printed = _bundle("--retune", "--out", str(out), "--set-tracker", "refer_momentum=0.7", "report_threshold=0.65",
                      "miss_tolerance_frames=6", "report_overlap_iou=0.3", "referred_det_threshold=0.5",
                      "referred_det_refer=0.4",
                      "--eval", str(_metrics(tmp_path / "m2.json", 43.5)), "--tune-command", "TUNE-2",
                      "--eval-command", "EVAL-2", "--eval-note", "NOTE-2")
    assert "re-export" in printed
    _, written = load_trained(out)
    assert (written.tracker.refer_momentum, written.tracker.report_threshold) == (0.7, 0.65)
    assert written.tracker.det_threshold == cfg.tracker.det_threshold
    assert written.tracker.miss_tolerance_frames == 6 and isinstance(written.tracker.miss_tolerance_frames, int)
    assert json.loads((out / "config.json").read_text())["tracker"]["report_threshold"] == 0.65
    card = (out / "MODEL_CARD.md").read_text()
    assert "(HOTA 43.50)" in card and "(HOTA 40.00)" not in card and "NOTE-2" in card and "NOTE-1" not in card
    assert "| 1 | 1 | 3.500 |" in card and card.count("## Test metrics") == 1  # the history stays
    assert card.index("EVAL-1") < card.index("TUNE-2") < card.index("EVAL-2") < card.index("## Training loss")
    assert "> 0.65 to be reported once tracked" in card
    assert written.tracker.report_overlap_iou == 0.3 and "overlap by IoU > 0.3, only the older" in card
    assert (written.tracker.referred_det_threshold, written.tracker.referred_det_refer) == (0.5, 0.4)
    assert "(or > 0.5 when its own refer score is >= 0.4)" in card


def test_a_run_bundled_on_a_card_whose_runs_are_gone_keeps_its_history(tmp_path):
    """--continues-card: a later checkout continues the bundle (train --init-from) without its run
    directories; the new card still counts the earlier epochs, hours, speech stages and commands."""
    cfg = load_config("tiny")
    first, second, out = tmp_path / "first", tmp_path / "second", tmp_path / "bundle"
    for run, loss, seconds in ((first, 3.5, 3600), (second, 2.5, 1800)):
        _tiny_run(run, cfg, loss, seconds)
    (first / "speech_stages.json").write_text(json.dumps([{"epoch": 1, "step_in_epoch": 0, "steps": 100,
                                                          "seconds": 600, "auc_before": 0.5, "auc_after": 0.9,
                                                          "balance_words": True}]))
    _bundle("--run", str(first), "--eval", str(_metrics(tmp_path / "m1.json", 30.0)), "--out", str(out),
            "--data-command", "SYNTH-TRAIN", "--test-command", "SYNTH-TEST",
            "--train-command", "# stage 1 (this bundle)\nTRAIN-1",
            "--eval-command", "EVAL-1")
    encoder = tmp_path / "logmel.pt"  # an encoder trained alone (compare_speech_frontends.py --save), 12 min
    torch.save({"model": {}, "config": {**cfg.to_dict(), "query_encoder": {"frontend": "logmel"}},
                "speech_warmup": {"steps": 400, "seconds": 720, "loss": 0.05, "content_word_auc": 0.97,
                                  "colour_word_auc": 0.87}}, encoder)
    _bundle("--run", str(second), "--continues-card", str(out / "MODEL_CARD.md"), "--out", str(out),
            "--eval", str(_metrics(tmp_path / "m2.json", 35.0)), "--train-command", "# stage 2 (this bundle)\nTRAIN-2",
            "--eval-command", "EVAL-2", "--speech-encoder", str(encoder), "--speech-encoder-command", "SPEECH-2")
    card = (out / "MODEL_CARD.md").read_text()
    assert "trained for 2 epochs in 2 run(s), 1.87 h of wall time" in card  # 1 h + 10 min stage, 12 min, 0.5 h
    assert "| 1 | 1 | 3.500 |" in card and "| 2 | 1 | 2.500 |" in card
    assert "speech stage after epoch 1 of run 1" in card and card.count("speech stage") == 1
    assert "(`research/speech_stage.py`, words weighed by rarity): 100 steps" in card
    line = ("- speech encoder trained alone before run 2 (`research/compare_speech_frontends.py`, logmel front end, "
            "then `train --speech-init`): 400 steps from scratch, 12.0 min, final bag-of-words loss 0.050, "
            "content-word AUC on the test voices 0.970 (colour words 0.870)")
    assert line in card
    assert (card.index("SYNTH-TRAIN") < card.index("TRAIN-1") < card.index("EVAL-1") < card.index("SPEECH-2")
            < card.index("TRAIN-2"))
    assert "(HOTA 35.00)" in card and "(HOTA 30.00)" not in card
    # only the newest stage is "this bundle"
    assert "# stage 1\nTRAIN-1" in card and card.count("(this bundle)") == 1 and "# stage 2 (this bundle)" in card
    _bundle("--run", str(second), "--continues-card", str(out / "MODEL_CARD.md"), "--out", str(out),
            "--eval", str(_metrics(tmp_path / "m3.json", 36.0)), "--train-command", "TRAIN-3",
            "--eval-command", "EVAL-3")
    assert line in (out / "MODEL_CARD.md").read_text()  # the encoder's line carries over to later bundles
    torch.save({"model": {}, "config": cfg.to_dict()}, tmp_path / "bare.pt")
    failed = subprocess.run(
        [sys.executable, str(SCRIPT), "--run", str(second), "--continues-card", str(out / "MODEL_CARD.md"),
         "--out", str(tmp_path / "b2"), "--eval", str(tmp_path / "m3.json"), "--train-command", "T",
         "--eval-command", "E", "--speech-encoder", str(tmp_path / "bare.pt")],
        capture_output=True, text=True, timeout=300, cwd=SCRIPT.parents[1])
    assert failed.returncode != 0 and "no 'speech_warmup' record" in failed.stderr


def test_a_soup_is_bundled_with_its_run_history(tmp_path):
    """--weights: a model soup (research/average_weights.py) of the run and the bundle it continued is what
    gets bundled, while the card keeps counting the run's epochs and names the soup's ingredients."""
    cfg = load_config("tiny")
    run, soup, out = tmp_path / "run", tmp_path / "soup", tmp_path / "bundle"
    torch.manual_seed(0)
    _tiny_run(run, cfg)
    soup.mkdir()
    common = ["--run", str(run), "--eval", str(_metrics(tmp_path / "m.json", 41.0)), "--out", str(out),
              "--data-command", "SYNTH-TRAIN", "--test-command", "SYNTH-TEST", "--train-command", "TRAIN",
              "--eval-command", "EVAL"]
    failed = subprocess.run([sys.executable, str(SCRIPT), *common, "--weights", str(soup)], capture_output=True,
                            text=True, timeout=300, cwd=SCRIPT.parents[1])
    assert failed.returncode != 0 and "no soup.json" in failed.stderr and not out.exists()
    torch.manual_seed(1)
    soup_state = build_echotrack(cfg).state_dict()
    torch.save({"model": soup_state, "config": cfg.to_dict(), "epoch": 1}, soup / "model.pt")
    (soup / "soup.json").write_text(json.dumps({"runs": ["runs/a", "runs/b"], "missing_as_zero": False}))
    assert "bundled" in _bundle(*common, "--weights", str(soup))
    bundled = torch.load(out / "model.pt", map_location="cpu", weights_only=False)["model"]
    name = next(k for k, v in soup_state.items() if v.is_floating_point() and v.numel() > 10)
    assert torch.equal(bundled[name], soup_state[name].half())
    card = (out / "MODEL_CARD.md").read_text()
    assert "weights of run 1's bundle: the element-wise mean of `runs/a` and `runs/b`" in card
    assert "| 1 | 1 | 3.500 |" in card and "(HOTA 41.00)" in card
    # a later bundle that continues this one keeps the line in its history
    later = tmp_path / "later"
    _bundle("--run", str(run), "--eval", str(_metrics(tmp_path / "m2.json", 42.0)), "--out", str(later),
            "--continues-card", str(out / "MODEL_CARD.md"), "--train-command", "TRAIN-2", "--eval-command", "EVAL-2")
    assert "weights of run 1's bundle: the element-wise mean of `runs/a` and `runs/b`" in (
        later / "MODEL_CARD.md").read_text()
